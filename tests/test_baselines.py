"""The paper's baselines: the factorised grid kernel against explicit features, the dual DPP and
LSTD-Q solves against their primal forms, LSPI and KLSPI against exact Q^pi and Q* on a finite MDP,
and the learners end to end (KDPP's interface, its t = 0 samples, ``kdpp-train``)."""

import dataclasses
import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY_TOML, enable_x64, jit_grow

from envs.arm import PlanarArm
from kdpp_jax.baselines import (
    DppLinearLearner,
    Intractable,
    LspiLearner,
    grid_feature_count,
    make_baseline,
)
from kdpp_jax.baselines.dpp_linear import (
    dpp_dual_system,
    dpp_targets,
    dual_kernel_matvec,
    extend_factor_rows,
    factor_product,
    fit_on_leading_block,
    next_state_preferences,
    ridge_dual_solve,
    solve_with_factor,
)
from kdpp_jax.baselines.features import (
    action_rbf_grid,
    action_table_gram,
    dual_action_weights,
    dual_preferences,
    explicit_grid_features,
    grid_center_diagonal,
    grid_gram,
    rbf_grid,
    ridge_resolution,
    state_rbf_grid,
    store_state_kernel,
)
from kdpp_jax.baselines.lspi import (
    dual_bellman_residual,
    dual_greedy_actions,
    kernel_bellman_residual,
    klspi_normal_equations,
    klspi_policy_iteration,
    lspi_dual_policy_iteration,
    lstdq_dual_solve,
    lstdq_dual_system,
    relative_residual,
    solve_klspi_weights,
)
from kdpp_jax.blocks import leading_block_sizes
from kdpp_jax.dictionary import leading_slots
from kdpp_jax.platform import batched_lapack_can_deadlock
from kdpp_jax.config import AlgoConfig
from kdpp_jax.dictionary import empty_dictionary
from kdpp_jax.kernels import HIGHEST, KernelParams
from kdpp_jax.learner import LearnerConfig, make_learner
from kdpp_jax.preferences import action_preferences
from kdpp_jax.samples import SampleStore

PRODUCT_CODES = np.array([[i, j] for i in (-1.0, 0.0, 1.0) for j in (-1.0, 0.0, 1.0)])  # 9 actions


def padded_store(obs, act, rew, nxt, capacity):
    n = len(obs)

    def pad(x, dtype):
        x = np.asarray(x)
        return jnp.asarray(np.concatenate([x, np.zeros((capacity - n,) + x.shape[1:], x.dtype)]),
                           dtype)

    return SampleStore(pad(obs, jnp.float64), pad(act, jnp.int32), pad(rew, jnp.float64),
                       pad(nxt, jnp.float64), jnp.int32(n))


def random_problem(rng, n=20, capacity=32):
    """A tiny continuous problem on a 2 x 3 state grid and 2 x 3 action grid (81 features > n)."""
    state_grid = rbf_grid(np.array([-1.0, 0.0]), np.array([1.0, 2.0]), 2, 3, jnp.float64)
    action_grid = action_rbf_grid(PRODUCT_CODES, 3, jnp.float64)
    obs = rng.uniform([-1.0, 0.0], [1.0, 2.0], size=(n, 2))
    nxt = np.clip(obs + rng.normal(scale=0.3, size=(n, 2)), [-1.0, 0.0], [1.0, 2.0])
    act = rng.integers(0, 9, size=n)
    rew = rng.normal(size=n)
    store = padded_store(obs, act, rew, nxt, capacity)

    def phi(s, a):
        return explicit_grid_features(s, a, state_grid, PRODUCT_CODES, "grid", action_grid)

    table = action_table_gram(jnp.asarray(PRODUCT_CODES), "grid", action_grid)
    return store, state_grid, table, phi, (obs, act, rew, nxt)


def primal_dpp_targets(phi, theta, obs, act, rew, nxt, gamma, eta):
    """Eq. 9's targets in numpy on explicit features ``phi(states, actions)`` of the 9 actions,
    Psi = phi^T theta: the float64 reference of the dual forms."""
    def psi_all(states):
        return np.stack([phi(states, np.full(len(states), a)) @ theta for a in range(9)], 1)

    def mop(p):
        e = np.exp(eta * (p - p.max(1, keepdims=True)))
        return (e / e.sum(1, keepdims=True) * p).sum(1)

    ps, pn = psi_all(obs), psi_all(nxt)
    return ps[np.arange(len(obs)), act] + rew + gamma * mop(pn) - mop(ps)


# --- features ------------------------------------------------------------------------------------


@pytest.mark.parametrize("scale", ["peak", "unit"])
@pytest.mark.parametrize("mode", ["grid", "onehot"])
def test_factorised_grid_kernel_equals_explicit_features(x64, rng, mode, scale):
    state_grid = rbf_grid(np.array([-1.0, 0.0]), np.array([1.0, 2.0]), 2, 3, jnp.float64, scale)
    single = np.array([[0.0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]])  # the arm's single-joint set
    codes = PRODUCT_CODES if mode == "grid" else single
    action_grid = action_rbf_grid(codes, 3, jnp.float64, scale)
    np.testing.assert_allclose(action_grid.centers, [[-1, 0, 1]] * 2)  # centres -1, 0, 1; h = 1
    np.testing.assert_allclose(state_grid.width, [1.0, 1.0])  # the centre spacing
    s1, s2 = rng.uniform(-1, 2, size=(7, 2)), rng.uniform(-1, 2, size=(5, 2))
    a1, a2 = rng.integers(0, len(codes), 7), rng.integers(0, len(codes), 5)
    table = action_table_gram(jnp.asarray(codes), mode, action_grid)
    got = grid_gram(jnp.asarray(s1), jnp.asarray(s2), state_grid) * table[a1][:, a2]
    phi1 = explicit_grid_features(s1, a1, state_grid, codes, mode, action_grid)
    phi2 = explicit_grid_features(s2, a2, state_grid, codes, mode, action_grid)
    np.testing.assert_allclose(got, phi1 @ phi2.T, rtol=1e-12, atol=1e-14)
    count = grid_feature_count(2, 2, len(codes), 3, 3, "auto")
    assert count == phi1.shape[1] == (81 if mode == "grid" else 9 * 5)
    if mode == "onehot":
        np.testing.assert_array_equal(table, np.eye(5))


def test_unit_feature_scale_sets_the_centre_diagonal_to_one(x64, rng):
    """``feature_scale = "unit"``: each dimension's bumps times 1/sqrt(g(m, m)) at its midpoint m
    (3 centres over [-1, 1], h = 1: g(0, 0) = 1 + 2/e), so k = 1 at the grid's centre; the
    kernel is the peak grid's over a constant, and the explicit features agree with it."""
    peak = rbf_grid(-1.0, 1.0, 2, 3, jnp.float64)
    unit = rbf_grid(-1.0, 1.0, 2, 3, jnp.float64, "unit")
    np.testing.assert_allclose(unit.scale, [(1 + 2 / np.e) ** -0.5] * 2, rtol=1e-14)
    assert peak.scale is None and np.isclose(grid_center_diagonal(peak), (1 + 2 / np.e) ** 2)
    x = jnp.asarray(rng.uniform(-1, 1, size=(6, 2)))
    centre = jnp.zeros((1, 2))
    assert np.isclose(float(grid_gram(centre, centre, unit)[0, 0]), 1.0, rtol=1e-14)
    assert np.isclose(grid_center_diagonal(unit), 1.0, rtol=1e-14)
    np.testing.assert_allclose(grid_gram(x, x, unit) * grid_center_diagonal(peak),
                               grid_gram(x, x, peak), rtol=1e-13)
    phi = explicit_grid_features(x, np.zeros(6, int), unit, np.zeros((1, 1)), "onehot")
    np.testing.assert_allclose(phi @ phi.T, grid_gram(x, x, unit), rtol=1e-12)
    with pytest.raises(ValueError, match="feature_scale"):
        rbf_grid(-1.0, 1.0, 2, 3, jnp.float64, "max")


def test_peak_features_make_the_ridge_vanish_at_high_dimension(x64, rng):
    """The reason for "unit": at 102 grid dimensions (the 100-DOF arm's observation) k(x, x) is
    ~1e25 with the paper's bumps, and with repeated samples chol(K + 1e-4 I) fails in float64;
    with the unit scale it succeeds. The learners warn, at their constructor's caller, when the
    ridge is below 100 eps of the centre diagonal: at 40 joints with "peak", not with "unit" or
    at 10 joints; in float32 at the unit scale the hint is the dtype, not the scale."""
    d = 102
    x = rng.uniform(-0.3, 0.3, size=(40, d))
    x = jnp.asarray(np.concatenate([x, x]))  # every sample twice
    for scale, ok in (("peak", False), ("unit", True)):
        grid = rbf_grid(-np.pi / 2, np.pi / 2, d, 9, jnp.float64, scale)
        k = grid_gram(x, x, grid)
        chol = jnp.linalg.cholesky(k + 1e-4 * jnp.eye(80))
        assert bool(jnp.all(jnp.isfinite(chol))) == ok, scale
    assert ridge_resolution(1e-4, 2.3e10, jnp.float64) is not None
    assert ridge_resolution(1e-4, 2.5e5, jnp.float64) is None
    cfg = LearnerConfig(**TINY_KDPP)
    with pytest.warns(RuntimeWarning, match="feature_scale = 'unit'") as dpp:
        DppLinearLearner(PlanarArm(40), cfg, AlgoConfig(name="dpp"), dtype=jnp.float64)
    with pytest.warns(RuntimeWarning, match="the ridge 0.0001 is") as lspi:
        LspiLearner(PlanarArm(40), cfg, AlgoConfig(), dtype=jnp.float64)
    assert dpp[0].filename == lspi[0].filename == __file__
    assert "x64" in ridge_resolution(1e-6, 1.0, jnp.float32)  # unit scale, float32
    assert ridge_resolution(1e-4, 1.0, jnp.float32) is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        unit = DppLinearLearner(PlanarArm(40), cfg, AlgoConfig(feature_scale="unit"),
                                dtype=jnp.float64)
        DppLinearLearner(PlanarArm(10), cfg, AlgoConfig(), dtype=jnp.float64)
    assert np.isclose(unit.center_diagonal, 1.0)


def test_unit_features_are_the_peak_features_with_a_rescaled_ridge(x64):
    """A constant feature scale is a ridge rescaled: DPP with "unit" features and sigma runs the
    iterations of "peak" features with sigma^2 times the centre diagonal D (weights / D, the
    same preferences, samples and metrics up to rounding)."""
    d = DppLinearLearner(PlanarArm(2), LearnerConfig(**TINY_KDPP),
                         AlgoConfig(feature_scale="peak"), dtype=jnp.float64).center_diagonal
    runs = {}
    for scale in ("peak", "unit"):
        sigma = 0.05 * (np.sqrt(d) if scale == "peak" else 1.0)
        cfg = LearnerConfig(**dict(TINY_KDPP, max_iterations=3, sigma=float(sigma)))
        runs[scale] = seed0_iterations(DppLinearLearner(  # one leading block: less to compile
            PlanarArm(2), cfg, AlgoConfig(feature_scale=scale, num_block_sizes=1),
            dtype=jnp.float64), 3)
    peak, unit = runs["peak"], runs["unit"]
    assert d > 2.0  # (1.77^2 at the 2-joint arm): the two runs' kernels really differ
    for (w0, m0), (w1, m1) in zip(peak, unit, strict=True):
        np.testing.assert_allclose(w0 * d, w1, rtol=1e-7, atol=1e-9 * np.abs(w1).max())
        for key in ("test_return", "target_rms", "fit_residual", "samples", "final_reward"):
            np.testing.assert_allclose(m1[key], m0[key], rtol=1e-7, atol=1e-12)


def test_paper_feature_counts():
    assert grid_feature_count(4, 4, 81, 9, 3, "auto") == 9**4 * 3**4 == 531441
    assert grid_feature_count(10, 10, 21, 9, 3, "auto") == 9**10 * 21  # one-hot, single-joint set
    assert grid_feature_count(10, 10, 21, 9, 3, "grid") == 9**10 * 3**10
    learner = DppLinearLearner(PlanarArm(4), LearnerConfig(), AlgoConfig(name="dpp"))
    assert learner.feature_count == 531441 and learner.action_features == "grid"
    assert LspiLearner(PlanarArm(10), LearnerConfig(), AlgoConfig()).action_features == "onehot"


def test_grid_covers_the_task_space_observation():
    """With the arm's task_space_weight w the two task-space numbers join the grid like the angles:
    9 centres each over [-w, w] (the end effector lies in [-1, 1]^2), the count 9^(N+2) x |A|."""
    w = 34.0
    env = PlanarArm(3, task_space_weight=w)
    grid = state_rbf_grid(env, 9)
    np.testing.assert_allclose(grid.centers[3], np.linspace(-w, w, 9), rtol=1e-6)
    np.testing.assert_allclose(grid.centers[0], np.linspace(-np.pi / 2, np.pi / 2, 9), rtol=1e-6)
    np.testing.assert_allclose(grid.width, [np.pi / 8] * 3 + [w / 4] * 2, rtol=1e-6)
    learner = DppLinearLearner(env, LearnerConfig(), AlgoConfig(name="dpp"))
    assert learner.feature_count == 9**5 * 3**3


def test_missing_bounds_and_intractable_are_reported():
    class Unbounded:
        action_codes = jnp.asarray(PRODUCT_CODES)
        observation_size = 2

    with pytest.raises(ValueError, match="no observation_bounds"):
        DppLinearLearner(Unbounded(), LearnerConfig(), AlgoConfig())
    with pytest.raises(Intractable) as e:
        LspiLearner(PlanarArm(4), LearnerConfig(), AlgoConfig(max_dual_gb=1.0), dtype=jnp.float32)
    msg = str(e.value)
    assert "\n" not in msg and "5.314e+05 primal features" in msg and "30720 stored samples" in msg
    assert e.value.feature_count == 531441 and e.value.primal_bytes == 531441**2 * 4
    assert e.value.dual_bytes > 1e9


# --- dual solves against their primal forms ------------------------------------------------------


def test_dual_dpp_ridge_equals_primal_ridge(x64, rng):
    """Eq. 13: the chunked dual targets and ridge solve equal the primal ones on explicit features,
    with 81 features, 20 samples in a 32-slot store of 8-row chunks (the last one part padding)."""
    gamma, eta, sigma = 0.9, 0.7, 0.1
    store, state_grid, table, phi, (obs, act, rew, nxt) = random_problem(rng)
    n = len(obs)
    c0 = np.concatenate([rng.normal(size=n), np.zeros(32 - n)])

    @jax.jit
    def solve(store, c0):
        kernel = store_state_kernel(store.obs, state_grid)
        system, y, finite = dpp_dual_system(store, c0, kernel, table, gamma, eta, sigma, 8)
        c, info = ridge_dual_solve(system, y)
        return y, finite, c, info, dual_kernel_matvec(store, c, kernel, table, 8)

    y, finite, c, info, fitted = solve(store, jnp.asarray(c0))

    big_phi = phi(obs, act)  # (n, 81)
    y_ref = primal_dpp_targets(phi, big_phi.T @ c0[:n], obs, act, rew, nxt, gamma, eta)
    theta = np.linalg.solve(big_phi.T @ big_phi + sigma**2 * np.eye(81), big_phi.T @ y_ref)
    assert bool(finite) and bool(info.ok)
    np.testing.assert_allclose(y[:n], y_ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(big_phi.T @ np.asarray(c[:n]), theta, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(c[n:], 0.0)
    probe_s, probe_a = rng.uniform([-1, 0], [1, 2], size=(6, 2)), rng.integers(0, 9, 6)
    dual_pred = (grid_gram(jnp.asarray(probe_s), store.obs[:n], state_grid)
                 * table[probe_a][:, store.action[:n]]) @ c[:n]
    np.testing.assert_allclose(dual_pred, phi(probe_s, probe_a) @ theta, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(fitted[:n], big_phi @ theta, rtol=1e-7, atol=1e-8)


def test_leading_block_sizes():
    assert leading_block_sizes(64, 32, 8) == (32, 64)
    assert leading_block_sizes(30720, 1024, 8) == (4096, 8192, 12288, 15360, 19456, 23552,
                                                   27648, 30720)
    assert leading_block_sizes(256, 32, 1) == (256,)
    with pytest.raises(ValueError, match="multiple"):
        leading_block_sizes(100, 32, 4)
    with pytest.raises(ValueError, match=">= 1"):
        leading_block_sizes(64, 32, 0)


def dual_fit(name, state_grid, table, gamma=0.9, eta=0.7, sigma=0.1, ridge=1e-2):
    """``fit(store, c) -> (new c, (the block size it ran on, solve ok))``: DPP's regression or
    LSPI's policy iteration on whatever store it is given, as the learners run them."""

    def fit(store, c):
        kernel = store_state_kernel(store.obs, state_grid)
        if name == "dpp":
            system, y, _ = dpp_dual_system(store, c, kernel, table, gamma, eta, sigma, 8)
            new_c, info = ridge_dual_solve(system, y)
            ok = info.ok
        else:
            new_c, ok, _ = lspi_dual_policy_iteration(store, c, kernel, table, gamma, ridge, 2, 8)
        return new_c, (jnp.int32(store.capacity), ok)

    return fit


@pytest.mark.parametrize("name", ["dpp", "lspi"])
def test_fit_on_the_leading_block_equals_the_whole_store(x64, rng, name):
    """Every count, each seed under lax.map with its own count: DPP's regression and LSPI's
    policy iteration built and solved on the smallest leading block of the store that holds the
    samples equal the same on the whole padded store, and the block is that size."""
    capacity, sizes = 48, leading_block_sizes(48, 8, 4)
    assert sizes == (16, 24, 40, 48)
    counts = [1, 16, 17, 24, 25, 39, 40, 41, 48]
    store, state_grid, table, _, _ = random_problem(rng, n=48, capacity=48)
    stores = SampleStore(*(jnp.stack([x] * len(counts)) for x in store[:4]),
                         jnp.asarray(counts, jnp.int32))
    c0 = jnp.asarray(rng.normal(size=(len(counts), capacity)))
    c0 = jnp.where(jnp.arange(capacity)[None, :] < stores.count[:, None], c0, 0.0)
    fit = dual_fit(name, state_grid, table)
    blocked = jax.jit(lambda st, c: jax.lax.map(
        lambda x: fit_on_leading_block(fit, *x, sizes), (st, c)))
    whole = jax.jit(lambda st, c: jax.lax.map(
        lambda x: fit_on_leading_block(fit, *x, (capacity,)), (st, c)))
    (xs, (used, ok)), (ref, (used_ref, _)) = blocked(stores, c0), whole(stores, c0)
    assert bool(jnp.all(ok)) and bool(jnp.all(used_ref == capacity))
    for count, x, x_ref, k in zip(counts, np.asarray(xs), np.asarray(ref), np.asarray(used)):
        assert k == min(s for s in sizes if s >= count)
        np.testing.assert_allclose(x, x_ref, rtol=1e-9, atol=1e-12 * np.abs(x_ref).max())
        assert np.all(x[count:] == 0.0)
    with pytest.raises(ValueError, match="end at the capacity"):
        fit_on_leading_block(fit, store, c0[0], (16, 24))


def test_jittered_tries_rebuild_the_system_and_the_block_uses_the_whole_scale(x64, rng):
    """A stored block that needs jitter (indefinite by 1e-3): the tries that rebuild the system
    give the factor of the tries that keep it, and with the whole system's jitter scale the
    block's solve equals the whole jittered solve; vmapped without the seed axis, the block is
    the whole capacity."""
    capacity, count, sizes = 48, 20, (16, 24, 40, 48)
    b = rng.normal(size=(count, 5))
    system = np.eye(capacity)
    system[:count, :count] = b @ b.T - 1e-3 * np.eye(count)
    rhs = np.zeros(capacity)
    rhs[:count] = rng.normal(size=count)
    system, rhs = jnp.asarray(system), jnp.asarray(rhs)
    scale = jnp.mean(jnp.diag(system))
    kept, info = jax.jit(lambda s, r: ridge_dual_solve(s, r, scale))(system, rhs)
    rebuilt, rebuilt_info = jax.jit(lambda s, r: ridge_dual_solve(
        s, r, scale, rebuild=lambda: s + 0.0))(system, rhs)
    assert bool(info.ok) and float(info.jitter) > 1e-3
    assert float(rebuilt_info.jitter) == float(info.jitter)
    np.testing.assert_allclose(rebuilt, kept, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(kept[:count], np.linalg.solve(
        system[:count, :count] + float(info.jitter) * np.eye(count), rhs[:count]), rtol=1e-8)
    store = SampleStore(jnp.zeros((capacity, 1)), jnp.zeros(capacity, jnp.int32),
                        jnp.zeros(capacity), jnp.zeros((capacity, 1)), jnp.int32(count))

    def fit(st, c):  # the block of the system above, with the whole capacity's jitter steps
        k = st.capacity
        x, i = ridge_dual_solve(system[:k, :k], rhs[:k], scale)
        return x, (i.jitter, jnp.int32(k))

    block, (jitter, k) = jax.jit(lambda st: fit_on_leading_block(
        fit, st, jnp.zeros(capacity), sizes))(store)
    assert int(k) == 24 and float(jitter) == float(info.jitter)
    np.testing.assert_allclose(block, kept, rtol=1e-9, atol=1e-12)
    stores = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), store)
    _, (_, ks) = jax.jit(jax.vmap(lambda st: fit_on_leading_block(
        fit, st, jnp.zeros(capacity), sizes)))(stores)
    assert list(np.asarray(ks)) == [48, 48]


def test_kept_factor_grows_and_solves_as_a_float64_cholesky(x64, rng):
    """extend_factor_rows, batch after batch of B = 7 rows (not a multiple of the 8-row blocks),
    gives the rows of numpy's Cholesky factor of K + sigma^2 I on the samples so far, whatever the
    factor holds past them (NaN here: never read), at every width that holds them, in one tier or
    three; and
    solve_with_factor and factor_product are numpy's solve and product on those rows, 0 past
    them."""
    n, b, block, sigma = 48, 7, 8, 0.1
    a = rng.normal(size=(n, 5))
    gram = np.exp(-0.5 * np.square(a[:, None] - a[None]).sum(-1))  # an RBF Gram matrix
    system = gram + sigma**2 * np.eye(n)
    factor = jnp.full((n, n), jnp.nan)
    for start in range(0, n - b + 1, b):
        rows = np.where(np.arange(n)[None, :] < start + b, gram[start:start + b], 0.0)
        want = np.linalg.cholesky(system[:start + b, :start + b])[start:]
        for width in range(-(-max(start, 1) // block) * block, n + 1, block):
            for tiers in (None, leading_block_sizes(width, block, 3)):
                new, ok = jax.jit(extend_factor_rows, static_argnums=(4, 5, 6, 7))(
                    factor, jnp.asarray(rows), start, sigma, width, block, HIGHEST, tiers)
                assert bool(ok)
                np.testing.assert_allclose(new[:, :start + b], want, rtol=1e-10, atol=1e-12)
                assert not np.any(np.asarray(new[:, start + b:]))
        factor = factor.at[start:start + b].set(new)
        m = start + b
        y = jnp.asarray(np.where(np.arange(n) < m, rng.normal(size=n), 7.0))
        got = jax.jit(solve_with_factor, static_argnums=3)(factor, y, m, block)
        np.testing.assert_allclose(got[:m], np.linalg.solve(system[:m, :m], y[:m]), rtol=1e-9)
        assert not np.any(np.asarray(got[m:]))
        prod = jax.jit(factor_product, static_argnums=3)(factor, y, m, block)
        np.testing.assert_allclose(prod[:m], system[:m, :m] @ y[:m], rtol=1e-10)
        assert not np.any(np.asarray(prod[m:]))
    bad = jnp.asarray(-np.eye(b, n))  # K22 + sigma^2 I not positive definite
    _, ok = extend_factor_rows(jnp.zeros((n, n)), bad, 0, sigma, block, block)
    assert not bool(ok)


@pytest.mark.parametrize("layout", ["trajectories", "shuffled"])
def test_next_state_preferences_equal_their_direct_evaluation(x64, rng, layout):
    """Psi(s', .) taken from the next stored sample where its state is s' (trajectories of 5
    steps: 18 of 23 samples, across 8-row chunk boundaries) equals the direct evaluation at
    every next state, and so does a store in no order (every row evaluated); padding rows are 0.
    The targets from it equal the primal reference on explicit features."""
    gamma, eta = 0.9, 0.7
    store, state_grid, table, phi, _ = random_problem(rng)
    n, steps = 23, 5
    walk = [rng.uniform([-1.0, 0.0], [1.0, 2.0])]
    obs, nxt = [], []
    for t in range(n):  # trajectory t // steps; a new start after its last step
        step = np.clip(walk[-1] + rng.normal(scale=0.3, size=2), [-1.0, 0.0], [1.0, 2.0])
        obs.append(walk[-1])
        nxt.append(step)
        walk.append(step if (t + 1) % steps else rng.uniform([-1.0, 0.0], [1.0, 2.0]))
    obs, nxt = np.array(obs), np.array(nxt)
    if layout == "shuffled":
        perm = rng.permutation(n)
        obs, nxt = obs[perm], nxt[perm]
    follows = np.all(nxt[:-1] == obs[1:], axis=1)
    assert follows.sum() == (18 if layout == "trajectories" else 0)
    act, rew = rng.integers(0, 9, size=n), rng.normal(size=n)
    store = padded_store(obs, act, rew, nxt, 32)
    kernel = store_state_kernel(store.obs, state_grid)
    c = jnp.where(store.mask, jnp.asarray(rng.normal(size=32)), 0.0)
    w = dual_action_weights(c, store.action, table, store.mask)
    psi_s = dual_preferences(kernel, store.obs, w)
    got = jax.jit(next_state_preferences, static_argnums=(3, 4))(store, psi_s, w, kernel, 8)
    want = dual_preferences(kernel, store.next_obs, w)
    np.testing.assert_allclose(got[:n], want[:n], rtol=1e-13, atol=1e-13)
    assert not np.any(np.asarray(got[n:]))

    theta = phi(obs, act).T @ np.asarray(c[:n])
    y_ref = primal_dpp_targets(phi, theta, obs, act, rew, nxt, gamma, eta)
    y, finite = dpp_targets(store, c, kernel, table, gamma, eta, 8)
    assert bool(finite)
    np.testing.assert_allclose(y[:n], y_ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(y[n:], 0.0)


def test_dpp_targets_are_those_of_the_dual_system(x64, rng):
    store, state_grid, table, _, _ = random_problem(rng)
    kernel = store_state_kernel(store.obs, state_grid)
    c = jnp.where(store.mask, jnp.asarray(rng.normal(size=32)), 0.0)
    _, y, finite = dpp_dual_system(store, c, kernel, table, 0.9, 0.7, 0.1, 8)
    y2, finite2 = dpp_targets(store, c, kernel, table, 0.9, 0.7, 8)
    assert bool(finite) and bool(finite2)
    np.testing.assert_array_equal(y, y2)


def test_dual_lstdq_equals_primal_lstdq(x64, rng):
    """The dual system (K - gamma K'_pi + lambda I) c = r gives w = Phi^T c, the primal solution,
    with pi greedy w.r.t. a random dual Q (the path LSPI takes)."""
    gamma, ridge = 0.9, 1e-2
    store, state_grid, table, phi, (obs, act, rew, nxt) = random_problem(rng)
    n = len(obs)
    c0 = np.concatenate([rng.normal(size=n), np.zeros(32 - n)])

    @jax.jit
    def solve(store, c0):
        kernel = store_state_kernel(store.obs, state_grid)
        pi = dual_greedy_actions(kernel, store, c0, table)
        system, rhs, finite = lstdq_dual_system(store, kernel, table, pi, gamma, ridge, 8)
        c = lstdq_dual_solve(system, rhs)
        c_lspi, ok, _ = lspi_dual_policy_iteration(store, c0, kernel, table, gamma, ridge, 1, 8)
        return pi(store.next_obs), finite, c, c_lspi, ok

    pi_next, finite, c, c_lspi, ok = solve(store, jnp.asarray(c0))

    big_phi = phi(obs, act)
    theta0 = big_phi.T @ c0[:n]
    q_next = np.stack([phi(nxt, np.full(n, a)) @ theta0 for a in range(9)], 1)
    pi_ref = q_next.argmax(1)
    np.testing.assert_array_equal(pi_next[:n], pi_ref)
    phi_next = phi(nxt, pi_ref)
    w = np.linalg.solve(big_phi.T @ (big_phi - gamma * phi_next) + ridge * np.eye(81),
                        big_phi.T @ rew)
    assert bool(finite) and bool(ok)
    np.testing.assert_allclose(big_phi.T @ np.asarray(c[:n]), w, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(c[n:], 0.0)
    np.testing.assert_allclose(c_lspi, c, rtol=1e-12, atol=1e-12)


def counting(kernel):
    """``kernel`` and the list of the row counts it is called (traced) with."""
    calls = []

    def counted(states):
        calls.append(states.shape[0])
        return kernel(states)

    return counted, calls


def test_lstdq_system_evaluates_the_grid_kernel_twice_per_chunk(x64, rng):
    """LSPI's greedy policy takes the next states' kernel rows that K'_pi needs: two grid-kernel
    evaluations per chunk (the states', the next states'), not three, and the same system as the
    policy evaluated on its own."""
    store, state_grid, table, _, _ = random_problem(rng)
    counted, calls = counting(store_state_kernel(store.obs, state_grid))
    c0 = jnp.where(store.mask, jnp.asarray(rng.normal(size=32)), 0.0)
    pi = dual_greedy_actions(counted, store, c0, table)
    shared = jax.jit(lambda: lstdq_dual_system(store, counted, table, pi, 0.9, 1e-2, 8))()
    assert len(calls) == 2  # traced once: the while loop's body
    separate = jax.jit(lambda: lstdq_dual_system(store, counted, table, lambda s: pi(s), 0.9,
                                                 1e-2, 8))()
    assert len(calls) == 2 + 3
    for a, b in zip(shared, separate, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=0)


def test_lstdq_system_from_the_state_kernel_matrix(x64, rng):
    """With K_s(S, S) formed once (one evaluation of chunk rows), each chunk evaluates the grid
    kernel only at the next states that are not the next row's state (a trajectory end, the
    chunk's last row), and the system and the Bellman residual are the streamed ones."""
    from kdpp_jax.baselines.lspi import stored_state_gram

    n, steps = 20, 5  # four 5-step trajectories, stored in order; capacity 32, chunks of 8
    obs = rng.uniform([-1.0, 0.0], [1.0, 2.0], size=(n, 2))
    nxt = np.concatenate([obs[1:], obs[:1]])
    nxt[steps - 1::steps] = rng.uniform([-1.0, 0.0], [1.0, 2.0], size=(n // steps, 2))
    store = padded_store(obs, rng.integers(0, 9, n), rng.normal(size=n), nxt, 32)
    _, state_grid, table, _, _ = random_problem(rng)
    kernel = store_state_kernel(store.obs, state_grid)
    counted, calls = counting(kernel)
    c0 = jnp.where(store.mask, jnp.asarray(rng.normal(size=32)), 0.0)
    pi = dual_greedy_actions(counted, store, c0, table)

    @jax.jit
    def both():
        gram = stored_state_gram(store, counted, 8)
        streamed = lstdq_dual_system(store, counted, table, pi, 0.9, 1e-2, 8)
        matrix = lstdq_dual_system(store, counted, table, pi, 0.9, 1e-2, 8, state_gram=gram,
                                   next_piece=4)
        res = [dual_bellman_residual(store, c0, counted, table, 0.9, 8, next_piece=4,
                                     state_gram=g) for g in (None, gram)]
        return gram, streamed, matrix, res

    gram, streamed, matrix, res = both()
    # the matrix (8 rows), the streamed system (8, 8), the matrix's system (the next states in
    # pieces of 4), the streamed residual (8 rows, its next states in 4s), the matrix's (4s only)
    assert calls == [8, 8, 8, 4, 8, 4, 4]
    np.testing.assert_allclose(gram[:n], np.asarray(kernel(store.obs[:n])), rtol=1e-14)
    assert not np.any(np.asarray(gram[n:]))
    for a, b in zip(matrix, streamed, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(res[1], res[0], rtol=1e-13)


# --- a finite MDP: exact Q^pi and Q* -------------------------------------------------------------

GAMMA = 0.9


@pytest.fixture
def mdp(rng):
    """5 states x 2 actions, deterministic transitions, every (s, a) sampled once (10 samples)."""
    nxt = rng.integers(0, 5, size=(5, 2))
    reward = rng.normal(size=(5, 2))
    s, a = np.meshgrid(np.arange(5), np.arange(2), indexing="ij")
    s, a = s.ravel(), a.ravel()
    return nxt, reward, s, a


def q_of_policy(nxt, reward, pi):
    idx = np.arange(10).reshape(5, 2)
    m = np.eye(10)
    for s in range(5):
        for a in range(2):
            m[idx[s, a], idx[nxt[s, a], pi[nxt[s, a]]]] -= GAMMA
    return np.linalg.solve(m, reward.ravel()).reshape(5, 2)


def q_star(nxt, reward):
    q = np.zeros((5, 2))
    for _ in range(2000):
        q = reward + GAMMA * q.max(1)[nxt]
    return q


def indicator_store(nxt, s, a, scale=1.0):
    obs = (s * scale)[:, None].astype(float)
    nobs = (nxt[s, a] * scale)[:, None].astype(float)
    return obs, nobs


def test_lstdq_and_lspi_are_exact_on_a_finite_mdp(x64, mdp):
    """With indicator features (K = I) the dual LSTD-Q gives Q^pi, and LSPI iterated gives Q*."""
    nxt, reward, s, a = mdp
    obs, nobs = indicator_store(nxt, s, a)
    store = padded_store(obs, a, reward[s, a], nobs, 16)
    mask = np.arange(16) < 10

    def kernel(states):  # the state indicator against the store's states
        same = states[:, None, 0] == store.obs[None, :, 0]
        return jnp.where(same & mask[None, :], 1.0, 0.0)

    table = jnp.eye(2)
    pi = np.array([1, 0, 0, 1, 1])

    @jax.jit
    def solve(store):
        system, rhs, _ = lstdq_dual_system(store, kernel, table,
                                           lambda st: jnp.asarray(pi)[st[:, 0].astype(jnp.int32)],
                                           GAMMA, 1e-10, 8)
        c_star, ok, _ = lspi_dual_policy_iteration(store, jnp.zeros(16), kernel, table, GAMMA,
                                                   1e-10, 30, 8)
        return lstdq_dual_solve(system, rhs), c_star, ok

    c, c_star, ok = solve(store)
    np.testing.assert_allclose(c[:10], q_of_policy(nxt, reward, pi)[s, a], rtol=1e-6, atol=1e-6)
    assert bool(ok)
    np.testing.assert_allclose(c_star[:10], q_star(nxt, reward)[s, a], rtol=1e-6, atol=1e-6)


def test_klspi_gives_q_star_on_far_apart_points(x64, mdp):
    """The MDP embedded as points 10 apart with unit length scales (K_MM = I to e^-50): KLSPI's
    ALD dictionary holds every (s, a), its LSTD-Q gives Q^pi and its policy iteration Q*."""
    nxt, reward, s, a = mdp
    codes = jnp.asarray([[-5.0], [5.0]])
    params = KernelParams(1.0, 1.0)
    obs, nobs = indicator_store(nxt, s, a, scale=10.0)
    store = padded_store(obs, a, reward[s, a], nobs, 16)
    pi = np.array([0, 1, 1, 0, 1])

    @jax.jit
    def solve(store):
        d, _ = jit_grow(empty_dictionary(12, 1, 1, jnp.float64), store.obs[:10],
                        codes[store.action[:10]], jnp.ones(10, bool), params, 1e-4, 1e-12)
        eqs, finite = klspi_normal_equations(
            d, store, codes, params, lambda st: jnp.asarray(pi)[(st[:, 0] / 10).astype(jnp.int32)],
            GAMMA, 8)
        w = solve_klspi_weights(d.chol, eqs, 1e-10)
        w_star, ok, _ = klspi_policy_iteration(d, jnp.zeros(12), store, codes, params, GAMMA,
                                               1e-10, 30, 8)
        states = jnp.arange(5.0)[:, None] * 10.0
        q_table = lambda w: action_preferences(states, d, w, codes, params)  # noqa: E731
        return d.count, finite, w, q_table(w), q_table(w_star), ok

    count, finite, w, q_pi, q_opt, ok = solve(store)
    assert int(count) == 10 and bool(finite) and bool(ok)
    np.testing.assert_allclose(q_pi, q_of_policy(nxt, reward, pi), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(w[10:], 0.0)
    np.testing.assert_allclose(q_opt, q_star(nxt, reward), rtol=1e-6, atol=1e-6)


def test_klspi_at_gamma_zero_is_kdpp_regression(x64, rng):
    """gamma = 0 turns the whitened LSTD-Q into KDPP's subset-of-regressors solve
    (lambda = sigma^2)."""
    from kdpp_jax.dictionary import dictionary_kernel
    from kdpp_jax.regression import subset_of_regressors_solve

    params, sigma = KernelParams(1.5, 3.0), 0.1
    codes = jnp.asarray(PRODUCT_CODES)
    obs, nxt = rng.uniform(-1, 1, size=(40, 2)), rng.uniform(-1, 1, size=(40, 2))
    act, rew = rng.integers(0, 9, 40), rng.normal(size=40)
    store = padded_store(obs, act, rew, nxt, 48)

    @jax.jit
    def solve(store):
        d, _ = jit_grow(empty_dictionary(40, 2, 2, jnp.float64), store.obs[:40],
                        codes[store.action[:40]], jnp.ones(40, bool), params, 1e-3, 1e-9)
        eqs, _ = klspi_normal_equations(d, store, codes, params,
                                        lambda st: jnp.zeros(len(st), jnp.int32), 0.0, 16)
        w = solve_klspi_weights(d.chol, eqs, sigma**2)
        knm = dictionary_kernel(d, store.obs[:40], codes[store.action[:40]], params)
        alpha, _ = subset_of_regressors_solve(d.chol, knm, store.reward[:40], sigma)
        return d.count, knm @ w, knm @ alpha

    count, fit_klspi, fit_kdpp = solve(store)
    assert 5 < int(count) < 40  # a sparse dictionary: SoR, not the full kernel ridge
    np.testing.assert_allclose(fit_klspi, fit_kdpp, rtol=1e-8, atol=1e-8)


def test_klspi_on_the_leading_slots_equals_the_whole_dictionary(x64, rng):
    """KLSPI's policy iteration and residual on a dictionary's first 32 of 64 slots (its 20
    points) equal those on all 64, whatever the seeds' batching."""

    store, _, _, _, _ = random_problem(rng, n=20, capacity=32)
    params = KernelParams(jnp.float64(0.7), jnp.float64(0.9))
    codes = jnp.asarray(PRODUCT_CODES)
    d = jit_grow(empty_dictionary(64, 2, 2, jnp.float64), store.obs[:20],
                 codes[store.action[:20]], jnp.ones(20, bool), params, 1e-4, 1e-8)[0]
    assert 0 < int(d.count) <= 32
    w0 = jnp.zeros(64)

    def fit(dk, w):
        w, ok, sys_ok = klspi_policy_iteration(dk, w, store, codes, params, 0.9, 1e-4, 2, 8)
        return w, ok & sys_ok, kernel_bellman_residual(dk, w, store, codes, params, 0.9, 8)

    whole, ok, sums = jax.jit(fit)(d, w0)
    part, ok2, sums2 = jax.jit(fit)(leading_slots(d, 32), w0[:32])
    assert bool(ok) and bool(ok2) and leading_slots(d, 64) is d
    np.testing.assert_allclose(part, whole[:32], rtol=1e-9, atol=1e-12)
    assert np.all(np.asarray(whole[32:]) == 0.0)
    np.testing.assert_allclose(sums2, sums, rtol=1e-9)


def test_klspi_greedy_policy_from_action_weights_equals_the_policy_function(x64, rng):
    """The greedy policy given as action weights (its preferences read from the chunk's own
    next-state kernel) builds the equations the same policy as a function of the states does."""
    from kdpp_jax.baselines.lspi import kernel_greedy_actions
    from kdpp_jax.preferences import action_weights

    params, gamma = KernelParams(1.5, 3.0), 0.9
    codes = jnp.asarray(PRODUCT_CODES)
    obs, nxt = rng.uniform(-1, 1, size=(40, 2)), rng.uniform(-1, 1, size=(40, 2))
    store = padded_store(obs, rng.integers(0, 9, 40), rng.normal(size=40), nxt, 48)

    @jax.jit
    def both(store, w):
        d, _ = jit_grow(empty_dictionary(40, 2, 2, jnp.float64), store.obs[:40],
                        codes[store.action[:40]], jnp.ones(40, bool), params, 1e-3, 1e-9)
        w = jnp.where(d.mask, w, 0.0)
        aw = action_weights(d, w, codes, params)
        fn = kernel_greedy_actions(d, w, codes, params)
        greedy = fn(store.next_obs[:40])
        return ([klspi_normal_equations(d, store, codes, params, pol, gamma, 16,
                                        whiten_each_chunk=each)[0]
                 for pol in (aw, fn) for each in (False, True)], greedy)

    eqs, greedy = both(store, jnp.asarray(rng.normal(size=40)))
    assert len(np.unique(np.asarray(greedy))) > 1  # the policy does vary with the state
    for a, b in ((eqs[0], eqs[2]), (eqs[1], eqs[3])):
        np.testing.assert_allclose(a.gram, b.gram, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(a.rhs, b.rhs, rtol=1e-12, atol=1e-12)


def test_klspi_normal_equations_both_orders_match_a_numpy_reference(x64, rng):
    """Whitening once at the end (float64's order) and whitening each chunk give the same
    P (P - gamma P'_pi)^T and P r as numpy on the explicit kernel matrices, over several chunks
    and a partly filled last one; padded dictionary slots stay zero."""
    from kdpp_jax.dictionary import dictionary_kernel

    params, gamma = KernelParams(1.5, 3.0), 0.9
    codes = jnp.asarray(PRODUCT_CODES)
    obs, nxt = rng.uniform(-1, 1, size=(40, 2)), rng.uniform(-1, 1, size=(40, 2))
    act, rew = rng.integers(0, 9, 40), rng.normal(size=40)
    store = padded_store(obs, act, rew, nxt, 48)
    policy = lambda st: (jnp.abs(st[:, 0]) * 8).astype(jnp.int32)  # noqa: E731

    @jax.jit
    def both(store):
        d, _ = jit_grow(empty_dictionary(40, 2, 2, jnp.float64), store.obs[:40],
                        codes[store.action[:40]], jnp.ones(40, bool), params, 1e-3, 1e-9)
        out = [klspi_normal_equations(d, store, codes, params, policy, gamma, 16,
                                      whiten_each_chunk=w)[0] for w in (None, True, False)]
        k = dictionary_kernel(d, store.obs[:40], codes[store.action[:40]], params)
        k_next = dictionary_kernel(d, store.next_obs[:40], codes[policy(store.next_obs[:40])],
                                   params)
        return d.count, d.chol, k, k_next, out

    count, chol, k, k_next, (default, each, once) = both(store)
    m = int(count)
    assert 5 < m < 40
    p = np.linalg.solve(np.asarray(chol), np.asarray(k).T)  # L^-1 K_MN
    p_next = np.linalg.solve(np.asarray(chol), np.asarray(k_next).T)
    gram_ref, rhs_ref = p @ (p - gamma * p_next).T, p @ rew
    for eqs in (default, each, once):
        np.testing.assert_allclose(eqs.gram, gram_ref, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(eqs.rhs, rhs_ref, rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(eqs.gram[m:], 0.0)
    np.testing.assert_array_equal(default.gram, once.gram)  # float64 picks the whiten-once order


# --- the learners end to end ---------------------------------------------------------------------

TINY_KDPP = dict(num_trajectories=3, steps_per_trajectory=8, test_steps=8, max_iterations=2,
                 dictionary_capacity=64, chunk_size=32)
ALGO = AlgoConfig(policy_iterations=2)


def seed0_iterations(learner, iterations: int) -> list:
    """``(weights, metrics)`` after each of ``iterations`` jitted iterations from ``init()``, with
    kdpp-train's keys for seed 0 of one."""
    step, state, out = jax.jit(learner.iteration), learner.init(), []
    for t in range(iterations):
        state, m = step(state, train_keys(1, t)[0])
        out.append((state.weights, m))
    return out


def train_keys(seeds, t):
    """The keys kdpp-train uses for iteration t with ``seeds`` seeds and run.seed = 0."""
    seed_keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    return jax.vmap(lambda k: jax.random.fold_in(k, t))(seed_keys)


@pytest.fixture(scope="module")
def kdpp_first_iteration():
    with enable_x64():
        learner = make_learner(PlanarArm(2), LearnerConfig(**TINY_KDPP), dtype=jnp.float64)
        state, metrics = jax.jit(learner.iteration)(learner.init(), train_keys(2, 0)[0])
        return jax.device_get(state.samples), jax.device_get(metrics)


@pytest.fixture(scope="module")
def baseline_runs():
    """Two jitted iterations of each baseline with kdpp-train's keys for seed 0 of 2."""
    out = {}
    with enable_x64():
        for name in ("dpp", "lspi", "klspi"):
            learner = make_baseline(name, PlanarArm(2), LearnerConfig(**TINY_KDPP), ALGO,
                                    dtype=jnp.float64)
            if name == "klspi":  # 64 slots: below MIN_BLOCKED_CAPACITY, so set here
                assert learner.block_sizes == (64,)
                learner.block_sizes = (32, 64)
            step = jax.jit(learner.iteration)
            state = learner.init()
            states, metrics = [], []
            for t in range(2):
                state, m = step(state, train_keys(2, t)[0])
                states.append(jax.device_get(state))
                metrics.append(jax.device_get(m))
            out[name] = (learner, states, metrics)
    return out


@pytest.mark.parametrize("name", ["lspi", "klspi"])
def test_bellman_residual_from_the_next_row_equals_every_row(baseline_runs, name):
    """LSPI's and KLSPI's fit residual reads Q(s', .) from the chunk's next row (one Q pass per
    chunk): the sums equal evaluating Q at every next state, on the stored samples of two
    iterations (48 in chunks of 32, 8-step trajectories; in one chunk of 64, whose 6 trajectory
    ends take two trips of 4), and the learner's metric is that residual."""
    learner, states, metrics = baseline_runs[name]
    state, h = states[-1], states[-1].hyper
    assert learner.next_piece == 8  # next_state_piece(32, 8): 4 ends and the last row, in 8s
    with enable_x64():
        for chunk, piece in ((32, learner.next_piece), (64, 4)):
            if name == "lspi":
                kernel = learner.state_kernel(state.samples)
                sums = [dual_bellman_residual(state.samples, state.weights, kernel,
                                              learner.action_table, h.gamma, chunk,
                                              next_piece=p) for p in (None, piece)]
            else:
                sums = [kernel_bellman_residual(state.dictionary, state.weights, state.samples,
                                                learner.action_codes, h.kernel, h.gamma, chunk,
                                                next_piece=p) for p in (None, piece)]
            (t0, r0), (t1, r1) = sums
            if chunk == 32:
                want = t0, r0
            assert float(t0) > 0 and float(r0) > 0
            np.testing.assert_allclose([t1, r1], [t0, r0], rtol=1e-12)
        np.testing.assert_allclose(metrics[-1]["fit_residual"], relative_residual(*want),
                                   rtol=1e-9)


def test_lspi_state_gram_forms_learn_the_same(baseline_runs):
    """algo.state_gram: the fixture's LSPI ("auto": the matrix, at this size) and "stream" give
    the same weights and metrics to rounding; "auto" streams where the matrix's estimate (one
    N x N array more) does not fit max_dual_gb; "matrix" there is intractable."""
    mat, states, metrics = baseline_runs["lspi"]
    assert mat.state_gram_matrix
    cfg = mat.config
    with enable_x64():
        stream = make_baseline("lspi", PlanarArm(2), cfg,
                               dataclasses.replace(ALGO, state_gram="stream"), dtype=jnp.float64)
        assert not stream.state_gram_matrix
        step, state = jax.jit(stream.iteration), stream.init()
        for t in range(2):
            state, m = step(state, train_keys(2, t)[0])
            w0 = np.asarray(state.weights)
            np.testing.assert_allclose(states[t].weights, w0, rtol=1e-9,
                                       atol=1e-12 * np.abs(w0).max())
            for key in ("test_return", "target_rms", "fit_residual", "samples"):
                np.testing.assert_allclose(metrics[t][key], m[key], rtol=1e-9)
    n = cfg.store_capacity
    assert mat.peak_bytes_estimate - stream.peak_bytes_estimate == n * n * 8
    between = (stream.peak_bytes_estimate + n * n * 4) / 1e9  # fits streamed, not the matrix
    assert not LspiLearner(PlanarArm(2), cfg, AlgoConfig(max_dual_gb=between),
                           dtype=jnp.float64).state_gram_matrix
    with pytest.raises(Intractable, match="algo.max_dual_gb"):
        LspiLearner(PlanarArm(2), cfg, AlgoConfig(max_dual_gb=between, state_gram="matrix"),
                    dtype=jnp.float64)


@pytest.mark.parametrize("name", ["dpp", "lspi", "klspi"])
def test_baseline_learners_end_to_end(name, baseline_runs, kdpp_first_iteration):
    learner, states, metrics = baseline_runs[name]
    kdpp_samples, kdpp_metrics = kdpp_first_iteration
    assert learner.trace_count == 1
    vmapped = name == "klspi" and not batched_lapack_can_deadlock()
    assert learner.seed_batching == ("vmap" if vmapped else "map")
    for t, m in enumerate(metrics):
        assert set(m) == set(kdpp_metrics)
        for k, v in m.items():
            assert np.all(np.isfinite(np.asarray(v, float))), (name, k)
        assert int(m["iteration"]) == t and int(m["samples"]) == 24 * (t + 1)
        assert bool(m["targets_finite"]) and bool(m["solve_ok"]) and not bool(m["state_kept"])
        np.testing.assert_allclose(np.sum(m["trace_reward"]), m["test_return"], rtol=1e-6)
        assert np.asarray(m["trace_obs"]).shape == (8, 2)
        if name == "klspi":
            assert int(m["dictionary_size"]) == int(states[t].dictionary.count) <= 64
        else:  # the dual basis is the store
            assert int(m["dictionary_size"]) == 24 * (t + 1) == int(m["dictionary_added"]) * (t + 1)
    # t = 0 explores uniformly with KDPP's sampling stream: the same samples for the same key
    got, want = states[0].samples, kdpp_samples
    assert int(got.count) == int(want.count) == 24
    for field in ("obs", "action", "reward", "next_obs"):
        np.testing.assert_array_equal(getattr(got, field), getattr(want, field))
    np.testing.assert_allclose(metrics[0]["explore_return"], kdpp_metrics["explore_return"])
    if name == "dpp":  # the ridge fit to its own targets is close (sigma = 0.01)
        assert float(metrics[-1]["fit_residual"]) < 0.05


@pytest.mark.parametrize("name", ["dpp", "lspi", "klspi"])
def test_learners_equal_with_and_without_the_leading_block(baseline_runs, name):
    """DPP and LSPI with the default block sizes (their first iteration solves 32 of 64 rows),
    KLSPI with sizes (32, 64) (its first fit and novelty pass use 32 of 64 dictionary slots),
    against the whole capacity every time: the same weights, the same metrics."""
    whole = AlgoConfig(policy_iterations=2, num_block_sizes=1)
    learner, states, metrics = baseline_runs[name]
    assert learner.block_sizes == (32, 64)
    with enable_x64():
        other = make_baseline(name, PlanarArm(2), LearnerConfig(**TINY_KDPP), whole,
                              dtype=jnp.float64)
        assert other.block_sizes == (64,)
        step, state = jax.jit(other.iteration), other.init()
        for t in range(2):
            state, m = step(state, train_keys(2, t)[0])
            if name == "klspi":  # the blocked learner fitted on the first 32 slots only
                assert 0 < int(m["dictionary_size"]) <= 32
            np.testing.assert_allclose(state.weights, states[t].weights, rtol=1e-8,
                                       atol=1e-10 * np.abs(states[t].weights).max())
            for key in ("test_return", "fit_residual", "final_reward"):
                np.testing.assert_allclose(m[key], metrics[t][key], rtol=1e-7, atol=1e-10)


def test_dpp_without_jitter_tries_equals_the_default(baseline_runs):
    """algo.jitter_tries = 0 drops the retries (and their N x N buffer) but changes nothing where
    no retry is needed; the estimate counts one N x N array less."""
    learner, states, metrics = baseline_runs["dpp"]
    with enable_x64():
        other = make_baseline("dpp", PlanarArm(2), LearnerConfig(**TINY_KDPP),
                              AlgoConfig(policy_iterations=2, jitter_tries=0), dtype=jnp.float64)
        step, state = jax.jit(other.iteration), other.init()
        for t in range(2):
            state, m = step(state, train_keys(2, t)[0])
            assert float(metrics[t]["solve_jitter"]) == 0.0 and bool(m["solve_ok"])
            np.testing.assert_array_equal(state.weights, states[t].weights)
    n = learner.config.store_capacity
    assert learner.peak_bytes_estimate - other.peak_bytes_estimate == n * n * 8


def test_dpp_with_the_kept_factor_equals_refactoring(x64):
    """algo.incremental_factor: 4 iterations of 24 samples (starts 0, 24, 48, 72: across the
    16-row blocks) give the refactoring learner's weights and metrics to rounding; seeds run one
    after another and the estimate counts 1.25 N x N arrays (the factor)."""
    cfg = LearnerConfig(**dict(TINY_KDPP, max_iterations=4, chunk_size=16))
    runs = {}
    for inc in (False, True):
        learner = DppLinearLearner(PlanarArm(2), cfg,  # two leading blocks, 48 and 96 rows
                                   AlgoConfig(incremental_factor=inc, num_block_sizes=2),
                                   dtype=jnp.float64)
        runs[inc] = learner, seed0_iterations(learner, 4)
    (whole, want), (kept, got) = runs[False], runs[True]
    assert (whole.seed_batching, kept.seed_batching) == ("map", "sequential")
    n = cfg.store_capacity
    assert whole.peak_bytes_estimate - kept.peak_bytes_estimate == 2 * n * n * 8
    for (w0, m0), (w1, m1) in zip(want, got, strict=True):
        assert bool(m1["solve_ok"]) and not bool(m1["state_kept"])
        np.testing.assert_allclose(w1, w0, rtol=1e-7, atol=1e-9 * np.abs(w0).max())
        for key in ("test_return", "target_rms", "fit_residual", "samples"):
            np.testing.assert_allclose(m1[key], m0[key], rtol=1e-7)


def test_one_seed_step_is_the_iteration_alone(x64):
    """kdpp-train's step for one seed (how a learner with a kept factor runs each seed) compiles
    to the iteration's memory: no copy of the state for a frozen-seed branch it never takes."""
    from kdpp_jax.train import compiled_bytes, iteration_step, seed_batched

    cfg = LearnerConfig(**dict(TINY_KDPP, max_iterations=4, chunk_size=16))
    learner = DppLinearLearner(PlanarArm(2), cfg,  # one leading block: a smaller program
                               AlgoConfig(incremental_factor=True, num_block_sizes=1),
                               dtype=jnp.float64)
    state = jax.tree_util.tree_map(lambda x: x[None], learner.init())
    args = (state, train_keys(1, 0), jnp.ones((1,), bool))
    plain = seed_batched(learner, lambda s, k, a: learner.iteration(s, k), donate=True)
    want = plain.lower(*args).compile().memory_analysis().temp_size_in_bytes
    step = iteration_step(learner, 1).lower(*args).compile()
    assert step.memory_analysis().temp_size_in_bytes == want
    n = cfg.store_capacity
    assert compiled_bytes(step) < want + 2 * n * n * 8  # the state in, aliased out


@pytest.mark.parametrize("incremental", [False, True])
def test_dpp_fault_keeps_the_whole_previous_state(x64, incremental):
    """A NaN reward poisons the DPP targets: the iteration is flagged and nothing is stored
    (with the kept factor too, whose rows past the count are then never read)."""

    class NanArm(PlanarArm):
        def step(self, state, action):
            nxt = super().step(state, action)
            return nxt._replace(reward=jnp.where(nxt.obs[0] > 0.1, jnp.nan, nxt.reward))

    algo = AlgoConfig(policy_iterations=2, incremental_factor=incremental)
    learner = DppLinearLearner(NanArm(2), LearnerConfig(**TINY_KDPP), algo, dtype=jnp.float64)
    state, m = jax.jit(learner.iteration)(learner.init(), jax.random.PRNGKey(0))
    assert not bool(m["targets_finite"]) and bool(m["state_kept"])
    assert not bool(m["solve_ok"])  # no sweep solved: kdpp-train logs both faults either way
    assert int(state.samples.count) == 0 and int(state.iteration) == 1
    assert bool(jnp.all(state.weights == 0.0))


def test_baseline_states_checkpoint_round_trip(tmp_path, x64):
    from kdpp_jax.checkpoint import load_latest_checkpoint, save_checkpoint
    from kdpp_jax.train import stack_states

    kept = AlgoConfig(policy_iterations=2, incremental_factor=True)
    for name, algo in (("dpp", ALGO), ("klspi", ALGO), ("dpp", kept)):
        learner = make_baseline(name, PlanarArm(2), LearnerConfig(**TINY_KDPP), algo,
                                dtype=jnp.float64)
        name += "-kept" if algo.incremental_factor else ""
        template = stack_states([learner.init()] * 2)
        state = jax.tree_util.tree_map(lambda x: x + 3, template)
        save_checkpoint(tmp_path / name, state, 1, [None, 1], {}, {"algo": name})
        ck = load_latest_checkpoint(tmp_path / name, template, {"algo": name})
        assert type(ck.state) is type(template)
        for x, y in zip(jax.tree_util.tree_leaves(ck.state), jax.tree_util.tree_leaves(state),
                        strict=True):
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("name", ["dpp", "klspi"])
def test_kdpp_train_runs_a_baseline(tmp_path, capsys, restore_x64, baseline_runs, name):
    """kdpp-train with algo.name set: 2 seeds (lax.map for DPP, vmap for KLSPI), summary with algo
    and feature_count, and seed 0's metrics equal to the learner run alone with the same keys."""
    from kdpp_jax.train import main

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_TOML)
    out = tmp_path / "run"
    rc = main([str(cfg), "--quiet", "--seeds", "2", "--out", str(out),
               "--set", f"algo.name={name}", "--set", "algo.policy_iterations=2"])
    assert rc == 0
    assert capsys.readouterr().out.startswith("tiny: success")
    summary = json.loads((out / "summary.json").read_text())
    learner, _, metrics = baseline_runs[name]
    assert summary["algo"] == name and summary["status"] == "completed"
    want_features = 9**2 * 3**2 if name == "dpp" else 64  # the grid; the dictionary capacity
    assert summary["feature_count"] == learner.feature_count == want_features
    assert summary["peak_memory_bytes"] > 0
    assert summary["peak_memory_kind"] in ("device", "host_rss")
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    seed0 = [r for r in rows if r["seed"] == 0]
    assert summary["dictionary_size"][0] == seed0[-1]["dictionary_size"]
    assert len(seed0) == len(metrics) == 2
    for row, m in zip(seed0, metrics, strict=True):
        np.testing.assert_allclose(row["test_return"], float(m["test_return"]), rtol=1e-9)
        np.testing.assert_allclose(row["target_rms"], float(m["target_rms"]), rtol=1e-9)


def test_kdpp_train_shows_a_few_faults_per_seed_and_keeps_them_all(tmp_path, capsys,
                                                                     restore_x64, monkeypatch):
    """A run whose every iteration faults (NaN rewards: DPP's targets and solve, two quantities
    each) prints FAULTS_SHOWN warnings for the seed and one line that the rest are not shown;
    summary.json holds every fault."""
    import kdpp_jax.train as train_module
    from kdpp_jax.train import FAULTS_SHOWN, main

    class NanArm(PlanarArm):
        def step(self, state, action):
            nxt = super().step(state, action)
            return nxt._replace(reward=jnp.full_like(nxt.reward, jnp.nan))

    monkeypatch.setattr(train_module, "build_env", lambda cfg: NanArm(2))
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_TOML)
    out = tmp_path / "run"
    assert main([str(cfg), "--quiet", "--seeds", "1", "--out", str(out), "--set",
                 "algo.name=dpp", "--set", "algo.num_block_sizes=1", "--set",
                 "kdpp.max_iterations=3"]) == 0
    err = capsys.readouterr().err
    assert FAULTS_SHOWN == 3 and err.count("non-finite") == FAULTS_SHOWN
    assert err.count("seed 0: further faults are not shown") == 1
    faults = json.loads((out / "summary.json").read_text())["numerical_faults"]
    assert len(faults) == 6 and {f["quantity"] for f in faults} == {"DPP targets", "solve"}


def test_kdpp_train_runs_kept_factor_seeds_one_after_another(tmp_path, capsys, restore_x64,
                                                             monkeypatch):
    """DPP with algo.incremental_factor: each seed a sub-run in seed-XX/ with its key of the
    batched run, so the merged metrics and summary are the batched run's (to rounding), one
    learner traced once for all; no checkpoint is left; --resume skips the completed sub-runs
    and rewrites the same results."""
    import kdpp_jax.train as train_module
    from kdpp_jax.train import main

    built = []
    build = train_module.build_learner
    monkeypatch.setattr(train_module, "build_learner", lambda c: built.append(build(c)) or built[-1])
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_TOML)
    args = [str(cfg), "--quiet", "--seeds", "2", "--set", "algo.name=dpp",
            "--set", "algo.num_block_sizes=1"]  # one leading block: less to compile
    runs = {}
    for inc in ("false", "true"):
        out = tmp_path / inc
        assert main(args + ["--out", str(out), "--set", f"algo.incremental_factor={inc}"]) == 0
        rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        runs[inc] = (sorted(rows, key=lambda r: (r["seed"], r["iteration"])),
                     json.loads((out / "summary.json").read_text()))
    assert len(built) == 2 and built[1].trace_count == 1  # both seeds ran one compiled step
    capsys.readouterr()
    (rows0, sum0), (rows1, sum1) = runs["false"], runs["true"]
    assert [(r["seed"], r["iteration"]) for r in rows1] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    for r0, r1 in zip(rows0, rows1, strict=True):
        assert (r0["seed"], r0["iteration"]) == (r1["seed"], r1["iteration"])
        for key in ("test_return", "target_rms", "final_reward"):
            np.testing.assert_allclose(r1[key], r0[key], rtol=1e-7)
    # every key of the batched run's summary (a per-seed key missing from PER_SEED_KEYS would
    # take seed 0's value here), the floats to rounding; the times are the runs' own
    assert set(sum1) == set(sum0) | {"seeds_run"}
    for key in set(sum0) - {"wall_s", "wall_s_per_iteration", "peak_memory_bytes",
                            "memory_by_piece"}:
        if key in ("final_reward", "test_return"):
            np.testing.assert_allclose(sum1[key], sum0[key], rtol=1e-7, err_msg=key)
        else:
            assert sum1[key] == sum0[key], key
    out = tmp_path / "true"
    assert sorted(p.name for p in out.iterdir()) == [
        "config.json", "metrics.jsonl", "seed-00", "seed-01", "summary.json"]
    assert not list(out.glob("seed-*/ckpt-*"))
    stamp = (out / "seed-00" / "metrics.jsonl").stat().st_mtime_ns
    (out / "metrics.jsonl").unlink()
    # a sub-run written before a config key existed (the key at its default) is still this run's
    sub_config = json.loads((out / "seed-00" / "config.json").read_text())
    assert sub_config["algo"].pop("max_dual_gb") == AlgoConfig().max_dual_gb
    (out / "seed-00" / "config.json").write_text(json.dumps(sub_config))
    assert main(args + ["--resume", str(out), "--set", "algo.incremental_factor=true"]) == 0
    assert (out / "seed-00" / "metrics.jsonl").stat().st_mtime_ns == stamp
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows == rows1
    config = (out / "config.json").read_text()
    assert main(args + ["--resume", str(out), "--set", "algo.incremental_factor=true",
                        "--set", "kdpp.gamma=0.9"]) == 2  # another value is a difference
    assert "kdpp.gamma differs" in capsys.readouterr().err
    assert (out / "config.json").read_text() == config  # refused before anything is written
    # a fresh run reruns every seed: an older run's completed sub-runs and checkpoints (here of
    # a seed this run does not have) do not pass for its own on a later --resume
    bogus = json.loads((out / "seed-01" / "summary.json").read_text())
    (out / "seed-01" / "summary.json").write_text(json.dumps(dict(bogus, final_reward=[1.0])))
    (out / "seed-05").mkdir()
    (out / "seed-05" / "ckpt-00004.npz").write_bytes(b"an older run's")
    assert main(args + ["--out", str(out), "--set", "algo.incremental_factor=true"]) == 0
    assert json.loads((out / "summary.json").read_text())["final_reward"] == sum1["final_reward"]
    assert sorted(p.name for p in out.glob("seed-*")) == ["seed-00", "seed-01"]
    # one seed runs in place, its checkpoint (with the factor) resumed into shapes only
    one = tmp_path / "one"
    one_args = [str(cfg), "--quiet", "--seeds", "1", "--set", "algo.name=dpp",
                "--set", "algo.incremental_factor=true", "--set", "kdpp.max_iterations=3"]
    assert main(one_args + ["--out", str(one), "--checkpoint-every", "1"]) == 0
    whole = json.loads((one / "summary.json").read_text())
    (one / "ckpt-00003.npz").unlink()  # as a run stopped after iteration 2 leaves it
    assert main(one_args + ["--resume", str(one)]) == 0
    resumed = json.loads((one / "summary.json").read_text())
    for key in ("final_reward", "test_return", "iterations_run", "dictionary_size"):
        assert resumed[key] == whole[key], key


def test_kdpp_train_reports_intractable_and_bad_names(tmp_path, capsys, restore_x64):
    from kdpp_jax.train import main

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_TOML)
    out = tmp_path / "run"
    rc = main([str(cfg), "--quiet", "--out", str(out), "--set", "algo.name=lspi",
               "--set", "algo.max_dual_gb=1e-9"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert rc == 0 and len(lines) == 1
    assert lines[0].startswith("tiny: intractable: lspi: 729 primal features")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "intractable" and summary["algo"] == "lspi"
    assert summary["feature_count"] == 729 and "max_dual_gb" in summary["reason"]
    assert not (out / "metrics.jsonl").exists()
    assert json.loads((out / "config.json").read_text())["algo"]["name"] == "lspi"

    assert main([str(cfg), "--out", str(out), "--set", "algo.name=lsp"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["kdpp-train: error: algo.name must be one of 'kdpp', 'klspi', 'dpp', 'lspi', "
                   "got 'lsp' (did you mean 'lspi'?)"]
    assert main([str(cfg), "--out", str(out), "--set", "algo.ridge=-1"]) == 2
    assert "algo.ridge must be > 0" in capsys.readouterr().err


def test_kdpp_train_streams_when_the_matrix_does_not_fit_the_device(tmp_path, capsys,
                                                                    restore_x64, monkeypatch):
    """LSPI with algo.state_gram = "auto" whose compiled iteration with the state-kernel matrix
    is above the device's memory streams instead (one note line) and runs; "matrix" asked for is
    reported intractable."""
    from kdpp_jax import train

    built = []
    build = train.build_learner
    monkeypatch.setattr(train, "build_learner", lambda c: built.append(build(c)) or built[-1])
    monkeypatch.setattr(train, "device_memory_bytes", lambda: 10**6)
    # XLA's figure of the program being checked: above the limit while the learner has the matrix
    monkeypatch.setattr(train, "compiled_bytes",
                        lambda step: 10**7 if built[-1].state_gram_matrix else 10**5)
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_TOML)
    out = tmp_path / "run"
    args = [str(cfg), "--quiet", "--checkpoint-every", "0", "--set", "algo.name=lspi",
            "--set", "algo.num_block_sizes=1"]  # one leading block: less to compile
    assert train.main(args + ["--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "note: with the state-kernel matrix the compiled iteration needs 0.0 GB" in text
    assert "streaming the kernel instead" in text
    learner = built[-1]
    assert not learner.state_gram_matrix and learner.trace_count == 2  # matrix, then streamed
    assert json.loads((out / "summary.json").read_text())["status"] == "completed"
    assert train.main(args + ["--out", str(tmp_path / "m"), "--set", "algo.state_gram=matrix"]) == 0
    summary = json.loads((tmp_path / "m" / "summary.json").read_text())
    assert summary["status"] == "intractable" and "compiled iteration needs" in summary["reason"]


def test_kdpp_train_reports_a_compiled_program_too_big_for_the_device(tmp_path, capsys,
                                                                       restore_x64, monkeypatch):
    """Within algo.max_dual_gb by the estimate, but above what the device has by XLA's memory
    analysis of the compiled iteration: reported as intractable before anything runs."""
    from kdpp_jax import train

    limits = []

    def small_device():
        limits.append(1)
        return 10**5  # 100 kB: less than the tiny DPP's N x N dual system

    monkeypatch.setattr(train, "device_memory_bytes", small_device)
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_TOML)
    out = tmp_path / "run"
    one_block = ["--set", "algo.num_block_sizes=1"]  # less to compile
    assert train.main([str(cfg), "--quiet", "--out", str(out), "--set", "algo.name=dpp",
                       *one_block]) == 0
    line = capsys.readouterr().out.strip()
    assert limits and "the compiled iteration needs" in line and "more than the 0.0 GB" in line
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "intractable" and summary["dual_bytes"] > 10**5
    assert not (out / "metrics.jsonl").exists() and not list(out.glob("ckpt-*"))
    # KDPP is not checked (its memory is O(chunk x C + C^2))
    assert train.main([str(cfg), "--quiet", "--out", str(tmp_path / "k"), *one_block]) == 0
    assert len(limits) == 1
