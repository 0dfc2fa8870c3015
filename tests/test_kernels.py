import jax
import jax.numpy as jnp
import numpy as np
from conftest import np_product_gram, np_rbf

from kdpp_jax.kernels import KernelParams, product_gram, product_kernel, rbf_gram, squared_distances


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
    import pytest

    with pytest.raises(ValueError, match="expected"):
        squared_distances(jnp.zeros((3, 2)), jnp.zeros((3, 4)))
