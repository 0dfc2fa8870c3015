import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.arm import PlanarArm, arm_action_codes, end_effector
from kdpp_jax.rollout import rollout


def test_kinematics_by_hand():
    np.testing.assert_allclose(end_effector(jnp.zeros(4)), [1.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(end_effector(jnp.array([math.pi / 2, 0.0])), [0.0, 1.0], atol=1e-7)
    # two links of 0.5: up, then back to horizontal
    np.testing.assert_allclose(end_effector(jnp.array([math.pi / 2, -math.pi / 2])), [0.5, 0.5],
                               atol=1e-7)
    # three links of 1/3 with a 60 degree bend at each joint
    th = jnp.full(3, math.pi / 3)
    want = np.sum([[np.cos(k * math.pi / 3), np.sin(k * math.pi / 3)] for k in (1, 2, 3)], 0) / 3
    np.testing.assert_allclose(end_effector(th), want, atol=1e-6)


def test_reward_and_start_state(maybe_jit):
    env = PlanarArm(4)
    s = maybe_jit(env.reset)(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(s.obs, np.zeros(4))
    # paper: R = -1000 * |p - (0.6830, 0)|^2; at theta = 0 the tip is at (1, 0)
    s1 = maybe_jit(env.step)(s, jnp.int32(40))  # action 40 of 81 holds every joint
    np.testing.assert_allclose(s1.reward, -1000 * (1 - 0.683) ** 2, rtol=1e-5)
    assert not bool(env.success(s1))


def test_action_tables():
    p = arm_action_codes(4, "product")
    assert p.shape == (81, 4) and len({tuple(r) for r in p}) == 81
    single = arm_action_codes(10, "single")
    assert single.shape == (21, 10) and len({tuple(r) for r in single}) == 21
    assert np.all(np.abs(single).sum(1) <= 1)
    paper = arm_action_codes(10, "single_3n")  # the paper's 3 x N count: the N holds repeat
    assert paper.shape == (30, 10)
    assert {tuple(r) for r in paper} == {tuple(r) for r in single}
    np.testing.assert_array_equal(np.abs(paper).sum(1).reshape(10, 3), [[1, 0, 1]] * 10)
    np.testing.assert_array_equal(paper.reshape(10, 3, 10).sum(1), 0.0)  # -1, 0, +1 per joint
    assert PlanarArm(4).action_codes.shape == (81, 4)
    assert PlanarArm(10).action_codes.shape == (21, 10)
    with pytest.raises(ValueError):
        PlanarArm(4, action_set="bogus")
    with pytest.raises(ValueError):
        PlanarArm(0)


def test_action_codings_change_the_codes_not_the_dynamics():
    signed = PlanarArm(10)
    per_joint = PlanarArm(10, action_coding="per_joint")
    one_hot = PlanarArm(10, action_coding="one_hot")
    codes = np.asarray(per_joint.action_codes)
    assert codes.shape == (21, 30) and len({tuple(r) for r in codes}) == 21
    blocks = codes.reshape(21, 10, 3)
    np.testing.assert_array_equal(blocks.sum(-1), 1.0)  # one choice per joint
    # the choice index is the signed increment + 1 (decrease, hold, increase)
    np.testing.assert_array_equal(blocks.argmax(-1) - 1, np.asarray(signed.action_codes))
    # per joint, hold is sqrt(2) from every move, moves of two joints 2 apart; one-hot: all sqrt(2)
    d = np.linalg.norm(codes[:, None] - codes[None], axis=-1)
    np.testing.assert_allclose(d[0, 1:], np.sqrt(2.0))
    np.testing.assert_allclose(d[1, 3], 2.0)
    np.testing.assert_array_equal(one_hot.action_codes, np.eye(21))
    key = jax.random.PRNGKey(0)
    for a in range(21):
        s1 = signed.step(signed.reset(key), jnp.int32(a))
        for other in (per_joint, one_hot):
            s2 = other.step(other.reset(key), jnp.int32(a))
            np.testing.assert_array_equal(s1.obs, s2.obs)
            np.testing.assert_array_equal(s1.reward, s2.reward)
    with pytest.raises(ValueError, match="action_coding"):
        PlanarArm(4, action_coding="binary")


def test_step_moves_and_clips():
    env = PlanarArm(2, action_set="single")  # codes: hold, j0-, j0+, j1-, j1+
    s = env.reset(jax.random.PRNGKey(0))
    s = env.step(s, jnp.int32(2))
    np.testing.assert_allclose(s.obs, [0.0875, 0.0], atol=1e-7)
    for _ in range(30):
        s = env.step(s, jnp.int32(2))
    np.testing.assert_allclose(s.obs, [math.pi / 2, 0.0], atol=1e-6)


def test_success_near_target():
    env = PlanarArm(3)
    # three links of 1/3 at cumulative angles (t, 0, -t): tip at ((1 + 2 cos t) / 3, 0)
    t = math.acos((3 * 0.683 - 1) / 2)
    s = env.reset(jax.random.PRNGKey(0))._replace(obs=jnp.array([t, -t, -t]))
    s = env.step(s, jnp.int32(13))  # action 13 of 27 holds every joint
    assert float(s.reward) > -1e-6 and bool(env.success(s))


def test_vmapped_rollout_shapes(maybe_jit):
    env = PlanarArm(3)

    def policy(key, obs):
        return jax.random.randint(key, (), 0, env.num_actions)

    run = maybe_jit(lambda k: rollout(env, policy, k, 5, 7))
    tr, metrics, final = run(jax.random.PRNGKey(1))
    assert tr.obs.shape == (5, 7, 3) and tr.action.shape == (5, 7) and tr.reward.shape == (5, 7)
    assert metrics["distance"].shape == (5, 7) and final.obs.shape == (5, 3)
    np.testing.assert_allclose(tr.next_obs[:, :-1], tr.obs[:, 1:])
    assert bool(jnp.all(jnp.abs(tr.obs) <= math.pi / 2 + 1e-6))


def test_repeated_holds_share_one_transition_and_one_kernel_point():
    """single_3n: every code of a hold is the same point under every coding, and steps alike."""
    for coding in ("signed", "per_joint", "one_hot"):
        env = PlanarArm(3, action_set="single_3n", action_coding=coding)
        codes = np.asarray(env.action_codes)
        holds = np.flatnonzero(np.abs(np.asarray(env.increments)).sum(1) == 0)
        np.testing.assert_array_equal(holds, [1, 4, 7])
        np.testing.assert_array_equal(env.hold_actions, holds)
        np.testing.assert_array_equal(codes[holds], np.broadcast_to(codes[1], (3, codes.shape[1])))
        assert len({tuple(r) for r in codes}) == 7  # 2N + 1 distinct kernel points
    s = env.step(env.reset(jax.random.PRNGKey(0)), jnp.int32(2))  # joint 0 up
    for a in (1, 4, 7):
        np.testing.assert_array_equal(env.step(s, jnp.int32(a)).obs, s.obs)


def test_task_space_observation(maybe_jit):
    """task_space_weight w appends w * p_end; the kernel of that observation factorises into a
    joint-space RBF and a task-space RBF of length l_s / w (envs/arm.py docstring)."""
    w, ls = 20.0, 2.0
    env, plain = PlanarArm(3, task_space_weight=w), PlanarArm(3)
    s = maybe_jit(env.step)(env.reset(jax.random.PRNGKey(0)), jnp.int32(2))
    s0 = plain.step(plain.reset(jax.random.PRNGKey(0)), jnp.int32(2))
    assert env.observation_size == 5 and s.obs.shape == (5,)
    np.testing.assert_array_equal(env.angles(s.obs), s0.obs)
    np.testing.assert_allclose(s.obs[3:], w * np.asarray(end_effector(s0.obs)), rtol=1e-6)
    np.testing.assert_array_equal(s.reward, s0.reward)  # the dynamics and reward are unchanged
    low, high = env.observation_bounds
    np.testing.assert_allclose(high, [math.pi / 2] * 3 + [w, w])
    np.testing.assert_array_equal(low, -high)
    th = jnp.array([[0.1, -0.3, 0.7], [0.5, 0.2, -0.4]])
    o = env.observation(th)
    dth, dp = th[0] - th[1], end_effector(th[0]) - end_effector(th[1])
    k_obs = np.exp(-np.sum(np.square(o[0] - o[1])) / (2 * ls ** 2))
    k_split = (np.exp(-np.sum(np.square(dth)) / (2 * ls ** 2))
               * np.exp(-np.sum(np.square(dp)) / (2 * (ls / w) ** 2)))
    np.testing.assert_allclose(k_obs, k_split, rtol=1e-5)  # float32
    with pytest.raises(ValueError, match="task_space_weight"):
        PlanarArm(3, task_space_weight=-1.0)
