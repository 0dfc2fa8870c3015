import jax.numpy as jnp
import numpy as np
from conftest import enable_x64, jit_grow, np_product_gram

from kdpp_jax.dictionary import empty_dictionary
from kdpp_jax.kernels import KernelParams
from kdpp_jax.regression import (
    add_normal_equations,
    cholesky_with_jitter,
    factor_system,
    normal_equations,
    solve_dual_weights,
    subset_of_regressors_solve,
)

PARAMS = KernelParams(1.0, 2.0)


def problem(rng, capacity, n=80, pad_rows=0):
    s = rng.uniform(-1, 1, size=(n, 2))
    a = rng.integers(-1, 2, size=(n, 1)).astype(float)
    d, _ = jit_grow(empty_dictionary(capacity, 2, 1, jnp.float64), s, a,
                    jnp.ones(n, bool), PARAMS, 1e-3, 1e-9)
    knm = np.asarray(np_product_gram(s, a, np.asarray(d.states), np.asarray(d.actions), 1.0, 2.0))
    knm[:, int(d.count):] = 0.0
    y = np.sin(3 * s[:, 0]) + 0.5 * a[:, 0] + 0.01 * rng.normal(size=n)
    if pad_rows:
        knm = np.vstack([knm, np.zeros((pad_rows, capacity))])
        y = np.concatenate([y, np.zeros(pad_rows)])
    return d, knm, y


def test_sor_solve_matches_float64_formula(x64, rng, maybe_jit):
    sigma = 0.1
    d, knm, y = problem(rng, 64)
    m = int(d.count)
    k = knm[:, :m]
    ds, da = np.asarray(d.states[:m]), np.asarray(d.actions[:m])
    kmm = np_product_gram(ds, da, ds, da, 1.0, 2.0) + 1e-9 * np.eye(m)
    want = np.linalg.solve(k.T @ k + sigma**2 * kmm, k.T @ y)
    alpha, info = maybe_jit(subset_of_regressors_solve)(d.chol, knm, y, sigma)
    assert bool(info.ok)
    np.testing.assert_allclose(alpha[:m] , want, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(alpha[m:], 0.0)
    # the fitted values are what matters for the learner: residual small
    assert np.linalg.norm(knm @ np.asarray(alpha) - y) < 0.05 * np.linalg.norm(y)


def test_padding_rows_and_capacity_do_not_change_result(x64):
    d1, knm1, y1 = problem(np.random.default_rng(1), 64)
    a1, _ = subset_of_regressors_solve(d1.chol, knm1, y1, 0.1)
    d2, knm2, y2 = problem(np.random.default_rng(1), 128, pad_rows=17)
    a2, _ = subset_of_regressors_solve(d2.chol, knm2, y2, 0.1)
    m = int(d2.count)
    np.testing.assert_allclose(a1[:m], a2[:m], rtol=1e-9)
    np.testing.assert_allclose(a2[m:], 0.0)


def test_chunked_accumulation_equals_one_shot(x64, rng):
    d, knm, y = problem(rng, 64)
    eqs = add_normal_equations(normal_equations(d.chol, knm[:30], y[:30]),
                               normal_equations(d.chol, knm[30:], y[30:]))
    a_chunked, _ = solve_dual_weights(d.chol, eqs, 0.1)
    a_one, _ = subset_of_regressors_solve(d.chol, knm, y, 0.1)
    np.testing.assert_allclose(a_chunked, a_one, rtol=1e-10, atol=1e-12)


def test_float32_solve_predictions_close_to_float64(rng):
    with enable_x64():
        d, knm, y = problem(rng, 64, n=400)
        a64, _ = subset_of_regressors_solve(d.chol, knm, y, 0.01)
        pred64 = knm @ np.asarray(a64)
    d32 = d._replace(chol=jnp.asarray(d.chol, jnp.float32))
    a32, info = subset_of_regressors_solve(d32.chol, jnp.asarray(knm, jnp.float32),
                                           jnp.asarray(y, jnp.float32), 0.01)
    pred32 = knm @ np.asarray(a32, np.float64)
    assert bool(info.ok)
    assert np.linalg.norm(pred32 - pred64) / np.linalg.norm(pred64) < 1e-3


def test_cholesky_jitter_escalates_on_failure():
    # rank-one minus a small identity (indefinite): plain Cholesky fails; jitter makes it succeed
    v = jnp.arange(1.0, 6.0)
    chol, info = cholesky_with_jitter(jnp.outer(v, v) - 1e-3 * jnp.eye(5))
    assert bool(info.ok) and float(info.jitter) > 0
    assert bool(jnp.all(jnp.isfinite(chol)))
    chol, info = cholesky_with_jitter(jnp.eye(3) * 2.0)
    assert bool(info.ok) and float(info.jitter) == 0.0
    # no tries: the first factorisation only, a failure reported as such
    _, info = cholesky_with_jitter(jnp.outer(v, v) - 1e-3 * jnp.eye(5), max_tries=0)
    assert not bool(info.ok) and float(info.jitter) == 0.0
    chol, info = cholesky_with_jitter(jnp.eye(3) * 2.0, max_tries=0)
    assert bool(info.ok)
    np.testing.assert_allclose(chol, np.sqrt(2.0) * np.eye(3))
    # the tries that rebuild the matrix give the tries that keep it
    m = jnp.outer(v, v) - 1e-3 * jnp.eye(5)
    kept, kept_info = cholesky_with_jitter(m)
    rebuilt, info = cholesky_with_jitter(m, rebuild=lambda: jnp.outer(v, v) - 1e-3 * jnp.eye(5))
    assert float(info.jitter) == float(kept_info.jitter) > 0
    np.testing.assert_array_equal(rebuilt, kept)


def test_factor_of_a_leading_block_takes_the_whole_systems_jitter(x64):
    """A gram that needs jitter, padded with zeros to a capacity of 12: the factor of its
    leading 5 x 5 block with ``slots = 12`` is the whole factor's leading block, jitter included;
    with the block's own mean diagonal the jitter differs."""
    v = jnp.arange(1.0, 6.0)
    gram = jnp.outer(v, v) - 1e-3 * jnp.eye(5)
    full = jnp.zeros((12, 12)).at[:5, :5].set(gram)
    sigma = 1e-4
    chol_full, info_full = factor_system(full, sigma)
    chol_block, info_block = factor_system(gram, sigma, slots=12)
    assert bool(info_full.ok) and float(info_full.jitter) > 0
    np.testing.assert_allclose(float(info_block.jitter), float(info_full.jitter), rtol=1e-13)
    np.testing.assert_allclose(chol_block, chol_full[:5, :5], rtol=1e-12, atol=1e-15)
    _, info_own = factor_system(gram, sigma)
    assert abs(float(info_own.jitter) / float(info_full.jitter) - 1) > 0.1


def test_fit_residual_from_normal_equations(x64, rng):
    from kdpp_jax.regression import relative_fit_residual

    d, knm, y = problem(rng, 64)
    eqs = normal_equations(d.chol, knm, y)
    alpha, _ = solve_dual_weights(d.chol, eqs, 0.1)
    want = np.linalg.norm(knm @ np.asarray(alpha) - y) / np.linalg.norm(y)
    np.testing.assert_allclose(relative_fit_residual(d.chol, eqs, alpha, y @ y), want, rtol=1e-6)

