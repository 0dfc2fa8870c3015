"""Tests of the MJX PAM-hand bottle-cap environment (envs/hand.py).

MJX compiles slowly on CPU, so one module-scoped, jitted, vmapped rollout (reset + 24 steps, over a
scripted and three random action sequences) serves most tests; the float64 comparison compiles a
second, single-trajectory rollout.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import enable_x64

import envs
from envs.hand import (
    ACTIONS_PER_FINGER,
    NUM_ACTIONS,
    SUCCESS_ANGLE,
    VALVE_PAIRS,
    PamHand,
    action_code_table,
    action_index,
    unscrew_script,
)
from envs.hand_model import HandConstants

STEPS = 24
SCRIPT = unscrew_script(4)  # 4 x (grip, twist, twist, release, return, return) = 24 actions

# MJX (float32, default solver tolerance 1e-8, vmapped) against C MuJoCo (float64), max abs error
# over 24 actions (1200 physics steps), as measured on this batch:
#   scripted sequence: qpos 2.7e-4 rad (nearly all in the cap angle: 145.918 vs 145.902 deg),
#                      qvel 7.8e-4 rad/s, act 1.9e-6 bar;
#   random sequences:  qpos up to 6.6e-4 rad, qvel up to 2.3e-3 rad/s, act 1.9e-6 bar.
# The tolerances below leave a margin of about 4x (10x for the pressures).
F32_ATOL = {"qpos": 3e-3, "qvel": 1e-2, "act": 2e-5}
# float64 with solver tolerance 0 (both always run the same 4 Newton iterations): max abs error
# 4.4e-16 rad / 3.6e-15 rad/s / 0 bar over the 24 actions of the float64 test.  With the default
# tolerance 1e-8 the two stop iterating at different points (MJX tests convergence before its first
# iteration, C after it) and differ by up to 3.9e-7 rad / 1.7e-6 rad/s on the same sequence.
F64_ATOL = 1e-11


def _rollout_fn(env):
    def rollout(key, actions):
        s0 = env.reset(key)

        def body(s, a):
            s = env.step(s, a)
            d = s.pipeline_state.data
            out = {
                "obs": s.obs,
                "reward": s.reward,
                "qpos": d.qpos,
                "qvel": d.qvel,
                "act": d.act,
                "cap_angle": s.metrics["cap_angle"],
                "displacement": s.metrics["displacement"],
                "success": env.success(s),
            }
            return s, out

        _, traj = jax.lax.scan(body, s0, actions)
        first = {"obs": s0.obs, "reward": s0.reward, "cap_angle": s0.metrics["cap_angle"]}
        return first, traj

    return rollout


@pytest.fixture(scope="module")
def env():
    return envs.make("hand")


@pytest.fixture(scope="module")
def batch(env):
    """Trajectory 0: the scripted unscrewing; 1-3: uniformly random actions."""
    rng = np.random.default_rng(0)
    actions = np.stack([np.array(SCRIPT)] + [rng.integers(0, NUM_ACTIONS, STEPS) for _ in range(3)])
    actions = actions.astype(np.int32)
    keys = jax.random.split(jax.random.PRNGKey(0), len(actions))
    first, traj = jax.jit(jax.vmap(_rollout_fn(env)))(keys, jnp.asarray(actions))
    first, traj = jax.tree_util.tree_map(np.asarray, (first, traj))
    return actions, first, traj


# --------------------------------------------------------------------------------------------
# action table


def test_action_table_structure(env):
    codes = np.asarray(env.action_codes)
    assert env.action_codes.dtype == jnp.float32
    assert codes.shape == (625, 12) == (NUM_ACTIONS, 12)
    assert env.num_actions == 625 and env.observation_size == 24
    np.testing.assert_array_equal(codes, action_code_table())
    assert set(np.unique(codes)) <= {-1.0, 0.0, 1.0}
    assert len(np.unique(codes, axis=0)) == 625
    per_joint = codes.reshape(625, 2, 3, 2)  # (action, finger, joint, (u1, u2))
    active = np.any(per_joint != 0, axis=-1)  # (action, finger, joint)
    assert active.sum(axis=-1).max() == 1  # at most one commanded joint per finger
    # per finger: the all-zero command + 3 joints x 8 non-zero pairs
    assert len(VALVE_PAIRS) == 8 and ACTIONS_PER_FINGER == 25
    assert len(np.unique(codes[:, :6], axis=0)) == 25 == len(np.unique(codes[:, 6:], axis=0))
    assert np.all(codes[0] == 0)
    assert (active.sum(axis=(1, 2)) == 2).sum() == 24 * 24


def test_action_index_roundtrip():
    codes = action_code_table()
    assert action_index() == 0
    for finger, off in (("ff", 0), ("th", 6)):
        for joint in range(3):
            for u1, u2 in VALVE_PAIRS:
                a = action_index(**{finger: (joint, u1, u2)})
                expect = np.zeros(12)
                expect[off + 2 * joint : off + 2 * joint + 2] = (u1, u2)
                np.testing.assert_array_equal(codes[a], expect)
    a = action_index(ff=(1, 1, -1), th=(2, -1, 0))
    np.testing.assert_array_equal(codes[a], [0, 0, 1, -1, 0, 0, 0, 0, 0, 0, -1, 0])
    assert a == action_index(ff=("mcp", 1, -1), th=("ip", -1, 0))
    assert action_index(ff=(2, 0, 0)) == 0


def test_displacement_unit(env):
    # the marker is on the rim, and 120 degrees of rotation moves it by 1.8 units: return 1800
    assert math.isclose(env.marker_radius, env.constants.cap_radius)
    arc = env.marker_radius * math.radians(120.0)
    assert math.isclose(1000.0 * arc / env.displacement_unit, 1800.0)


# --------------------------------------------------------------------------------------------
# smoke test


def test_smoke_shapes_and_finite(env, batch):
    actions, first, traj = batch
    b = len(actions)
    assert first["obs"].shape == (b, 24) and first["obs"].dtype == np.float32
    assert traj["obs"].shape == (b, STEPS, 24)
    assert traj["reward"].shape == (b, STEPS)
    assert np.all(first["reward"] == 0.0)
    for k, v in traj.items():
        assert np.all(np.isfinite(v)), k
    # every reset is the same fixed initial state (no pressure noise by default)
    np.testing.assert_array_equal(
        first["obs"], np.broadcast_to(first["obs"][0], first["obs"].shape)
    )
    # observation scaling: pressures / p_max in [0, 1], everything O(1)
    obs = traj["obs"].reshape(b, STEPS, 6, 4)
    assert obs[..., 2:].min() >= 0.0 and obs[..., 2:].max() <= 1.0 + 1e-6
    assert np.abs(traj["obs"]).max() < 5.0
    # initial state: at rest, co-contracted at p_init, pads off the rim
    obs0 = first["obs"][0].reshape(6, 4)
    np.testing.assert_allclose(obs0[:, 2:], env.constants.p_init / env.constants.p_max, atol=1e-6)
    assert np.abs(obs0[:, 1]).max() < 1e-6
    assert first["cap_angle"][0] == 0.0


def test_reset_pressure_noise():
    env = PamHand(init_pressure_noise=0.1)
    reset = jax.jit(jax.vmap(env.reset))
    s = reset(jax.random.split(jax.random.PRNGKey(1), 3))
    p = np.asarray(s.obs).reshape(3, 6, 4)[..., 2:]
    assert not np.allclose(p[0], p[1])
    assert np.all(np.abs(p - 0.5) <= 0.1 + 1e-6)


# --------------------------------------------------------------------------------------------
# MJX against C MuJoCo


@pytest.mark.parametrize("which", [0, 1])
def test_mjx_matches_c_mujoco_float32(env, batch, which):
    actions, _, traj = batch
    ref = env.mujoco_rollout(actions[which])
    for name, atol in F32_ATOL.items():
        err = np.abs(traj[name][which] - ref[name][1:]).max()
        assert err < atol, (name, err)


def test_mjx_matches_c_mujoco_float64():
    rng = np.random.default_rng(3)
    actions = np.concatenate([SCRIPT[:12], rng.integers(0, NUM_ACTIONS, 12)]).astype(np.int32)
    with enable_x64():
        env = PamHand(dtype="float64", constants=HandConstants(solver_tolerance=0.0))
        _, traj = jax.jit(_rollout_fn(env))(jax.random.PRNGKey(0), jnp.asarray(actions))
        traj = jax.tree_util.tree_map(np.asarray, traj)
    assert traj["qpos"].dtype == np.float64
    ref = env.mujoco_rollout(actions)
    for name in ("qpos", "qvel", "act"):
        err = np.abs(traj[name] - ref[name][1:]).max()
        assert err < F64_ATOL, (name, err)
    # the sequence does make contact and turn the cap
    assert ref["qpos"][-1, 0] > 0.5


# --------------------------------------------------------------------------------------------
# task


def test_scripted_sequence_unscrews_cap(batch):
    _, _, traj = batch
    cap = traj["cap_angle"][0]
    assert cap[-1] > SUCCESS_ANGLE  # > 120 degrees (about 146)
    assert traj["success"][0, -1]
    assert traj["reward"][0].sum() >= 1800.0
    # ratchet: the cap's friction loss keeps it from turning back between strokes
    assert np.all(np.diff(cap) > -1e-3)
    # and each 6-step cycle makes progress
    assert np.all(np.diff(cap[5::6]) > math.radians(20.0))


def test_reward_telescopes_to_displacement(env, batch):
    _, first, traj = batch
    total = traj["reward"].sum(axis=1)
    np.testing.assert_allclose(total, 1000.0 * traj["displacement"][:, -1], rtol=1e-5, atol=1e-2)
    turned = traj["cap_angle"][:, -1] - first["cap_angle"]
    expect = 1000.0 * env.marker_radius * turned / env.displacement_unit
    np.testing.assert_allclose(total, expect, rtol=1e-4, atol=0.05)
    # success agrees with the paper's criterion on the return
    assert np.all(traj["success"][:, -1] == (traj["cap_angle"][:, -1] > SUCCESS_ANGLE))


# --------------------------------------------------------------------------------------------
# long


@pytest.mark.slow
def test_long_random_rollouts_stay_finite(env):
    n, steps = 10, 50
    actions = jax.random.randint(jax.random.PRNGKey(7), (n, steps), 0, NUM_ACTIONS)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    _, traj = jax.jit(jax.vmap(_rollout_fn(env)))(keys, actions)
    traj = jax.tree_util.tree_map(np.asarray, traj)
    for k, v in traj.items():
        assert np.all(np.isfinite(v)), k
    assert np.abs(traj["obs"]).max() < 10.0
    act = traj["act"]
    assert act.min() >= 0.0 and act.max() <= env.constants.p_max + 1e-5
