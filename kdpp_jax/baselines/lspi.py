"""Least-squares policy iteration baselines: LSPI (Lagoudakis & Parr 2003) on the RBF grid features
in the dual, and KLSPI (Xu, Hu & Lu 2007) on the kernel features of an ALD dictionary.

**LSTD-Q.** For a policy pi and samples (x_n = [s_n, a_n], r_n, s'_n), regularised LSTD-Q finds the
weights w of Q(x) = phi(x)^T w from

    (Phi^T (Phi - gamma Phi'_pi) + lambda I) w = Phi^T r,                        (primal, F x F)

with Phi the ``(N, F)`` features of the samples and Phi'_pi those of (s'_n, pi(s'_n)).

**Dual LSTD-Q** (LSPI on the grid, whose F = 531441 at 4 DOF). Let K = Phi Phi^T and
K'_pi = Phi'_pi Phi^T, i.e. ``K_nm = k(x_n, x_m)`` and ``K'_nm = k((s'_n, pi(s'_n)), x_m)``. If

    (K - gamma K'_pi + lambda I) c = r                                            (dual, N x N)

then w = Phi^T c solves the primal system. Substituting w = Phi^T c, and A_pi = Phi - gamma Phi'_pi:

    (Phi^T A_pi + lambda I) Phi^T c = Phi^T (A_pi Phi^T + lambda I) c
                                    = Phi^T (K - gamma K'_pi + lambda I) c = Phi^T r.

Conversely ``A_pi Phi^T`` (N x N, = K - gamma K'_pi) and ``Phi^T A_pi`` (F x F) have the same
non-zero eigenvalues (AB and BA), so the spectra of the dual and primal matrices differ only by
copies of lambda: the dual one is non-singular whenever the primal one is, whose solution is then
unique, hence equal to Phi^T c. So ``Q(x) = sum_n c_n k(x, x_n)``. The system is not symmetric: it
is solved by LU (``jnp.linalg.solve``); padded rows and columns are the identity with r = 0, so
c = 0 there.

**KLSPI** uses the kernel features k_M(x) of an ALD dictionary built with exactly KDPP's kernel and
code (:func:`kdpp_jax.dictionary.grow_dictionary`, the product Gaussian kernel, ``tol``), and solves
the primal M x M LSTD-Q accumulated over chunks of the store, in KDPP's whitened form: with the
dictionary factor K_MM = L L^T, ``P = L^-1 K_MN`` and ``P'_pi = L^-1 K_M(x'_pi)``,

    (P (P - gamma P'_pi)^T + lambda I) beta = P r,     w = L^-T beta,    Q(x) = k_M(x)^T w,

i.e. LSTD-Q on the whitened features z(x) = L^-1 k_M(x), regularised on beta. At gamma = 0 this is
KDPP's subset-of-regressors regression (:mod:`kdpp_jax.regression`) with sigma^2 = lambda. Padded
dictionary slots have zero rows of P, so beta = w = 0 there.

**Policy iteration.** Each learner iteration collects I x J samples like KDPP (uniform at t = 0,
else the soft-max of Eq. 20 on Q with the same ``eta_explore``; decision: the paper gives no
exploration for LSPI, and using KDPP's keeps the comparison about the value update alone), stores
them (every sample is reused, as in KDPP), then repeats ``policy_iterations`` times: pi = greedy
w.r.t. the current Q on every s'_n, LSTD-Q for the new weights. ``policy_iterations = 1`` (the
default) gives one policy improvement per batch of samples, as many value updates per iteration as
KDPP makes; larger values iterate LSPI towards its fixed point on the stored samples. lambda is
``algo.ridge`` (default 1e-4, the paper's sigma^2 in KDPP), a static setting (not in ``hyper``).

``fit_residual`` of these learners is the relative Bellman-optimality residual of the new Q on the
stored samples, ``|Q(x_n) - r_n - gamma max_a Q(s'_n, a)| / |r + gamma max_a Q(s', a)|`` (0 at the
fixed point of LSPI with exact features and lambda -> 0), and ``target_rms`` the rms of those
backed-up targets. ``targets_finite`` and ``solve_ok`` say that every LSTD-Q solution was finite
(``solve_ok`` also that its system was); ``solve_jitter`` is 0 (LU has none).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular

from kdpp_jax.baselines.dpp_linear import (
    BaselineLearner,
    DualGridLearner,
    DualState,
    collect_samples,
    fit_on_leading_block,
    iteration_metrics,
    keep_state_on_fault,
    samples_finite,
)
from kdpp_jax.baselines.features import (
    check_dual_tractable,
    dual_action_weights,
    dual_peak_bytes,
    dual_preferences,
    dual_preferences_from_rows,
)
from kdpp_jax.blocks import dictionary_block_sizes, on_leading_block
from kdpp_jax.dictionary import (
    Dictionary,
    empty_dictionary,
    grow_dictionary,
    leading_slots,
)
from kdpp_jax.gram import masked_action_gram, sample_kernel_columns
from kdpp_jax.kernels import HIGHEST, KernelParams, state_gram
from kdpp_jax.learner import Hyperparameters, LearnerConfig
from kdpp_jax.platform import batched_lapack_can_deadlock
from kdpp_jax.preferences import ActionWeights, action_weights, preferences_from_weights
from kdpp_jax.rollout import greedy_test_rollout
from kdpp_jax.samples import (
    SampleStore,
    append_samples,
    empty_store,
    filled_chunks,
    next_state_values,
    store_chunk,
)

# ---------------------------------------------------------------------------------------------
# Dual LSTD-Q (LSPI on the grid features)


class DualGreedyPolicy(NamedTuple):
    """The greedy policy of ``Q = sum_m c_m k(., x_m)``: called on ``states (n, ds)``, the
    ``(n,)`` int32 greedy actions; :meth:`from_state_kernel` gives them from the states' kernel
    rows against the store, ``(n, N)``, when the caller has those rows already."""

    state_kernel: Callable
    weights: jax.Array  # (|A|, N): c with the action factor folded in
    precision: Any = HIGHEST

    def from_state_kernel(self, k_states: jax.Array) -> jax.Array:
        q = dual_preferences_from_rows(k_states, self.weights, self.precision)
        return jnp.argmax(q, axis=-1).astype(jnp.int32)

    def __call__(self, states: jax.Array) -> jax.Array:
        return self.from_state_kernel(self.state_kernel(states))


def dual_greedy_actions(state_kernel: Callable, store: SampleStore, c, action_table,
                        precision=HIGHEST) -> DualGreedyPolicy:
    """``states (n, ds) -> (n,)`` int32, the greedy policy of ``Q = sum_m c_m k(., x_m)``."""
    w = dual_action_weights(c, store.action, action_table, store.mask)
    return DualGreedyPolicy(state_kernel, w, precision)


def stored_state_gram(store: SampleStore, state_kernel: Callable, chunk_size: int) -> jax.Array:
    """``K_s(S, S)``, the state kernel among the stored states, ``(N, N)``, built ``chunk_size``
    rows at a time (one grid-kernel pass); rows past the count are 0 (its columns there are the
    kernel against the padding's states, which every reader masks)."""
    n = store.capacity
    num_chunks = filled_chunks(store, chunk_size)

    def body(carry):
        i, gram = carry
        obs, _, _, _, valid = store_chunk(store, i, chunk_size)
        rows = jnp.where(valid[:, None], state_kernel(obs), 0.0)
        return i + 1, jax.lax.dynamic_update_slice_in_dim(gram, rows, i * chunk_size, axis=0)

    init = (jnp.zeros((), jnp.int32), jnp.zeros((n, n), store.reward.dtype))
    return jax.lax.while_loop(lambda c: c[0] < num_chunks, body, init)[1]


def chunk_rows(a: jax.Array, i, chunk_size: int) -> jax.Array:
    """Rows ``[i * chunk, (i + 1) * chunk)`` of ``a`` (a chunk of :func:`stored_state_gram`)."""
    return jax.lax.dynamic_slice_in_dim(a, i * chunk_size, chunk_size, axis=0)


def lstdq_dual_system(store: SampleStore, state_kernel: Callable, action_table,
                      next_action_fn: Callable, gamma, ridge, chunk_size: int, precision=HIGHEST,
                      state_gram: jax.Array | None = None, next_piece: int | None = None):
    """The dual LSTD-Q system ``K - gamma K'_pi + lambda I`` and its right-hand side r.

    Built ``chunk_size`` rows at a time: row n of K'_pi needs only pi(s'_n).

    Args:
      store: the padded sample store, capacity N (a multiple of ``chunk_size``); also the basis.
      state_kernel: ``states (n, ds) -> (n, N)`` kernel against the store's states.
      action_table: ``(|A|, |A|)`` action factor K_A.
      next_action_fn: ``states (n, ds) -> (n,)`` int32, the policy pi evaluated. A
        :class:`DualGreedyPolicy` (LSPI's) takes the next states' kernel rows that K'_pi needs
        anyway, so each chunk evaluates the grid kernel twice, not three times (each evaluation
        is a pass over ``(chunk, N)`` per state dimension: most of an LSPI iteration at 40 DOF).
      gamma, ridge: discount and lambda.
      state_gram, next_piece: :func:`stored_state_gram` of ``store``, if formed: the rows of K
        are its rows and those of K'_pi the next row's where the next state is that row's state
        (:func:`kdpp_jax.samples.next_state_values`, ``next_piece`` rows evaluated at a time;
        None: every next state evaluated), so the chunks evaluate the grid kernel only at
        trajectory ends and their last rows.
    Returns:
      ``system (N, N)`` (identity on padded rows and columns), ``rhs (N,)`` (rewards, 0 on padding)
      and whether both are finite.
    """
    n = store.capacity
    mask = store.mask
    num_chunks = filled_chunks(store, chunk_size)

    def body(carry):
        i, system, finite = carry
        obs, act, _, nxt, valid = store_chunk(store, i, chunk_size)
        if state_gram is None:
            ks, ks_next = state_kernel(obs), state_kernel(nxt)  # (c, N) each
        else:
            ks = chunk_rows(state_gram, i, chunk_size)
            ks_next = next_state_values(obs, nxt, valid, ks, state_kernel, next_piece)
        if isinstance(next_action_fn, DualGreedyPolicy):
            pi_next = next_action_fn.from_state_kernel(ks_next)  # (c,)
        else:
            pi_next = next_action_fn(nxt)
        k = ks * action_table[act][:, store.action]  # (c, N) rows of K
        k_next = ks_next * action_table[pi_next][:, store.action]  # rows of K'_pi
        block = jnp.where(valid[:, None] & mask[None, :], k - gamma * k_next, 0.0)
        system = jax.lax.dynamic_update_slice_in_dim(system, block, i * chunk_size, axis=0)
        return i + 1, system, finite & jnp.all(jnp.isfinite(block))

    dtype = store.reward.dtype
    init = (jnp.zeros((), jnp.int32), jnp.zeros((n, n), dtype), jnp.array(True))
    _, system, finite = jax.lax.while_loop(lambda s: s[0] < num_chunks, body, init)
    diag = jnp.arange(n)
    system = system.at[diag, diag].add(jnp.where(mask, ridge, 1.0).astype(dtype))
    rhs = jnp.where(mask, store.reward, 0.0)
    return system, rhs, finite & jnp.all(jnp.isfinite(rhs))


def lstdq_dual_solve(system, rhs) -> jax.Array:
    """Dual LSTD-Q weights ``c = system^-1 r`` (LU; the system is not symmetric), ``(N,)``."""
    return jnp.linalg.solve(system, rhs)


def lspi_dual_policy_iteration(store: SampleStore, c, state_kernel: Callable, action_table, gamma,
                               ridge, iterations: int, chunk_size: int, precision=HIGHEST,
                               state_gram: jax.Array | None = None,
                               next_piece: int | None = None):
    """``iterations`` rounds of: pi = greedy w.r.t. Q_c, c = dual LSTD-Q of pi, over the whole
    of ``store`` (:class:`LspiLearner` passes the leading block that holds the samples,
    :func:`~kdpp_jax.baselines.dpp_linear.fit_on_leading_block`). ``state_gram``,
    ``next_piece``: as :func:`lstdq_dual_system` takes them (one matrix serves every round).

    A non-finite solution stops the update (c stays at the last finite one). Returns
    ``(c, all solutions finite, all systems finite)``."""

    def one_round(_, carry):
        c, ok, system_ok = carry
        pi = dual_greedy_actions(state_kernel, store, c, action_table, precision)
        system, rhs, finite = lstdq_dual_system(store, state_kernel, action_table, pi, gamma, ridge,
                                                chunk_size, precision, state_gram, next_piece)
        new_c = lstdq_dual_solve(system, rhs)
        good = finite & jnp.all(jnp.isfinite(new_c))
        return jnp.where(good, new_c, c), ok & jnp.all(jnp.isfinite(new_c)), system_ok & finite

    return jax.lax.fori_loop(0, iterations, one_round, (c, jnp.array(True), jnp.array(True)))


def bellman_residual_sums(store: SampleStore, q_fn: Callable, gamma, chunk_size: int, dtype,
                          next_piece: int | None = None, q_chunk: Callable | None = None):
    """Sums over stored samples of ``b_n^2`` and ``(Q(x_n) - b_n)^2`` with the backed-up target
    ``b_n = r_n + gamma max_a Q(s'_n, a)``; ``q_fn(states (n, ds)) -> (n, |A|)`` (chunked).

    ``next_piece``: with it, ``Q(s'_n, .)`` is the chunk's next row of ``Q(s, .)`` where the next
    state is that row's state, and only the rest are evaluated, ``next_piece`` rows at a time
    (:func:`kdpp_jax.samples.next_state_values`; :func:`~kdpp_jax.samples.next_state_piece` of
    the chunk bounds them): one ``q_fn`` pass per chunk instead of two. None: every row's.
    ``q_chunk(i) -> (chunk, |A|)``, if given, is ``Q(s, .)`` on chunk i's states (from rows the
    caller has); ``q_fn`` then serves the next states alone."""
    num_chunks = filled_chunks(store, chunk_size)

    def body(carry):
        i, target_sq, residual_sq = carry
        obs, act, rew, nxt, valid = store_chunk(store, i, chunk_size)
        q_s = q_fn(obs) if q_chunk is None else q_chunk(i)
        q_sa = jnp.take_along_axis(q_s, act[:, None], axis=1)[:, 0]
        q_next = next_state_values(obs, nxt, valid, q_s, q_fn, next_piece)
        b = rew + gamma * jnp.max(q_next, axis=-1)
        b, q_sa = jnp.where(valid, b, 0.0), jnp.where(valid, q_sa, 0.0)
        return i + 1, target_sq + b @ b, residual_sq + jnp.sum(jnp.square(q_sa - b))

    zero = jnp.zeros((), dtype)
    _, target_sq, residual_sq = jax.lax.while_loop(
        lambda s: s[0] < num_chunks, body, (jnp.zeros((), jnp.int32), zero, zero))
    return target_sq, residual_sq


def dual_bellman_residual(store: SampleStore, c, state_kernel: Callable, action_table, gamma,
                          chunk_size: int, precision=HIGHEST, next_piece: int | None = None,
                          state_gram: jax.Array | None = None):
    """:func:`bellman_residual_sums` for the dual Q of ``c`` over the stored samples; with
    ``state_gram`` (:func:`stored_state_gram`) Q at the stored states comes from its rows."""
    w = dual_action_weights(c, store.action, action_table, store.mask)  # (A, N)

    def q_chunk(i):  # Q(s, .) on chunk i's states from the matrix's rows
        return dual_preferences_from_rows(chunk_rows(state_gram, i, chunk_size), w, precision)

    return bellman_residual_sums(
        store, lambda x: dual_preferences(state_kernel, x, w, precision), gamma, chunk_size,
        c.dtype, next_piece, None if state_gram is None else q_chunk)


def relative_residual(target_sq, residual_sq) -> jax.Array:
    return jnp.sqrt(residual_sq / jnp.maximum(target_sq, jnp.finfo(target_sq.dtype).tiny))


class LspiLearner(DualGridLearner):
    """LSPI (Lagoudakis & Parr 2003) on the RBF grid features, in the dual (module docstring).

    ``state.hyper`` supplies gamma and eta_explore; lambda is ``algo.ridge``; ``eta``, ``sigma``,
    ``tol`` and the length scales are unused."""

    name = "lspi"
    #: N x N arrays of the peak-memory estimate with the state-kernel matrix: the streamed
    #: form's 2.25 (the system and the copy its LU runs in) and the matrix
    MATRIX_SQUARE_ARRAYS = 3.25

    def __init__(self, env: Any, config: LearnerConfig, algo, precision=HIGHEST,
                 dtype=jnp.float32):
        super().__init__(env, config, algo, precision, dtype)  # tractable when streamed
        #: the estimate streamed (``peak_bytes_estimate`` is the form's that runs)
        self.streamed_bytes_estimate = self.peak_bytes_estimate
        fits = (dual_peak_bytes(config.store_capacity, config.chunk_size, self.dtype.itemsize,
                                self.MATRIX_SQUARE_ARRAYS) <= algo.max_dual_gb * 1e9)
        #: whether a fit forms the state kernel K_s(S, S) once (``algo.state_gram``)
        self.state_gram_matrix = algo.state_gram == "matrix" or (algo.state_gram == "auto"
                                                                 and fits)
        if self.state_gram_matrix:  # "matrix" that does not fit raises Intractable here
            self.peak_bytes_estimate = check_dual_tractable(
                self.name, self.feature_count, config.store_capacity, config.chunk_size,
                self.dtype.itemsize, algo.max_dual_gb, self.MATRIX_SQUARE_ARRAYS)

    def fall_back_to_streaming(self) -> bool:
        """Streams the state kernel from now on if ``algo.state_gram = "auto"`` chose the matrix
        (``kdpp-train`` asks when the compiled iteration with it exceeds the device's memory);
        returns whether it changed anything. The next trace builds the streamed program."""
        if not (self.state_gram_matrix and self.algo.state_gram == "auto"):
            return False
        self.state_gram_matrix = False
        self.peak_bytes_estimate = self.streamed_bytes_estimate
        self.__dict__.pop("_compiled_steps", None)  # kdpp-train's compiled programs of the matrix
        return True

    def iteration(self, state: DualState, key: jax.Array):
        """Collect, store, ``policy_iterations`` rounds of greedy + dual LSTD-Q, greedy test."""
        self.trace_count += 1
        c, h, prec = self.config, state.hyper, self.precision
        tr, flat, samples, dropped = self._explore(state, key)

        def fit(store, weights):  # on the leading block ``store`` that holds the samples
            kern = self.state_kernel(store)
            gram = (stored_state_gram(store, kern, c.chunk_size) if self.state_gram_matrix
                    else None)
            new_weights, solution_ok, system_ok = lspi_dual_policy_iteration(
                store, weights, kern, self.action_table, h.gamma, self.algo.ridge,
                self.algo.policy_iterations, c.chunk_size, prec, gram, self.next_piece)
            sums = dual_bellman_residual(store, new_weights, kern, self.action_table, h.gamma,
                                         c.chunk_size, prec, self.next_piece, gram)
            return new_weights, (solution_ok, system_ok, sums)

        weights, (solution_ok, system_ok, (target_sq, residual_sq)) = fit_on_leading_block(
            fit, samples, state.weights, self.block_sizes)
        kernel = self.state_kernel(samples)
        test, test_metrics, final = greedy_test_rollout(
            self.env, self.preferences_fn(samples, weights, kernel), c.test_steps)
        new_state = DualState(weights, samples, state.iteration + 1, state.rejected_full,
                              state.dropped_samples + dropped, h)
        solve_ok = solution_ok & system_ok
        good = solve_ok & samples_finite(flat)
        new_state = keep_state_on_fault(new_state, state, good)
        metrics = iteration_metrics(
            self.env, state, new_state, good, tr, test, test_metrics, final, samples,
            dictionary_size=samples.count, dictionary_added=samples.count - state.samples.count,
            dictionary_full=False, targets_finite=solution_ok, solve_ok=solve_ok,
            target_sq=target_sq, fit_residual=relative_residual(target_sq, residual_sq),
            # LSTD-Q backs up the greedy policy: its operator is the max, entropy 0
            solve_jitter=jnp.zeros((), self.dtype), policy_entropy=0.0)
        return new_state, metrics


# ---------------------------------------------------------------------------------------------
# KLSPI: primal LSTD-Q on an ALD dictionary's kernel features


class LstdEquations(NamedTuple):
    gram: jax.Array  # (C, C) P (P - gamma P'_pi)^T
    rhs: jax.Array  # (C,) P r


class KlspiState(NamedTuple):
    dictionary: Dictionary
    weights: jax.Array  # (C,) w of Q(x) = k_M(x)^T w, 0 on padding
    samples: SampleStore
    iteration: jax.Array  # () int32
    rejected_full: jax.Array  # () int32, novel samples refused by a full dictionary, cumulative
    dropped_samples: jax.Array  # () int32, transitions refused by a full sample store, cumulative
    hyper: Hyperparameters


def kernel_greedy_actions(d: Dictionary, w, action_codes, params: KernelParams,
                          precision=HIGHEST) -> Callable:
    """``states (n, ds) -> (n,)`` int32, the greedy policy of ``Q(x) = k_M(x)^T w``, as a function
    of the states (the learner passes the policy to :func:`klspi_normal_equations` as action
    weights instead; this is its reference in the tests)."""
    aw = action_weights(d, w, action_codes, params, precision)
    return lambda s: jnp.argmax(preferences_from_weights(s, d, aw, params, precision),
                                axis=-1).astype(jnp.int32)


def klspi_normal_equations(d: Dictionary, store: SampleStore, action_codes, params: KernelParams,
                           policy: Callable | ActionWeights, gamma, chunk_size: int,
                           precision=HIGHEST, whiten_each_chunk: bool | None = None):
    """Whitened LSTD-Q equations ``P (P - gamma P'_pi)^T`` and ``P r``, accumulated over the chunks
    of the store that hold samples.

    Two orders of the same products. ``whiten_each_chunk=False`` accumulates the unwhitened
    ``K_MN (K_MN - gamma K'_pi)^T`` and ``K_MN r`` with matmuls alone and whitens once at the end,
    ``L^-1 G L^-T``: half the FLOPs of whitening each chunk (two ``C x C`` by ``C x chunk``
    triangular solves per chunk) and no triangular solve inside the loop; the end's two ``C x C``
    solves make it pay once N > C samples are stored (docs/performance.md). Its rounding error grows
    with the conditioning of ``K_MM`` squared, so it is the float64 order; float32 whitens each
    chunk (``True``), as KDPP's float32 path does. ``None`` (default) picks by the dictionary's
    dtype.

    Each chunk's kernel is built as ``(C, chunk)``, the dictionary along the rows: the product is
    then ``A B^T`` of two row-major ``(C, chunk)`` blocks, which XLA's CPU matmul ran 1.9-2.5x
    faster than ``A^T B`` of the ``(chunk, C)`` blocks (4096 x 2048 float64, the 2-core Xeon); the
    action factor is gathered from the ``(C, |A|)`` table of ``k_a`` against the dictionary, and
    the greedy policy (``policy`` given as :class:`ActionWeights`) reads its preferences from the
    next states' kernel the chunk builds anyway (docs/performance.md, "KLSPI's system build").

    Args:
      d: the dictionary (its factor ``chol`` is L of K_MM, identity on padding).
      store: the padded sample store (capacity a multiple of ``chunk_size``).
      action_codes: ``(|A|, da)``; params: KDPP's kernel length scales.
      policy: the policy pi evaluated: :class:`ActionWeights` ``aw`` for the greedy policy of
        ``Q(s, .) = aw k_s(s)`` (:func:`kdpp_jax.preferences.action_weights`), or any
        ``states (n, ds) -> (n,)`` int32.
      whiten_each_chunk: the order above; ``None``: ``True`` unless the dictionary is float64.
    Returns:
      :class:`LstdEquations` and whether every entry is finite.
    """
    num_chunks = filled_chunks(store, chunk_size)
    cap, dtype = d.capacity, d.chol.dtype
    if whiten_each_chunk is None:
        whiten_each_chunk = dtype != jnp.float64
    # each chunk's (C, c) factors: P and P'_pi, or K_MN and K'_pi to be whitened at the end
    to_basis = ((lambda k: solve_triangular(d.chol, k, lower=True)) if whiten_each_chunk
                else (lambda k: k))
    ka = masked_action_gram(d, action_codes, params, precision).T  # (C, A), 0 on padding

    def body(carry):
        i, gram, rhs = carry
        obs, act, rew, nxt, valid = store_chunk(store, i, chunk_size)
        ks_next = state_gram(d.states, nxt, params, precision)  # (C, c)
        if isinstance(policy, ActionWeights):
            q_next = jnp.matmul(policy.weights, ks_next, precision=precision)  # (A, c)
            pi_next = jnp.argmax(q_next, axis=0).astype(jnp.int32)
        else:
            pi_next = policy(nxt)
        k = sample_kernel_columns(d, ka, obs, act, valid, params, precision)  # (C, c)
        k_next = jnp.where(valid[None, :], ks_next * ka[:, pi_next], 0.0)
        p, p_next = to_basis(k), to_basis(k_next)  # (C, c)
        gram = gram + jnp.matmul(p, (p - gamma * p_next).T, precision=precision)
        rhs = rhs + jnp.matmul(p, jnp.where(valid, rew, 0.0), precision=precision)
        return i + 1, gram, rhs

    init = (jnp.zeros((), jnp.int32), jnp.zeros((cap, cap), dtype), jnp.zeros((cap,), dtype))
    _, gram, rhs = jax.lax.while_loop(lambda s: s[0] < num_chunks, body, init)
    if not whiten_each_chunk:  # L^-1 G L^-T and L^-1 K_MN r
        left = solve_triangular(d.chol, gram, lower=True)
        gram = solve_triangular(d.chol, left.T, lower=True).T
        rhs = solve_triangular(d.chol, rhs, lower=True)
    finite = jnp.all(jnp.isfinite(gram)) & jnp.all(jnp.isfinite(rhs))
    return LstdEquations(gram, rhs), finite


def solve_klspi_weights(chol, eqs: LstdEquations, ridge) -> jax.Array:
    """``w = L^-T (P (P - gamma P'_pi)^T + lambda I)^-1 P r`` (LU), ``(C,)``; 0 on padding."""
    c = eqs.gram.shape[0]
    beta = jnp.linalg.solve(eqs.gram + ridge * jnp.eye(c, dtype=eqs.gram.dtype), eqs.rhs)
    return solve_triangular(chol.T, beta, lower=False)


def klspi_policy_iteration(d: Dictionary, w, store: SampleStore, action_codes, params, gamma, ridge,
                           iterations: int, chunk_size: int, precision=HIGHEST):
    """``iterations`` rounds of: pi = greedy w.r.t. Q_w, w = whitened LSTD-Q of pi.

    Returns ``(w, all solutions finite, all systems finite)``; a non-finite round keeps w."""

    def one_round(_, carry):
        w, ok, system_ok = carry
        greedy = action_weights(d, w, action_codes, params, precision)  # pi = greedy of Q_w
        eqs, finite = klspi_normal_equations(d, store, action_codes, params, greedy, gamma,
                                             chunk_size, precision)
        new_w = solve_klspi_weights(d.chol, eqs, ridge)
        good = finite & jnp.all(jnp.isfinite(new_w))
        return jnp.where(good, new_w, w), ok & jnp.all(jnp.isfinite(new_w)), system_ok & finite

    return jax.lax.fori_loop(0, iterations, one_round, (w, jnp.array(True), jnp.array(True)))


def kernel_bellman_residual(d: Dictionary, w, store: SampleStore, action_codes, params, gamma,
                            chunk_size: int, precision=HIGHEST, next_piece: int | None = None):
    """:func:`bellman_residual_sums` for ``Q(x) = k_M(x)^T w``."""
    aw = action_weights(d, w, action_codes, params, precision)
    return bellman_residual_sums(
        store, lambda x: preferences_from_weights(x, d, aw, params, precision), gamma, chunk_size,
        w.dtype, next_piece)


class KlspiLearner(BaselineLearner):
    """KLSPI (Xu, Hu & Lu 2007): LSPI on the kernel features of an ALD dictionary grown exactly as
    in KDPP (same kernel, same ``tol``, same code); see the module docstring.

    ``feature_count`` is the dictionary capacity. The state is small (a C x C factor per seed), so
    seeds are vmapped (``seed_batching = "vmap"``), except where vmapped LAPACK calls can deadlock
    (:func:`kdpp_jax.platform.batched_lapack_can_deadlock`)."""

    name = "klspi"

    @property
    def seed_batching(self) -> str:
        return "map" if batched_lapack_can_deadlock() else "vmap"

    def __init__(self, env: Any, config: LearnerConfig, algo, precision=HIGHEST,
                 dtype=jnp.float32):
        super().__init__(env, config, algo, precision, dtype)
        cap = int(config.dictionary_capacity)
        self.feature_count = cap
        #: static dictionary sizes the fit runs on (the smallest holding every point; exact, as
        #: the slots past the count are padding); vmapped seeds share the one that holds the
        #: largest dictionary (:func:`kdpp_jax.blocks.on_leading_block`)
        self.block_sizes = dictionary_block_sizes(cap, algo.num_block_sizes)

    def init(self, **hyper_overrides) -> KlspiState:
        c = self.config
        return KlspiState(
            dictionary=empty_dictionary(
                c.dictionary_capacity, self.state_dim, self.action_codes.shape[1], self.dtype),
            weights=jnp.zeros((c.dictionary_capacity,), self.dtype),
            samples=empty_store(c.store_capacity, self.state_dim, self.dtype),
            iteration=jnp.zeros((), jnp.int32),
            rejected_full=jnp.zeros((), jnp.int32),
            dropped_samples=jnp.zeros((), jnp.int32),
            hyper=c.hyperparameters(self.dtype, **hyper_overrides),
        )

    def preferences_fn(self, d: Dictionary, w, params: KernelParams):
        """``states (n, ds) -> Q (n, |A|)`` for fixed (dictionary, w)."""
        aw = action_weights(d, w, self.action_codes, params, self.precision)
        return lambda s: preferences_from_weights(s, d, aw, params, self.precision)

    def iteration(self, state: KlspiState, key: jax.Array):
        """Collect, grow the dictionary, store, ``policy_iterations`` rounds of LSTD-Q, test."""
        self.trace_count += 1
        c, h, prec = self.config, state.hyper, self.precision
        params = h.kernel
        d = state.dictionary
        tr, flat = collect_samples(self.env, self.preferences_fn(d, state.weights, params), key,
                                   state.iteration, h.eta_explore, c.num_trajectories,
                                   c.steps_per_trajectory, self.dtype)
        d, growth = grow_dictionary(d, flat.obs, self.action_codes[flat.action],
                                    jnp.ones(flat.action.shape, bool), params, h.tol, h.jitter,
                                    prec, block_sizes=self.block_sizes)
        samples, dropped = append_samples(state.samples, flat)
        # new dictionary slots carry w = 0, so Q_t is unchanged by the growth

        def fit_at(k):  # the policy iteration and its residual on the first k slots
            dk, cap = leading_slots(d, k), d.capacity
            w, sol_ok, sys_ok = klspi_policy_iteration(
                dk, state.weights[:k], samples, self.action_codes, params, h.gamma,
                self.algo.ridge, self.algo.policy_iterations, c.chunk_size, prec)
            sums = kernel_bellman_residual(dk, w, samples, self.action_codes, params, h.gamma,
                                           c.chunk_size, prec, self.next_piece)
            return jnp.pad(w, (0, cap - k)), sol_ok, sys_ok, sums

        weights, solution_ok, system_ok, (target_sq, residual_sq) = on_leading_block(
            fit_at, d.count, self.block_sizes)
        test, test_metrics, final = greedy_test_rollout(
            self.env, self.preferences_fn(d, weights, params), c.test_steps)
        new_state = KlspiState(d, weights, samples, state.iteration + 1,
                               state.rejected_full + growth.rejected_full,
                               state.dropped_samples + dropped, h)
        solve_ok = solution_ok & system_ok
        good = solve_ok & samples_finite(flat)
        new_state = keep_state_on_fault(new_state, state, good)
        metrics = iteration_metrics(
            self.env, state, new_state, good, tr, test, test_metrics, final, samples,
            dictionary_size=d.count, dictionary_added=growth.added,
            dictionary_full=d.count >= d.capacity, targets_finite=solution_ok, solve_ok=solve_ok,
            target_sq=target_sq, fit_residual=relative_residual(target_sq, residual_sq),
            # LSTD-Q backs up the greedy policy: its operator is the max, entropy 0
            solve_jitter=jnp.zeros((), self.dtype), policy_entropy=0.0)
        return new_state, metrics
