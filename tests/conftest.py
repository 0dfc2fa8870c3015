"""Shared fixtures: float64 references and a with/without-jit parameter; one compilation cache
for the whole session; the CPU backend's cheaper code generation."""

import os
import shutil
import tempfile

# Most of the suite's time on a 2-core machine is XLA compiling small programs that then run for
# milliseconds. LLVM's optimisation level for the CPU backend is the cheap lever: level 0 cuts a
# module's time by about 30% (tests/test_learner.py: 83 s -> 58 s, AMD EPYC 2 cores). XLA's own
# HLO passes (fusion, layout, algebraic simplification) still run and float semantics are the
# same (no fast-math at any level), so every tolerance holds unchanged. It must be in the
# environment before jax starts its backend; the kdpp-train subprocesses inherit it. A user's own
# setting of the flag is kept.
_FAST_COMPILE = "--xla_backend_optimization_level=0"
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FAST_COMPILE).strip()

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from kdpp_jax.dictionary import grow_dictionary

# Many tests compile the same programs: the learner's iteration for the same tiny config in several
# modules, and the kdpp-train subprocesses of the checkpoint, script and reproduce tests (a resumed
# run compiles exactly what the run it resumes compiled). JAX's persistent compilation cache, in a
# directory made for this session and inherited through the environment by the pytest-xdist workers
# (started after this hook runs in the controller) and the subprocesses they start, lets
# each such program compile once: about a fifth of the suite's time on a 2-core machine. It changes
# what is compiled not at all (the cache key is the program), only how often. A user's own
# JAX_COMPILATION_CACHE_DIR is kept and not removed.
_SESSION_CACHE = None


def pytest_configure(config):
    global _SESSION_CACHE
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        _SESSION_CACHE = tempfile.mkdtemp(prefix="kdpp-jax-test-cache-")
        os.environ["JAX_COMPILATION_CACHE_DIR"] = _SESSION_CACHE
    # programs that compile in under 0.2 s are not worth a file
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


def pytest_unconfigure(config):
    if _SESSION_CACHE is not None:
        shutil.rmtree(_SESSION_CACHE, ignore_errors=True)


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


#: grow_dictionary jitted, as the learner runs it (its eager dispatch is slow): the tests' set-up
jit_grow = jax.jit(grow_dictionary)


@pytest.fixture(params=[False, True], ids=["nojit", "jit"])
def maybe_jit(request):
    """Runs the function under test both as plain Python and under jax.jit."""
    return (lambda f, **kw: jax.jit(f, **kw)) if request.param else (lambda f, **kw: f)


@pytest.fixture
def restore_x64():
    """kdpp-train (and its build_learner) turns float64 on for the whole process; put the flag
    back afterwards."""
    before = jax.config.read("jax_enable_x64")
    yield
    jax.config.update("jax_enable_x64", before)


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
