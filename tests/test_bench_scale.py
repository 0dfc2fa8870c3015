"""The scale benchmark's synthetic learner state (scripts/bench.py ``scale_inputs``) at tiny sizes.

The benchmark times the kept ``P P^T`` update at N = 1e6, M = 2e4 on a state it builds without
running the iterations; these tests check that state is what the learner would hold: the
dictionary factors are the Cholesky factors of the kernel Gram (the older one a leading block of
the newer), and the update from the older state gives ``P P^T`` recomputed from scratch.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import bench  # noqa: E402

from conftest import enable_x64, np_product_gram  # noqa: E402


@pytest.fixture(scope="module")
def x():
    with enable_x64():
        yield bench.scale_inputs(n=600, m=100, b=100, new_points=16, ds=3, da=2, num_actions=5,
                                 chunk=128, dtype=jnp.float64)


def test_factors_are_the_kernel_gram_cholesky(x):
    d1, d0 = x["d1"], x["state"].dictionary
    m, m0 = int(d1.count), int(d0.count)
    assert (m, m0) == (100, 84)
    s, a = np.asarray(d1.states[:m]), np.asarray(d1.actions[:m])
    p = x["params"]
    k = np_product_gram(s, a, s, a, p.state_length_scale, p.action_length_scale)
    l1 = np.asarray(d1.chol)
    np.testing.assert_allclose(l1[:m, :m] @ l1[:m, :m].T, k + 1e-6 * np.eye(m), atol=1e-10)
    np.testing.assert_array_equal(l1[m:, m:], np.eye(l1.shape[0] - m))
    l0 = np.asarray(d0.chol)
    np.testing.assert_array_equal(l0[:m0, :m0], l1[:m0, :m0])
    np.testing.assert_array_equal(l0[m0:, m0:], np.eye(l0.shape[0] - m0))
    assert int(x["state"].samples.count) == 500 and int(x["store"].count) == 600


def test_kept_gram_update_equals_recomputation(x):
    with enable_x64():
        learner, state, d1, store, new = x["learner"], x["state"], x["d1"], x["store"], x["new"]
        old = jax.jit(learner.full_gram)(state)  # older samples, older points
        upd = jax.jit(lambda g: learner.update_gram(g, state.dictionary, d1, store, new, True,
                                                    x["params"]))(old)
        full = jax.jit(learner.full_gram)(state._replace(dictionary=d1, samples=store))
        assert float(jnp.linalg.norm(full)) > 1.0
        np.testing.assert_allclose(np.asarray(upd), np.asarray(full), rtol=1e-9, atol=1e-9)
