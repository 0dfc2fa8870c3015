import jax.numpy as jnp
import numpy as np
import pytest

from kdpp_jax.dpp import boltzmann_entropy, boltzmann_softmax, dpp_target


def np_softmax_op(psi, eta):
    z = eta * psi
    w = np.exp(z - z.max(-1, keepdims=True))
    w /= w.sum(-1, keepdims=True)
    return (w * psi).sum(-1)


def test_matches_float64_reference(x64, rng, maybe_jit):
    psi = rng.normal(size=(5, 9)) * 10
    for eta in (0.0, 1e-3, 0.3, 5.0):
        np.testing.assert_allclose(maybe_jit(boltzmann_softmax)(psi, eta), np_softmax_op(psi, eta),
                                   rtol=1e-12)


def test_limits_mean_and_max(x64, rng):
    psi = rng.normal(size=(4, 7))
    np.testing.assert_allclose(boltzmann_softmax(psi, 0.0), psi.mean(-1), rtol=1e-12)
    np.testing.assert_allclose(boltzmann_softmax(psi, 1e-9), psi.mean(-1), rtol=1e-6)
    np.testing.assert_allclose(boltzmann_softmax(psi, 1e6), psi.max(-1), rtol=1e-9)


@pytest.mark.parametrize("scale", [1e3, 1e6, 1e30])
def test_stable_for_large_eta_psi(scale, rng):
    psi = jnp.asarray(rng.normal(size=(3, 625)) * scale, jnp.float32)
    out = boltzmann_softmax(psi, 1e4)
    assert bool(jnp.all(jnp.isfinite(out)))
    np.testing.assert_allclose(out, psi.max(-1), rtol=1e-6)


def test_between_min_and_max(rng):
    psi = jnp.asarray(rng.normal(size=(200, 11)) * 50, jnp.float32)
    for eta in (0.0, 1e-4, 0.1, 10.0):
        out = boltzmann_softmax(psi, eta)
        assert bool(jnp.all(out <= psi.max(-1) + 1e-4)) and bool(jnp.all(out >= psi.min(-1) - 1e-4))


def test_dpp_target_matches_eq9(x64, rng, maybe_jit):
    n, a = 6, 5
    psi_s, psi_next = rng.normal(size=(n, a)), rng.normal(size=(n, a))
    act = rng.integers(0, a, size=n)
    r = rng.normal(size=n)
    gamma, eta = 0.95, 0.7
    want = psi_s[np.arange(n), act] + r + gamma * np_softmax_op(psi_next, eta) - np_softmax_op(psi_s, eta)
    got = maybe_jit(dpp_target)(psi_s[np.arange(n), act], psi_s, psi_next, r, gamma, eta)
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_boltzmann_entropy_matches_reference_and_limits(x64, rng):
    psi = rng.normal(size=(7, 21)) * 300.0
    for eta in (1e-4, 1e-2, 1.0):
        z = eta * psi
        p = np.exp(z - z.max(1, keepdims=True))
        p /= p.sum(1, keepdims=True)
        ref = -(p * np.log(np.maximum(p, 1e-300))).sum(1) / np.log(21)
        np.testing.assert_allclose(boltzmann_entropy(jnp.asarray(psi), eta), ref, rtol=1e-10,
                                   atol=1e-12)
    np.testing.assert_allclose(boltzmann_entropy(jnp.asarray(psi), 0.0), 1.0, rtol=1e-12)
    # a sharp soft-max (eta * gaps in the hundreds) is greedy: entropy 0, finite
    sharp = boltzmann_entropy(jnp.asarray(psi), 10.0)
    assert np.all(np.isfinite(sharp)) and np.all(np.asarray(sharp) < 1e-6)
