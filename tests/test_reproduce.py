"""scripts/reproduce.py on a tiny grid: rows match the runs' summaries, a failing combination does
not stop the grid, the results.md block is replaced (not duplicated), and the figures exist."""

import json
import re
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "reproduce.py"
BEGIN, END = "<!-- reproduce:begin -->", "<!-- reproduce:end -->"
TITLE = "## The arm: Section IV reproduction"
LABEL = {"kdpp": "KDPP", "klspi": "KLSPI", "dpp": "DPP", "lspi": "LSPI"}
# One learner that runs (KDPP) and one that stops as intractable (DPP). KLSPI runs through
# kdpp-train exactly as KDPP does (tests/test_baselines.py runs it end to end); in this grid it
# would only add a compilation, about 15 s on 2 cores. LSPI stops as intractable by DPP's path
# (its own report: test_baselines.py::test_kdpp_train_reports_intractable_and_bad_names); here it
# would only add two processes, about 6 s.
ALGOS = ["kdpp", "dpp"]
# 2 iterations of 5-step trajectories. A capacity of 64 is below the 20 x 5 samples one arm4
# iteration adds but above arm10_10x50's 10 x 5, so arm4 fails in kdpp-train's config check and
# arm10_10x50 runs: a failure that comes first in the grid and must not stop it. DPP gets a
# memory limit it exceeds, so it stops as intractable, in about a second.
TINY = ["--seeds", "2", "--set", "kdpp.max_iterations=2", "--set", "kdpp.steps_per_trajectory=5",
        "--set", "kdpp.test_steps=5", "--set", "kdpp.dictionary_capacity=64",
        "--set", "kdpp.chunk_size=64", "--set", "algo.max_dual_gb=1e-6"]


def reproduce(*args, timeout=300):
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout)


def table_rows(md: str, arm: str) -> dict:
    """``{label: cells}`` of the table under the ``(`arm`)`` heading of the reproduce block."""
    block = md.split(BEGIN, 1)[1].split(END, 1)[0]
    section = re.split(r"^### ", block, flags=re.M)
    (text,) = [s for s in section if s.splitlines()[0].endswith(f"(`{arm}`)")]
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]
        if cells and cells[0] in LABEL.values():
            rows[cells[0]] = cells
    return rows


def without_section(md: str) -> str:
    start = md.index(TITLE)
    end = md.index(END) + len(END) + 2  # the markers' section and the blank line after it
    return md[:start] + md[end:]


def outside_markers(md: str) -> tuple[str, str]:
    return md[:md.index(BEGIN)], md[md.index(END):]


def unchanged_but_the_section(md: str, original: str) -> bool:
    """Only the generated block differs from ``original`` (which may not have the section yet)."""
    if BEGIN in original:
        return outside_markers(md) == outside_markers(original)
    return without_section(md) == original


def is_png(path: Path) -> bool:
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def check_row(cells, summary, metrics_path):
    if summary.get("status") == "intractable":
        assert cells[1].startswith("intractable") and summary.get("reason", "") in cells[1]
        return
    its = [s for s in summary["iterations_to_success"] if s is not None]
    assert cells[1] == f"{len(its)}/{summary['seeds']}"
    rewards = [r for r in summary["final_reward"] if r is not None]
    assert cells[3] == format(float(np.median(rewards)), ".3g")
    if summary.get("algo", "kdpp") in ("kdpp", "klspi"):
        d = summary["dictionary_size"]
        assert cells[4] == f"{np.mean(d):.0f} ({min(d):.0f}-{max(d):.0f})"
    walls = {}
    for line in metrics_path.read_text().splitlines():
        r = json.loads(line)
        walls.setdefault(r["iteration"], r["wall_s"])
    want = f"{np.median(list(walls.values())):.3g} ({summary['wall_s_per_iteration']:.3g})"
    assert cells[5] == want


def test_reproduce_grid(tmp_path):
    pytest.importorskip("matplotlib")
    # the premise of TINY's capacity: arm4 gathers 20 trajectories, arm10_10x50 10
    assert tomllib.loads((ROOT / "configs/arm4.toml").read_text())["kdpp"]["num_trajectories"] == 20
    assert tomllib.loads((ROOT / "configs/arm10_10x50.toml").read_text())["kdpp"][
        "num_trajectories"] == 10
    docs, out_root = tmp_path / "docs", tmp_path / "runs"
    docs.mkdir()
    original = (ROOT / "docs" / "results.md").read_text()
    shutil.copy(ROOT / "docs" / "results.md", docs / "results.md")
    common = ["--out-root", str(out_root), "--docs", str(docs)]

    proc = reproduce("--only", "arm4,arm10_10x50", "--algos", ",".join(ALGOS), *TINY, *common)
    assert proc.returncode == 0, proc.stderr
    n = 2 * len(ALGOS)
    assert f"[1/{n}] arm4-kdpp: failed" in proc.stderr
    assert f"[{len(ALGOS) + 1}/{n}] arm10_10x50-kdpp: ok" in proc.stderr  # the grid went on
    record = json.loads((out_root / "arm4-kdpp" / "reproduce.json").read_text())
    assert record["status"] == "failed" and record["returncode"] == 2
    assert "dictionary_capacity" in record["reason"]

    md = (docs / "results.md").read_text()
    assert md.count(BEGIN) == md.count(END) == md.count(TITLE) == 1
    assert md.index(TITLE) < md.index("## The hand")
    assert unchanged_but_the_section(md, original)  # nothing else in the file changed
    assert table_rows(md, "arm4")["KDPP"][1].startswith(
        "failed: kdpp-train: error: kdpp.dictionary_capacity")
    rows = json.loads((out_root / "grid.json").read_text())["rows"]
    grid = {(r["arm"], r["algo"]): r for r in rows}
    rows = table_rows(md, "arm10_10x50")
    for algo in ALGOS:
        run = out_root / f"arm10_10x50-{algo}"
        summary = json.loads((run / "summary.json").read_text())
        check_row(rows[LABEL[algo]], summary, run / "metrics.jsonl")
        row = grid[("arm10_10x50", algo)]
        if algo == "dpp":
            assert row["status"] == summary["status"] == "intractable"
        else:
            assert row["status"] == "ok" and row["seeds"] == summary["seeds"] == 2
            assert row["dictionary_size_mean"] == pytest.approx(np.mean(summary["dictionary_size"]))
            assert row["s_per_iteration"] == summary["wall_s_per_iteration"]
    assert grid[("arm4", "kdpp")]["status"] == "failed"
    assert rows["KLSPI"][1] == rows["LSPI"][1] == "not run"  # left out: the table says so
    assert is_png(docs / "repro_learning_curves.png") and is_png(docs / "repro_dictionary_size.png")

    # a person's note survives; a second report replaces the block instead of adding one
    cells = table_rows(md, "arm10_10x50")["KDPP"]
    line = "| " + " | ".join(cells) + " |"
    assert line in md
    noted = "| " + " | ".join(cells[:-1] + ["a note"]) + " |"  # the "why it differs" cell
    (docs / "results.md").write_text(md.replace(line, noted))
    again = reproduce("--report-only", *common)
    assert again.returncode == 0, again.stderr
    md2 = (docs / "results.md").read_text()
    assert md2.count(BEGIN) == md2.count(END) == md2.count(TITLE) == 1
    assert unchanged_but_the_section(md2, original)
    assert table_rows(md2, "arm10_10x50")["KDPP"][-1] == "a note"

    # a resumed grid reuses a finished run without running it again
    summary_path = out_root / "arm10_10x50-kdpp" / "summary.json"
    stamp = summary_path.stat().st_mtime_ns
    reuse = reproduce("--only", "arm10_10x50", "--algos", "kdpp", "--skip-existing", *TINY, *common)
    assert reuse.returncode == 0, reuse.stderr
    assert "arm10_10x50-kdpp: exists, reused (ok)" in reuse.stderr
    assert "running" not in reuse.stderr and summary_path.stat().st_mtime_ns == stamp


def _fake_run(run: Path, summary: dict, iterations: int = 0) -> None:
    run.mkdir(parents=True)
    (run / "summary.json").write_text(json.dumps(summary))
    if iterations:
        rows = [{"iteration": t, "seed": s, "final_reward": -50.0 / (t + 1), "test_return": -1.0,
                 "success": False, "dictionary_size": 10 * t, "wall_s": 0.5 + t}
                for t in range(iterations) for s in range(2)]
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_report_renders_baselines_and_intractable_runs(tmp_path):
    """The summary fields the baselines add (algo, feature_count, peak memory, intractable)."""
    pytest.importorskip("matplotlib")
    out_root, docs = tmp_path / "runs", tmp_path / "docs"
    base = {"seeds": 2, "success_rate": 0.5, "iterations_to_success": [3, None],
            "final_reward": [-0.5, -4.0], "iterations_run": 3, "wall_s": 6.0,
            "wall_s_per_iteration": 2.0, "device": "cpu: test", "peak_memory_bytes": 1.5e9,
            "peak_memory_kind": "host RSS"}
    _fake_run(out_root / "arm4-lspi", {**base, "algo": "lspi", "feature_count": 531441,
                                       "dictionary_size": [400, 420]}, iterations=3)
    _fake_run(out_root / "arm4-dpp", {"algo": "dpp", "status": "intractable", "seeds": 2,
                                      "reason": "531441 features need 2.3 TB",
                                      "feature_count": 531441, "dual_size": 30000,
                                      "dual_bytes": 2.1e10, "device": "cpu: test"})
    _fake_run(out_root / "arm4-klspi", {**base, "algo": "kdpp", "dictionary_size": [5, 6]})
    proc = reproduce("--report-only", "--out-root", str(out_root), "--docs", str(docs))
    assert proc.returncode == 0, proc.stderr
    md = (docs / "results.md").read_text()
    assert md.startswith("# Results") and md.count(BEGIN) == 1
    rows = table_rows(md, "arm4")
    assert rows["LSPI"][1:6] == ["1/2", "3.0 (3-3)", "-2.25", "531441 primal; dual basis 410",
                                 "1.5 (2)"]
    assert rows["LSPI"][6] == "1.5 GB (host RSS)"
    assert rows["DPP"][1] == "intractable: 531441 features need 2.3 TB"
    assert rows["DPP"][4] == "531441 primal; dual basis 30000"
    assert rows["DPP"][6] == "about 21 GB needed (dual system, estimated)"
    assert rows["KLSPI"][1].startswith("failed: summary.json reports algo 'kdpp'")
    assert rows["KDPP"][1] == "not run"
    assert "531441 RBFs" in rows["DPP"][7] and rows["DPP"][8] == ""
    assert "- machine: cpu: test" in md
    assert is_png(docs / "repro_learning_curves.png") and is_png(docs / "repro_dictionary_size.png")


def test_report_counts_the_seed_iterations_a_fault_kept(tmp_path):
    """A run whose solves failed says so in its success cell: the seed-iterations with a
    numerical fault in summary.json against those of metrics.jsonl; a run without faults does
    not."""
    pytest.importorskip("matplotlib")
    out_root, docs = tmp_path / "runs", tmp_path / "docs"
    base = {"seeds": 2, "success_rate": 0.0, "iterations_to_success": [None, None],
            "final_reward": [-30.0, -40.0], "iterations_run": 3, "wall_s": 6.0,
            "wall_s_per_iteration": 2.0, "device": "cpu: test", "feature_count": 531441,
            "dictionary_size": [2000, 2000]}
    # two quantities at one seed-iteration count once (LSPI reports both for one bad solution)
    faults = [{"seed": 0, "iteration": t, "quantity": q} for t, q in
              ((1, "solve"), (2, "DPP targets"), (2, "solve"))]
    _fake_run(out_root / "arm4-dpp", {**base, "algo": "dpp", "numerical_faults": faults},
              iterations=3)
    _fake_run(out_root / "arm4-lspi", {**base, "algo": "lspi", "numerical_faults": []},
              iterations=3)
    proc = reproduce("--report-only", "--out-root", str(out_root), "--docs", str(docs))
    assert proc.returncode == 0, proc.stderr
    rows = table_rows((docs / "results.md").read_text(), "arm4")
    assert rows["DPP"][1] == ("0/2 (2 of 6 seed-iterations kept their state: non-finite solve or "
                              "targets)")
    assert rows["LSPI"][1] == "0/2"


def test_command_line_errors():
    for args, message in ((["--only", "arm100"], "needs --stretch"),
                          (["--only", "arm7"], "unknown arm7"), (["--algos", "ppo"], "unknown ppo"),
                          (["--seeds", "0"], "--seeds must be >= 1")):
        proc = reproduce(*args, "--report-only", timeout=60)
        assert proc.returncode == 2 and message in proc.stderr, (args, proc.stderr)


def test_a_run_past_its_timeout_is_recorded_as_failed(tmp_path):
    pytest.importorskip("matplotlib")
    # SIGTERM at 0.5 s, most likely during kdpp-train's start-up (before its handler is in
    # place: it ends at once), else after its first iteration with a checkpoint
    proc = reproduce("--only", "arm10_10x50", "--algos", "kdpp", "--timeout", "0.5", *TINY,
                     "--out-root", str(tmp_path / "runs"), "--docs", str(tmp_path / "docs"))
    assert proc.returncode == 0, proc.stderr
    record = json.loads((tmp_path / "runs" / "arm10_10x50-kdpp" / "reproduce.json").read_text())
    assert record["status"] == "failed" and record["reason"] in (
        "timed out after 0.5 s",
        "timed out after 0.5 s; stopped with its checkpoint (continue with --resume)")
    assert "timed out after 0.5 s" in (tmp_path / "docs" / "results.md").read_text()


def test_a_kill_after_the_grace_says_how_long_an_iteration_took(tmp_path):
    """A run killed after its grace stopped mid-iteration: the reason names its longest
    iteration where that exceeds the grace (the arm40 LSPI run lost five iterations so)."""
    module = _reproduce_module()
    run = tmp_path / "run"
    run.mkdir()
    rows = [{"iteration": 0, "seed": 0, "wall_s": 3.0}, {"iteration": 1, "seed": 0, "wall_s": 29.4}]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + "{torn")
    assert module.grace_hint(run, 25.0) == ("; its iterations took up to 29 s: a --grace above "
                                            "that lets it stop after the iteration in progress "
                                            "with its checkpoint")
    assert module.grace_hint(run, 60.0) == ""
    assert module.grace_hint(tmp_path / "none", 25.0) == ""


def _reproduce_module():
    sys.path.insert(0, str(ROOT / "scripts"))
    import reproduce as module

    return module


# A child that says when its SIGTERM handler is in place, then waits; on SIGTERM it exits 143 (as
# kdpp-train does after saving its checkpoint), or ignores it with IGNORE set.
CHILD = """
import os, signal, sys, time
if os.environ.get("IGNORE"):
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
else:
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
open(sys.argv[1], "w").close()
time.sleep(60)
"""


@pytest.mark.parametrize("ignore", [False, True])
def test_a_timeout_sends_sigterm_then_kills_after_the_grace(tmp_path, monkeypatch, ignore):
    module = _reproduce_module()
    ready = tmp_path / "ready"
    if ignore:
        monkeypatch.setenv("IGNORE", "1")
    with open(tmp_path / "out", "w") as out, open(tmp_path / "err", "w") as err:
        t0 = time.perf_counter()
        rc, reason = module.run_subprocess([sys.executable, "-c", CHILD, str(ready)], out, err,
                                           timeout=4.0, grace=1.0)
        elapsed = time.perf_counter() - t0
    assert ready.exists()  # the signal came after the handler was in place
    assert elapsed < 30
    if ignore:  # still running after the grace: killed
        assert rc is None and reason == ("timed out after 4 s; killed 1 s later (no checkpoint "
                                         "of the last iterations)")
    else:
        assert rc == 143 and reason == "timed out after 4 s"


def test_run_subprocess_returns_the_exit_code_within_the_timeout(tmp_path):
    module = _reproduce_module()
    with open(tmp_path / "out", "w") as out, open(tmp_path / "err", "w") as err:
        assert module.run_subprocess([sys.executable, "-c", "raise SystemExit(3)"], out, err,
                                     timeout=60.0, grace=1.0) == (3, None)
        assert module.run_subprocess([sys.executable, "-c", "pass"], out, err, timeout=None,
                                     grace=1.0) == (0, None)


def _without_wall(path: Path) -> list[dict]:
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def test_resume_continues_a_stopped_combination_from_its_checkpoint(tmp_path):
    """A combination stopped after iteration 1 of 2 (its checkpoint kept, as a timeout leaves it)
    is continued by --resume: the same metrics and summary as the whole run, and the record adds
    the attempts' times."""
    pytest.importorskip("matplotlib")
    module = _reproduce_module()
    runs = tmp_path / "runs"
    run_dir = runs / "arm10_10x50-kdpp"
    sets = [TINY[i + 1] for i, a in enumerate(TINY) if a == "--set"]
    argv = module.train_command(module.ARM_BY_NAME["arm10_10x50"], "kdpp", 2, run_dir, sets,
                                runnable=True) + ["--checkpoint-every", "1"]
    whole = subprocess.run(argv, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert whole.returncode == 0, whole.stderr
    metrics, summary = _without_wall(run_dir / "metrics.jsonl"), json.loads(
        (run_dir / "summary.json").read_text())
    # as a run stopped after iteration 1 leaves its directory
    (run_dir / "ckpt-00002.npz").unlink()
    (run_dir / "summary.json").unlink()
    (run_dir / "reproduce.json").write_text(json.dumps(
        {"status": "failed", "reason": "timed out after 5 s", "elapsed_s": 5.0}))
    proc = reproduce("--resume", "--only", "arm10_10x50", "--algos", "kdpp", *TINY,
                     "--out-root", str(runs), "--docs", str(tmp_path / "docs"))
    assert proc.returncode == 0, proc.stderr
    assert "continuing" in proc.stderr and "--resume" in proc.stderr
    record = json.loads((run_dir / "reproduce.json").read_text())
    assert record["status"] == "ok" and record["attempts_s"][0] == 5.0
    assert record["elapsed_s"] == pytest.approx(sum(record["attempts_s"]))
    assert "--out" in record["command"]  # the docs show the command of a whole run
    assert _without_wall(run_dir / "metrics.jsonl") == metrics
    resumed = json.loads((run_dir / "summary.json").read_text())
    for key in ("iterations_to_success", "final_reward", "dictionary_size", "seeds"):
        assert resumed[key] == summary[key], key


def test_a_run_of_seed_sub_runs_counts_as_resumable(tmp_path):
    """--resume continues a run whose seeds run one after another (DPP with the kept factor)
    once a sub-run completed or checkpointed, though its directory has no checkpoint itself."""
    module = _reproduce_module()
    run_dir = tmp_path / "arm10-dpp"
    (run_dir / "seed-00").mkdir(parents=True)
    assert not module.has_checkpoint(run_dir)
    (run_dir / "seed-00" / "summary.json").write_text("{}")
    assert module.has_checkpoint(run_dir)
    (run_dir / "seed-00" / "summary.json").unlink()
    (run_dir / "seed-00" / "ckpt-00003.npz").write_bytes(b"")
    assert module.has_checkpoint(run_dir)


def test_time_per_iteration_of_seeds_run_in_turn_sums_the_seeds(tmp_path):
    """A batched run's rows share each iteration's time; a run of one-seed sub-runs has each
    seed's own, and its iteration of every seed is their sum (seeds that stopped add nothing)."""
    module = _reproduce_module()
    # (seed, iteration, wall_s): seed 0 ran iterations 0-2, seed 1 succeeded after 0-1; a
    # repeated row (a resumed sub-run's) counts once
    rows = [(0, 0, 2.0), (0, 1, 3.0), (0, 1, 3.0), (0, 2, 11.0), (1, 0, 5.0), (1, 1, 7.0)]
    lines = [json.dumps({"seed": s, "iteration": t, "wall_s": w}) for s, t, w in rows]
    (tmp_path / "metrics.jsonl").write_text("\n".join(lines + ["{broken"]) + "\n")
    assert module.iteration_wall_times(tmp_path) == [2.0, 3.0, 11.0]
    assert module.iteration_wall_times(tmp_path, seeds_in_turn=True) == [7.0, 10.0, 11.0]
    summary = {"seeds": 2, "iterations_to_success": [2, None], "final_reward": [-0.5, -9.0],
               "wall_s": 28.0, "wall_s_per_iteration": 28.0 / 3}
    assert module.summary_numbers(summary, tmp_path)["s_per_iteration_median"] == 3.0
    summary["seeds_run"] = "one after another"
    assert module.summary_numbers(summary, tmp_path)["s_per_iteration_median"] == 10.0


def test_a_note_survives_a_row_with_a_stray_cell(capsys):
    """A hand edit that left an empty cell before the note ("... ||") keeps the note, with a
    warning; a well-formed row reads as before, and a row without a note gives none."""
    module = _reproduce_module()
    dashes = ["-"] * 6
    rows = ["| DPP | " + " | ".join(dashes + ["paper", "", "a note"]) + " |",
            "| LSPI | " + " | ".join(dashes + ["paper", "another \\| note"]) + " |",
            "| KDPP | " + " | ".join(dashes + ["paper", ""]) + " |"]
    text = "\n".join([module.BEGIN, "### 40 DOF (`arm40`)", "", *rows, module.END])
    assert module.previous_why(text) == {("arm40", "dpp"): "a note",
                                         ("arm40", "lspi"): "another | note"}
    err = capsys.readouterr().err
    assert "arm40 DPP row" in err and "10 cells, not 9" in err and "LSPI" not in err
