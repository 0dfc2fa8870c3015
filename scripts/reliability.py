"""Fault trials for ``kdpp-train``: random SIGKILLs with resume, and bad inputs.

    python scripts/reliability.py [--trials 8] [--out docs/reliability.md]

1. Runs a small 4-DOF config once uninterrupted, then ``--trials`` times: starts the same run,
   waits for its first checkpoint (before it, there is nothing to resume: compilation), kills it
   with SIGKILL at a uniformly random moment between then and the uninterrupted run's end, resumes
   it with ``--resume``, and compares every per-iteration metric except wall time with the
   uninterrupted run.
2. Feeds a list of bad configs and command lines to ``kdpp-train`` and records the exit code and
   the message.
3. Scans the run records in ``docs/runs/`` for non-finite targets or failed solves.

Writes a Markdown report with the CPU it ran on.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))
# heavy enough (about a second per iteration on 2 cores) that a random kill lands mid-run
SMALL = """[env]
name = "arm"
num_joints = 4

[kdpp]
num_trajectories = 20
steps_per_trajectory = 30
test_steps = 30
max_iterations = 8
dictionary_capacity = 1024
chunk_size = 512
"""

BAD = [
    ("missing file", ["no/such.toml"]),
    ("malformed TOML", ["@MALFORMED"]),
    ("unknown section", ["@GOOD", "--set", "kdppp.eta=1e-3"]),
    ("unknown key", ["@GOOD", "--set", "kdpp.gama=0.9"]),
    ("wrong type", ["@GOOD", "--set", "kdpp.num_trajectories=2.5"]),
    ("gamma outside (0, 1)", ["@GOOD", "--set", "kdpp.gamma=1.0"]),
    ("negative TOL", ["@GOOD", "--set", "kdpp.tol=-1e-4"]),
    ("negative sigma", ["@GOOD", "--set", "kdpp.sigma=-0.01"]),
    ("zero trajectories", ["@GOOD", "--set", "kdpp.num_trajectories=0"]),
    ("capacity below one iteration", ["@GOOD", "--set", "kdpp.dictionary_capacity=10"]),
    ("infinite eta", ["@GOOD", "--set", "kdpp.eta=inf"]),
    ("unknown env key", ["@GOOD", "--set", "env.num_jonts=4"]),
    ("impossible env value", ["@GOOD", "--set", "env.num_joints=0"]),
    ("bad target shape", ["@GOOD", "--set", "env.target=[1.0, 2.0, 3.0]"]),
    ("unknown environment", ["@GOOD", "--set", "env.name='cartpole'"]),
    ("malformed --set", ["@GOOD", "--set", "kdpp.eta"]),
    ("output path is a file", ["@GOOD", "--out", "@FILE"]),
    ("unwritable output directory", ["@GOOD", "--out", "/proc/kdpp-out"]),
    ("resume from a missing directory", ["--resume", "no/such/dir"]),
    ("negative --checkpoint-every", ["@GOOD", "--checkpoint-every", "-1"]),
]


def kdpp_train(args, **kw):
    return subprocess.run([sys.executable, "-m", "kdpp_jax.train", *map(str, args)],
                          capture_output=True, text=True, env=ENV, **kw)


def rows(out: Path):
    keep = []
    for line in (out / "metrics.jsonl").read_text().splitlines():
        r = json.loads(line)
        r.pop("wall_s")
        keep.append(r)
    return keep


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip() + f" ({os.cpu_count()} cores)"
    return "unknown CPU"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "docs" / "reliability.md"))
    args = p.parse_args(argv)
    rng = random.Random(args.seed)
    tmp = Path(tempfile.mkdtemp(prefix="kdpp-reliability-"))
    cfg = tmp / "small.toml"
    cfg.write_text(SMALL)

    def start(out):
        return subprocess.Popen([sys.executable, "-m", "kdpp_jax.train", str(cfg), "--seeds", "2",
                                 "--out", str(out), "--quiet"], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, env=ENV)

    def wait_first_checkpoint(proc, out):
        while not (out / "ckpt-00001.npz").exists() and proc.poll() is None:
            time.sleep(0.005)
        return time.perf_counter()

    ref_proc = start(tmp / "ref")
    t_first = wait_first_checkpoint(ref_proc, tmp / "ref")
    assert ref_proc.wait(timeout=600) == 0
    duration = time.perf_counter() - t_first  # from the first checkpoint to the end
    want = rows(tmp / "ref")

    trials = []
    for k in range(args.trials):
        out = tmp / f"trial{k}"
        kill_at = rng.uniform(0.0, duration)
        proc = start(out)
        wait_first_checkpoint(proc, out)
        time.sleep(kill_at)
        finished_first = proc.poll() is not None
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        saved = sorted(p.name for p in out.glob("ckpt-*.npz")) if out.exists() else []
        if saved:
            res = kdpp_train(["--resume", out, "--quiet"], timeout=600)
        else:  # killed before the first checkpoint: nothing to resume, start again
            res = kdpp_train([cfg, "--seeds", 2, "--out", out, "--quiet"], timeout=600)
        ok = res.returncode == 0 and rows(out) == want
        trials.append({"kill_s": kill_at, "checkpoints_before_kill": saved,
                       "finished_before_kill": finished_first, "returncode": res.returncode,
                       "identical": ok})
        print(f"trial {k}: kill at {kill_at:.1f} s, checkpoints {saved}, identical {ok}",
              file=sys.stderr)

    bad_rows = []
    good = tmp / "good.toml"
    good.write_text(SMALL)
    (tmp / "bad.toml").write_text("[kdpp\ngamma = ")
    (tmp / "afile").write_text("")
    for name, argv_ in BAD:
        a = [str(tmp / "bad.toml") if x == "@MALFORMED" else str(good) if x == "@GOOD"
             else str(tmp / "afile") if x == "@FILE" else x for x in argv_]
        res = kdpp_train(a, timeout=300)
        lines = [ln for ln in res.stderr.strip().splitlines() if ln]
        bad_rows.append((name, " ".join(argv_).replace("@GOOD", "CONFIG"), res.returncode,
                         lines[-1] if lines else "", len(lines), "Traceback" in res.stderr))

    flags, faults = 0, 0
    for f in glob.glob(str(ROOT / "docs" / "runs" / "*" / "metrics.jsonl")):
        for line in open(f):
            r = json.loads(line)
            flags += 1
            faults += not (r.get("targets_finite", True) and r.get("solve_ok", True))

    n_ok = sum(t["identical"] for t in trials)
    lines = [
        "# Reliability", "",
        f"Measured by `python scripts/reliability.py --trials {args.trials}` on {cpu_name()}.", "",
        "## Kill and resume", "",
        "A 4-DOF arm run (2 seeds, 20 x 30 samples, 8 iterations) was killed with SIGKILL at a uniformly random "
        f"moment in the {duration:.1f} s between its first checkpoint and the end of an "
        "uninterrupted run, and resumed with `kdpp-train --resume DIR`. "
        f"**{n_ok} of {len(trials)} resumed runs gave per-iteration metrics identical** (every "
        "field but wall time) to the uninterrupted run.", "",
        "| trial | killed (s after the first checkpoint) | newest checkpoints on disk | identical |",
        "| --- | --- | --- | --- |",
    ]
    for k, t in enumerate(trials):
        note = " (had finished)" if t["finished_before_kill"] else ""
        ck = ", ".join(t["checkpoints_before_kill"][-2:]) or "none (restarted)"
        lines.append(f"| {k} | {t['kill_s']:.2f}{note} | {ck} | {t['identical']} |")
    lines += ["", "## Bad input", "",
              "| case | command | exit code | lines on stderr | traceback | message |",
              "| --- | --- | --- | --- | --- | --- |"]
    for name, cmd, code, msg, n, tb in bad_rows:
        lines.append(f"| {name} | `kdpp-train {cmd}` | {code} | {n} | {tb} | {msg.replace('|', '/')} |")
    lines += ["", "## Numerical faults", "",
              f"Across the {flags} (iteration, seed) records in `docs/runs/`, {faults} had a "
              "non-finite target or a failed solve.", ""]
    Path(args.out).write_text("\n".join(lines))
    print(args.out)
    return 0 if n_ok == len(trials) else 1


if __name__ == "__main__":
    sys.exit(main())
