"""``P P^T`` kept across iterations (kdpp_jax.gram) equals the recomputation from scratch."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import jit_grow, np_product_gram

from kdpp_jax.dictionary import empty_dictionary
from kdpp_jax.gram import GRAM_BLOCK, extend_gram, stored_gram
from kdpp_jax.kernels import KernelParams
from kdpp_jax.linalg import lower_inverse
from kdpp_jax.rollout import Transitions
from kdpp_jax.samples import append_samples, empty_store

# jitted, as the learner runs them (eager dispatch is slow)
_stored_gram = jax.jit(stored_gram, static_argnames="chunk_size")
_extend_gram = jax.jit(extend_gram, static_argnames=("chunk_size", "block"))

PARAMS = KernelParams(0.8, 2.0)
CODES = np.array([[-1.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


def batch(rng, n):
    s = rng.uniform(-1, 1, size=(n, 3))
    act = rng.integers(0, len(CODES), size=n).astype(np.int32)
    return Transitions(jnp.asarray(s), jnp.asarray(act), jnp.asarray(rng.normal(size=n)),
                       jnp.asarray(s + 0.1 * rng.normal(size=s.shape)))


def np_whitened_gram(d, store):
    """Float64 reference: P = L^-1 K_MN with L = chol(K_MM + jitter I) from scratch."""
    m, n = int(d.count), int(store.count)
    ds, da = np.asarray(d.states[:m]), np.asarray(d.actions[:m])
    s, a = np.asarray(store.obs[:n]), CODES[np.asarray(store.action[:n])]
    kmm = np_product_gram(ds, da, ds, da, *PARAMS) + 1e-8 * np.eye(m)
    p = np.linalg.solve(np.linalg.cholesky(kmm), np_product_gram(ds, da, s, a, *PARAMS))
    return p @ p.T


@pytest.mark.parametrize("inverse", [False, True])
@pytest.mark.parametrize("capacity, block", [(120, 8), (64, 16)])
def test_extended_gram_matches_recomputation(x64, rng, capacity, block, inverse):
    """Three rounds of (new samples, new points), with several blocks of new points per round
    and, at capacity 64, a dictionary that fills up part-way through a round; with ``inverse``
    every solve is a product with the grown factor's inverse (``run.gram_inverse``)."""
    d = empty_dictionary(capacity, 3, 2, jnp.float64)
    store = empty_store(256, 3, jnp.float64)
    gram = jnp.zeros((capacity, capacity))
    codes = jnp.asarray(CODES)
    for _ in range(3):
        tr = batch(rng, 60)
        # the new samples against the old dictionary, then the new points against every sample
        new_only, _ = append_samples(empty_store(64, 3, jnp.float64), tr)
        gram = gram + _stored_gram(d, new_only, codes, PARAMS, chunk_size=32)
        store, _ = append_samples(store, tr)
        d1, info = jit_grow(d, tr.obs, codes[tr.action], jnp.ones(60, bool), PARAMS, 1e-2,
                            1e-8)
        assert int(info.added) > block or int(d1.count) == capacity  # several blocks
        inv = lower_inverse(d1.chol) if inverse else None
        gram = _extend_gram(gram, d1, d.count, store, codes, PARAMS, chunk_size=32, block=block,
                            inv=inv)
        d = d1
        full = _stored_gram(d, store, codes, PARAMS, chunk_size=32)
        np.testing.assert_allclose(gram, full, rtol=0, atol=1e-10 * float(jnp.abs(full).max()))
        m = int(d.count)
        np.testing.assert_allclose(gram[:m, :m], np_whitened_gram(d, store), rtol=0,
                                   atol=1e-8 * float(jnp.abs(full).max()))
        assert m == capacity or float(jnp.abs(gram[m:]).max()) == 0.0  # padding rows stay zero
    assert int(d.count) == capacity or capacity == 120


@functools.lru_cache(maxsize=None)
def _learner_after_iterations(gram_block, iterations=4, gram_inverse=False):
    """The learner and its state after ``iterations`` (kept: several tests read the same runs,
    and the states are immutable arrays). The key is the arguments alone: a run under a
    monkeypatch (the gram_inverse one, MIN_BLOCKED_CAPACITY) must have one caller."""
    from envs.arm import PlanarArm
    from kdpp_jax.learner import LearnerConfig, make_learner

    cfg = LearnerConfig(num_trajectories=4, steps_per_trajectory=12, test_steps=12,
                        max_iterations=iterations, dictionary_capacity=160, chunk_size=32,
                        state_length_scale=1.0)
    learner = make_learner(PlanarArm(3), cfg, dtype=jnp.float64, gram_block=gram_block,
                           gram_inverse=gram_inverse)
    assert learner.incremental_gram
    step = jax.jit(learner.iteration)
    state, added = learner.init(), []
    for t in range(iterations):
        state, m = step(state, jax.random.PRNGKey(t))
        assert bool(m["solve_ok"]) and not bool(m["state_kept"])
        added.append(int(m["dictionary_added"]))
    return learner, state, added


@pytest.mark.parametrize("gram_block", [8, GRAM_BLOCK, 512])
def test_learner_keeps_the_recomputed_gram(x64, gram_block):
    """After a few iterations the learner's kept P P^T is the recomputation, whatever the number
    of new points per step of its update (``run.gram_block``: 8 makes several steps per
    iteration; 512 acts as the dictionary's capacity of 160, one step)."""
    learner, state, added = _learner_after_iterations(gram_block)
    assert learner.gram_block == min(gram_block, 160)
    full = learner.full_gram(state)
    assert int(state.dictionary.count) > 20
    assert max(added) > 8  # 8: several update steps in some iteration
    np.testing.assert_allclose(state.gram, full, rtol=0, atol=1e-10 * float(jnp.abs(full).max()))


def test_gram_block_changes_rounding_only(x64):
    """The same iterations with 8 and 512 new points per update step: the same dictionary, the
    same kept G and the same preferences at the stored states up to rounding (alpha itself, the
    dual weights of an ill-conditioned system, amplifies G's rounding: 4e-4 relative here)."""
    learner, a, _ = _learner_after_iterations(8)
    _, b, _ = _learner_after_iterations(512)
    assert_same_up_to_rounding(learner, a, b)


def assert_same_up_to_rounding(learner, a, b):
    """States ``a`` and ``b`` of the same iterations: the same dictionary, kept G within 1e-11
    and preferences at ``a``'s stored states within 1e-6 of their largest."""
    assert int(a.dictionary.count) == int(b.dictionary.count)
    np.testing.assert_allclose(a.gram, b.gram, rtol=0, atol=1e-11 * float(jnp.abs(a.gram).max()))
    states = a.samples.obs[:int(a.samples.count)]
    psi_a, psi_b = (learner.preferences_fn(s.dictionary, s.alpha, s.hyper.kernel)(states)
                    for s in (a, b))
    np.testing.assert_allclose(psi_a, psi_b, rtol=0, atol=1e-6 * float(jnp.abs(psi_a).max()))


# the default block width under -m slow only (the 8-row steps take the same paths, more of them)
@pytest.mark.parametrize("gram_block", [8, pytest.param(GRAM_BLOCK, marks=pytest.mark.slow)])
def test_gram_inverse_changes_rounding_only(x64, gram_block, monkeypatch):
    """``run.gram_inverse``: the update's solves as products with the grown factor's inverse give
    the recomputed P P^T, and the same dictionary, G and preferences as the solves (several
    update steps per iteration at 8 new points a step). The learner with the inverse runs its
    regression on leading blocks of 32, 64, ... slots (the capacity of 160 is below the size from
    which they are used), so its kept inverse is sliced and padded back as the dictionary grows."""
    from kdpp_jax import blocks

    learner, a, _ = _learner_after_iterations(gram_block)
    monkeypatch.setattr(blocks, "MIN_BLOCKED_CAPACITY", 64)
    inverse, b, _ = _learner_after_iterations(gram_block, gram_inverse=True)
    assert inverse.gram_inverse and not learner.gram_inverse
    full = inverse.full_gram(b)
    np.testing.assert_allclose(b.gram, full, rtol=0, atol=1e-10 * float(jnp.abs(full).max()))
    assert_same_up_to_rounding(learner, a, b)
    # the kept inverse, extended each iteration (across a change of the leading block the
    # regression runs on), is that of the factor from scratch; without the option there is none
    assert a.inv is None and b.inv.shape == (160, 160)
    assert int(b.dictionary.count) > inverse.block_sizes[0]
    ref = np.linalg.inv(np.asarray(b.dictionary.chol))
    np.testing.assert_allclose(b.inv, ref, rtol=0, atol=1e-10 * float(np.abs(ref).max()))
    np.testing.assert_array_equal(b.inv[int(b.dictionary.count):],
                                  np.eye(160)[int(b.dictionary.count):])


def test_gram_inverse_is_float64_only():
    from envs.arm import PlanarArm
    from kdpp_jax.learner import LearnerConfig, make_learner

    cfg = LearnerConfig(num_trajectories=2, steps_per_trajectory=4, test_steps=4,
                        max_iterations=2, dictionary_capacity=16, chunk_size=8)
    with pytest.raises(ValueError, match="gram_inverse applies to float64 learners only"):
        make_learner(PlanarArm(3), cfg, dtype=jnp.float32, gram_inverse=True)


@pytest.mark.parametrize("gram_inverse", [False, True])
def test_update_reuses_the_growth_projection(x64, gram_inverse):
    """The growth's ``P0`` of the new samples (``GrowthInfo.projection``) is their rows of P over
    the old dictionary: the kept P P^T updated from it is the one computed from the samples'
    kernel again (by the solve or, with ``gram_inverse``, the inverse), and, where the samples
    were not stored, adds nothing either way; a projection of another shape is refused."""
    from kdpp_jax.dictionary import grow_dictionary
    from kdpp_jax.rollout import exploration_temperature

    learner, state, _ = _learner_after_iterations(GRAM_BLOCK, iterations=2)
    if gram_inverse:  # the same state with the factor's inverse, as gram_inverse keeps it
        learner = type(learner)(learner.env, learner.config, dtype=jnp.float64,
                                gram_inverse=True)
        state = state._replace(inv=lower_inverse(state.dictionary.chol))
    h, params = state.hyper, state.hyper.kernel

    def update(state, key, stored, reuse):
        d0 = state.dictionary
        eta = exploration_temperature(h.eta_explore, state.iteration, learner.config.explore_schedule)
        local = learner.explore(d0, state.alpha, params, eta, key)
        d1, growth = grow_dictionary(d0, local.obs, learner.action_codes[local.action],
                                     jnp.ones(local.action.shape, bool), params, h.tol,
                                     h.jitter, inv=state.inv)
        samples, _ = learner.store_samples(state.samples, local)
        inv = learner.factor_inverse(state.inv, d0, d1)
        gram = learner.update_gram(state.gram, d0, d1, samples, local, stored, params, inv,
                                   growth.projection if reuse else None)
        return gram, growth.added

    f = jax.jit(update, static_argnums=3)
    key = jax.random.PRNGKey(7)
    m = int(state.dictionary.count)
    for stored in (True, False):
        (reused, added), (again, _) = (f(state, key, jnp.array(stored), reuse)
                                       for reuse in (True, False))
        assert int(added) > 0
        scale = float(jnp.abs(again).max())
        np.testing.assert_allclose(reused, again, rtol=0, atol=1e-12 * scale)
        if not stored:  # the old points' block is the old G: no new sample was added
            np.testing.assert_array_equal(reused[:m, :m], state.gram[:m, :m])
    local = learner.explore(state.dictionary, state.alpha, params, 0.1, key)
    with pytest.raises(ValueError, match="projection must be"):
        learner.update_gram(state.gram, state.dictionary, state.dictionary, state.samples, local,
                            True, params, state.inv, jnp.zeros((state.dictionary.capacity, 3)))
