"""Shared fixtures: float64 references and a with/without-jit parameter."""

import jax
import numpy as np
import pytest


#: a tiny 2-DOF arm config, for command-line and config tests
TINY_TOML = """
[env]
name = "arm"
num_joints = 2

[kdpp]
num_trajectories = 3
steps_per_trajectory = 8
test_steps = 8
max_iterations = 2
dictionary_capacity = 64
chunk_size = 32
"""


def enable_x64():
    """float64 context manager across jax versions (``jax.enable_x64`` in newer releases)."""
    ctx = getattr(jax, "enable_x64", None)
    if ctx is None:
        from jax.experimental import enable_x64 as ctx
    return ctx()


@pytest.fixture(params=[False, True], ids=["nojit", "jit"])
def maybe_jit(request):
    """Runs the function under test both as plain Python and under jax.jit."""
    return (lambda f, **kw: jax.jit(f, **kw)) if request.param else (lambda f, **kw: f)


@pytest.fixture
def x64():
    """Enables float64 for the duration of a test (numerical references)."""
    with enable_x64():
        yield


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def np_rbf(x, y, ls):
    d = ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)
    return np.exp(-0.5 * d / ls**2)


def np_product_gram(s, a, s2, a2, ls_s, ls_a):
    return np_rbf(s, s2, ls_s) * np_rbf(a, a2, ls_a)
