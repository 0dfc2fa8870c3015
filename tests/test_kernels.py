import jax
import jax.numpy as jnp
import numpy as np
from conftest import np_product_gram, np_rbf

import pytest

from kdpp_jax.kernels import (
    HIGHEST,
    MATMUL_PRECISIONS,
    KernelParams,
    matmul_precision,
    precision_runs_here,
    product_gram,
    product_kernel,
    rbf_gram,
    squared_distances,
)


def test_rbf_gram_matches_float64_reference(x64, rng, maybe_jit):
    x, y = rng.normal(size=(7, 3)), rng.normal(size=(5, 3))
    got = maybe_jit(rbf_gram)(jnp.asarray(x), jnp.asarray(y), 1.3)
    assert got.dtype == jnp.float64
    np.testing.assert_allclose(got, np_rbf(x, y, 1.3), rtol=1e-12, atol=1e-14)


def test_rbf_gram_float32_accuracy(rng):
    x, y = rng.normal(size=(50, 4)), rng.normal(size=(40, 4))
    got = rbf_gram(jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32), 1.5)
    np.testing.assert_allclose(got, np_rbf(x, y, 1.5), atol=2e-6)


def test_squared_distances_nonnegative_and_zero_on_diagonal(rng):
    x = jnp.asarray(rng.normal(size=(30, 6)) * 100, jnp.float32)
    d = squared_distances(x, x)
    assert float(d.min()) >= 0.0
    np.testing.assert_allclose(np.diag(d), 0.0, atol=5e-2)  # cancellation at |x|^2 ~ 1e5


def test_product_gram_is_kernel_on_concatenated_points(x64, rng, maybe_jit):
    s, a = rng.normal(size=(6, 4)), rng.normal(size=(6, 2))
    s2, a2 = rng.normal(size=(3, 4)), rng.normal(size=(3, 2))
    params = KernelParams(0.9, 2.0)
    got = maybe_jit(product_gram)(s, a, s2, a2, params)
    np.testing.assert_allclose(got, np_product_gram(s, a, s2, a2, 0.9, 2.0), rtol=1e-12)
    pair = jax.vmap(jax.vmap(product_kernel, (None, None, 0, 0, None)), (0, 0, None, None, None))
    np.testing.assert_allclose(got, pair(s, a, s2, a2, params), rtol=1e-12)


def test_shape_check():
    with pytest.raises(ValueError, match="expected"):
        squared_distances(jnp.zeros((3, 2)), jnp.zeros((3, 4)))


def test_matmul_precision_names():
    assert matmul_precision("highest") is HIGHEST
    assert matmul_precision("default", jnp.float64) is jax.lax.Precision.DEFAULT
    preset = jax.lax.DotAlgorithmPreset.BF16_BF16_F32_X6
    assert matmul_precision("bf16x6", jnp.float32, backend="gpu") is preset
    with pytest.raises(ValueError, match="unknown matmul precision 'fast'; one of 'highest'"):
        matmul_precision("fast")
    with pytest.raises(ValueError, match="'tf32x3' is a float32 algorithm; float64 matmuls"):
        matmul_precision("tf32x3", jnp.float64, backend="gpu")


@pytest.mark.parametrize("name", ["bf16x6", "bf16x3", "tf32x3"])
def test_float32_algorithms_resolve_to_highest_off_gpu(name):
    with pytest.warns(RuntimeWarning, match=f"{name!r} is a GPU tensor-core algorithm; on the cpu"):
        assert matmul_precision(name, jnp.float32, backend="cpu") is HIGHEST


def test_precision_probe_reports_what_does_not_compile():
    assert precision_runs_here(HIGHEST) is None
    if jax.default_backend() != "cpu":
        pytest.skip("the failing case is the CPU's")
    # XLA's CPU backend has no TF32 dot; the probe returns its reason instead of raising
    assert "not supported" in precision_runs_here(MATMUL_PRECISIONS["tf32x3"])
