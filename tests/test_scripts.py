"""Smoke tests of the plotting script on a synthetic run directory."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_plot_trace_writes_png(tmp_path):
    pytest.importorskip("matplotlib")
    rows = [{"seed": 0, "iteration": t, "success": t == 2,
             "trace_cap_angle": [0.01 * t * k for k in range(10)]} for t in range(3)]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "plot_trace.py"), str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    png = tmp_path / "trace_cap_angle.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "plot_trace.py"), str(tmp_path),
                          "--metric", "nope"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "no trace_nope" in bad.stderr


def test_kdpp_plot_learning_curves(tmp_path):
    pytest.importorskip("matplotlib")
    from kdpp_jax.plot import curves, main

    run = tmp_path / "run"
    run.mkdir()
    rows = [{"seed": s, "iteration": t, "test_return": -100.0 + 10 * t + s, "final_reward": -5.0 + t,
             "dictionary_size": 10 * t, "wall_s": 0.5} for s in range(2) for t in range(4 if s else 2)]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    c = curves(run)
    assert c["test_return"].shape == (4, 2)
    assert c["test_return"][3, 0] == c["test_return"][1, 0]  # seed 0 froze after iteration 1
    assert main([str(run)]) == 0 and (run / "learning_curves.png").read_bytes()[:4] == b"\x89PNG"
    assert main([str(tmp_path / "missing")]) == 2
    assert np.all(c["wall_s"][:2] == 0.5)  # a batched run's iteration time, shared by its seeds
    (run / "summary.json").write_text(json.dumps({"seeds_run": "one after another"}))
    walls = curves(run)["wall_s"]  # seeds run in turn: each row its own seed's time
    np.testing.assert_array_equal(walls[:, 0], [1.0, 1.0, 0.5, 0.5])
    np.testing.assert_array_equal(walls[:, 1], walls[:, 0])


def test_draw_arm_writes_png(tmp_path):
    pytest.importorskip("matplotlib")
    rows = [{"seed": 0, "iteration": 0, "final_reward": -3.0,
             "trace_obs": [[0.05 * k, -0.05 * k, 0.0] for k in range(1, 9)]}]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (tmp_path / "config.json").write_text(json.dumps({"env": {"name": "arm", "num_joints": 3}}))
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "draw_arm.py"), str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "arm_reaching.png").read_bytes()[:4] == b"\x89PNG"


def test_link_points_by_hand():
    sys.path.insert(0, str(ROOT / "scripts"))
    from draw_arm import link_points

    import numpy as np

    pts = link_points(np.array([np.pi / 2, -np.pi / 2]))
    np.testing.assert_allclose(pts, [[0, 0], [0, 0.5], [0.5, 0.5]], atol=1e-12)


GOAL_TOML = """
[env]
name = "arm"
num_joints = 3
success_reward = -50.0

[kdpp]
num_trajectories = 2
steps_per_trajectory = 4
test_steps = 4
max_iterations = 1
dictionary_capacity = 8
chunk_size = 16

[run]
seeds = 2
"""


def one_point_state(learner, obs, weight, **fields):
    """A fresh learner state whose dictionary holds one point, (obs[0], hold), with dual weight
    ``weight``, and whose sample store holds ``obs``; ``fields`` replace others (``iteration``)."""
    import jax.numpy as jnp

    s = learner.init()
    hold = int(learner.env.hold_actions[0])
    d = s.dictionary._replace(
        states=s.dictionary.states.at[0].set(jnp.asarray(obs[0], s.dictionary.states.dtype)),
        actions=s.dictionary.actions.at[0].set(learner.env.action_codes[hold]),
        count=jnp.asarray(1, s.dictionary.count.dtype))
    samples = s.samples._replace(obs=s.samples.obs.at[:len(obs)].set(obs),
                                 count=jnp.asarray(len(obs), s.samples.count.dtype))
    fields = {k: jnp.asarray(v, getattr(s, k).dtype) for k, v in fields.items()}
    return s._replace(dictionary=d, alpha=s.alpha.at[0].set(weight), samples=samples, **fields)


def test_greedy_at_goal_reads_hold_from_a_checkpoint(tmp_path):
    """One dictionary point at (s0, hold): weight +1 makes hold greedy at every state, -1 the worst
    action; the inside count is the numpy reward test on the stored states."""
    sys.path.insert(0, str(ROOT / "scripts"))
    import numpy as np
    from greedy_at_goal import greedy_at_goal, main

    from kdpp_jax.checkpoint import save_checkpoint
    from kdpp_jax.config import load_config
    from kdpp_jax.train import build_learner, stack_states

    (tmp_path / "goal.toml").write_text(GOAL_TOML)
    cfg = load_config(tmp_path / "goal.toml")
    run = tmp_path / "run"
    assert main([str(run)]) == 2  # no run directory yet: a clear error, not a traceback
    run.mkdir()
    (run / "config.json").write_text(json.dumps(cfg.to_dict()))
    assert main([str(run)]) == 2  # no checkpoint
    learner = build_learner(cfg)
    env = learner.env
    obs = np.random.default_rng(0).uniform(-1.2, 1.2, (16, 3)).astype(np.float32)
    angles = np.cumsum(obs, 1)
    tip = np.stack([np.cos(angles).sum(1), np.sin(angles).sum(1)], 1) / 3
    inside = -1000 * np.sum((tip - [0.683, 0.0]) ** 2, 1) > -50.0
    assert 0 < inside.sum() < 16
    states = [one_point_state(learner, obs, weight) for weight in (1.0, -1.0)]
    save_checkpoint(run, stack_states(states), 1, [None, 1], {}, cfg.to_dict())
    plus, minus = greedy_at_goal(run)
    assert plus["inside"] == minus["inside"] == int(inside.sum())
    assert plus["stored"] == 16 and minus["success_at"] == 1
    assert plus["hold_greedy"] == plus["inside"] and plus["gap_over_spread"] == 0.0
    assert minus["hold_greedy"] == 0 and minus["gap_over_spread"] == 1.0
    assert minus["moves_above_hold"] == len(env.increments) - 1
    # hold greedy: the next state is the state, inside and no farther
    assert plus["greedy_still"] == plus["greedy_stays"] == plus["greedy_closer"] == plus["inside"]
    assert plus["hold_best_one_step"] == minus["hold_best_one_step"] <= plus["inside"]
    assert main([str(run), "--json", str(tmp_path / "rows.json")]) == 0
    assert len(json.loads((tmp_path / "rows.json").read_text())) == 2
    assert main(["--pool", str(tmp_path / "rows.json")]) == 0


def test_compare_moves_counts_the_greedy_actions_effect():
    """Three states, three actions (0 = hold): the counts follow from the rewards by hand."""
    sys.path.insert(0, str(ROOT / "scripts"))
    import numpy as np
    from greedy_at_goal import compare_moves

    after = np.array([[-0.5, -0.6, -2.0],   # greedy 1: inside, farther; hold best in one step
                      [-0.2, -1.5, -0.1],   # greedy 1: leaves (farther); action 2 beats hold
                      [-0.9, -0.95, -0.4]])  # greedy 2: inside, closer; action 2 beats hold
    prefs = np.array([[0.0, 1.0, 0.5], [0.0, 2.0, 1.0], [0.0, 0.1, 0.3]])
    still = np.array([[True, True, False], [True, False, False], [True, False, False]])
    got = compare_moves(prefs, after, still, np.array([0]), success_reward=-1.0)
    assert got == {"hold_best_one_step": 1, "greedy_still": 1, "greedy_stays": 2,
                   "greedy_closer": 1, "random_still": pytest.approx(2 / 3 + 1 / 3 + 1 / 3),
                   "random_stays": pytest.approx(2 / 3 + 2 / 3 + 1),
                   "random_closer": pytest.approx(1 / 3 + 2 / 3 + 2 / 3)}
    assert compare_moves(prefs[:0], after[:0], still[:0], np.array([0]), -1.0)["greedy_stays"] == 0


def test_compare_moves_reads_the_reward_now_from_hold():
    """A move that ties hold exactly leaves hold best in one step and counts as no farther; the
    reward now is hold's own column, so a second hold index (the best of them) is used."""
    sys.path.insert(0, str(ROOT / "scripts"))
    import numpy as np
    from greedy_at_goal import compare_moves

    after = np.array([[-0.3, -0.3, -0.7, -0.3], [-0.31, -0.5, -0.3, -0.4]], np.float32)
    prefs = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    got = compare_moves(prefs, after, after > 0, np.array([0, 3]), success_reward=-1.0)
    # row 0: every action <= -0.3 = hold; row 1: action 2 (-0.3) beats the best hold (-0.31)
    assert got["hold_best_one_step"] == 1
    assert got["greedy_closer"] == 1          # row 0's greedy ties hold; row 1's is farther
    assert got["random_closer"] == pytest.approx(3 / 4 + 2 / 4)


def test_one_step_ties_hold_and_a_push_against_a_joint_limit():
    """The arm's step in the rollouts' float32: from angles stored in float64 with a joint at
    float32(-pi/2), hold and the push past the limit leave the angles unchanged and tie exactly
    (a float64 step would clip to float64(-pi/2), 4e-8 rad away); the other moves do not."""
    sys.path.insert(0, str(ROOT / "scripts"))
    import numpy as np
    from greedy_at_goal import one_step

    from envs.arm import PlanarArm

    env = PlanarArm(num_joints=3, action_set="single")
    theta = np.array([[0.2625, np.float32(-np.pi / 2), 0.525], [0.1, 0.2, 0.3]], np.float64)
    after, still = one_step(env, theta)
    push = [a for a, inc in enumerate(np.asarray(env.increments)) if inc[1] < 0]
    assert len(push) == 1 and after.shape == still.shape == (2, len(env.increments))
    hold = int(env.hold_actions[0])
    assert still[0, hold] and still[0, push[0]] and still[0].sum() == 2
    assert after[0, push[0]] == after[0, hold]
    assert still[1].sum() == 1 and still[1, hold]


def test_pool_rows_weighs_seeds_by_their_inside_states():
    sys.path.insert(0, str(ROOT / "scripts"))
    from greedy_at_goal import pool_rows

    def row(success_at, inside, stays):
        return {"success_at": success_at, "inside": inside, "hold_best_one_step": 0,
                "greedy_still": 0, "random_still": 0.0, "greedy_stays": stays,
                "random_stays": inside / 2, "greedy_closer": 0,
                "random_closer": 0.0}

    got = pool_rows([row(3, 10, 9), row(5, 30, 3), row(None, 4, 1), row(None, 0, 0)])
    assert got["succeeded"]["seeds"] == 2 and got["succeeded"]["inside"] == 40
    assert got["succeeded"]["greedy_stays"] == pytest.approx(12 / 40)
    assert got["succeeded"]["random_stays"] == pytest.approx(0.5)
    assert got["failed"]["seeds"] == 2 and got["failed"]["greedy_stays"] == pytest.approx(0.25)
    assert pool_rows([row(None, 0, 0)])["failed"]["greedy_stays"] is None


def test_exploration_stats_windows_and_greedy_probability(tmp_path):
    sys.path.insert(0, str(ROOT / "scripts"))
    import numpy as np
    from exploration_stats import greedy_probability, main, window_stats

    rows = [{"seed": s, "iteration": t, "dictionary_added": 120 - 10 * t + s,
             "explore_return": -110.0 if t < 10 else -101.0, "test_return": -100.0}
            for s in range(2) for t in range(12)]
    early, late = window_stats(rows, 1, 5), window_stats(rows, 10)
    assert early["rows"] == 10 and early["added"] == 90.5  # t = 1..5: 110..70, seeds +0 / +1
    assert late["rows"] == 4 and late["added"] == 15.5 and abs(late["gap"] - 0.01) < 1e-12
    assert abs(early["gap"] - 0.1) < 1e-12
    assert window_stats(rows, 20)["added"] is None
    p, gap = greedy_probability(np.array([[0.0, 1.0, 3.0], [2.0, 2.0, -1.0]]), 1.0)
    np.testing.assert_allclose(p, [np.exp(3) / (1 + np.exp(1) + np.exp(3)),
                                   1 / (2 + np.exp(-3))])
    np.testing.assert_allclose(gap, [2.0, 0.0])
    run = tmp_path / "run"
    assert main([str(run)]) == 2  # no metrics: a clear error
    run.mkdir()
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert main([str(run)]) == 0
    assert main([str(run), "--early", "one"]) == 2
    assert main([str(run), "--checkpoint"]) == 2  # no config.json: a clear error


def test_exploration_stats_reads_the_scheduled_temperature_from_a_checkpoint(tmp_path):
    """One dictionary point at (s0, hold) with weight 1: Psi(s, a) = k_s(s, s0) k_a(a, hold), so
    the greedy probability follows from the kernel in numpy; per_update divides eta_explore by t."""
    sys.path.insert(0, str(ROOT / "scripts"))
    import numpy as np
    from exploration_stats import checkpoint_stats

    from kdpp_jax.checkpoint import save_checkpoint
    from kdpp_jax.config import load_config
    from kdpp_jax.train import build_learner, stack_states

    (tmp_path / "goal.toml").write_text(GOAL_TOML)
    cfg = load_config(tmp_path / "goal.toml", ["kdpp.explore_schedule='per_update'",
                                               "kdpp.eta_explore=8.0"])
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(cfg.to_dict()))
    learner = build_learner(cfg)
    env = learner.env
    obs = np.random.default_rng(1).uniform(-1.0, 1.0, (8, 3))
    hold = int(env.hold_actions[0])
    s = one_point_state(learner, obs, 1.0, iteration=4)
    save_checkpoint(run, stack_states([s, s]), 4, [None, 2], {}, cfg.to_dict())
    rows = checkpoint_stats(run)
    assert [r["iteration"] for r in rows] == [4, 4] and rows[1]["success_at"] == 2
    assert abs(rows[0]["eta"] - 2.0) < 1e-6  # 8 / t
    # the last iteration's samples: the 8 stored, as one iteration holds 2 x 4
    ks = np.exp(-0.5 * np.sum((obs - obs[0]) ** 2, 1) / cfg.kdpp.state_length_scale ** 2)
    codes = np.asarray(env.action_codes)
    ka = np.exp(-0.5 * np.sum((codes - codes[hold]) ** 2, 1) / cfg.kdpp.action_length_scale ** 2)
    psi = ks[:, None] * ka[None, :]
    z = np.exp(2.0 * (psi - psi.max(1, keepdims=True)))
    expect = np.median(z.max(1) / z.sum(1))
    np.testing.assert_allclose(rows[0]["greedy_probability"], expect, rtol=1e-5)


def test_grid_conditioning_reports_both_scales(tmp_path):
    """The conditioning script on a tiny arm (a subprocess: it turns float64 on): four systems,
    each with its figures; the figures of a known matrix are its own."""
    sys.path.insert(0, str(ROOT / "scripts"))
    from conftest import TINY_TOML
    from grid_conditioning import system_figures

    f = system_figures(np.diag([1.0, 1e-3]), np.array([1.0, 1.0]))
    assert np.isclose(f["condition"], 1e3) and f["relative_residual"] < 1e-15
    assert np.isclose(f["diagonal_median"], 0.5005)
    (tmp_path / "tiny.toml").write_text(TINY_TOML)
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "grid_conditioning.py"),
                           str(tmp_path / "tiny.toml"), "--iterations", "2"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "48 stored samples from 2 LSPI iterations" in proc.stdout
    for scale in ("peak", "unit"):
        for what in ("DPP K + sigma^2 I", "LSPI K - gamma K'_pi + lambda I"):
            assert f"  {scale:4s} {what}" in proc.stdout
    assert proc.stdout.count("  condition ") == 4
