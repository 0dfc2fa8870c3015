"""DPP with linear function approximation on the RBF grid features (paper Eqs. 8-10), solved in the
N x N dual (Eq. 13), as a learner with the interface of :class:`kdpp_jax.learner.Learner`.

Primal problem (Eqs. 8, 10): with Phi the ``(N, F)`` grid features of the N stored samples and y the
DPP targets O Psi_t (Eq. 9),

    theta = argmin |Phi theta - y|^2 + sigma^2 |theta|^2 = (Phi^T Phi + sigma^2 I)^-1 Phi^T y.

By the push-through (Woodbury) identity of Eq. 13, ``(Phi^T Phi + sigma^2 I)^-1 Phi^T =
Phi^T (Phi Phi^T + sigma^2 I)^-1``, so ``theta = Phi^T c`` with the dual weights

    c = (K + sigma^2 I)^-1 y,      K = Phi Phi^T,  K_nm = k(x_n, x_m)  (:mod:`.features`),

and ``Psi(x) = phi(x)^T theta = sum_n c_n k(x, x_n)`` over ALL stored samples. The F x F primal
system (531441^2 entries at 4 DOF, 2.3 TB in float64) is never formed; the dual one is N x N with N
the padded store capacity (T x I x J rounded up to whole chunks).

One iteration (t = ``state.iteration``), exactly KDPP's loop with the grid kernel in place of the
dictionary:

1. I rollouts of J steps, uniform at t = 0, else the soft-max policy of Eq. 20 with ``eta_explore``
   on Psi_t (:func:`collect_samples`, the same sampling stream as KDPP);
2. the samples join the store (their c is 0, so Psi_t is unchanged);
3. DPP targets y (Eq. 9, the Boltzmann operator with ``eta``) for every stored sample under the
   current c, K built ``chunk_size`` rows at a time (:func:`dpp_dual_system`), then the ridge solve
   by Cholesky (:func:`ridge_dual_solve`, with the jitter escalation of KDPP's solve); ``sweeps``
   times, as KDPP;
4. a greedy test rollout.

The padded rows and columns of the system are the identity and their targets 0, so c = 0 there,
and the regression runs on the smallest static leading block of the store that holds the stored
samples, its k x k system built at that size (:func:`fit_on_leading_block`,
``algo.num_block_sizes``). A non-finite target or a failed solve keeps the whole previous state
(as KDPP).

``seed_batching = "map"``: the N x N temporaries are GBs per seed on the real configs, so seeds run
one after another inside one program (``jax.lax.map``), never vmapped side by side.

``algo.incremental_factor``: the Gram matrix of the stored samples never changes (the grid is
fixed), so the Cholesky factor of ``K + sigma^2 I`` is kept in the state and extended by the new
samples' rows (:func:`grow_factor`) instead of refactored, and each sweep solves against it
(:func:`solve_with_factor`). ``seed_batching`` is then ``"sequential"``: each seed's state holds
an N x N factor, so ``kdpp-train`` runs the seeds as one-seed programs, one after another.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_solve, solve_triangular

from kdpp_jax.baselines.features import (
    action_rbf_grid,
    action_table_gram,
    check_dual_tractable,
    dual_action_weights,
    dual_preferences,
    grid_center_diagonal,
    grid_feature_count,
    resolve_action_features,
    ridge_resolution,
    state_rbf_grid,
    store_state_kernel,
)
from kdpp_jax.blocks import leading_block_sizes, on_leading_block
from kdpp_jax.dpp import boltzmann_entropy, dpp_target, entropy_sample
from kdpp_jax.kernels import HIGHEST
from kdpp_jax.learner import Hyperparameters, LearnerConfig
from kdpp_jax.regression import SolveInfo, cholesky_with_jitter
from kdpp_jax.rollout import (
    Transitions,
    exploration_temperature,
    greedy_test_rollout,
    rollout,
    softmax_policy,
)
from kdpp_jax.samples import (
    SampleStore,
    append_samples,
    empty_store,
    filled_chunks,
    leading_samples,
    next_state_piece,
    next_state_values,
    store_chunk,
)


class DualState(NamedTuple):
    """State of a dual grid-feature learner (DPP, LSPI)."""

    weights: jax.Array  # (N,) dual weights c over the sample store, 0 on padding
    samples: SampleStore
    iteration: jax.Array  # () int32, t of the next iteration
    rejected_full: jax.Array  # () int32, always 0 (the dual basis refuses nothing the store keeps)
    dropped_samples: jax.Array  # () int32, transitions refused by a full sample store, cumulative
    hyper: Hyperparameters
    #: DPP with ``algo.incremental_factor``: ``(N, N)`` lower Cholesky factor of ``K + sigma^2 I``
    #: on the stored samples in its leading rows (the rest is never read); None otherwise
    factor: jax.Array | None = None


# ---------------------------------------------------------------------------------------------
# Pieces shared by every baseline learner


def collect_samples(env, preferences_fn: Callable, key, iteration, eta_explore,
                    num_trajectories: int, steps: int, dtype, schedule: str = "constant"):
    """Lines 3-6 of Algorithm 1 for any value function: uniform at t = 0, else the soft-max policy
    of Eq. 20 with ``eta_explore`` (following ``schedule``,
    :func:`kdpp_jax.rollout.exploration_temperature`). The same calls as KDPP, so t = 0 gives
    KDPP's samples.

    Returns ``(transitions (I, J, ...), flat transitions (I * J, ...) in dtype)``."""
    eta_b = exploration_temperature(eta_explore, iteration, schedule)
    policy = softmax_policy(preferences_fn, eta_b)
    tr, _, _ = rollout(env, policy, key, num_trajectories, steps)
    flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), tr)
    flat = Transitions(flat.obs.astype(dtype), flat.action, flat.reward.astype(dtype),
                       flat.next_obs.astype(dtype))
    return tr, flat


def samples_finite(flat: Transitions) -> jax.Array:
    return (jnp.all(jnp.isfinite(flat.obs)) & jnp.all(jnp.isfinite(flat.reward))
            & jnp.all(jnp.isfinite(flat.next_obs)))


def keep_state_on_fault(new_state, state, good):
    """The new state if ``good``, else the previous one whole (with the iteration counted)."""
    old = state._replace(iteration=state.iteration + 1)
    return jax.tree_util.tree_map(lambda n, o: jnp.where(good, n, o), new_state, old)


def iteration_metrics(env, state, new_state, good, tr, test, test_metrics, final, samples, *,
                      dictionary_size, dictionary_added, dictionary_full, targets_finite, solve_ok,
                      target_sq, fit_residual, solve_jitter, policy_entropy) -> dict:
    """The metrics dict of :meth:`kdpp_jax.learner.Learner.iteration`, key for key
    (``policy_entropy`` 0 for LSPI and KLSPI, whose backups use the greedy policy: the max)."""
    rewards = test.reward
    metrics = {
        "iteration": state.iteration,
        "test_return": jnp.sum(rewards),
        "final_reward": rewards[-1],
        "success": env.success(final),
        # the criterion met at some step of the test rollout (not necessarily the last)
        "test_reached": jnp.any(test_metrics["success"]),
        "dictionary_size": jnp.asarray(dictionary_size, jnp.int32),
        "dictionary_added": jnp.asarray(dictionary_added, jnp.int32),
        "dictionary_full": jnp.asarray(dictionary_full, bool),
        "dictionary_rejected_full": new_state.rejected_full,
        "samples": samples.count,
        "samples_dropped": new_state.dropped_samples,
        "targets_finite": targets_finite,
        "solve_ok": solve_ok,
        "state_kept": ~good,
        "explore_return": jnp.mean(jnp.sum(tr.reward, axis=1)),
        "target_rms": jnp.sqrt(target_sq / samples.count),
        "fit_residual": fit_residual,
        "solve_jitter": solve_jitter,
        "policy_entropy": jnp.asarray(policy_entropy, target_sq.dtype),
    }
    metrics.update({f"test_{k}": v for k, v in final.metrics.items()})
    metrics["trace_reward"] = rewards
    metrics["trace_obs"] = test.next_obs
    metrics.update({f"trace_{k}": v for k, v in test_metrics.items()})
    return metrics


# ---------------------------------------------------------------------------------------------
# The DPP pieces


def next_state_preferences(store: SampleStore, psi_s, w, state_kernel: Callable,
                           chunk_size: int, precision=HIGHEST) -> jax.Array:
    """``Psi(s'_n, .)`` for every stored sample, ``(N, |A|)``, from ``psi_s = Psi(s_n, .)``:
    a stored sample's next state is the next row's state but at a trajectory's last step, so
    only those rows (about one in J) are evaluated, ``chunk_size`` at a time
    (:func:`kdpp_jax.samples.next_state_values`; exact in any layout). Rows at and past the count
    are 0."""
    return next_state_values(store.obs, store.next_obs, store.mask, psi_s,
                             lambda s: dual_preferences(state_kernel, s, w, precision), chunk_size)


def stored_targets(store: SampleStore, psi_s, w, state_kernel: Callable, gamma, eta,
                   chunk_size: int, precision=HIGHEST):
    """DPP targets (Eq. 9) of every stored sample from ``psi_s = Psi(s_n, .)`` (``(N, |A|)``)
    under the dual action weights ``w``: ``(y (N,), 0 past the count; whether all are finite)``."""
    psi_next = next_state_preferences(store, psi_s, w, state_kernel, chunk_size, precision)
    psi_sa = jnp.take_along_axis(psi_s, store.action[:, None], axis=1)[:, 0]
    y = jnp.where(store.mask,
                  dpp_target(psi_sa, psi_s, psi_next, store.reward, gamma, eta), 0.0)
    return y, jnp.all(jnp.isfinite(y))


def dpp_targets(store: SampleStore, c, state_kernel: Callable, action_table, gamma, eta,
                chunk_size: int, precision=HIGHEST):
    """DPP targets (Eq. 9) of every stored sample under the dual weights ``c``, ``chunk_size``
    rows at a time, without the system (:func:`dpp_dual_system` builds both): one kernel pass
    over the stored states, the next states taken from it (:func:`next_state_preferences`).
    Returns ``(y (N,), 0 on padding; whether every target is finite)``."""
    w = dual_action_weights(c, store.action, action_table, store.mask)  # (A, N)
    num_chunks = filled_chunks(store, chunk_size)

    def body(carry):
        i, psi = carry
        obs = jax.lax.dynamic_slice_in_dim(store.obs, i * chunk_size, chunk_size, axis=0)
        psi_i = dual_preferences(state_kernel, obs, w, precision)  # (c, A)
        return i + 1, jax.lax.dynamic_update_slice_in_dim(psi, psi_i, i * chunk_size, axis=0)

    init = (jnp.zeros((), jnp.int32), jnp.zeros((store.capacity, w.shape[0]), c.dtype))
    _, psi_s = jax.lax.while_loop(lambda s: s[0] < num_chunks, body, init)
    return stored_targets(store, psi_s, w, state_kernel, gamma, eta, chunk_size, precision)


def dpp_dual_system(store: SampleStore, c, state_kernel: Callable, action_table, gamma, eta, sigma,
                    chunk_size: int, precision=HIGHEST):
    """DPP targets (Eq. 9) under the dual weights ``c`` and the ridge system of Eq. 13.

    Built ``chunk_size`` rows at a time over the chunks that hold samples.

    Args:
      store: the padded sample store, capacity N (a multiple of ``chunk_size``); also the basis.
      c: ``(N,)`` dual weights of Psi_t (0 on padding and on samples not yet fitted).
      state_kernel: ``states (n, ds) -> (n, N)`` kernel against the store's states.
      action_table: ``(|A|, |A|)`` action factor K_A.
      gamma, eta, sigma: discount, operator inverse temperature, ridge (sigma^2 on the diagonal).
    Returns:
      ``system (N, N)``: ``K + sigma^2 I`` on stored rows and columns, identity on padding;
      ``y (N,)``: targets, 0 on padding; whether every target is finite.
    """
    n = store.capacity
    mask = store.mask
    w = dual_action_weights(c, store.action, action_table, mask)  # (A, N)
    num_chunks = filled_chunks(store, chunk_size)

    def body(carry):  # K's rows and Psi at the stored states from one kernel pass
        i, system, psi = carry
        obs, act, _, _, valid = store_chunk(store, i, chunk_size)
        ks = state_kernel(obs)  # (c, N)
        block = jnp.where(valid[:, None] & mask[None, :],
                          ks * action_table[act][:, store.action], 0.0)  # (c, N) rows of K
        system = jax.lax.dynamic_update_slice_in_dim(system, block, i * chunk_size, axis=0)
        psi = jax.lax.dynamic_update_slice_in_dim(
            psi, jnp.matmul(ks, w.T, precision=precision), i * chunk_size, axis=0)
        return i + 1, system, psi

    init = (jnp.zeros((), jnp.int32), jnp.zeros((n, n), c.dtype),
            jnp.zeros((n, w.shape[0]), c.dtype))
    _, system, psi_s = jax.lax.while_loop(lambda s: s[0] < num_chunks, body, init)
    y, finite = stored_targets(store, psi_s, w, state_kernel, gamma, eta, chunk_size, precision)
    diag = jnp.arange(n)
    system = system.at[diag, diag].add(jnp.where(mask, jnp.square(sigma), 1.0).astype(c.dtype))
    return system, y, finite


def ridge_dual_solve(system, y, jitter_scale=None, rebuild: Callable | None = None,
                     jitter_tries: int = 8) -> tuple[jax.Array, SolveInfo]:
    """``c = system^-1 y`` for the SPD ridge system, by Cholesky with up to ``jitter_tries``
    jittered retries (in steps of ``jitter_scale``, by default the system's mean diagonal),
    factored with :func:`kdpp_jax.linalg.cholesky_in_place`. ``rebuild() -> system``, if given,
    serves the jittered tries, so that ``system`` need not outlive its factorisation
    (:func:`kdpp_jax.regression.cholesky_with_jitter`)."""
    chol, info = cholesky_with_jitter(system, jitter_tries, method="in_place", scale=jitter_scale,
                                      rebuild=rebuild)
    return cho_solve((chol, True), y), info


def new_kernel_rows(store: SampleStore, start, num_rows: int, state_kernel: Callable,
                    action_table) -> jax.Array:
    """Rows ``[start, start + num_rows)`` of K over the stored columns (0 past the count),
    ``(num_rows, N)``: the kernel rows of the samples appended at ``start``."""
    obs = jax.lax.dynamic_slice_in_dim(store.obs, start, num_rows, axis=0)
    act = jax.lax.dynamic_slice_in_dim(store.action, start, num_rows, axis=0)
    rows = state_kernel(obs) * action_table[act][:, store.action]
    return jnp.where(store.mask[None, :], rows, 0.0)


def live_factor_rows(factor, s, block: int, count, width: int | None = None):
    """Rows ``s .. s + block`` of the kept factor (its first ``width`` columns, default all),
    zero on the rows at and past ``count`` (whatever they hold is never read), and their
    ``block x block`` diagonal block with the identity on those rows. Returns ``(rows, diag)``."""
    width = factor.shape[1] if width is None else width
    live = s + jnp.arange(block) < count
    rows = jax.lax.dynamic_slice(factor, (s, jnp.int32(0)), (block, width))
    rows = jnp.where(live[:, None], rows, 0.0)
    diag = jax.lax.dynamic_slice_in_dim(rows, s, block, axis=1)
    diag = jnp.where(live[:, None] & live[None, :], diag, jnp.eye(block, dtype=diag.dtype))
    return rows, diag


def extend_factor_rows(factor, rows, start, sigma, width: int, block: int,
                       precision=HIGHEST, tiers: tuple[int, ...] | None = None
                       ) -> tuple[jax.Array, jax.Array]:
    """The rows ``[start, start + B)`` of the lower Cholesky factor of ``K + sigma^2 I`` once B
    samples join the ``start`` already factored.

    The Gram matrix of the stored samples never changes (the grid features are fixed), so the
    factor ``L`` of iteration t is the leading block of that of iteration t + 1:

        [K11 + s^2 I   K21^T      ]   [L11  0  ] [L11^T  X^T  ]
        [K21           K22 + s^2 I] = [X    L22] [0      L22^T],

    ``X = K21 L11^-T`` (blocked forward substitution, ``block`` columns at a time, the
    off-diagonal products as matmuls) and ``L22 = chol(K22 + s^2 I - X X^T)``. Block j's matmul
    runs over the columns of the smallest of ``tiers`` past it (static widths), about ``B start^2``
    FLOPs in all with enough tiers (``2 B width start`` with the one tier ``width``), against the
    ``start^3 / 3`` of refactoring.

    Args:
      factor: ``(N, N)``, the factor of the first ``start`` samples in its leading rows (the
        rows past them are not read).
      rows: ``(B, N)`` kernel rows of the new samples, columns past ``start + B`` zero
        (:func:`new_kernel_rows`); ``start + B <= N``.
      width: static columns of ``X`` worked on, ``start <= width <= N``, a multiple of ``block``
        (a leading-block size).
      tiers: increasing multiples of ``block`` ending at ``width`` (default ``(width,)``).
    Returns:
      ``(new rows (B, N), whether L22 is finite)``.
    """
    n = factor.shape[0]
    b = rows.shape[0]
    tiers = (width,) if tiers is None else tuple(tiers)
    if width % block or width > n or tiers[-1] != width or any(
            t % block or t <= u for t, u in zip(tiers, (0,) + tiers[:-1])):
        raise ValueError(f"width {width} and tiers {tiers} must be increasing multiples of "
                         f"{block} ending at the width, at most {n}")
    start = jnp.asarray(start, jnp.int32)
    k21t = jnp.where(jnp.arange(width)[:, None] < start, rows[:, :width].T, 0.0)  # (width, B)

    def body_at(w):
        def body(j, xt):  # X^T, (width, B); its rows >= s are still 0
            s = (j * block).astype(jnp.int32)
            lrow, diag = live_factor_rows(factor, s, block, start, w)  # rows of L11
            rhs = (jax.lax.dynamic_slice_in_dim(k21t, s, block, axis=0)
                   - jnp.matmul(lrow, xt[:w], precision=precision))  # (block, B)
            return jax.lax.dynamic_update_slice_in_dim(
                xt, solve_triangular(diag.T, rhs, lower=False, trans="T"), s, axis=0)
        return body

    blocks = (start + block - 1) // block
    xt = jnp.zeros((width, b), rows.dtype)
    lo = 0
    for w in tiers:  # blocks j with j * block in [previous tier, w): columns < w suffice
        xt = jax.lax.fori_loop(jnp.minimum(lo // block, blocks), jnp.minimum(w // block, blocks),
                               body_at(w), xt)
        lo = w
    x = xt.T
    k22 = jax.lax.dynamic_slice_in_dim(rows, start, b, axis=1)
    s22 = (k22 + jnp.square(sigma).astype(rows.dtype) * jnp.eye(b, dtype=rows.dtype)
           - jnp.matmul(x, x.T, precision=precision))
    l22 = jnp.linalg.cholesky(s22)
    out = jax.lax.dynamic_update_slice_in_dim(jnp.pad(x, ((0, 0), (0, n - width))), l22, start,
                                              axis=1)
    return out, jnp.all(jnp.isfinite(l22))


#: static column tiers per leading block that :func:`grow_factor`'s substitution steps through
#: (:func:`kdpp_jax.blocks.leading_block_sizes` of the block)
FACTOR_TIERS = 8


def solve_with_factor(factor, y, count, block: int, precision=HIGHEST) -> jax.Array:
    """``(L L^T)^-1 y`` on the first ``count`` rows for the kept factor ``L (N, N)`` of
    :func:`grow_factor`, 0 past them (whatever L holds there), by blocked forward and back
    substitution over the ``ceil(count / block)`` filled row blocks: ``block x N`` row slices of
    L and matrix-vector products. Why not ``cho_solve``: XLA's triangular solve wants L
    column-major and copies the whole factor to get it (3.13 N^2 of temporaries at N = 4096)."""
    n = factor.shape[0]
    count = jnp.asarray(count, jnp.int32)
    num_blocks = (count + block - 1) // block
    inside = jnp.arange(n) < count
    y = jnp.where(inside, y, 0.0)

    def forward(j, z):  # z_j = L_jj^-1 (y_j - L_j,<j z_<j); z is 0 from row j * block on
        s = (j * block).astype(jnp.int32)
        rows, diag = live_factor_rows(factor, s, block, count)
        r = jax.lax.dynamic_slice_in_dim(y, s, block) - jnp.matmul(rows, z, precision=precision)
        return jax.lax.dynamic_update_slice_in_dim(
            z, solve_triangular(diag.T, r, lower=False, trans="T"), s, axis=0)

    def backward(i, carry):  # x_j = L_jj^-T r_j, then r_<j -= L_j,<j^T x_j (row slices only)
        x, r = carry
        s = ((num_blocks - 1 - i) * block).astype(jnp.int32)
        rows, diag = live_factor_rows(factor, s, block, count)
        xj = solve_triangular(diag.T, jax.lax.dynamic_slice_in_dim(r, s, block), lower=False)
        r = r - jnp.where(jnp.arange(n) < s, jnp.matmul(xj, rows, precision=precision), 0.0)
        return jax.lax.dynamic_update_slice_in_dim(x, xj, s, axis=0), r

    z = jax.lax.fori_loop(0, num_blocks, forward, jnp.zeros_like(y))
    x, _ = jax.lax.fori_loop(0, num_blocks, backward, (jnp.zeros_like(y), z))
    return jnp.where(inside, x, 0.0)


def factor_product(factor, v, count, block: int, precision=HIGHEST) -> jax.Array:
    """``L L^T v`` on the first ``count`` rows for the kept factor ``L`` (0 past them), by
    ``block x N`` row slices: ``K v = L L^T v - sigma^2 v`` without the kernel pass that
    :func:`dual_kernel_matvec` makes (a fitted-values diagnostic at the cost of two matrix-vector
    products)."""
    n = factor.shape[0]
    count = jnp.asarray(count, jnp.int32)
    num_blocks = (count + block - 1) // block
    inside = jnp.arange(n) < count

    def rows_at(j):  # a live row is 0 past its diagonal, so past the count too
        s = (j * block).astype(jnp.int32)
        return s, live_factor_rows(factor, s, block, count)[0]

    def transposed(j, u):  # u = L^T v, one row block's share at a time
        s, rows = rows_at(j)
        return u + jnp.matmul(jax.lax.dynamic_slice_in_dim(v, s, block), rows,
                              precision=precision)

    def lower(j, w):  # w = L u, block by block
        s, rows = rows_at(j)
        return jax.lax.dynamic_update_slice_in_dim(
            w, jnp.matmul(rows, u, precision=precision), s, axis=0)

    v = jnp.where(inside, v, 0.0)
    u = jax.lax.fori_loop(0, num_blocks, transposed, jnp.zeros_like(v))
    return jnp.where(inside, jax.lax.fori_loop(0, num_blocks, lower, jnp.zeros_like(v)), 0.0)


def grow_factor(factor, store: SampleStore, start, num_new: int, state_kernel: Callable,
                action_table, sigma, sizes: tuple[int, ...], block: int, precision=HIGHEST):
    """Extends the factor of the first ``start`` stored samples by the ``num_new`` appended at
    ``start`` (:func:`extend_factor_rows` at the smallest width in ``sizes`` holding ``start``).

    ``store.count`` is ``start + num_new`` if they were appended, else ``start`` (a full store):
    the factor is then left alone. Only the rows before the count are read, ever
    (:func:`extend_factor_rows`, :func:`solve_with_factor`): the rows past it may hold anything
    (the zeros of the start, or the rows of an iteration whose state was not kept), so a faulty
    iteration keeps its previous state without writing the factor back (an N x N copy).
    Returns ``(factor, whether the new rows are finite)``."""
    appended = store.count > start
    offset = jnp.where(appended, start, 0)
    rows = new_kernel_rows(store, offset, num_new, state_kernel, action_table)
    new, ok = on_leading_block(
        lambda k: extend_factor_rows(factor, rows, offset, sigma, k, block, precision,
                                     leading_block_sizes(k, block, FACTOR_TIERS)),
        start, sizes)
    before = jax.lax.dynamic_slice_in_dim(factor, offset, num_new, axis=0)
    factor = jax.lax.dynamic_update_slice_in_dim(factor, jnp.where(appended, new, before),
                                                 offset, axis=0)
    return factor, ok | ~appended


def fit_on_leading_block(fit: Callable, store: SampleStore, c, sizes: tuple[int, ...]):
    """``fit(store_k, c_k) -> (new c_k (k,), aux)`` on the first ``k`` rows of the sample store
    and of the dual weights ``c``, ``k`` the smallest of ``sizes`` that holds the stored samples
    (:func:`kdpp_jax.blocks.on_leading_block`); the new weights are padded back to the capacity
    with zeros. Returns ``(new c (N,), aux)``; ``aux``'s shapes must not depend on ``k``.

    Everything ``fit`` builds is built at the block's size: the k x k system, never the capacity's
    N x N one with an identity on the padding (unless the block is the whole store), so both the
    memory and the work of each iteration follow the samples stored so far. Exact: the rows past
    the count are padding, with weight 0 and masked out of every kernel sum and system row."""
    n = store.capacity
    if not sizes or sizes[-1] != n:
        raise ValueError(f"sizes {sizes} must end at the capacity {n}")

    def run_at(k):
        new_c, aux = fit(leading_samples(store, k), c[:k])
        return jnp.pad(new_c, (0, n - k)), aux

    return on_leading_block(run_at, store.count, sizes)


def dual_kernel_matvec(store: SampleStore, c, state_kernel: Callable, action_table, chunk_size: int,
                       precision=HIGHEST) -> jax.Array:
    """``K c`` on the stored samples (the fitted values), 0 on padding, ``(N,)``; K is rebuilt
    chunk by chunk, never held whole."""
    mask = store.mask
    cm = jnp.where(mask, c, 0.0)
    num_chunks = filled_chunks(store, chunk_size)

    def body(carry):
        i, out = carry
        obs, act, _, _, valid = store_chunk(store, i, chunk_size)
        block = state_kernel(obs) * action_table[act][:, store.action]
        v = jnp.where(valid, jnp.matmul(block, cm, precision=precision), 0.0)
        return i + 1, jax.lax.dynamic_update_slice_in_dim(out, v, i * chunk_size, axis=0)

    _, out = jax.lax.while_loop(lambda s: s[0] < num_chunks, body,
                                (jnp.zeros((), jnp.int32), jnp.zeros_like(cm)))
    return out


# ---------------------------------------------------------------------------------------------
# Learners


class BaselineLearner:
    """What every baseline learner holds, as KDPP's :class:`kdpp_jax.learner.Learner` does: the
    env, the settings, the action table and a trace counter. Subclasses define ``init`` and
    ``iteration``."""

    def __init__(self, env: Any, config: LearnerConfig, algo, precision=HIGHEST,
                 dtype=jnp.float32):
        self.env = env
        self.config = config
        self.algo = algo
        self.precision = precision
        self.dtype = jnp.dtype(dtype)
        self.action_codes = jnp.asarray(env.action_codes, self.dtype)
        self.state_dim = int(env.observation_size)
        #: rows of a chunk whose next state is evaluated, not read from the next row (the
        #: Bellman residual's ``next_piece``; :func:`kdpp_jax.samples.next_state_piece`)
        self.next_piece = next_state_piece(config.chunk_size, config.steps_per_trajectory)
        #: incremented each time ``iteration`` is traced (a retracing guard for tests)
        self.trace_count = 0


class DualGridLearner(BaselineLearner):
    """Static structure shared by the dual grid-feature learners (DPP, LSPI): the RBF grid, the
    action table, the feature count and the memory check. Subclasses define ``iteration``."""

    name = "dual"
    #: seeds run one after another in one program (the N x N temporaries are GBs per seed)
    seed_batching = "map"

    def __init__(self, env: Any, config: LearnerConfig, algo, precision=HIGHEST,
                 dtype=jnp.float32):
        super().__init__(env, config, algo, precision, dtype)
        num_actions, action_dim = self.action_codes.shape
        self.action_features = resolve_action_features(algo.action_features, num_actions,
                                                       action_dim)
        self.state_grid = state_rbf_grid(env, algo.state_centers, self.dtype, algo.feature_scale)
        self.action_grid = (action_rbf_grid(self.action_codes, algo.action_centers, self.dtype,
                                            algo.feature_scale)
                            if self.action_features == "grid" else None)
        #: primal features F (a Python int), e.g. 9^4 x 3^4 = 531441 for the 4-DOF arm
        self.feature_count = grid_feature_count(self.state_dim, action_dim, num_actions,
                                                algo.state_centers, algo.action_centers,
                                                self.action_features)
        #: estimated peak bytes of one iteration; construction raises Intractable above max_dual_gb
        self.peak_bytes_estimate = check_dual_tractable(
            self.name, self.feature_count, config.store_capacity, config.chunk_size,
            self.dtype.itemsize, algo.max_dual_gb, self.square_arrays(algo))
        self.action_table = action_table_gram(self.action_codes, self.action_features,
                                              self.action_grid, precision)  # (A, A)
        #: k(x, x) at the grid's centre and the largest action factor (features.py, "Feature
        #: scale"): ~1.77^d with the paper's bumps, ~1 with ``algo.feature_scale = "unit"``
        self.center_diagonal = grid_center_diagonal(self.state_grid) * float(
            jnp.max(jnp.diagonal(self.action_table)))
        problem = ridge_resolution(self.ridge(config, algo), self.center_diagonal, self.dtype)
        if problem:  # at the caller of the constructor: past each __init__ of the chain here
            inits = sum(1 for k in type(self).__mro__
                        if issubclass(k, DualGridLearner) and "__init__" in vars(k))
            warnings.warn(f"{self.name}: {problem}", RuntimeWarning, stacklevel=1 + inits)
        #: static sizes of the leading block each dual solve runs on (:func:`leading_block_sizes`)
        self.block_sizes = leading_block_sizes(config.store_capacity, config.chunk_size,
                                               algo.num_block_sizes)

    @staticmethod
    def ridge(config: LearnerConfig, algo) -> float:
        """The ridge added to the dual system's diagonal: ``algo.ridge`` (LSPI's lambda); DPP
        overrides it with ``sigma^2``."""
        return float(algo.ridge)

    @staticmethod
    def square_arrays(algo) -> float:
        """N x N arrays of the peak-memory estimate (:func:`~.features.dual_peak_bytes`): 2.25,
        as LSPI's LU and DPP's Cholesky without jittered tries measure; DPP overrides it."""
        return 2.25

    def init(self, **hyper_overrides) -> DualState:
        """The state before iteration 0; keyword arguments override hyperparameters."""
        c = self.config
        n = c.store_capacity
        return DualState(
            weights=jnp.zeros((n,), self.dtype),
            samples=empty_store(n, self.state_dim, self.dtype),
            iteration=jnp.zeros((), jnp.int32),
            rejected_full=jnp.zeros((), jnp.int32),
            dropped_samples=jnp.zeros((), jnp.int32),
            hyper=c.hyperparameters(self.dtype, **hyper_overrides),
        )

    def state_kernel(self, store: SampleStore) -> Callable:
        """``states (n, ds) -> (n, N)`` grid state kernel against the store's states."""
        return store_state_kernel(store.obs, self.state_grid, self.precision)

    def preferences_fn(self, store: SampleStore, weights, state_kernel: Callable | None = None):
        """``states (n, ds) -> (n, |A|)``: ``sum_m c_m k([s, a], x_m)`` for every action."""
        kernel = self.state_kernel(store) if state_kernel is None else state_kernel
        w = dual_action_weights(weights, store.action, self.action_table, store.mask)
        return lambda s: dual_preferences(kernel, s, w, self.precision)

    def _explore(self, state, key):
        c, h = self.config, state.hyper
        prefs = self.preferences_fn(state.samples, state.weights)
        tr, flat = collect_samples(self.env, prefs, key, state.iteration, h.eta_explore,
                                   c.num_trajectories, c.steps_per_trajectory, self.dtype,
                                   c.explore_schedule)
        samples, dropped = append_samples(state.samples, flat)
        return tr, flat, samples, dropped


class DppLinearLearner(DualGridLearner):
    """DPP with linear function approximation on the RBF grid (Eqs. 8-10), in the dual (Eq. 13).

    See the module docstring. ``sigma`` (from ``state.hyper``) is the ridge: sigma^2 on the
    diagonal, the paper's sigma = 0.01 as in KDPP. ``state_length_scale``, ``action_length_scale``
    and ``tol`` are unused (the grid fixes the features)."""

    name = "dpp"

    def __init__(self, env: Any, config: LearnerConfig, algo, precision=HIGHEST,
                 dtype=jnp.float32):
        super().__init__(env, config, algo, precision, dtype)
        if algo.incremental_factor:
            #: the state holds an N x N factor per seed: seeds run one after another, each in
            #: its own program (``kdpp-train`` runs them as sub-runs), so only one is held
            self.seed_batching = "sequential"

    @staticmethod
    def ridge(config: LearnerConfig, algo) -> float:
        """``sigma^2`` of ``K + sigma^2 I`` (the configured sigma; a ``hyper`` override at
        ``init`` is not seen by the construction-time warning)."""
        return float(config.sigma) ** 2

    @staticmethod
    def square_arrays(algo) -> float:
        """3.25 N x N arrays with jittered tries (the rebuilt system), 2.25 without, 1.25 with
        the factor kept and extended (``algo.incremental_factor``: the state's factor)."""
        if algo.incremental_factor:
            return 1.25
        return 3.25 if algo.jitter_tries else 2.25

    def init(self, **hyper_overrides) -> DualState:
        state = super().init(**hyper_overrides)
        if not self.algo.incremental_factor:
            return state
        n = self.config.store_capacity  # zeros: rows past the count are never read
        return state._replace(factor=jnp.zeros((n, n), self.dtype))

    def iteration(self, state: DualState, key: jax.Array):
        """One DPP iteration; returns ``(new_state, metrics)`` with KDPP's metric keys.

        ``fit_residual`` is ``|K c - y| / |y|`` on the stored samples (K c rebuilt by chunks)."""
        if self.algo.incremental_factor:
            return self._iteration_on_kept_factor(state, key)
        self.trace_count += 1
        c, h, prec = self.config, state.hyper, self.precision
        tr, flat, samples, dropped = self._explore(state, key)
        kernel = self.state_kernel(samples)
        n = c.store_capacity

        def fit(store, weights):  # one regression on the leading block ``store`` (k rows)
            kern = self.state_kernel(store)

            def build():
                return dpp_dual_system(store, weights, kern, self.action_table, h.gamma, h.eta,
                                       h.sigma, c.chunk_size, prec)

            system, y, finite = build()
            # jitter steps of the whole capacity's system (its padding's diagonal is 1); the
            # diagonal by a gather (jnp.trace would make an N x N masked copy)
            d = jnp.arange(store.capacity)
            scale = (jnp.sum(system[d, d]) + (n - store.capacity)) / n
            new_weights, info = ridge_dual_solve(system, y, scale, lambda: build()[0],
                                                 self.algo.jitter_tries)
            fitted = dual_kernel_matvec(store, new_weights, kern, self.action_table,
                                        c.chunk_size, prec)
            sq = jnp.sum(y * y)
            residual = jnp.sqrt(jnp.sum(jnp.square(fitted - y))
                                / jnp.maximum(sq, jnp.finfo(self.dtype).tiny))
            return new_weights, (finite, info, sq, residual)

        def sweep(_, carry):
            weights, finite, ok, _, _, _ = carry
            new_weights, (finite_i, info, sq, residual) = fit_on_leading_block(
                fit, samples, weights, self.block_sizes)
            good = finite_i & info.ok & jnp.all(jnp.isfinite(new_weights))
            return (jnp.where(good, new_weights, weights), finite & finite_i, ok & good, sq,
                    residual, info.jitter)

        zero = jnp.zeros((), self.dtype)
        weights, targets_finite, solve_ok, target_sq, fit_residual, jitter = jax.lax.fori_loop(
            0, c.sweeps, sweep,
            (state.weights, jnp.array(True), jnp.array(True), zero, zero, zero))

        prefs = self.preferences_fn(samples, weights, kernel)
        test, test_metrics, final = greedy_test_rollout(self.env, prefs, c.test_steps)
        policy_entropy = jnp.mean(boltzmann_entropy(prefs(entropy_sample(flat.obs)), h.eta))
        new_state = DualState(weights, samples, state.iteration + 1, state.rejected_full,
                              state.dropped_samples + dropped, h)
        good = targets_finite & solve_ok & samples_finite(flat)
        new_state = keep_state_on_fault(new_state, state, good)
        metrics = iteration_metrics(
            self.env, state, new_state, good, tr, test, test_metrics, final, samples,
            dictionary_size=samples.count,  # the dual basis: every stored sample
            dictionary_added=samples.count - state.samples.count,
            dictionary_full=False,  # never refuses a sample the store keeps (see samples_dropped)
            targets_finite=targets_finite, solve_ok=solve_ok, target_sq=target_sq,
            policy_entropy=policy_entropy,
            fit_residual=fit_residual, solve_jitter=jitter)
        return new_state, metrics

    def _iteration_on_kept_factor(self, state: DualState, key: jax.Array):
        """The iteration with ``algo.incremental_factor``: the factor of ``K + sigma^2 I`` is
        extended by the new samples' rows (:func:`grow_factor`) instead of refactored, and each
        sweep is a target pass and two triangular solves against it. Same arithmetic as the
        refactoring iteration up to rounding (tested); no jittered tries: a failed extension
        keeps the previous state (``solve_ok`` false)."""
        self.trace_count += 1
        c, h, prec = self.config, state.hyper, self.precision
        tr, flat, samples, dropped = self._explore(state, key)
        kernel = self.state_kernel(samples)
        start = state.samples.count
        factor, grown = grow_factor(
            state.factor, samples, start, flat.obs.shape[0], kernel, self.action_table, h.sigma,
            self.block_sizes, c.chunk_size, prec)

        def targets(store, weights):  # on the leading block ``store``, as the refactoring fit
            return dpp_targets(store, weights, self.state_kernel(store), self.action_table,
                               h.gamma, h.eta, c.chunk_size, prec)

        def sweep(_, carry):
            weights, finite, ok, _, _ = carry
            y, finite_i = fit_on_leading_block(targets, samples, weights, self.block_sizes)
            new_weights = solve_with_factor(factor, y, samples.count, c.chunk_size, prec)
            # K c = L L^T c - sigma^2 c: no kernel pass for the diagnostic
            fitted = (factor_product(factor, new_weights, samples.count, c.chunk_size, prec)
                      - jnp.square(h.sigma) * new_weights)
            sq = jnp.sum(y * y)
            residual = jnp.sqrt(jnp.sum(jnp.square(fitted - y))
                                / jnp.maximum(sq, jnp.finfo(self.dtype).tiny))
            good = finite_i & grown & jnp.all(jnp.isfinite(new_weights))
            # solve_ok as the refactoring iteration's: every sweep's solve good
            return (jnp.where(good, new_weights, weights), finite & finite_i, ok & good, sq,
                    residual)

        zero = jnp.zeros((), self.dtype)
        weights, targets_finite, solve_ok, target_sq, fit_residual = jax.lax.fori_loop(
            0, c.sweeps, sweep, (state.weights, jnp.array(True), jnp.array(True), zero, zero))

        prefs = self.preferences_fn(samples, weights, kernel)
        test, test_metrics, final = greedy_test_rollout(self.env, prefs, c.test_steps)
        policy_entropy = jnp.mean(boltzmann_entropy(prefs(entropy_sample(flat.obs)), h.eta))
        good = targets_finite & solve_ok & samples_finite(flat)
        # a faulty iteration keeps the previous state but the grown factor: its rows past the
        # kept count are never read (grow_factor), and an N x N select would copy it
        new_state = DualState(weights, samples, state.iteration + 1, state.rejected_full,
                              state.dropped_samples + dropped, h)
        new_state = keep_state_on_fault(new_state, state._replace(factor=None), good)
        new_state = new_state._replace(factor=factor)
        metrics = iteration_metrics(
            self.env, state, new_state, good, tr, test, test_metrics, final, samples,
            dictionary_size=samples.count, dictionary_added=samples.count - state.samples.count,
            dictionary_full=False, targets_finite=targets_finite, solve_ok=solve_ok,
            target_sq=target_sq, policy_entropy=policy_entropy, fit_residual=fit_residual,
            solve_jitter=zero)
        return new_state, metrics
