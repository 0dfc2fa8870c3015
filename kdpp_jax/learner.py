"""Kernel Dynamic Policy Programming, Algorithm 1, as one jitted iteration.

``make_learner(env, config)`` returns a :class:`Learner` whose ``iteration(state, key)`` does one
pass of Algorithm 1 for iteration t = ``state.iteration``:

1. lines 3-6: I rollouts of J steps with the uniform policy at t = 0, else the soft-max policy of
   Eq. 20 with temperature ``eta_explore`` on the current preferences Psi_t (divided by t with
   ``explore_schedule = "per_update"``, :func:`kdpp_jax.rollout.exploration_temperature`);
2. lines 7-15: the new samples are offered to the ALD dictionary in order (new entries get
   alpha = 0, so Psi_t is unchanged by growth);
3. lines 16-20: DPP targets (Eq. 9) for every stored sample of every iteration l = 0..t, then the
   sparse solve for alpha_{t+1} (:mod:`kdpp_jax.regression`); repeated ``sweeps`` times
   (the paper: 1). The system matrix ``P P^T`` of that solve depends on the samples and the
   dictionary only, both of which grow by appending, so it is kept in the state and updated
   (:mod:`kdpp_jax.gram`); each sweep recomputes only the targets.
4. a greedy test rollout with Psi_{t+1}, judged by the environment's ``success``.

All shapes are static (padded dictionary, padded sample store), so the function compiles once. A
non-finite target or a failed solve leaves the previous alpha in place and is flagged in the metrics.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from kdpp_jax.blocks import dictionary_block_sizes, on_leading_block
from kdpp_jax.dictionary import Dictionary, empty_dictionary, grow_dictionary, leading_slots
from kdpp_jax.dpp import boltzmann_entropy, dpp_target, entropy_sample
from kdpp_jax.gram import (
    GRAM_BLOCK,
    extend_gram,
    fold_chunks,
    masked_action_gram,
    sample_kernel,
    stored_gram,
)
from kdpp_jax.kernels import HIGHEST, KernelParams, state_gram
from kdpp_jax.linalg import (check_cholesky_form, extend_lower_inverse, factor_solve, inverse_solve,
                             lower_inverse, uses_blocked)
from kdpp_jax.platform import batched_lapack_can_deadlock
from kdpp_jax.preferences import action_weights, preferences_from_weights
from kdpp_jax.regression import (
    NormalEquations,
    add_normal_equations,
    dual_weights,
    factor_system,
    normal_equations,
    relative_fit_residual,
    whiten,
    zero_normal_equations,
)
from kdpp_jax.rollout import (
    Transitions,
    exploration_temperature,
    greedy_test_rollout,
    rollout_from_keys,
    softmax_policy,
)
from kdpp_jax.samples import (
    SampleStore,
    append_samples,
    empty_store,
    next_state_piece,
    next_state_values,
    store_chunk,
)

#: the mesh axis that samples and trajectories are split over (see :class:`Learner`)
DATA_AXIS = "data"


class Hyperparameters(NamedTuple):
    """The real-valued hyperparameters, carried in :class:`LearnerState` as arrays so that runs
    with different values can be vmapped together (one compile for a whole sweep)."""

    gamma: jax.Array
    eta: jax.Array
    sigma: jax.Array
    tol: jax.Array
    eta_explore: jax.Array
    state_length_scale: jax.Array
    action_length_scale: jax.Array
    jitter: jax.Array

    @property
    def kernel(self) -> KernelParams:
        return KernelParams(self.state_length_scale, self.action_length_scale)


HYPERPARAMETERS = Hyperparameters._fields


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    """Settings of Algorithm 1. Sizes (capacity, I, J, T, ...) are static; the fields named in
    :data:`HYPERPARAMETERS` only give the defaults of ``LearnerState.hyper``."""

    gamma: float = 0.95
    eta: float = 1e-4
    sigma: float = 0.01
    tol: float = 1e-4
    eta_explore: float = 0.1
    state_length_scale: float = 1.5
    action_length_scale: float = 4.0
    dictionary_capacity: int = 2048
    num_trajectories: int = 20
    steps_per_trajectory: int = 50
    test_steps: int = 50
    max_iterations: int = 30
    sweeps: int = 1
    chunk_size: int = 2048
    jitter: float = 1e-6
    #: "constant" (Eq. 20) or "per_update" (eta_explore / t); see
    #: :func:`kdpp_jax.rollout.exploration_temperature`
    explore_schedule: str = "constant"

    @property
    def samples_per_iteration(self) -> int:
        return self.num_trajectories * self.steps_per_trajectory

    @property
    def store_capacity(self) -> int:
        """T * I * J rounded up to whole chunks."""
        return self.store_capacity_for(1)

    def store_capacity_for(self, devices: int) -> int:
        """T * I * J rounded up so that each of ``devices`` blocks holds whole chunks."""
        n = self.max_iterations * self.samples_per_iteration
        block = self.chunk_size * devices
        return -(-n // block) * block

    def hyperparameters(self, dtype=jnp.float32, **overrides) -> Hyperparameters:
        values = {f: getattr(self, f) for f in HYPERPARAMETERS} | overrides
        return Hyperparameters(**{f: jnp.asarray(v, dtype) for f, v in values.items()})


class LearnerState(NamedTuple):
    dictionary: Dictionary
    alpha: jax.Array  # (C,) dual weights of Psi_t, 0 on padding
    samples: SampleStore
    gram: jax.Array  # (C, C) P P^T over the stored samples (kdpp_jax.gram)
    iteration: jax.Array  # () int32, t of the next iteration
    rejected_full: jax.Array  # () int32, novel samples refused by a full dictionary, cumulative
    dropped_samples: jax.Array  # () int32, transitions refused by a full sample store, cumulative
    hyper: Hyperparameters
    #: (C, C) ``L^-1`` of the dictionary's factor, kept with ``run.gram_inverse``
    #: (:meth:`Learner.factor_inverse`); None otherwise, so a state without it has the leaves it had
    inv: Any = None


def _chunk_targets(d: Dictionary, w, ka, store: SampleStore, i, action_codes, params, gamma, eta,
                   chunk_size: int, precision, piece: int | None):
    """Lines 16-19 on chunk i of the store: ``(y, knm)``, the DPP targets (Eq. 9, zero on padding)
    and the chunk's kernel against the dictionary. ``Psi(s', .)`` is the next row's ``Psi(s, .)``
    where the next state is the next row's state (:func:`kdpp_jax.samples.next_state_values`),
    the rest evaluated ``piece`` rows at a time (``None``: every row, directly)."""
    obs, act, rew, nxt, valid = store_chunk(store, i, chunk_size)
    ks = state_gram(obs, d.states, params, precision)  # (c, C)
    psi_s = jnp.matmul(ks, w.weights.T, precision=precision)  # (c, A)

    psi_next = next_state_values(  # (c, A)
        obs, nxt, valid, psi_s, lambda x: preferences_from_weights(x, d, w, params, precision),
        piece)
    psi_sa = jnp.take_along_axis(psi_s, act[:, None], axis=1)[:, 0]
    y = jnp.where(valid, dpp_target(psi_sa, psi_s, psi_next, rew, gamma, eta), 0.0)
    knm = jnp.where(valid[:, None], ks * ka[act], 0.0)  # (c, C) k([s_n, a_n], x~_m)
    return y, knm


def _fold_targets(d: Dictionary, alpha, store: SampleStore, action_codes, params, gamma, eta,
                  chunk_size: int, precision, add, init, piece: int | None):
    """Lines 16-19 over the chunks of the store that hold samples: ``acc = add(acc, y, knm)`` per
    chunk (:func:`_chunk_targets`), with whether every target was finite and ``y . y``."""
    w = action_weights(d, alpha, action_codes, params, precision)  # (A, C)
    ka = masked_action_gram(d, action_codes, params, precision)

    def fn(carry, i):
        acc, finite, sq = carry
        y, knm = _chunk_targets(d, w, ka, store, i, action_codes, params, gamma, eta, chunk_size,
                                precision, piece)
        return add(acc, y, knm), finite & jnp.all(jnp.isfinite(y)), sq + y @ y

    return fold_chunks(store, chunk_size, fn, (init, jnp.array(True), jnp.zeros((), alpha.dtype)))


def dpp_targets(
    d: Dictionary,
    alpha,
    store: SampleStore,
    action_codes,
    params: KernelParams,
    gamma,
    eta,
    chunk_size: int,
    precision=HIGHEST,
    next_piece: int | None = None,
):
    """Lines 16-19, streamed over the chunks of the store that hold samples: the DPP target y_n
    (Eq. 9) of every stored sample, reduced to ``K_MN y`` (C,) (line 20's right-hand side before
    whitening). Also returns whether every target was finite and ``y . y`` (a diagnostic).

    ``next_piece``: with it, ``Psi(s', .)`` is read from the next row where the next state is the
    next row's state and only the rest are evaluated, ``next_piece`` rows at a time (for a store
    of J-step trajectories, ``kdpp_jax.samples.next_state_piece(chunk_size, J)`` rows hold a
    chunk's rest); without it every next state is evaluated. The same targets either way, up to
    the rounding of matmuls of different sizes (1.7e-15 relative at ``arm10``, float64)."""
    return _fold_targets(d, alpha, store, action_codes, params, gamma, eta, chunk_size, precision,
                         lambda u, y, knm: u + jnp.matmul(y, knm, precision=precision),
                         jnp.zeros((d.capacity,), alpha.dtype), next_piece)


def dpp_normal_equations(
    d: Dictionary,
    alpha,
    store: SampleStore,
    action_codes,
    params: KernelParams,
    gamma,
    eta,
    chunk_size: int,
    precision=HIGHEST,
    solve: str = "xla",
    next_piece: int | None = None,
):
    """Lines 16-19 and the whitened normal equations of line 20 from scratch, streamed over the
    chunks that hold samples: each chunk's ``P = L^-1 K_MN`` gives both ``P P^T`` and ``P y``, so
    the two are rounded consistently (the float32 path, and the reference of the float64 one).
    Returns the equations, whether every target was finite and ``y . y``. ``next_piece`` as in
    :func:`dpp_targets`."""
    def add(eqs, y, knm):
        return add_normal_equations(eqs, normal_equations(d.chol, knm, y, precision, solve))

    return _fold_targets(d, alpha, store, action_codes, params, gamma, eta, chunk_size, precision,
                         add, zero_normal_equations(d.capacity, alpha.dtype), next_piece)


class Learner:
    """KDPP on one environment. Holds static structure only; all state is in :class:`LearnerState`.

    With ``mesh`` (a one-axis :class:`jax.sharding.Mesh` whose axis is named :data:`DATA_AXIS`,
    e.g. ``data_mesh(k)``), the iteration runs over the mesh's k devices:

    * the I exploration trajectories are split into k groups of I / k, one per device
      (``shard_map``; trajectory i uses the same key as on one device);
    * the sample store is laid out as k equal blocks, block d on device d; each iteration appends
      the samples of device d's trajectories to block d, so samples never cross devices;
    * each device adds its own samples' terms of ``P P^T`` (kept across iterations,
      :mod:`kdpp_jax.gram`) and of ``K_MN y``, and ``psum`` over the mesh adds them (an M x M
      for the new samples, M x 128 blocks for new points, an M-vector per sweep);
    * the dictionary growth (sequential in sample order, on the I x J new samples), the M x M solve
      and the test rollout run replicated on every device.

    The result is the single-device one up to the order of floating-point sums (tested). Without a
    mesh nothing of this is traced, so one device costs nothing extra.

    Without a mesh, the regression (lines 16-20) and the growth's batched novelty pass run on
    the smallest of ``num_block_sizes`` static leading blocks of the dictionary's slots that
    holds its points (:func:`kdpp_jax.blocks.on_leading_block`): the slots past the count are
    padding (zero kernel columns, identity factor, ``alpha = 0``), so the result is the whole
    capacity's up to rounding (tested), at the cost of the points held. Seeds vmapped by
    :func:`kdpp_jax.train.seed_batched` (axis :data:`kdpp_jax.blocks.SEED_AXIS`) share the block
    that holds the largest of their dictionaries; under a ``vmap`` without that name the whole
    capacity is used.
    """

    def __init__(self, env: Any, config: LearnerConfig, precision=HIGHEST, dtype=jnp.float32,
                 mesh=None, solve: str = "xla", factor: str = "xla", num_block_sizes: int = 8,
                 gram_block: int = GRAM_BLOCK, gram_inverse: bool = False):
        self.env = env
        self.config = config
        self.precision = precision
        uses_blocked(precision, solve)  # checks the name
        #: the form of the wide triangular solves against the factor (:mod:`kdpp_jax.linalg`)
        self.solve = solve
        #: new dictionary points per step of the kept ``P P^T``'s update (``run.gram_block``), at
        #: most the capacity (a wider step only pads its blocks)
        if int(gram_block) < 1:
            raise ValueError(f"gram_block must be >= 1, got {gram_block}")
        self.gram_block = min(int(gram_block), config.dictionary_capacity)
        #: whether the float64 update forms ``L^-1`` of the grown factor once per iteration and
        #: makes each of its solves against the factor a product with it (``run.gram_inverse``)
        self.gram_inverse = bool(gram_inverse)
        #: the form of the M x M system's Cholesky factorisation (:func:`kdpp_jax.linalg.cholesky`)
        self.factor = check_cholesky_form(factor)
        self.dtype = jnp.dtype(dtype)
        self.action_codes = jnp.asarray(env.action_codes, self.dtype)
        self.state_dim = int(env.observation_size)
        self.mesh = mesh
        self.devices = 1 if mesh is None else int(mesh.devices.size)
        if mesh is not None and tuple(mesh.axis_names) != (DATA_AXIS,):
            raise ValueError(f"the mesh must have the one axis {DATA_AXIS!r}, got {mesh.axis_names}")
        if config.num_trajectories % self.devices:
            raise ValueError(f"num_trajectories = {config.num_trajectories} must be a multiple of "
                             f"the {self.devices} devices it is split over")
        #: ``P P^T`` kept and updated across iterations (float64) or recomputed (float32); see
        #: :meth:`regression`
        self.incremental_gram = self.dtype == jnp.float64
        if self.gram_inverse and not self.incremental_gram:
            raise ValueError("gram_inverse applies to float64 learners only (float32 recomputes "
                             "the normal equations)")
        #: rows per piece of the next states a chunk of the target pass evaluates: the rest are
        #: the next rows' states (:func:`kdpp_jax.samples.next_state_values`), since the store
        #: appends whole J-step trajectories; this holds a chunk's trajectory ends and last row
        self.next_piece = next_state_piece(config.chunk_size, config.steps_per_trajectory)
        #: incremented each time ``iteration`` is traced (a retracing guard for tests)
        self.trace_count = 0
        cap = int(config.dictionary_capacity)
        #: static dictionary sizes the regression runs on (see the class docstring)
        self.block_sizes = dictionary_block_sizes(cap, num_block_sizes) if mesh is None else (cap,)

    def init(self, **hyper_overrides) -> LearnerState:
        """The state before iteration 0; keyword arguments override hyperparameters."""
        c = self.config
        return LearnerState(
            dictionary=empty_dictionary(
                c.dictionary_capacity, self.state_dim, self.action_codes.shape[1], self.dtype),
            alpha=jnp.zeros((c.dictionary_capacity,), self.dtype),
            samples=empty_store(c.store_capacity_for(self.devices), self.state_dim, self.dtype),
            gram=jnp.zeros((c.dictionary_capacity,) * 2, self.dtype),
            # the inverse of the empty dictionary's factor, the identity
            inv=(jnp.eye(c.dictionary_capacity, dtype=self.dtype) if self.gram_inverse
                 else None),
            iteration=jnp.zeros((), jnp.int32),
            rejected_full=jnp.zeros((), jnp.int32),
            dropped_samples=jnp.zeros((), jnp.int32),
            hyper=c.hyperparameters(self.dtype, **hyper_overrides),
        )

    # -- the pieces that differ on a mesh. ``self.mesh is None``: plain single-device code; else
    # they run inside one ``shard_map`` over the whole iteration (see ``iteration``), so every
    # collective is explicit and the partitioner never splits the sequential parts.

    def _local_keys(self, keys):
        """This device's share of the per-trajectory keys (all of them without a mesh)."""
        if self.mesh is None:
            return keys
        share = keys.shape[0] // self.devices
        start = jax.lax.axis_index(DATA_AXIS) * share
        return jax.lax.dynamic_slice_in_dim(keys, start, share, axis=0)

    def _gather(self, local: Transitions) -> Transitions:
        """Every device's transitions concatenated in device order (identity without a mesh).

        One packed ``all_gather`` rather than one per field: XLA's CPU runtime may start
        independent collectives in a different order on each device and deadlock."""
        if self.mesh is None:
            return local
        ds = local.obs.shape[1]
        packed = jnp.concatenate([local.obs, local.next_obs, local.reward[:, None],
                                  local.action[:, None].astype(self.dtype)], axis=1)
        packed = jax.lax.all_gather(packed, DATA_AXIS, axis=0, tiled=True)
        return Transitions(packed[:, :ds], packed[:, -1].astype(jnp.int32), packed[:, 2 * ds],
                           packed[:, ds:2 * ds])

    def _sum(self, tree):
        """A sum over the mesh, one ``psum`` for the whole tree (identity without a mesh)."""
        if self.mesh is None:
            return tree
        return jax.lax.psum(tree, DATA_AXIS)

    def _local_store(self, store: SampleStore) -> SampleStore:
        """This device's block of the store, with its own count (every block holds count / k)."""
        return store._replace(count=store.count // self.devices)

    def _local_columns(self, x):
        """This device's columns of ``x (..., B)``, one column per sample of the iteration in
        :meth:`_gather`'s order (every column without a mesh)."""
        if self.mesh is None:
            return x
        share = x.shape[-1] // self.devices
        return jax.lax.dynamic_slice_in_dim(x, jax.lax.axis_index(DATA_AXIS) * share, share,
                                            axis=-1)

    def explore(self, d: Dictionary, alpha, params: KernelParams, eta, key) -> Transitions:
        """Lines 3-6: this device's soft-max rollouts of J steps, flattened to ``(I_local * J, ...)``
        in trajectory order (the order of Algorithm 1's loops)."""
        c = self.config
        keys = self._local_keys(jax.random.split(key, c.num_trajectories))
        policy = softmax_policy(self.preferences_fn(d, alpha, params), eta)
        tr = rollout_from_keys(self.env, policy, keys, c.steps_per_trajectory)[0]
        flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), tr)
        return Transitions(flat.obs.astype(self.dtype), flat.action, flat.reward.astype(self.dtype),
                           flat.next_obs.astype(self.dtype))

    def store_samples(self, store: SampleStore, local: Transitions):
        """Appends this device's samples to its block; returns the store with the global count."""
        new, dropped = append_samples(self._local_store(store), local)
        # equal blocks and equal shares: every block fits or none does
        b = local.obs.shape[0] * self.devices
        fits = dropped == 0
        count = store.count + jnp.where(fits, b, 0).astype(jnp.int32)
        return new._replace(count=count), jnp.where(fits, 0, b).astype(jnp.int32)

    def targets(self, d: Dictionary, alpha, store: SampleStore, params, gamma, eta):
        """:func:`dpp_targets` over this device's block, summed over the mesh."""
        u, finite, sq = dpp_targets(d, alpha, self._local_store(store), self.action_codes, params,
                                    gamma, eta, self.config.chunk_size, self.precision,
                                    self.next_piece)
        u, bad, sq = self._sum((u, (~finite).astype(sq.dtype), sq))
        return u, bad == 0, sq

    def normal_equations(self, d: Dictionary, alpha, store: SampleStore, params, gamma, eta):
        """:func:`dpp_normal_equations` over this device's block, summed over the mesh."""
        eqs, finite, sq = dpp_normal_equations(
            d, alpha, self._local_store(store), self.action_codes, params, gamma, eta,
            self.config.chunk_size, self.precision, self.solve, self.next_piece)
        eqs, bad, sq = self._sum((eqs, (~finite).astype(sq.dtype), sq))
        return eqs, bad == 0, sq

    def kept_inverse(self, d: Dictionary):
        """``L^-1`` of ``d``'s factor from scratch (recursive halving,
        :func:`kdpp_jax.linalg.lower_inverse`) with ``gram_inverse``, else None: the state's
        ``inv`` for a dictionary set from outside (:meth:`init` keeps it for the empty one)."""
        if not self.gram_inverse:
            return None
        return lower_inverse(d.chol, self.precision, self.solve)

    def factor_inverse(self, inv, d0: Dictionary, d1: Dictionary):
        """``L^-1`` of ``d1``'s factor with ``gram_inverse``, from ``inv``, that of ``d0``'s, of
        which ``d1`` is the growth: only the new points' rows are computed
        (:func:`kdpp_jax.linalg.extend_lower_inverse`, ``gram_block`` rows a step); else None:
        the solves take the factor."""
        if not self.gram_inverse:
            return None
        return extend_lower_inverse(inv, d1.chol, d0.count, d1.count, self.gram_block,
                                    self.precision, self.solve)

    def update_gram(self, gram, d0: Dictionary, d1: Dictionary, store: SampleStore,
                    local: Transitions, stored, params, inv=None, projection=None):
        """``P P^T`` after this iteration (float64, :mod:`kdpp_jax.gram`): the new samples
        (``stored``: they went into the store) against the old dictionary, then the new points
        against every stored sample. Each device adds its own samples; the sums go over the
        mesh. ``inv``: :meth:`factor_inverse` of ``d1``, if formed (its leading square over
        ``d0``'s points is the inverse of ``d0``'s factor). ``projection``: the growth's
        ``P0`` of the iteration's samples in order (:class:`kdpp_jax.dictionary.GrowthInfo`,
        every device's), which are the new samples' rows of P over ``d0``'s points: given, they
        are not computed again (one ``(C, C) x (C, B)`` product or solve less; the same up to
        rounding, tested)."""
        if projection is not None:
            want = (d0.capacity, local.action.shape[0] * self.devices)
            if tuple(projection.shape) != want:
                raise ValueError(f"projection must be (dictionary slots, samples of the iteration) "
                                 f"= {want}, got {tuple(projection.shape)}")
            p = jnp.where(stored, self._local_columns(projection), 0.0)
        else:
            ka = masked_action_gram(d0, self.action_codes, params, self.precision)
            ok = jnp.broadcast_to(stored, local.action.shape)
            knm = sample_kernel(d0, ka, local.obs, local.action, ok, params, self.precision)
            if inv is None:
                p = whiten(d0.chol, knm, self.precision, self.solve)
            else:  # d0's rows of P: knm is zero past d0's points, the new points' rows masked
                p = inverse_solve(inv, knm.T, self.precision)
                p = jnp.where((jnp.arange(d0.capacity) < d0.count)[:, None], p, 0.0)
        gram = gram + self._sum(jnp.matmul(p, p.T, precision=self.precision))
        return extend_gram(gram, d1, d0.count, self._local_store(store), self.action_codes, params,
                           self.config.chunk_size, self.precision, block=self.gram_block,
                           sum_fn=self._sum, solve=self.solve, inv=inv)

    def regression(self, state: LearnerState, d: Dictionary, samples: SampleStore,
                   local: Transitions, stored, projection=None):
        """Lines 16-20, ``sweeps`` times, for the grown dictionary ``d`` and the appended store.

        Float64 keeps ``P P^T`` in the state (:meth:`update_gram`), factors the system once and
        computes only the targets and ``P y = L^-1 (K_MN y)`` per sweep. Float32 recomputes the
        normal equations per sweep from each chunk's ``P`` (:func:`dpp_normal_equations`): there
        the update's cross blocks and ``L^-1 (K_MN y)``, rounded unlike ``P P^T``, put errors into
        the directions that only ``sigma^2`` regularises (measured on a 3-DOF arm: alpha wrong
        by 100x). Returns ``(alpha, gram, targets_finite, solve_ok, y . y, fit residual, jitter,
        inv)``, ``inv`` the grown factor's inverse with ``gram_inverse`` (else None).
        """
        c, h = self.config, state.hyper
        params = h.kernel
        slots = c.dictionary_capacity  # the jitter's scale: the whole system's, on any block
        inv = None
        if self.incremental_gram:
            inv = self.factor_inverse(state.inv, state.dictionary, d)
            gram = self.update_gram(state.gram, state.dictionary, d, samples, local, stored, params,
                                    inv, projection)
            factor, info = factor_system(gram, h.sigma, self.factor, self.precision, slots)

        def sweep(_, carry):
            alpha, _, finite, ok, _, _, _ = carry
            if self.incremental_gram:
                u, finite_i, sq = self.targets(d, alpha, samples, params, h.gamma, h.eta)
                eqs = NormalEquations(gram, factor_solve(d.chol, u, self.precision, self.solve,
                                                         inv=inv))
                fac, inf = factor, info
            else:
                eqs, finite_i, sq = self.normal_equations(d, alpha, samples, params, h.gamma, h.eta)
                fac, inf = factor_system(eqs.gram, h.sigma, self.factor, self.precision, slots)
            new_alpha = dual_weights(d.chol, fac, eqs.rhs, self.precision, self.solve, inv)
            good = finite_i & inf.ok & jnp.all(jnp.isfinite(new_alpha))
            residual = relative_fit_residual(d.chol, eqs, new_alpha, sq)
            return (jnp.where(good, new_alpha, alpha), eqs.gram, finite & finite_i, ok & good, sq,
                    residual, inf.jitter)

        zero = jnp.zeros((), self.dtype)
        init = (state.alpha, state.gram, jnp.array(True), jnp.array(True), zero, zero, zero)
        return (*jax.lax.fori_loop(0, c.sweeps, sweep, init), inv)

    def regression_on_block(self, state: LearnerState, d: Dictionary, samples: SampleStore,
                            local: Transitions, stored, projection=None):
        """:meth:`regression` on the smallest leading block of ``self.block_sizes`` dictionary
        slots that holds ``d``'s points (the old dictionary's too: it is a prefix), its alpha
        padded back to the capacity with zeros, its ``P P^T`` and the factor's inverse
        (``gram_inverse``) written into the leading block of the state's (zero past the block,
        and the identity: the leading block of a lower factor's inverse is the inverse of its
        leading block)."""
        cap = d.capacity
        if self.block_sizes[-1] != cap:
            raise ValueError(f"block_sizes {self.block_sizes} must end at the capacity {cap}")

        def run_at(k):
            if k == cap:
                return self.regression(state, d, samples, local, stored, projection)
            old = state._replace(dictionary=leading_slots(state.dictionary, k),
                                 alpha=state.alpha[:k], gram=state.gram[:k, :k],
                                 inv=None if state.inv is None else state.inv[:k, :k])
            alpha, gram, *rest, inv = self.regression(
                old, leading_slots(d, k), samples, local, stored,
                None if projection is None else projection[:k])  # zero past the old points
            # written into the state's own arrays, whose slots past k are what the padding is
            # (zero in P P^T, the identity's rows in the inverse): in place where the state is
            # donated, as the training loop does, instead of a new C x C array each
            if inv is not None:
                inv = state.inv.at[:k, :k].set(inv)
            return (jnp.pad(alpha, (0, cap - k)), state.gram.at[:k, :k].set(gram), *rest, inv)

        return on_leading_block(run_at, d.count, self.block_sizes)

    def full_gram(self, state: LearnerState):
        """``P P^T`` recomputed from the stored samples (the reference of the kept one)."""
        gram = stored_gram(state.dictionary, self._local_store(state.samples), self.action_codes,
                           state.hyper.kernel, self.config.chunk_size, self.precision)
        return self._sum(gram)

    def preferences_fn(self, d: Dictionary, alpha, params: KernelParams):
        """A function ``states (N, ds) -> Psi (N, |A|)`` for fixed (dictionary, alpha)."""
        w = action_weights(d, alpha, self.action_codes, params, self.precision)
        return lambda s: preferences_from_weights(s, d, w, params, self.precision)

    def test_rollout(self, d: Dictionary, alpha, params: KernelParams, prefs=None):
        """Greedy test rollout from the env's reset (``prefs``: :meth:`preferences_fn` of the same
        arguments, when the caller has built it already).

        Returns ``(transitions, per-step metrics, final env state)`` of the one trajectory."""
        if prefs is None:
            prefs = self.preferences_fn(d, alpha, params)
        return greedy_test_rollout(self.env, prefs, self.config.test_steps)

    @property
    def seed_batching(self) -> str:
        """How :func:`kdpp_jax.train.run_batched` runs several seeds in one program: vmapped, or on
        a mesh one after another (``lax.map``), each iteration spread over the devices. A mesh is
        for problems that outgrow one device, and XLA's CPU runtime deadlocks on the collectives
        of a vmapped ``shard_map`` with data-dependent loops (seen with jax 0.10). On the CPU of
        jaxlib < 0.11, vmapped LAPACK calls can deadlock too
        (:func:`kdpp_jax.platform.batched_lapack_can_deadlock`), so seeds are mapped there."""
        if self.mesh is not None or batched_lapack_can_deadlock():
            return "map"
        return "vmap"

    def _state_specs(self, state: LearnerState, batched: bool):
        """Partition specs of a state on the mesh: the sample store split by blocks, everything
        else replicated (``batched``: with a leading seed axis)."""
        data = jax.sharding.PartitionSpec(*((None,) if batched else ()), DATA_AXIS)
        rep = jax.sharding.PartitionSpec()
        spec = jax.tree_util.tree_map(lambda _: rep, state)
        return spec._replace(samples=SampleStore(data, data, data, data, rep))

    def iteration(self, state: LearnerState, key: jax.Array):
        """One iteration of Algorithm 1; returns ``(new_state, metrics)`` (scalars)."""
        if self.mesh is None:
            return self._iteration(state, key)
        spec, rep = self._state_specs(state, batched=False), jax.sharding.PartitionSpec()
        # check_vma=False: env resets may ignore their key (invariant carries that turn varying)
        return jax.shard_map(self._iteration, mesh=self.mesh, in_specs=(spec, rep),
                             out_specs=(spec, rep), check_vma=False)(state, key)

    def place(self, states: LearnerState, batched: bool = True) -> LearnerState:
        """Puts (a batch of) states where the sharded iteration keeps them: store blocks on
        their devices, the rest replicated (unchanged without a mesh). Placing the first state so
        saves a second compilation when the iteration's own output comes back in."""
        if self.mesh is None:
            return states
        specs = self._state_specs(states, batched)
        shardings = jax.tree_util.tree_map(
            lambda spec: jax.sharding.NamedSharding(self.mesh, spec), specs,
            is_leaf=lambda x: isinstance(x, jax.sharding.PartitionSpec))
        return jax.device_put(states, shardings)

    def _iteration(self, state: LearnerState, key: jax.Array):
        self.trace_count += 1
        c, h, prec = self.config, state.hyper, self.precision
        params = h.kernel
        d, alpha = state.dictionary, state.alpha

        # Lines 3-6: uniform at t = 0 (Psi_0 = 0 would give it too; explicit for clarity).
        eta_b = exploration_temperature(h.eta_explore, state.iteration, c.explore_schedule)
        local = self.explore(d, alpha, params, eta_b, key)
        flat = self._gather(local)  # every sample of the iteration, in order

        # Lines 7-15: grow the dictionary in sample order.
        d, growth = grow_dictionary(
            d, flat.obs, self.action_codes[flat.action], jnp.ones(flat.action.shape, bool),
            params, h.tol, h.jitter, prec, solve=self.solve, block_sizes=self.block_sizes,
            inv=state.inv,  # the old factor's inverse, kept with gram_inverse (else None)
        )
        samples, dropped = self.store_samples(state.samples, local)

        # Lines 16-20, on the leading block of dictionary slots that holds its points.
        # (the growth's P0 of the new samples is their rows of P: the kept P P^T reuses it)
        alpha, gram, targets_finite, solve_ok, target_sq, fit_residual, solve_jitter, inv = (
            self.regression_on_block(state, d, samples, local, dropped == 0, growth.projection))

        prefs = self.preferences_fn(d, alpha, params)  # the action weights once, for both uses
        test, test_metrics, final = self.test_rollout(d, alpha, params, prefs)
        rewards = test.reward
        policy_entropy = jnp.mean(boltzmann_entropy(prefs(entropy_sample(flat.obs)), h.eta))
        new_state = LearnerState(
            dictionary=d,
            alpha=alpha,
            samples=samples,
            gram=gram,
            iteration=state.iteration + 1,
            rejected_full=state.rejected_full + growth.rejected_full,
            dropped_samples=state.dropped_samples + dropped,
            hyper=h,
            inv=inv,
        )
        # A numerical fault (non-finite samples, targets or solve) keeps the last good state whole:
        # the iteration's samples are not stored, so they cannot poison later iterations.
        good = (targets_finite & solve_ok & jnp.all(jnp.isfinite(flat.obs))
                & jnp.all(jnp.isfinite(flat.reward)) & jnp.all(jnp.isfinite(flat.next_obs)))
        new_state = jax.tree_util.tree_map(lambda n, o: jnp.where(good, n, o), new_state,
                                           state._replace(iteration=state.iteration + 1))
        metrics = {
            "iteration": state.iteration,
            "test_return": jnp.sum(rewards),
            "final_reward": rewards[-1],
            "success": self.env.success(final),
            # the criterion met at some step of the test rollout (not necessarily the last)
            "test_reached": jnp.any(test_metrics["success"]),
            # after a fault the previous dictionary is kept: report the one in the new state
            "dictionary_size": new_state.dictionary.count,
            "dictionary_added": jnp.where(good, growth.added, 0),
            "dictionary_full": new_state.dictionary.count >= d.capacity,
            "dictionary_rejected_full": new_state.rejected_full,
            "samples": samples.count,
            "samples_dropped": new_state.dropped_samples,
            "targets_finite": targets_finite,
            "solve_ok": solve_ok,
            "state_kept": ~good,  # a fault: the previous state was kept
            # mean return of the exploration rollouts
            "explore_return": jnp.sum(flat.reward) / c.num_trajectories,
            "target_rms": jnp.sqrt(target_sq / samples.count),
            "fit_residual": fit_residual,  # |K alpha - O Psi| / |O Psi| on the stored samples
            "solve_jitter": solve_jitter,
            # M_eta's sharpness at the iteration's states: 1 = mean over actions, 0 = max
            "policy_entropy": policy_entropy,
        }
        metrics.update({f"test_{k}": v for k, v in final.metrics.items()})
        # per-step traces of the greedy test rollout, (test_steps,) each: reward and env metrics
        metrics["trace_reward"] = rewards
        metrics["trace_obs"] = test.next_obs  # (test_steps, ds) states reached
        metrics.update({f"trace_{k}": v for k, v in test_metrics.items()})
        return new_state, metrics


def data_mesh(devices: int | None = None):
    """A one-axis mesh over the first ``devices`` visible devices (all if None), axis
    :data:`DATA_AXIS`, for :class:`Learner`'s ``mesh``."""
    import numpy as np

    available = jax.devices()
    k = len(available) if devices is None else int(devices)
    if not 1 <= k <= len(available):
        raise ValueError(f"asked for {k} devices, {len(available)} visible")
    return jax.sharding.Mesh(np.array(available[:k]), (DATA_AXIS,))


def make_learner(env: Any, config: LearnerConfig, precision=HIGHEST, dtype=jnp.float32,
                 mesh=None, solve: str = "xla", factor: str = "xla",
                 num_block_sizes: int = 8, gram_block: int = GRAM_BLOCK,
                 gram_inverse: bool = False) -> Learner:
    return Learner(env, config, precision, dtype, mesh, solve, factor, num_block_sizes,
                   gram_block, gram_inverse)
