"""Tensor-product RBF grid features of the paper's DPP and LSPI baselines, used only through their
inner products (the kernel trick), so no feature vector is ever built.

Section IV: "nine RBFs in each state dimension and three RBFs in each action dimension", a tensor
product grid, 9^4 x 3^4 = 531441 features at 4 DOF. One feature is a product of one Gaussian bump
per dimension, phi_k(u) = exp(-(u - c_k)^2 / (2 h^2)), so the inner product of two feature vectors
factorises over dimensions:

    k(x, x') = <phi(x), phi(x')> = prod_i g_i(x_i, x'_i),   g_i(u, v) = sum_k phi_k(u) phi_k(v).

Each g_i is a ``(n, K) @ (K, m)`` matmul of the per-dimension activations; the product over
dimensions is elementwise. Cost O(n m K d), memory O(n m), whatever the number of features K^d.

Conventions and decisions:

* **Centres and widths.** K centres evenly spaced over the dimension's range, end points included;
  the width h is the centre spacing (neighbouring bumps cross at exp(-1/8) ~= 0.88 of their peak,
  so the grid has no holes). State ranges come from ``env.observation_bounds`` (the arm's
  [-pi/2, pi/2] joint range); the action range is that of the action codes, {-1, 0, 1}: centres -1,
  0, 1 and h = 1. With the arm's ``task_space_weight`` w the two task-space numbers w * p_end are
  grid dimensions like the angles (9 centres over [-w, w]), so DPP and LSPI see the observation
  that KDPP and KLSPI see; ``--set env.task_space_weight=0`` gives them the paper's joint angles.
* **Action features.** ``"grid"``: the same tensor-product RBFs on the action codes (3 per action
  dimension), the paper's choice for the product action set (num_actions = 3^da). ``"onehot"``: one
  indicator feature per discrete action, k_a(a, a') = [a = a'], used for the arm's single-joint set
  at N > 4: it matches the paper's "x 30" action count at 10 DOF (our set has 2N + 1 = 21 distinct
  actions, see :mod:`envs.arm`), where 3^N grid features over the codes would be both more numerous
  and a worse description of a set that is not a grid. ``"auto"`` picks grid for the product set,
  one-hot otherwise.
* **Feature scale** (``feature_scale``). ``"peak"`` (the paper's bumps, each peaking at 1): one
  dimension's diagonal ``g_i(u, u) = sum_k phi_k(u)^2`` is about 1.77 inside the range (1.39 at its
  ends), so ``k(x, x)`` grows as about 1.77^d (:func:`grid_center_diagonal`): 90 at the 4-DOF arm
  (with its action RBFs), 306 at 10, 2.9e5 at 20 (22 grid dimensions with the task-space pair),
  2.8e10 at 40 and 2.3e25 at 100. A ridge ``sigma^2 = 1e-4`` is then 3.6e-15 (40 DOF) and 4.4e-30
  (100 DOF) of the diagonal, at or below float64 rounding: repeated or nearly repeated samples (the
  arm's zero action, its joint limits) make ``K + sigma^2 I`` numerically singular and DPP's
  Cholesky fails (measured on an H200: the 100-DOF arm's solve failed in all but one iteration of
  each seed, the 40-DOF arm's in nearly every one from the 5th-10th on; docs/results.md).
  ``"unit"`` divides each dimension's bumps by the square root of ``g_i`` at the dimension's
  midpoint, so the feature vector at the grid's centre has norm 1 and ``k(x, x)`` is at most about
  1 everywhere (less towards the range's ends), the scale of KDPP's Gaussian kernel: the same ridge
  then regularises as much, relative to the data, as in KDPP. A constant scale of the features is a
  rescaled ridge (``K -> c K`` with ``sigma^2 -> c sigma^2`` fits the same function; tested), so
  ``"unit"`` changes the regulariser's strength relative to the data, not the function class.
  ``"peak"`` stays the default (the paper's features; the 4-20 DOF rows ran with it); the 40 and
  100-DOF configs set ``"unit"``, and :func:`ridge_resolution` gives the learners' warning where it
  is needed.
* Because actions are discrete, the action factor is a ``(|A|, |A|)`` table ``K_A`` over the action
  set, looked up by action index: ``k([s, a], [s', a']) = K_s(s, s') K_A[a, a']``.
* The all-action preferences factor like KDPP's (:mod:`kdpp_jax.preferences`): with dual weights c
  over basis samples (S_b, A_b), ``Psi(s, .) = K_s(s, S_b) @ (c * K_A[:, A_b])^T``.

Shapes: states ``(n, ds)``, action indices ``(n,)`` int32, action codes ``(|A|, da)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from kdpp_jax.kernels import HIGHEST

ACTION_FEATURES = ("auto", "grid", "onehot")
FEATURE_SCALES = ("peak", "unit")


class Intractable(Exception):
    """A baseline whose linear system cannot be held in the memory allowed (one-line message).

    Attributes: ``feature_count`` (primal features), ``primal_bytes`` (the F x F primal system),
    ``dual_size`` (the N of the refused N x N dual system), ``dual_bytes`` (its estimated peak).
    """

    def __init__(self, message: str, feature_count: int, primal_bytes: int, dual_size: int,
                 dual_bytes: int):
        super().__init__(message)
        self.feature_count = feature_count
        self.primal_bytes = primal_bytes
        self.dual_size = dual_size
        self.dual_bytes = dual_bytes


class RbfGrid(NamedTuple):
    """Per-dimension RBF centres, widths and bump scales of a tensor-product grid (a pytree)."""

    centers: jax.Array  # (d, K)
    width: jax.Array  # (d,)
    scale: jax.Array | None = None  # (d,) factor on each dimension's bumps; None: 1 (the peak)


def rbf_grid(low, high, dim: int, num_centers: int, dtype=jnp.float32,
             feature_scale: str = "peak") -> RbfGrid:
    """``num_centers`` evenly spaced centres over [low, high] in each of ``dim`` dimensions, width =
    spacing. ``low``/``high`` are scalars or ``(dim,)`` arrays with ``high > low``.
    ``feature_scale``: ``"peak"`` (bumps peak at 1) or ``"unit"`` (each dimension's bumps scaled
    so that their squared norm at the dimension's midpoint is 1; module docstring)."""
    if num_centers < 2:
        raise ValueError(f"an RBF grid needs at least 2 centres per dimension, got {num_centers}")
    if feature_scale not in FEATURE_SCALES:
        raise ValueError(f"feature_scale must be one of {FEATURE_SCALES}, got {feature_scale!r}")
    low = np.broadcast_to(np.asarray(low, np.float64), (dim,))
    high = np.broadcast_to(np.asarray(high, np.float64), (dim,))
    if not np.all(np.isfinite(low) & np.isfinite(high) & (high > low)):
        raise ValueError(f"RBF grid bounds must be finite with high > low, got {low} and {high}")
    t = np.linspace(0.0, 1.0, num_centers)
    centers = low[:, None] + (high - low)[:, None] * t[None, :]  # (d, K)
    width = (high - low) / (num_centers - 1)
    if feature_scale == "peak":
        return RbfGrid(jnp.asarray(centers, dtype), jnp.asarray(width, dtype))
    return RbfGrid(jnp.asarray(centers, dtype), jnp.asarray(width, dtype),
                   jnp.asarray(1.0 / np.sqrt(_midpoint_diagonal(centers, width)), dtype))


def _midpoint_diagonal(centers, width) -> np.ndarray:
    """Each dimension's peak-bump ``g_i(m, m) = sum_k phi_k(m)^2`` at its midpoint m (the mean of
    its end centres), float64 numpy, ``(d, K), (d,) -> (d,)``."""
    centers = np.asarray(centers, np.float64)
    width = np.asarray(width, np.float64)
    mid = 0.5 * (centers[:, :1] + centers[:, -1:])
    return np.sum(np.exp(-np.square((mid - centers) / width[:, None])), axis=1)


def grid_center_diagonal(grid: RbfGrid) -> float:
    """``k(x_c, x_c)`` at the grid's centre x_c (each dimension's midpoint), a Python float
    computed in float64 (2.3e25 at 102 dimensions of the paper's bumps; 1 with the unit scale)."""
    scale = 1.0 if grid.scale is None else np.asarray(grid.scale, np.float64)
    return float(np.prod(_midpoint_diagonal(grid.centers, grid.width) * np.square(scale)))


def ridge_resolution(ridge: float, diagonal: float, dtype) -> str | None:
    """A warning's text when ``ridge`` is below ``100 eps`` of the kernel's ``diagonal`` (the
    dtype's rounding of a repeated sample's row), else None: the solve of ``K + ridge I`` is then
    numerically singular wherever samples repeat (module docstring, "Feature scale"; the 40-DOF
    arm's DPP failed at 16 eps in float64, the 20-DOF arm's ran at 1.5e6 eps)."""
    relative = float(ridge) / float(diagonal)
    floor = 100.0 * float(jnp.finfo(dtype).eps)
    if relative >= floor:
        return None
    if diagonal > 10.0:  # the paper's bumps at several dimensions: the scale is the cause
        hint = "algo.feature_scale = 'unit' scales the features to a unit diagonal"
    else:
        hint = "a larger ridge or run.x64 = true lifts it"
    return (f"the ridge {float(ridge):.3g} is {relative:.2g} of the grid kernel's diagonal at the "
            f"grid centre ({float(diagonal):.3g}), below {floor:.2g} (100 eps of "
            f"{jnp.dtype(dtype).name}): K + ridge I can be numerically singular where samples "
            f"repeat; {hint}")


def state_rbf_grid(env, num_centers: int, dtype=jnp.float32, feature_scale: str = "peak"
                   ) -> RbfGrid:
    """The state grid over ``env.observation_bounds`` (a pair low, high of scalars or (ds,) arrays).

    Raises ``ValueError`` when the environment declares no bounds."""
    bounds = getattr(env, "observation_bounds", None)
    if bounds is None:
        raise ValueError(
            f"{type(env).__name__} has no observation_bounds (low, high): the RBF grid baselines "
            "need a bounded state range")
    low, high = bounds
    return rbf_grid(low, high, int(env.observation_size), num_centers, dtype, feature_scale)


def action_rbf_grid(action_codes, num_centers: int, dtype=jnp.float32,
                    feature_scale: str = "peak") -> RbfGrid:
    """The action grid over the range of the action codes ({-1, 0, 1}: centres -1, 0, 1, h = 1)."""
    codes = np.asarray(action_codes, np.float64)
    low, high = codes.min(), codes.max()
    if high <= low:  # a single action value: any bump through it will do
        low, high = low - 1.0, high + 1.0
    return rbf_grid(low, high, codes.shape[1], num_centers, dtype, feature_scale)


def resolve_action_features(mode: str, num_actions: int, action_dim: int) -> str:
    """``"auto"`` -> ``"grid"`` for the product action set (3^da actions), else ``"onehot"``."""
    if mode not in ACTION_FEATURES:
        raise ValueError(f"action features must be one of {ACTION_FEATURES}, got {mode!r}")
    if mode == "auto":
        return "grid" if num_actions == 3**action_dim else "onehot"
    return mode


def grid_feature_count(state_dim: int, action_dim: int, num_actions: int, state_centers: int,
                       action_centers: int, action_features: str) -> int:
    """Number of primal features (a Python int, exact): ``Ks^ds * Ka^da`` (grid actions) or
    ``Ks^ds * |A|`` (one-hot actions); 9^4 x 3^4 = 531441 for the 4-DOF arm."""
    mode = resolve_action_features(action_features, num_actions, action_dim)
    per_action = action_centers**action_dim if mode == "grid" else num_actions
    return state_centers**state_dim * per_action


def rbf_activations(u: jax.Array, centers: jax.Array, width, scale=1.0) -> jax.Array:
    """One dimension's bumps ``scale * exp(-(u - c_k)^2 / (2 h^2))``, ``(n,), (K,) -> (n, K)``."""
    return scale * jnp.exp(-0.5 * jnp.square((u[:, None] - centers[None, :]) / width))


def grid_activations(x: jax.Array, grid: RbfGrid) -> jax.Array:
    """Every dimension's bumps, ``(n, d) -> (d, n, K)``."""
    if x.ndim != 2 or x.shape[1] != grid.centers.shape[0]:
        raise ValueError(f"expected (n, {grid.centers.shape[0]}) points, got {x.shape}")
    scale = jnp.ones_like(grid.width) if grid.scale is None else grid.scale
    return jax.vmap(rbf_activations, in_axes=(1, 0, 0, 0))(x, grid.centers, grid.width, scale)


def grid_gram_from_activations(act_x: jax.Array, act_y: jax.Array, precision=HIGHEST) -> jax.Array:
    """``prod_i act_x[i] @ act_y[i]^T``, ``(d, n, K), (d, m, K) -> (n, m)``: the grid kernel.

    A scan over dimensions keeps one ``(n, m)`` product and one matmul result alive."""

    def one_dimension(gram, xy):
        ax, ay = xy
        return gram * jnp.matmul(ax, ay.T, precision=precision), None

    n, m = act_x.shape[1], act_y.shape[1]
    gram, _ = jax.lax.scan(one_dimension, jnp.ones((n, m), act_x.dtype), (act_x, act_y))
    return gram


def grid_gram(x: jax.Array, y: jax.Array, grid: RbfGrid, precision=HIGHEST) -> jax.Array:
    """Inner products of tensor-product grid features, ``(n, d), (m, d) -> (n, m)``."""
    return grid_gram_from_activations(grid_activations(x, grid), grid_activations(y, grid),
                                      precision)


def action_table_gram(action_codes: jax.Array, mode: str, grid: RbfGrid | None = None,
                      precision=HIGHEST) -> jax.Array:
    """The action factor ``K_A[a, a'] = <phi_a(a), phi_a(a')>`` over the action set, ``(|A|, |A|)``:
    the grid kernel on the codes (``"grid"``) or the identity (``"onehot"``)."""
    if mode == "onehot":
        return jnp.eye(action_codes.shape[0], dtype=action_codes.dtype)
    if mode != "grid" or grid is None:
        raise ValueError(f"action features {mode!r} need 'onehot', or 'grid' with a grid")
    return grid_gram(action_codes, action_codes, grid, precision)


def store_state_kernel(basis_states: jax.Array, grid: RbfGrid, precision=HIGHEST) -> Callable:
    """A function ``states (n, ds) -> (n, N)`` of grid-kernel values against fixed basis states
    ``(N, ds)``; the basis activations are computed once, here."""
    basis = grid_activations(basis_states, grid)  # (ds, N, K)
    return lambda s: grid_gram_from_activations(grid_activations(s, grid), basis, precision)


def dual_action_weights(c: jax.Array, basis_actions: jax.Array, action_table: jax.Array,
                        mask: jax.Array) -> jax.Array:
    """``(c * mask) * K_A[:, A_b]``: dual weights with the action factor folded in, ``(|A|, N)``."""
    return action_table[:, basis_actions] * jnp.where(mask, c, 0.0)[None, :]


def dual_preferences(state_kernel: Callable, states: jax.Array, weights: jax.Array,
                     precision=HIGHEST) -> jax.Array:
    """All-action values ``K_s(s, S_b) @ W^T`` of a batch of states, ``(n, ds) -> (n, |A|)``."""
    return dual_preferences_from_rows(state_kernel(states), weights, precision)


def dual_preferences_from_rows(k_states: jax.Array, weights: jax.Array,
                               precision=HIGHEST) -> jax.Array:
    """:func:`dual_preferences` from the states' kernel rows ``(n, N)`` the caller has."""
    return jnp.matmul(k_states, weights.T, precision=precision)


def explicit_grid_features(states, actions, state_grid: RbfGrid, action_codes, mode: str,
                           action_grid: RbfGrid | None = None) -> np.ndarray:
    """Reference only (tests, tiny grids): the explicit feature vectors, ``(n, F)`` float64 numpy.

    Tensor product in dimension order (state dims, then action dims or the one-hot block)."""
    states = np.asarray(states, np.float64)
    actions = np.asarray(actions)
    codes = np.asarray(action_codes, np.float64)

    def bumps(u, centers, width):
        return np.exp(-0.5 * ((u[:, None] - centers[None, :]) / width) ** 2)

    def kron_rows(a, b):
        return (a[:, :, None] * b[:, None, :]).reshape(a.shape[0], -1)

    def scales(grid):
        d = grid.centers.shape[0]
        return np.ones(d) if grid.scale is None else np.asarray(grid.scale, np.float64)

    feats = np.ones((states.shape[0], 1))
    sc, sw = np.asarray(state_grid.centers, np.float64), np.asarray(state_grid.width, np.float64)
    ss = scales(state_grid)
    for i in range(states.shape[1]):
        feats = kron_rows(feats, ss[i] * bumps(states[:, i], sc[i], sw[i]))
    if mode == "onehot":
        return kron_rows(feats, np.eye(codes.shape[0])[actions])
    ac, aw = np.asarray(action_grid.centers, np.float64), np.asarray(action_grid.width, np.float64)
    sa = scales(action_grid)
    a = codes[actions]
    for j in range(a.shape[1]):
        feats = kron_rows(feats, sa[j] * bumps(a[:, j], ac[j], aw[j]))
    return feats


def dual_peak_bytes(store_capacity: int, chunk_size: int, itemsize: int,
                    square_arrays: float = 3.25) -> int:
    """Estimated peak memory of one dual iteration: ``square_arrays`` ``N x N`` arrays plus a few
    ``chunk x N`` kernel blocks. XLA's memory analysis of one float64 iteration on the CPU
    (``docs/performance.md``): DPP 3.16 N^2 at N = 30720 and 40960 and 3.19 N^2 at 51200 (the
    system, the copy its factorisation runs in, and the system rebuilt for a jittered try, which
    XLA allocates whether or not one runs), 2.04 N^2 without jittered tries
    (``algo.jitter_tries = 0``), LSPI 2.01 N^2; it was 5.16 (DPP) and 3.00 N^2 (LSPI) before the
    systems were built on the leading block and factored without a kept copy; DPP keeping its
    factor (``algo.incremental_factor``) 1.28 N^2 at N = 30720. The learners pass 3.25 (DPP),
    2.25 (DPP without retries, LSPI) and 1.25 (DPP keeping its factor)."""
    n = int(store_capacity)
    return int(square_arrays * n * n + 4 * int(chunk_size) * n) * int(itemsize)


def check_dual_tractable(name: str, feature_count: int, store_capacity: int, chunk_size: int,
                         itemsize: int, max_dual_gb: float, square_arrays: float = 3.25) -> int:
    """Raises :class:`Intractable` when the dual system over ``store_capacity`` samples would need
    more than ``max_dual_gb`` (10^9 bytes); returns the estimate otherwise."""
    need = dual_peak_bytes(store_capacity, chunk_size, itemsize, square_arrays)
    if need > max_dual_gb * 1e9:
        primal = feature_count * feature_count * int(itemsize)
        raise Intractable(
            f"{name}: {_scientific(feature_count)} primal features (the primal F x F system needs "
            f"{_scientific(primal)} bytes); the dual system over {store_capacity} stored samples "
            f"needs about {_scientific(need)} bytes, above algo.max_dual_gb = {max_dual_gb:g} GB",
            feature_count, primal, int(store_capacity), need)
    return need


def _scientific(n: int) -> str:
    """``n`` as ``d.ddde+XX``, also for integers beyond the float range."""
    digits = str(int(n))
    if len(digits) <= 4:
        return digits
    mantissa = round(int(digits[:5]) / 10000, 3)
    exponent = len(digits) - 1
    if mantissa >= 10.0:
        mantissa, exponent = mantissa / 10, exponent + 1
    return f"{mantissa:.3f}e+{exponent:02d}"
