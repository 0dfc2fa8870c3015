import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from envs.arm import PlanarArm
from kdpp_jax.learner import LearnerConfig, make_learner
from kdpp_jax.samples import append_samples, empty_store
from kdpp_jax.rollout import Transitions

SMALL = dict(num_trajectories=6, steps_per_trajectory=15, test_steps=15, max_iterations=8,
             dictionary_capacity=256, chunk_size=64, state_length_scale=1.0,
             action_length_scale=4.0, eta=1e-4, eta_explore=0.1)


def run(learner, iterations, seed=0):
    state = learner.init()
    step = jax.jit(learner.iteration)
    out = []
    for t in range(iterations):
        state, m = step(state, jax.random.fold_in(jax.random.PRNGKey(seed), t))
        out.append(jax.device_get(m))
    return state, out


def test_iteration_traced_once():
    learner = make_learner(PlanarArm(2), LearnerConfig(**SMALL))
    _, metrics = run(learner, 3)
    assert learner.trace_count == 1
    assert [int(m["iteration"]) for m in metrics] == [0, 1, 2]
    assert [int(m["samples"]) for m in metrics] == [90, 180, 270]


def test_small_arm_improves():
    """A short end-to-end run (3-DOF: a 2-DOF arm cannot reach the paper's target): the greedy
    test return rises above its first value and the tip gets near the target."""
    learner = make_learner(PlanarArm(3), LearnerConfig(**SMALL))
    _, metrics = run(learner, 8)
    returns = [float(m["test_return"]) for m in metrics]
    assert all(bool(m["targets_finite"]) and bool(m["solve_ok"]) for m in metrics)
    assert max(returns[1:]) > returns[0] + 20.0, returns
    assert max(float(m["final_reward"]) for m in metrics) > -5.0


def test_capacity_does_not_change_learning(x64):
    """Padding never changes a result: the same run at two dictionary capacities."""
    cfg = dict(SMALL, max_iterations=3)
    results = []
    for capacity in (128, 320):
        learner = make_learner(PlanarArm(2), LearnerConfig(**dict(cfg, dictionary_capacity=capacity)),
                               dtype=jnp.float64)
        state, metrics = run(learner, 3)
        results.append((state, metrics))
    (s1, m1), (s2, m2) = results
    m = int(s1.dictionary.count)
    assert m == int(s2.dictionary.count) < 128
    np.testing.assert_allclose(s1.alpha[:m], s2.alpha[:m], rtol=1e-8, atol=1e-8)
    for a, b in zip(m1, m2):
        np.testing.assert_allclose(a["test_return"], b["test_return"], rtol=1e-9)


def test_full_dictionary_keeps_running_and_says_so():
    cfg = LearnerConfig(**dict(SMALL, dictionary_capacity=90, state_length_scale=0.2))
    state, metrics = run(make_learner(PlanarArm(2), cfg), 3)
    assert int(state.dictionary.count) == 90
    assert bool(metrics[-1]["dictionary_full"]) and int(metrics[-1]["dictionary_rejected_full"]) > 0
    assert all(np.isfinite(float(m["test_return"])) for m in metrics)
    assert bool(jnp.all(jnp.isfinite(state.alpha)))


def test_sample_store_refuses_overflow_whole():
    store = empty_store(10, 2)
    batch = Transitions(jnp.ones((4, 2)), jnp.ones(4, jnp.int32), jnp.ones(4), jnp.ones((4, 2)))
    store, dropped = append_samples(store, batch)
    store, dropped = append_samples(store, batch)
    assert int(store.count) == 8 and int(dropped) == 0
    store, dropped = append_samples(store, batch)
    assert int(store.count) == 8 and int(dropped) == 4
    np.testing.assert_array_equal(store.reward, [1] * 8 + [0, 0])


def test_learner_never_imports_envs():
    root = pathlib.Path(__file__).resolve().parents[1] / "kdpp_jax"
    for path in root.glob("*.py"):
        text = path.read_text()
        assert "import envs" not in text and "from envs" not in text, path
