"""Tests of the environment throughput benchmark (scripts/bench_envs.py) at tiny sizes.

One module-scoped ``bench_envs.run`` (arm DOF 4 at batch 1 and 64, hand batch 2, 4 actions) serves
every test; the hand comparison reuses the MJX executable that run compiled (MJX compiles slowly
on CPU), so the whole module takes about one MJX compilation.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import bench_envs  # noqa: E402

HAND_BATCH = 2
HAND_ACTIONS = 4  # 200 physics steps; trajectory 0 = grip, twist, twist, release
ARM_STEPS = 5
SEED = 0

# MJX (float32) against C MuJoCo (float64), final qpos after 4 actions (200 physics steps) from the
# same state with the same controls, max abs difference (rad), as measured on a 2-core CPU:
#   this test's two sequences: 7.4e-5 (scripted) and 1.3e-4 (random);
#   256 random 4-action sequences: median 1.2e-6, 99th percentile 2.3e-4, worst 3.5e-4, all of it
#   in the cap hinge (whose friction loss turns float32 rounding at stick-slip into a little more
#   or less slip); the finger joints agree to 4.3e-5.
# The tolerance leaves 3x over that worst case and 8x over this test's sequences.  It is tight
# enough to catch mismatched controls: the same controls applied one physics step (5 ms) late move
# the scripted trajectory's final qpos by 3e-3 (checked below); a different action, by ~4e-2.
QPOS_ATOL = 1e-3


@pytest.fixture(scope="module")
def rows():
    return bench_envs.run(
        quick=True,
        arm_dofs=[4],
        arm_batches=[1, 64],
        hand_batches=[HAND_BATCH],
        steps=ARM_STEPS,
        hand_actions=HAND_ACTIONS,
        repeats=2,
        row_budget_s=0.2,
        seed=SEED,
        progress=False,
    )


def _positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def test_rows_complete_and_positive(rows):
    from kdpp_jax.train import device_description

    keys = [(r["bench"], r.get("dof"), r["batch"], r.get("threads")) for r in rows]
    threads = bench_envs.usable_cpus()
    assert keys == [
        ("arm", 4, 1, None),
        ("arm", 4, 64, None),
        ("hand_mjx", None, HAND_BATCH, None),
        ("hand_c", None, HAND_BATCH, threads),
        ("hand_c", None, HAND_BATCH, 1),
    ]
    common = {"bench", "batch", "steps_per_s", "compile_s", "warmup_s", "wall_s", "repeats",
              "device", "dtype"}  # fmt: skip
    for r in rows:
        assert common <= set(r), (r["bench"], common - set(r))
        assert r["device"] == device_description()
        for k in ("steps_per_s", "wall_s", "warmup_s", "repeats"):
            assert _positive(r[k]), (r["bench"], k, r[k])
        assert 1 <= r["repeats"] <= 2
        if r["bench"] == "arm":
            assert r["dtype"] == "float32" and _positive(r["compile_s"])
            assert r["action_set"] == "product" and r["num_actions"] == 81
            assert math.isclose(r["steps_per_s"] * r["wall_s"], r["batch"] * ARM_STEPS)
        else:
            physics = r["batch"] * HAND_ACTIONS * 50
            assert r["physics_steps_per_action"] == 50 and r["actions"] == HAND_ACTIONS
            assert math.isclose(r["steps_per_s"] * r["wall_s"], physics)
            assert math.isclose(r["steps_per_s"], 50 * r["action_steps_per_s"])
        if r["bench"] == "hand_mjx":
            assert r["dtype"] == "float32" and _positive(r["compile_s"])
            assert _positive(r["mjx_over_c"])
            assert 0 <= r["qpos_err_vs_c"] < QPOS_ATOL
        if r["bench"] == "hand_c":
            assert r["dtype"] == "float64" and r["compile_s"] is None
            assert r["cpu"] == bench_envs.host_cpu()
    table = bench_envs.format_table(rows)
    assert table.splitlines()[0] == f"device: {device_description()}"
    assert len(table.splitlines()) == 4 + len(rows)


def test_c_and_mjx_hand_end_in_the_same_qpos(rows):
    env = bench_envs.hand_env()
    actions = bench_envs.hand_actions(HAND_BATCH, HAND_ACTIONS, SEED)  # the benchmark's sequences
    q_mjx = bench_envs.mjx_final_qpos(actions)  # (B, nq)
    with bench_envs.CHandRollout(env, 2) as c_pool, bench_envs.CHandRollout(env, 1) as c_one:
        q_c = c_pool.final_qpos(actions)
        np.testing.assert_array_equal(c_one.final_qpos(actions), q_c)
        # the rollout API gets the env's initial state and controls: it agrees with C MuJoCo
        # stepped in a Python loop by the env's own reference rollout
        for b in range(HAND_BATCH):
            ref = env.mujoco_rollout(actions[b])["qpos"][-1]
            np.testing.assert_allclose(q_c[b], ref, rtol=0, atol=1e-12)
        # the same controls one physics step late: far outside the tolerance
        late = c_pool.prepare(actions)
        late["control"] = np.concatenate([late["control"][:, :1] * 0, late["control"][:, :-1]], 1)
        q_late = c_pool.rollout(late)
    assert q_mjx.dtype == np.float32 and q_mjx.shape == q_c.shape == (HAND_BATCH, env.mj_model.nq)
    err = np.abs(q_mjx - q_c).max()
    assert err < QPOS_ATOL, err
    assert np.abs(q_late[0] - q_c[0]).max() > 2 * QPOS_ATOL
    # the comparison is not of a hand at rest: the scripted trajectory turned the cap by ~36 deg
    cap = env.mj_model.jnt_qposadr[env.mj_model.joint("cap").id]
    assert q_c[0, cap] - env.mj_init_data.qpos[cap] > 0.5
    # and the benchmark row measured the same difference
    row = next(r for r in rows if r["bench"] == "hand_mjx")
    assert math.isclose(row["qpos_err_vs_c"], float(err), rel_tol=1e-6, abs_tol=1e-9)


def test_options_and_parser():
    p = bench_envs.build_parser()
    args = p.parse_args(["--quick", "--arm-batches", "1,2^4", "--hand-batches", "3",
                         "--steps", "7"])  # fmt: skip
    opts = bench_envs.make_options(args)
    assert opts.arm_batches == (1, 16) and opts.hand_batches == (3,) and opts.steps == 7
    assert opts.repeats == 3 and opts.arm_dofs == bench_envs.ARM_DOFS
    full = bench_envs.make_options()
    assert full.arm_batches[-1] == 2**20 and full.hand_batches == bench_envs.HAND_BATCHES
    # a driver's namespace may carry other options: ignored; a misspelt keyword is an error
    args.other_bench_option = 1
    assert bench_envs.make_options(args, repeats=9).repeats == 9
    with pytest.raises(TypeError, match="stpes"):
        bench_envs.make_options(stpes=3)
    with pytest.raises(ValueError, match="hand_batches"):
        bench_envs.make_options(hand_batches=[0])
    with pytest.raises(SystemExit):
        p.parse_args(["--arm-batches", "1,x"])


def test_hand_actions():
    from envs.hand import NUM_ACTIONS, unscrew_script

    a = bench_envs.hand_actions(5, 8, seed=3)
    assert a.shape == (5, 8) and a.dtype == np.int32
    assert a.min() >= 0 and a.max() < NUM_ACTIONS
    assert list(a[0]) == unscrew_script(2)[:8]
    np.testing.assert_array_equal(a, bench_envs.hand_actions(5, 8, seed=3))


# ------------------------------------------------------------------------------------------------
# scripts/bench.py: the preference and learning-update benchmarks at toy sizes


def test_preference_bench_rows_and_errors(x64):
    """Every variant runs, and float32 errors against the float64 reference are small but real."""
    import bench

    ceilings = {f"matmul_{d}_{p}": 1e11 for d in ("float32", "float64")
                for p in bench.PRECISIONS} | {"exp_per_s": 1e9, "bandwidth_bytes_per_s": 1e10}
    rows = bench.bench_preferences([("toy", 40, 9, 30, 4, 2)], ceilings, quick=True)
    forms = {(r["form"], r["dtype"], r["precision"]) for r in rows}
    assert ("factored", "float64", "highest") in forms and ("direct", "float32", "highest") in forms
    for r in rows:
        assert r["seconds"] > 0 and r["floor_s"] > 0 and 0 < r["fraction_of_floor"]
        assert r["rel_err_vs_float64"] < 1e-5  # true float32 on the CPU at every precision
    assert all(r["rel_err_vs_float64"] > 1e-10 for r in rows if r["dtype"] == "float32")
    # the floor counts what it says: 2 N M (ds + A) matmul FLOPs for the factored form
    factored = next(r for r in rows if r["form"] == "factored")
    assert factored["flops"] == 2.0 * 40 * 30 * (4 + 9)


def test_prefs_target_lines_judge_each_accurate_row_against_its_floor():
    """The target summary skips rows too inaccurate (TF32) and the direct baseline, judges the
    accurate row nearest its own floor (queued), says whether it is within 2x, and names the
    fastest accurate row where that is another."""
    import bench

    def row(size, form, prec, t, tq, floor, err, dtype="float32"):
        return dict(size=size, form=form, dtype=dtype, precision=prec, seconds=t,
                    seconds_queued=tq, floor_s=floor, rel_err_vs_float64=err)

    prefs = [row("a", "factored", "highest", 3.0, 2.5, 1.0, 4e-7),
             row("a", "factored", "default", 1.1, 1.0, 0.9, 2.4e-4),  # near its floor, TF32's error
             row("a", "direct", "highest", 1.0, 1.0, 1.0, 1e-7),  # the baseline: never counted
             row("a", "fused", "tf32x3", 1.5, 1.4, 1.0, 5e-7),
             row("a", "factored", "bf16x3", 1.3, 1.2, 0.3, 4e-6),  # fastest, 4x its floor
             row("b", "factored", "highest", 3.0, 1.8, 1.0, 4e-7),
             row("c", "factored", "highest", 3.0, 2.9, 1.0, 4e-7),
             row("d", "factored", "default", 1.0, 1.0, 1.0, 1e-3),
             row("e", "factored", "highest", 3.0, 1.2, 1.0, 4e-7),  # nearest queued, 3x host
             row("e", "fused", "tf32x3", 1.9, 1.6, 1.0, 5e-7)]  # 1.9x from the host
    lines = bench.prefs_target_lines(prefs)[1:]
    assert len(lines) == 5
    assert lines[4].endswith(": within 2x (from the host: fused tf32x3 1.90x)")
    assert "fused tf32x3" in lines[0] and "1.50x the floor from the host" in lines[0]
    assert "within 2x (fastest: factored bf16x3 1200.00 ms queued)" in lines[0]
    assert lines[1].endswith("within 2x queued only") and lines[2].endswith("not within 2x")
    assert lines[3].startswith("d: no float32 row")


def test_floor_is_the_slowest_resource():
    import bench

    c = {"exp_per_s": 1e9, "bandwidth_bytes_per_s": 1e10}
    assert bench.floor_seconds(1e12, 1e6, 1e6, 1e12, c) == pytest.approx(1.0)  # matmul-bound
    assert bench.floor_seconds(1e6, 1e9, 1e6, 1e12, c) == pytest.approx(1.0)  # exp-bound
    assert bench.floor_seconds(1e6, 1e6, 1e10, 1e12, c) == pytest.approx(1.0)  # memory-bound


def test_seeds_bench_runs_every_seed_the_same_iterations(tmp_path):
    """The seeds part compares equal work: every seed of every K runs all the iterations."""
    from conftest import TINY_TOML

    import bench

    from kdpp_jax.train import step_compiler_options

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_TOML)
    # 3 iterations of a config with max_iterations = 2: the store is made room for all of them
    rows = bench.bench_seeds([str(cfg)], [1, 2], 3, {})
    assert [r["seeds"] for r in rows] == [1, 2]
    for r in rows:
        assert len(r["iteration_s"]) == 3 and all(_positive(t) for t in r["iteration_s"])
        # 3 iterations x 3 trajectories x 8 steps stored by every seed: none stopped early
        assert r["samples"] == [3 * 3 * 8] * r["seeds"]
        assert len(r["dictionary_size"]) == r["seeds"]
        assert all(0 < m <= 64 for m in r["dictionary_size"])
        assert r["compiler_options"] == step_compiler_options()  # as kdpp-train compiles it
    assert rows[0]["cost_vs_first"] == 1.0
    assert rows[1]["cost_vs_first"] == rows[1]["median_iteration_s"] / rows[0]["median_iteration_s"]


def test_linalg_bench_rows(x64):
    """Each operation runs at each size; float32 errors are real and as the conditioning allows:
    the blocked solve is as accurate as the triangular solve it replaces."""
    import bench

    rows = bench.bench_linalg(quick=True)
    ops = {(r["size"], r["op"], r["dtype"]) for r in rows}
    for size, *_ in bench.QUICK_LINALG_SIZES:
        for op in ("blocked solve", "P P^T", "triangular solve", "cholesky", "inverse product",
                   "inverse product, 4 parts", "vector solves",
                   "vector solves, 128-row block inverses"):
            assert {(size, op, "float32"), (size, op, "float64")} <= ops
    assert all(r["seconds"] > 0 and r["tflops"] > 0 for r in rows)
    f32 = {(r["size"], r["op"]): r["rel_err_vs_float64"] for r in rows if r["dtype"] == "float32"}
    for size, *_ in bench.QUICK_LINALG_SIZES:
        assert 0 < f32[size, "P P^T"] < 1e-5
        assert 0 < f32[size, "blocked solve"] < 10 * f32[size, "triangular solve"]
        # the block form skips only zeros: its float32 error is the one product's
        one, four = f32[size, "inverse product"], f32[size, "inverse product, 4 parts"]
        assert 0 < four < 2 * one and 0 < one < 2 * four
        # the system's vector solves by diagonal-block inverses round like the solves
        tri, blk = f32[size, "vector solves"], f32[size, "vector solves, 128-row block inverses"]
        assert 0 < blk < 10 * tri and 0 < tri < 1e-4


def test_klspi_bench_rows(x64):
    """Both orders in both dtypes; float64's agree to rounding, float32's errors are real."""
    import bench

    rows = bench.bench_klspi(quick=True)
    got = {(r["dtype"], r["order"]): r for r in rows}
    assert set(got) == {(d, o) for d in ("float64", "float32") for o in ("each chunk", "once")}
    assert all(r["seconds"] > 0 and r["m"] > 10 and r["flops"] > 0 for r in rows)
    assert got["float64", "each chunk"]["rel_err_vs_float64"] == 0.0  # the reference itself
    assert got["float64", "once"]["rel_err_vs_float64"] < 1e-10
    assert 0 < got["float32", "each chunk"]["rel_err_vs_float64"] < 1e-2


def test_dpp_bench_rows(x64):
    """Both forms of the last DPP iteration on the same stored samples: solves succeed, the
    kept factor's weights are the refactored ones to rounding, the ratio is the rows' own."""
    import bench

    rows = bench.bench_dpp(quick=True)
    assert [r["form"] for r in rows] == ["refactor", "kept factor"]
    ref, kept = rows
    assert ref["stored_before"] == kept["stored_before"] > 0
    assert kept["batch"] == 500 and kept["stored_after"] == kept["stored_before"] + 500
    assert all(r["solve_ok"] and r["seconds"] > 0 for r in rows)
    assert kept["rel_diff_vs_refactor"] < 1e-8
    assert kept["speedup_vs_refactor"] == ref["seconds"] / kept["seconds"]


def test_lspi_bench_rows(x64, monkeypatch):
    """Every piece once, on a config's own grid; the streamed systems and residual agree with
    the matrix's, the ratios are the rows' own, and the fit's sums add the right pieces."""
    import bench

    monkeypatch.setattr(bench, "QUICK_LSPI_SIZES", [("tiny", "configs/arm4.toml", 256, 128)])
    rows = bench.bench_lspi(quick=True)
    by = {r["part"]: r for r in rows}
    assert list(by) == [
        "grid kernel, one chunk", "state-kernel matrix", "system from the matrix",
        "system, policy from the kernel rows", "system, policy evaluating its own", "LU solve",
        "Bellman residual from the matrix", "Bellman residual, streamed"]
    assert all(r["seconds"] > 0 and r["n"] == 256 and r["state_dim"] == 4 for r in rows)
    for part, ref in (("system, policy from the kernel rows", "system from the matrix"),
                      ("system, policy evaluating its own", "system from the matrix"),
                      ("Bellman residual, streamed", "Bellman residual from the matrix")):
        assert by[part]["rel_diff_vs_matrix"] < 1e-12
        assert by[part]["matrix_speedup"] == by[part]["seconds"] / by[ref]["seconds"]
    t = {p: r["seconds"] for p, r in by.items()}
    matrix, streamed, own = bench.lspi_fit_times(t)
    assert matrix == (t["state-kernel matrix"] + t["system from the matrix"]
                      + t["Bellman residual from the matrix"])
    assert own - streamed == (t["system, policy evaluating its own"]
                              - t["system, policy from the kernel rows"])
    assert bench.lspi_fit_times({"LU solve": 1.0}) is None


def test_bench_stopped_by_sigterm_writes_the_rows_measured(tmp_path):
    """``timeout`` ends a long GPU call with SIGTERM: the JSON then holds every row printed so far
    (marked partial) instead of nothing."""
    import json
    import signal
    import subprocess
    import threading

    out = tmp_path / "bench.json"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "scripts" / "bench.py"), "--quick", "--parts", "linalg",
         "--json", str(out)], stderr=subprocess.PIPE, text=True, cwd=ROOT)
    watchdog = threading.Timer(300, proc.kill)  # a silent child must not hang the suite
    watchdog.start()
    try:
        printed = 0
        for line in proc.stderr:  # stop it once two rows are printed, well before the part ends
            printed += line.lstrip().startswith("linalg ")
            if printed == 2:
                proc.send_signal(signal.SIGTERM)
                break
        rest = proc.stderr.read()
        rc = proc.wait(timeout=120)
    finally:
        watchdog.cancel()
    assert rc == 128 + signal.SIGTERM, rest
    printed += sum(line.lstrip().startswith("linalg ") for line in rest.splitlines())
    data = json.loads(out.read_text())
    assert data["partial"] is True and "stopped by SIGTERM" in rest
    # each printed row is in the file (a row is kept, then printed: a signal between the two
    # leaves one row more than printed)
    assert printed >= 2 and printed <= len(data["rows"]) <= printed + 1
    assert all(r["bench"] == "linalg" and r["seconds"] > 0 for r in data["rows"])


def test_update_inputs_with_a_wider_chunk_hold_the_same_samples(x64):
    """The update benchmark's wide-chunk column streams the same store in fewer, wider chunks:
    the padded store has whole chunks and gives the same P P^T."""
    import jax
    import jax.numpy as jnp

    import bench
    from kdpp_jax.gram import stored_gram

    x = bench.build_update_inputs(jnp.float64, quick=True)
    wide = bench.with_chunk_size(x, 4 * x["chunk"])
    s0, s1 = x["store"], wide["store"]
    assert s1.capacity % wide["chunk"] == 0 and s1.capacity > s0.capacity
    assert int(s1.count) == int(s0.count) and wide["config"].chunk_size == wide["chunk"]
    np.testing.assert_array_equal(s1.obs[:s0.capacity], s0.obs)
    np.testing.assert_array_equal(s1.next_obs[s0.capacity:], 0.0)
    gram = jax.jit(stored_gram, static_argnums=4)
    g0 = gram(x["d"], s0, x["codes"], x["params"], x["chunk"])
    g1 = gram(x["d"], s1, x["codes"], x["params"], wide["chunk"])
    np.testing.assert_allclose(g1, g0, rtol=0, atol=1e-12 * float(jnp.abs(g0).max()))


def test_donated_timing_gives_each_call_its_own_copy():
    """``timeit_donated`` times a function that donates its state, as the training step does:
    every call takes a fresh device copy, so the caller's state survives and each call starts
    from it (a call handed the state itself would delete it, and the next call would fail)."""
    import jax
    import jax.numpy as jnp

    import bench

    seen = []

    def step(state, x):
        return jax.tree_util.tree_map(lambda v: v + x, state)

    f = jax.jit(step, donate_argnums=0)
    state = {"a": jnp.arange(4.0), "b": jnp.ones((2, 2))}
    t, tq = bench.timeit_donated(lambda s, x: seen.append(s) or f(s, x), state, 1.0, repeats=2,
                                 queued=3)
    assert t > 0 and tq > 0
    assert len(seen) == 1 + 2 + 3 and all(s is not state for s in seen)
    assert not any(v.is_deleted() for v in jax.tree_util.tree_leaves(state))
    np.testing.assert_array_equal(state["a"], np.arange(4.0))


@pytest.mark.parametrize("n", [1, 7, 16, 100])
def test_arm_kinematics_forms_equal_the_float64_end_effector(n, rng):
    """Every form of bench_arm_kinematics is the planar forward kinematics (float64 reference),
    N prime, square and 1 included (the blocked form's uneven and trivial blocks)."""
    import jax.numpy as jnp

    import bench_arm_kinematics as bak

    theta = rng.uniform(-np.pi / 2, np.pi / 2, size=(5, n))
    phi = np.cumsum(theta, -1)
    want = np.stack([np.cos(phi).sum(-1), np.sin(phi).sum(-1)], -1) / n
    for name, fn in bak.FORMS.items():
        got = np.asarray(fn(jnp.asarray(theta, jnp.float32)), np.float64)
        np.testing.assert_allclose(got, want, atol=2e-6 * max(1.0, n / 16), err_msg=name)


def test_arm_kinematics_bench_swaps_the_form_and_restores_it():
    import bench_arm_kinematics as bak
    from envs import arm

    rows = bak.run(dofs=(6,), batches=(8,), steps=3, repeats=1, budget_s=0.0)
    assert [r["form"] for r in rows] == list(bak.FORMS)
    assert all(r["steps_per_s"] > 0 and r["batch"] == 8 for r in rows)
    assert rows[0]["returns_rel_diff"] == 0.0  # the cumulative sum is the reference
    assert all(r["returns_rel_diff"] < 1e-5 for r in rows)
    assert arm.end_effector is bak.FORMS["cumsum"]
    with pytest.raises(RuntimeError), bak.arm_kinematics(bak.sequential_sum):
        assert arm.end_effector is bak.sequential_sum
        raise RuntimeError
    assert arm.end_effector is bak.FORMS["cumsum"]


def test_tune_fused_parses_configs_and_sweeps(tmp_path):
    """The fused kernel's sweep: configurations parse (bad ones refused), the library's defaults
    run first and once, every row agrees with the XLA form, and the JSON holds the rows
    (interpreted here: the times mean nothing)."""
    import json

    import tune_fused as tf

    assert tf.parse_config("128x64:4:1") == (128, 64, 4, 1)
    assert tf.parse_config("64x32") == (64, 32, None, None)
    assert tf.parse_config("64x32:-:2").label() == "64x32:-:2"
    for bad in ("12x", "64x64:4:1:2", "0x64", "64x64:0", "ax64"):
        with pytest.raises(ValueError, match="STATESxPOINTS"):
            tf.parse_config(bad)
    out = tmp_path / "tune.json"
    assert tf.main(["--quick", "--configs", "32x16:4:1,128x64:4:1", "--json", str(out)]) == 0
    saved = json.loads(out.read_text())
    rows = saved["rows"]
    assert [r["default"] for r in rows] == [True, False]  # 128x64:4:1 is the default: not twice
    assert (rows[1]["states"], rows[1]["points"], rows[1]["num_warps"]) == (32, 16, 4)
    assert all(r["rel_err_vs_float32"] < 1e-5 and r["seconds"] > 0 for r in rows)
    assert saved["precision"] == "tf32x3" and saved["actions"] == 41


def test_cholesky_bench_forms_agree_with_numpy(tmp_path):
    """Every Cholesky form of bench_cholesky factors the learner-like system (one and a vmapped
    batch) to numpy's factor; single-block forms are skipped; bad sizes are refused."""
    import json

    import bench_cholesky as bc

    seen = []
    rows = bc.run({"one": (80, 1), "three": (80, 3)}, blocks=(32, 128), repeats=1,
                  log=lambda s: None, on_row=lambda rs: seen.append(len(rs)))
    assert seen == list(range(1, 9))  # each row reported as it lands (a cut run keeps them)
    forms = {r["form"] for r in rows}
    assert forms == {"xla", "left-looking 32", "right-looking, solves 32",
                     "right-looking, products 32"}  # 128 >= C: one call, not timed again
    assert len(rows) == 8 and all(r["rel_err_vs_numpy"] < 1e-12 for r in rows)
    out = tmp_path / "c.json"
    assert bc.main(["--quick", "--sizes", "small", "--json", str(out)]) == 0
    saved = json.loads(out.read_text())
    assert {r["size"] for r in saved["rows"]} == {"small"} and saved["partial"] is False
    with pytest.raises(SystemExit):
        bc.main(["--quick", "--sizes", "huge"])


def test_checkpoint_bench_writes_both_formats_and_checks_them(tmp_path, capsys):
    """bench_checkpoint on a small synthetic state: both formats read back bit for bit, format 2
    is the smaller, from a checkpoint file too; bad input is refused."""
    import json

    import bench_checkpoint as bck

    from kdpp_jax.checkpoint import save_checkpoint

    out = tmp_path / "ck.json"
    bck.main(["--synthetic", "--seeds", "2", "--capacity", "128", "--points", "70", "--samples",
              "300", "--store", "1000", "--inverse", "--rounds", "1", "--json", str(out)])
    saved = json.loads(out.read_text())
    assert saved["sizes"]["format 2"] < 0.5 * saved["sizes"]["format 1"]
    assert "both read back bit for bit" in capsys.readouterr().out
    leaves = bck.synthetic_leaves(1, 128, 100, 10, 64, False)
    path = save_checkpoint(tmp_path / "run", leaves, 1, [None], {}, {})
    bck.main([str(path), "--rounds", "1", "--json", str(out)])
    assert json.loads(out.read_text())["source"] == str(path)
    with pytest.raises(SystemExit):
        bck.main(["--synthetic", "--points", "5000"])
    with pytest.raises(SystemExit):
        bck.main([])


def test_checkpoint_bench_from_the_device_trims_there(tmp_path, capsys, monkeypatch, restore_x64):
    """bench_checkpoint --device: the third variant's large leaves are trimmed on the device (the
    host copy smaller), and all three read back bit for bit."""
    import json

    import bench_checkpoint as bck

    from kdpp_jax import checkpoint as ckm

    monkeypatch.setattr(ckm, "TRIM_MIN_BYTES", 1)
    monkeypatch.setattr(ckm, "TRIM_UNIT", 16)
    trimmed = []
    monkeypatch.setattr(bck, "trimmed_host_copy", lambda leaves: trimmed.append(
        ckm._trimmed_on_device(leaves)) or trimmed[-1])
    out = tmp_path / "ck.json"
    bck.main(["--synthetic", "--seeds", "2", "--capacity", "128", "--points", "70", "--samples",
              "300", "--store", "1000", "--inverse", "--device", "--rounds", "1", "--json",
              str(out)])
    saved = json.loads(out.read_text())
    assert saved["sizes"]["format 2, trimmed"] == saved["sizes"]["format 2"]
    assert all(len(t["copy"]) == 1 for t in saved["times"].values())
    host = trimmed[0]
    assert [h.box.shape for h in host if isinstance(h, ckm.Trimmed)][:3] == [(2, 80, 80)] * 3
    assert "all read back bit for bit" in capsys.readouterr().out


def test_profile_reads_instructions_and_stacks_from_hlo_text():
    """profile_iteration's HLO parsing: tuple shapes and opcodes, the stack-frame tables as
    jaxlib writes them (each parent named one past its id, a root's as 1) and in the other
    convention (ids as written, 0 for none), the older one-line source metadata, container
    opcodes, GPU events of another program left out."""
    import profile_iteration as pi

    text = "\n".join([
        "HloModule m", "", "FileNames", '1 "/x/kdpp_jax/gram.py"', '2 "/x/kdpp_jax/learner.py"', "",
        "FunctionNames", '1 "fn"', '2 "Learner._iteration"', "",
        "FileLocations", "1 {file_name_id=1 function_name_id=1 line=117 end_line=117}",
        "2 {file_name_id=2 function_name_id=2 line=597 end_line=597}", "",
        "StackFrames", "1 {file_location_id=2 parent_frame_id=1}",
        "2 {file_location_id=1 parent_frame_id=2}", "",
        "ENTRY %main {",
        '  %dot.1 = f64[256,128]{1,0} dot(%a, %b), metadata={op_name="jit(f)/dot_general" '
        'stack_frame_id=2}',
        "  %while.3 = (s32[], f64[4]{0}) while(%t), condition=%c, body=%b",
        '  ROOT %add.2 = f64[4]{0} add(%x, %y), metadata={op_name="jit(f)/add" '
        'source_file="/x/kdpp_jax/kernels.py" source_line=105}', "}"])
    ins = pi.hlo_instructions(text)
    assert ins["dot.1"]["shape"] == "f64[256,128]{1,0}" and ins["dot.1"]["opcode"] == "dot"
    assert ins["dot.1"]["stack"] == [("gram.py", 117, "fn"), ("learner.py", 597,
                                                              "Learner._iteration")]
    direct = text.replace("parent_frame_id=1}", "parent_frame_id=0}").replace(
        "parent_frame_id=2}", "parent_frame_id=1}")
    assert pi.hlo_instructions(direct)["dot.1"]["stack"] == ins["dot.1"]["stack"]
    assert ins["while.3"]["shape"] == "(s32[], f64[4]{0})" and ins["while.3"]["opcode"] == "while"
    assert ins["add.2"]["stack"] == [("kernels.py", 105, "")] and ins["add.2"]["opcode"] == "add"
    events = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/host:CPU"}}] + [
        {"ph": "X", "pid": 1, "name": n, "dur": d} for n, d in
        [("dot.1", 5.0), ("dot.1", 3.0), ("while.3", 100.0), ("end: dot.1", 1.0), ("add.2", 2.0)]]
    kernels = pi.device_events(events, ins)  # the while's thunk holds its body's: left out
    assert sorted(kernels) == [("add.2", "add.2", 2.0), ("dot.1", "dot.1", 3.0),
                               ("dot.1", "dot.1", 5.0)]
    rows = pi.kernel_table(kernels, ins)
    assert rows[0]["hlo"] == "dot.1" and rows[0]["calls"] == 2 and rows[0]["seconds"] == 8e-6
    assert rows[0]["source"] == "gram.py:117 fn"
    assert rows[0]["phase"] == "learner.py:597 Learner._iteration" and rows[1]["phase"] == ""
    assert pi.summed_by(rows, "phase")[0] == dict(where="learner.py:597 Learner._iteration",
                                                  seconds=8e-6, calls=2)
    gpu = [{"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/device:GPU:0"}},
           {"ph": "X", "pid": 2, "name": "sm90_gemm", "dur": 7.0,
            "args": {"hlo_op": "dot.1", "hlo_module": "jit_step"}},
           {"ph": "X", "pid": 2, "name": "rng", "dur": 4.0,
            "args": {"hlo_op": "add.2", "hlo_module": "jit_keys"}}]
    assert pi.device_events(events + gpu, ins, "jit_step") == [("sm90_gemm", "dot.1", 7.0)]
    assert len(pi.device_events(events + gpu, ins)) == 2  # GPU first; no module: every one


def test_profile_iteration_attributes_an_iteration_to_the_library(x64, tmp_path, monkeypatch):
    """One traced iteration of a small arm run: kernels found, no container counted, most of
    the time attributed to the library's lines, the regression line of the iteration among the
    phases; the CLI writes its JSON, turns XLA's GPU command buffers off unless told (a user's own
    setting of that flag kept) and refuses bad counts."""
    import json
    import os

    import profile_iteration as pi

    small = ["kdpp.num_trajectories=4", "kdpp.steps_per_trajectory=10",
             "kdpp.dictionary_capacity=256"]
    monkeypatch.delenv("XLA_FLAGS", raising=False)  # restored after the test
    p = pi.profile(ROOT / "configs" / "arm4.toml", seeds=1, warmup=1, overrides=small)
    assert p["kernel_count"] > 100 and p["busy_seconds"] > 0
    assert not any(r["hlo"].startswith("while") for r in p["kernels"])
    attributed = sum(r["seconds"] for r in p["sources"] if r["where"])
    assert attributed > 0.5 * p["busy_seconds"]
    phases = {pi.code_at(r["where"]): r["seconds"] for r in p["phases"] if r["where"]}
    assert any("regression_on_block" in code and t > 0 for code, t in phases.items())
    out = tmp_path / "p.json"
    assert pi.main([str(ROOT / "configs" / "arm4.toml"), "--warmup", "1", "--top", "3",
                    "--json", str(out)] + [a for s in small for a in ("--set", s)]) == 0
    assert json.loads(out.read_text())["seeds"] == 1
    assert os.environ["XLA_FLAGS"].split()[-1] == pi.NO_COMMAND_BUFFERS
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_enable_command_buffer=FUSION")
    pi.without_command_buffers()
    assert os.environ["XLA_FLAGS"] == "--xla_gpu_enable_command_buffer=FUSION"
    with pytest.raises(SystemExit):
        pi.main([str(ROOT / "configs" / "arm4.toml"), "--seeds", "0"])


def test_e2e_command_is_kdpp_train_without_a_compile_cache(tmp_path):
    """bench.py's e2e rows run kdpp-train with a command line kdpp-train accepts, without the
    persistent compilation cache (its first iteration must be a compilation) and with the row's
    overrides."""
    import bench

    from kdpp_jax.train import parse_args

    cmd = bench.e2e_command("configs/arm4.toml", 10, tmp_path / "o", ["kdpp.max_iterations=3"])
    assert cmd[1:3] == ["-m", "kdpp_jax.train"]
    args = parse_args(cmd[3:])
    assert args.no_compile_cache and args.compile_cache is None
    assert (args.seeds, args.checkpoint_every, args.set) == (10, 0, ["kdpp.max_iterations=3"])
