"""Property tests over random shapes and values for the core operators (hypothesis)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from conftest import enable_x64, jit_grow  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from kdpp_jax.dictionary import (  # noqa: E402
    ald_novelty,
    dictionary_kernel,
    empty_dictionary,
)
from kdpp_jax.dpp import boltzmann_softmax  # noqa: E402
from kdpp_jax.kernels import KernelParams  # noqa: E402
from kdpp_jax.preferences import action_preferences  # noqa: E402
from kdpp_jax.regression import normal_equations, solve_dual_weights  # noqa: E402

SETTINGS = settings(max_examples=15, deadline=None)
# a few sizes only, so the jitted functions compile once per size and examples stay cheap
SIZES = st.sampled_from([4, 16, 40])
_novelty = jax.jit(ald_novelty)
_preferences = jax.jit(action_preferences)
_softmax = jax.jit(boltzmann_softmax)  # a few shapes (the edge cases 1 row, 1 action among them)


@jax.jit
def _solve(d, s, a, y, params, sigma):
    """The regression of the solve test, jitted (one compilation per sample count)."""
    eqs = normal_equations(d.chol, dictionary_kernel(d, s, a, params), y)
    alpha, info = solve_dual_weights(d.chol, eqs, sigma)
    return eqs, alpha, info


@SETTINGS
@given(rows=st.sampled_from([1, 3, 6]), actions=st.sampled_from([1, 2, 30]),
       scale=st.floats(1e-3, 1e6), eta=st.floats(0.0, 1e3), seed=st.integers(0, 2**31 - 1))
def test_softmax_operator_between_min_and_max(rows, actions, scale, eta, seed):
    psi = np.random.default_rng(seed).normal(size=(rows, actions)) * scale
    with enable_x64():
        out = np.asarray(_softmax(jnp.asarray(psi), eta))
    tol = 1e-9 * scale
    assert np.all(np.isfinite(out))
    assert np.all(out >= psi.min(1) - tol) and np.all(out <= psi.max(1) + tol)


def random_dictionary(seed, n, ds, ls, capacity):
    rng = np.random.default_rng(seed)
    s = rng.uniform(-2, 2, size=(n, ds))
    a = rng.integers(-1, 2, size=(n, 1)).astype(float)
    params = KernelParams(ls, 2.0)
    d, _ = jit_grow(empty_dictionary(capacity, ds, 1, jnp.float64), s, a, np.ones(n, bool),
                    params, 1e-4, 1e-9)
    return d, params, rng


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), n=SIZES, ds=st.sampled_from([1, 3]),
       ls=st.floats(0.2, 5.0))
def test_ald_novelty_in_unit_interval(seed, n, ds, ls):
    with enable_x64():
        d, params, rng = random_dictionary(seed, n, ds, ls, 48)
        q = rng.uniform(-3, 3, size=(10, ds))
        qa = rng.integers(-1, 2, size=(10, 1)).astype(float)
        nov = np.asarray(_novelty(d, q, qa, params))
        # the dictionary's own points have (almost) no novelty left (every slot is evaluated, so
        # the shape is the same in every example; the padded ones are dropped after)
        own = np.asarray(_novelty(d, d.states, d.actions, params))[: int(d.count)]
    assert np.all(nov >= -1e-9) and np.all(nov <= 1.0 + 1e-12)
    assert np.all(own <= 1e-6)


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), n=SIZES, sigma=st.floats(1e-3, 1.0))
def test_solve_residual_small(seed, n, sigma):
    with enable_x64():
        d, params, rng = random_dictionary(seed, n, 3, 1.0, 48)  # 3-D: the growth compiled above
        s = rng.uniform(-2, 2, size=(n, 3))
        a = rng.integers(-1, 2, size=(n, 1)).astype(float)
        y = jnp.asarray(rng.normal(size=n))
        eqs, alpha, info = _solve(d, s, a, y, params, sigma)
        beta = d.chol.T @ alpha
        system = eqs.gram + sigma**2 * jnp.eye(48)
        res = np.linalg.norm(np.asarray(system @ beta - eqs.rhs))
        assert bool(info.ok)
        assert res <= 1e-8 * max(1.0, float(np.linalg.norm(np.asarray(eqs.rhs))))


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), n=SIZES, extra=st.sampled_from([1, 50]))
def test_padding_never_changes_preferences(seed, n, extra):
    with enable_x64():
        d, params, rng = random_dictionary(seed, n, 3, 1.0, 48)
        m = int(d.count)
        big = empty_dictionary(48 + extra, 3, 1, jnp.float64)._replace(count=d.count)
        big = big._replace(states=big.states.at[:m].set(d.states[:m]).at[m:].set(rng.normal()),
                           actions=big.actions.at[:m].set(d.actions[:m]))
        alpha = jnp.asarray(rng.normal(size=48))
        alpha_big = jnp.concatenate([alpha[:m], jnp.asarray(rng.normal(size=48 + extra - m))])
        codes = jnp.asarray([[-1.0], [0.0], [1.0]])
        q = jnp.asarray(rng.uniform(-2, 2, size=(5, 3)))
        a = _preferences(q, d, alpha, codes, params)
        b = _preferences(q, big, alpha_big, codes, params)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)
