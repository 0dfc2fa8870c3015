"""Section IV of the paper as one grid: arms x algorithms x seeds, one ``kdpp-train`` run each.

    python3 scripts/reproduce.py [--seeds 10] [--only arm4,arm10] [--algos kdpp,klspi] [--stretch]
        [--skip-existing | --resume] [--set section.key=value ...] [--timeout S [--grace S]]
        [--out-root runs/reproduce] [--docs docs]
    python3 scripts/reproduce.py --report-only [--out-root runs/reproduce] [--docs docs]

Arms: the paper's ``arm4``, ``arm10`` (20 x 50 samples per iteration), ``arm10_10x50`` and
``arm20``, and beyond the paper ``arm40`` (and ``arm100`` with ``--stretch``). Algorithms (the
config's ``[algo] name``): ``kdpp``, ``klspi``, ``dpp``, ``lspi``. Every combination is its own
subprocess,

    python -m kdpp_jax.train CONFIG --seeds K --out OUT_ROOT/<arm>-<algo> --quiet \\
        --set algo.name=<algo>

so that its peak memory is its own and a failure does not stop the grid: a run that exits nonzero
or leaves no summary.json is recorded as failed, with its last stderr line, in
``OUT_ROOT/<arm>-<algo>/reproduce.json`` (beside ``stdout.log`` and ``stderr.log``).
A run past ``--timeout`` gets a SIGTERM: kdpp-train ends the iteration in progress, saves a
checkpoint and exits (killed if it has not within ``--grace`` seconds); ``--resume`` later
continues it from there (and reuses the combinations that finished), so a long row can be run
in pieces, on one machine or several, without losing iterations.

Then, from every run record under OUT_ROOT (not only this invocation's), writes

* ``DOCS/results.md``: the block between ``<!-- reproduce:begin -->`` and ``<!-- reproduce:end -->``
  (inserted as a section "The arm: Section IV reproduction" before the hand section if missing;
  the rest of the file is left as it is): one table per arm, a row per algorithm, with what the
  paper reports beside each cell and a "why it differs" column kept across regenerations;
* ``DOCS/repro_learning_curves.png``: final-state reward of the test rollout per iteration (Fig. 1);
* ``DOCS/repro_dictionary_size.png``: dictionary size per arm and algorithm (Fig. 2);
* ``OUT_ROOT/grid.json``: the table data.

Exit codes: 0 when the report was written (whatever the runs' outcomes), 2 on a bad command line,
130 when interrupted (the report is still written from what finished).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # the library from this checkout, installed or not
    sys.path.insert(0, str(ROOT))
DEFAULT_OUT_ROOT = Path("runs/reproduce")
DEFAULT_DOCS = Path("docs")
BEGIN, END = "<!-- reproduce:begin -->", "<!-- reproduce:end -->"
SECTION_TITLE = "## The arm: Section IV reproduction"
CURVES_PNG, DICT_PNG = "repro_learning_curves.png", "repro_dictionary_size.png"


@dataclass(frozen=True)
class Arm:
    name: str
    config: str  # relative to the repository root
    scope: str  # "paper", "extension" (run by default) or "stretch" (only with --stretch)
    paper_bound: int | None = None  # the paper's "less than N features" for KDPP


ARMS = (
    Arm("arm4", "configs/arm4.toml", "paper", 1000),
    Arm("arm10", "configs/arm10.toml", "paper", 2000),
    Arm("arm10_10x50", "configs/arm10_10x50.toml", "paper", 2000),
    Arm("arm20", "configs/arm20.toml", "paper", 5000),
    Arm("arm40", "configs/arm40.toml", "extension"),
    Arm("arm100", "configs/arm100.toml", "stretch"),
)
ARM_BY_NAME = {a.name: a for a in ARMS}
ALGOS = ("kdpp", "klspi", "dpp", "lspi")
KERNEL_ALGOS = ("kdpp", "klspi")
LABEL = {"kdpp": "KDPP", "klspi": "KLSPI", "dpp": "DPP", "lspi": "LSPI"}
COLOR = {"kdpp": "C0", "klspi": "C1", "dpp": "C2", "lspi": "C3"}

_DPP_4 = ("lower final reward than KDPP and KLSPI with the same samples; 9^4 x 3^4 = 531441 RBFs, "
          "> 100 GB of memory and > 30 min per iteration")
_NOT_RUN_10 = "not run there: 9^10 x 30 ~ 10^11 RBFs, intractable"
_NOT_RUN_20 = "not run there: 9^20 x 60 ~ 7 x 10^20 RBFs"
_JOURNAL_40 = ("beyond this paper (Section IV stops at 20 DOF); its journal version: only KDPP "
               "learned a viable policy at n = 40")
_FUTURE_100 = "beyond the paper: >= 100 dimensions is its stated future work"

#: what the paper (Section IV-B, Figs. 1 and 2) reports for each (arm, algorithm)
PAPER = {
    ("arm4", "kdpp"): "higher final reward than DPP and LSPI, better than KLSPI; < 1000 features",
    ("arm4", "klspi"): "higher final reward than DPP and LSPI, below KDPP; < 1000 features",
    ("arm4", "dpp"): _DPP_4,
    ("arm4", "lspi"): _DPP_4,
    ("arm10", "kdpp"): "learned good solutions; < 2000 features",
    ("arm10", "klspi"): "learned good solutions",
    ("arm10", "dpp"): _NOT_RUN_10,
    ("arm10", "lspi"): _NOT_RUN_10,
    ("arm10_10x50", "kdpp"): "still converged; < 2000 features",
    ("arm10_10x50", "klspi"): "could not learn good solutions",
    ("arm10_10x50", "dpp"): _NOT_RUN_10,
    ("arm10_10x50", "lspi"): _NOT_RUN_10,
    ("arm20", "kdpp"): "the only method that learned good solutions; < 5000 features",
    ("arm20", "klspi"): "failed to converge with the limited samples",
    ("arm20", "dpp"): _NOT_RUN_20,
    ("arm20", "lspi"): _NOT_RUN_20,
    **{("arm40", a): _JOURNAL_40 for a in ALGOS},
    **{("arm100", a): _FUTURE_100 for a in ALGOS},
}


# ----------------------------------------------------------------------------------- running


def shown_path(path: Path) -> str:
    """A path as written in commands: relative to the repository root when inside it."""
    path = path.resolve()
    try:
        return str(path.relative_to(ROOT))
    except ValueError:
        return str(path)


#: settings the grid adds for an algorithm: DPP keeps and extends its Cholesky factor (the same
#: weights to rounding, about B N^2 instead of N^3 / 3 FLOPs per iteration and 1.28 instead of
#: 2.08-3.25 N x N arrays; off in the library because a checkpoint then holds the N x N factor,
#: and the grid checkpoints only on a signal)
ALGO_SETS = {"dpp": ("algo.incremental_factor=true",)}


def algo_override(algo: str) -> list[str]:
    """``--set algo.name=<algo>`` and the algorithm's :data:`ALGO_SETS`; left out for kdpp while
    the library has no [algo] section (then KDPP is the only algorithm and the section name is
    refused)."""
    from kdpp_jax import config

    if algo == "kdpp" and "algo" not in getattr(config, "SECTIONS", ()):
        return []
    out = ["--set", f"algo.name={algo}"]
    for s in ALGO_SETS.get(algo, ()):
        out += ["--set", s]
    return out


def train_command(arm: Arm, algo: str, seeds: int, run_dir: Path, sets,
                  runnable: bool = False, resume: bool = False) -> list[str]:
    """The kdpp-train command line of one combination: as shown in the docs, or with
    ``runnable`` this interpreter and absolute paths; with ``resume``, continuing the newest
    checkpoint in ``run_dir`` (the same config, so kdpp-train's config check passes)."""
    python, config, out = "python", arm.config, shown_path(run_dir)
    if runnable:
        python, config, out = sys.executable, str(ROOT / arm.config), str(run_dir.resolve())
    # checkpoints only at the end and on a signal (a timeout sends one, see run_subprocess), not
    # every iteration: a stopped combination continues with --resume
    cmd = [python, "-m", "kdpp_jax.train", config, "--seeds", str(seeds),
           "--resume" if resume else "--out", out, "--quiet", "--checkpoint-every", "0",
           *algo_override(algo)]
    for s in sets:
        cmd += ["--set", s]
    return cmd


def last_line(path: Path) -> str:
    try:
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1] if lines else ""


def has_checkpoint(run_dir: Path) -> bool:
    """Whether ``run_dir`` has something to continue: a checkpoint, or a sub-run of a run whose
    seeds run one after another (``seed-XX/``: completed, or with a checkpoint)."""
    from kdpp_jax.checkpoint import list_checkpoints

    return bool(list_checkpoints(run_dir)) or any(
        (d / "summary.json").is_file() or list_checkpoints(d) for d in run_dir.glob("seed-*"))


def run_subprocess(argv, out, err, timeout, grace):
    """Runs ``argv``; returns ``(returncode, reason)``. Past ``timeout`` seconds the run gets a
    SIGTERM, on which kdpp-train stops after the iteration in progress and saves its checkpoint
    (so ``--resume`` loses nothing; before its handler is in place, during start-up, SIGTERM ends
    it at once, with nothing yet to save); if it has not exited ``grace`` seconds later it is
    killed. A Ctrl-C here reaches the run too (the same process group): it is waited for the
    same way."""
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=out, stderr=err)
    try:
        try:
            return proc.wait(timeout=timeout), None
        except subprocess.TimeoutExpired:
            reason = f"timed out after {timeout:g} s"
            proc.send_signal(signal.SIGTERM)
        except KeyboardInterrupt:
            reason = "interrupted"
        try:
            return proc.wait(timeout=grace), reason
        except (subprocess.TimeoutExpired, KeyboardInterrupt):
            proc.kill()
            proc.wait()
            return None, (f"{reason}; killed {grace:g} s later "
                          "(no checkpoint of the last iterations)")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def grace_hint(run_dir: Path, grace: float) -> str:
    """For a run killed after its grace: how long its longest iteration took (one metrics.jsonl
    row's ``wall_s``) when that exceeds the grace, since the run stops cleanly only between
    iterations; "" otherwise."""
    walls = []
    for row in metric_rows(run_dir) or []:
        try:
            walls.append(float(row["wall_s"]))
        except (ValueError, KeyError, TypeError):
            continue
    longest = max(walls, default=0.0)
    if longest <= grace:
        return ""
    return (f"; its iterations took up to {longest:.0f} s: a --grace above that lets it stop "
            "after the iteration in progress with its checkpoint")


def run_combination(arm: Arm, algo: str, args, out_root: Path, resume: bool = False) -> dict:
    """Runs one (arm, algorithm) as a subprocess; returns and writes its ``reproduce.json``.
    With ``resume``, continues the run's newest checkpoint; the record's ``elapsed_s`` then adds
    the earlier attempts' (each attempt's own is in ``attempts_s``)."""
    run_dir = out_root / f"{arm.name}-{algo}"
    run_dir.mkdir(parents=True, exist_ok=True)
    earlier = (read_json(run_dir / "reproduce.json") or {}) if resume else {}
    attempts = list(earlier.get("attempts_s", []))
    if not attempts and "elapsed_s" in earlier:  # one earlier attempt
        attempts = [earlier["elapsed_s"]]
    for stale in ("summary.json", "reproduce.json"):  # never mistake an old result for this one
        (run_dir / stale).unlink(missing_ok=True)
    argv = train_command(arm, algo, args.seeds, run_dir, args.set, runnable=True, resume=resume)
    record = {"arm": arm.name, "algo": algo, "seeds": args.seeds, "sets": list(args.set),
              "command": shlex.join(train_command(arm, algo, args.seeds, run_dir, args.set)),
              "out_root": shown_path(out_root)}
    t0 = time.perf_counter()
    with open(run_dir / "stdout.log", "a" if resume else "w") as out, \
            open(run_dir / "stderr.log", "a" if resume else "w") as err:
        rc, reason = run_subprocess(argv, out, err, args.timeout, args.grace)
    attempts.append(time.perf_counter() - t0)
    record.update(returncode=rc, elapsed_s=sum(attempts))
    if len(attempts) > 1:
        record["attempts_s"] = attempts
    summary = read_json(run_dir / "summary.json")
    if summary is not None and summary.get("status") == "intractable":
        record["status"] = "intractable"
    elif rc == 0 and summary is not None:
        record["status"] = "ok"
    else:
        tail = last_line(run_dir / "stderr.log")
        if reason is None and rc == 0:  # exited cleanly without its result
            reason = "exit code 0 but no summary.json" + (f"; {tail}" if tail else "")
        if reason is not None and rc in (130, 143) and has_checkpoint(run_dir):
            reason += "; stopped with its checkpoint (continue with --resume)"
        if reason is not None and rc is None and "killed" in reason:
            reason += grace_hint(run_dir, args.grace)
        record["status"] = "failed"
        record["reason"] = reason or tail or f"exit code {rc}"
    (run_dir / "reproduce.json").write_text(json.dumps(record, indent=2) + "\n")
    if reason is not None and reason.startswith("interrupted"):
        raise KeyboardInterrupt
    return record


# ---------------------------------------------------------------------------------- collecting


def read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None


def _finite(values) -> list[float]:
    return [float(v) for v in values or [] if v is not None and math.isfinite(float(v))]


def _mean(values):
    v = _finite(values)
    return float(np.mean(v)) if v else None


def metric_rows(run_dir: Path) -> list[dict] | None:
    """The rows of a run's metrics.jsonl that parse as JSON objects (a torn last line is
    skipped); None without the file."""
    try:
        lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    except OSError:
        return None
    rows = []
    for line in lines:
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict):
            rows.append(row)
    return rows


def iteration_wall_times(run_dir: Path, seeds_in_turn: bool = False,
                         rows: list[dict] | None = None) -> list[float]:
    """Wall time of each iteration from metrics.jsonl (or its ``rows``, read already): one value
    per iteration, shared by the seeds of a batched run; summed over the seeds that ran it where
    they ran one after another (``seeds_in_turn``, each row then its own seed's time), so both
    read as the time of one iteration of every seed."""
    walls, seen = {}, set()
    for row in (metric_rows(run_dir) or []) if rows is None else rows:
        if isinstance(row.get("iteration"), int) and row.get("wall_s") is not None:
            t = row["iteration"]
            if not seeds_in_turn:
                walls.setdefault(t, float(row["wall_s"]))
            elif (t, row.get("seed")) not in seen:
                seen.add((t, row.get("seed")))
                walls[t] = walls.get(t, 0.0) + float(row["wall_s"])
    return [walls[t] for t in sorted(walls)]


def summary_numbers(summary: dict, run_dir: Path) -> dict:
    """The table's numbers from one summary.json (and the per-iteration times of metrics.jsonl)."""
    its = [s for s in summary.get("iterations_to_success") or [] if s is not None]
    dicts = _finite(summary.get("dictionary_size"))
    rewards = _finite(summary.get("final_reward"))
    rows = metric_rows(run_dir)
    walls = iteration_wall_times(run_dir, seeds_in_turn="seeds_run" in summary, rows=rows or [])
    features = summary.get("feature_count")
    if isinstance(features, list):
        features = _mean(features)
    return {
        "seeds": summary.get("seeds"),
        "successes": len(its),
        "success_rate": summary.get("success_rate"),
        "iterations_to_success": summary.get("iterations_to_success"),
        "iterations_mean": float(np.mean(its)) if its else None,
        "iterations_min": min(its) if its else None,
        "iterations_max": max(its) if its else None,
        "final_reward_median": float(np.median(rewards)) if rewards else None,
        "dictionary_size_mean": float(np.mean(dicts)) if dicts else None,
        "dictionary_size_min": min(dicts) if dicts else None,
        "dictionary_size_max": max(dicts) if dicts else None,
        "feature_count": features,
        "iterations_run": summary.get("iterations_run"),
        "wall_s": summary.get("wall_s"),
        "s_per_iteration": summary.get("wall_s_per_iteration"),
        "s_per_iteration_median": float(np.median(walls)) if walls else None,
        # seed-iterations whose targets or solve were not finite (each kept its previous state;
        # one entry per quantity in summary.json, so a seed-iteration may have two)
        "numerical_faults": len({(f.get("seed"), f.get("iteration"))
                                 for f in summary.get("numerical_faults") or []}),
        "seed_iterations": None if rows is None else len(rows),  # (seed, iteration) rows
    }


def collect_row(run_dir: Path, arm: str, algo: str) -> dict:
    """One table row from a run directory: status ("ok", "intractable", "failed", "not run"),
    its numbers, the command that made it, and what the paper reports."""
    row = {"arm": arm, "algo": algo, "run_dir": shown_path(run_dir), "status": "not run",
           "paper": PAPER.get((arm, algo), ""), "why_it_differs": ""}
    record = read_json(run_dir / "reproduce.json") or {}
    summary = read_json(run_dir / "summary.json")
    for key in ("command", "seeds", "sets", "out_root", "elapsed_s"):
        if key in record:
            row[key] = record[key]
    if isinstance(summary, dict):
        row["device"] = summary.get("device")
        row["peak_memory_bytes"] = summary.get("peak_memory_bytes")
        row["peak_memory_kind"] = summary.get("peak_memory_kind")
    if isinstance(summary, dict) and summary.get("status") == "intractable":
        row.update(status="intractable", reason=summary.get("reason", ""),
                   **{k: summary.get(k) for k in ("feature_count", "dual_size", "dual_bytes")})
    elif record.get("status") == "failed":
        row.update(status="failed", reason=record.get("reason", ""))
    elif isinstance(summary, dict):
        ran = summary.get("algo", "kdpp")
        if ran != algo:
            row.update(status="failed", reason=f"summary.json reports algo {ran!r}, not {algo!r}")
        else:
            row.update(status="ok", **summary_numbers(summary, run_dir))
    elif record:
        row.update(status="failed", reason=record.get("reason", "no summary.json"))
    return row


def collect_grid(out_root: Path) -> list[dict]:
    """Rows for every arm with a run record under ``out_root``: all four algorithms each."""
    rows = []
    for arm in ARMS:
        dirs = [out_root / f"{arm.name}-{a}" for a in ALGOS]
        if not any((d / f).exists() for d in dirs for f in ("summary.json", "reproduce.json")):
            continue
        rows += [collect_row(d, arm.name, a) for d, a in zip(dirs, ALGOS, strict=True)]
    return rows


# ---------------------------------------------------------------------------------- rendering


def _g(x, fmt=".3g") -> str:
    return "-" if x is None else format(x, fmt)


def _cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def features_cell(row: dict) -> str:
    if row["algo"] in KERNEL_ALGOS:
        if row.get("dictionary_size_mean") is None:
            return "-"
        return (f"{row['dictionary_size_mean']:.0f} ({row['dictionary_size_min']:.0f}-"
                f"{row['dictionary_size_max']:.0f})")
    parts = []
    n = row.get("feature_count")
    if n is not None:  # exact while readable: 531441 at 4 DOF, 7.3e+10 at 10
        parts.append(f"{n:.0f} primal" if n < 1e7 else f"{n:.2g} primal")
    dual = row.get("dictionary_size_mean", row.get("dual_size"))
    if dual is not None:
        parts.append(f"dual basis {dual:.0f}")
    return "; ".join(parts) or "-"


def memory_cell(row: dict) -> str:
    b = row.get("peak_memory_bytes")
    if b is None and row.get("dual_bytes") is not None:  # an intractable run's estimate
        return f"about {row['dual_bytes'] / 1e9:.3g} GB needed (dual system, estimated)"
    if b is None:
        return "-"
    kind = row.get("peak_memory_kind")
    return f"{b / 1e9:.3g} GB" + (f" ({kind})" if kind else "")


def table_cells(row: dict) -> list[str]:
    """The cells of one row, in the order of :data:`TABLE_HEADER`."""
    head = [LABEL[row["algo"]]]
    tail = [memory_cell(row), row["paper"], row.get("why_it_differs", "")]
    if row["status"] != "ok":
        what = row["status"] + (f": {row['reason']}" if row.get("reason") else "")
        return head + [what, "-", "-", features_cell(row), "-"] + tail
    its = "-" if row["iterations_mean"] is None else (
        f"{row['iterations_mean']:.1f} ({row['iterations_min']}-{row['iterations_max']})")
    time_cell = f"{_g(row['s_per_iteration_median'])} ({_g(row['s_per_iteration'])})"
    success = f"{row['successes']}/{row['seeds']}"
    if row.get("numerical_faults"):  # a fault kept the previous state: say how often
        success += (f" ({row['numerical_faults']} of {row.get('seed_iterations') or '?'} "
                    "seed-iterations kept their state: non-finite solve or targets)")
    return head + [success, its, _g(row["final_reward_median"]), features_cell(row),
                   time_cell] + tail


TABLE_HEADER = ("algorithm", "success", "iterations to success, mean (min-max)",
                "final-state reward, median over seeds",
                "features: dictionary mean (min-max), or primal and dual basis",
                "s/iteration, median (mean)", "peak memory", "the paper", "why it differs")


def render_table(rows: list[dict]) -> str:
    lines = ["| " + " | ".join(TABLE_HEADER) + " |", "|" + " --- |" * len(TABLE_HEADER)]
    lines += ["| " + " | ".join(_cell(c) for c in table_cells(r)) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def arm_setting(arm: Arm, rows: list[dict]) -> tuple:
    """(N joints, trajectories, steps) from a run's config.json (else the arm's TOML)."""
    import tomllib

    cfg = next((c for c in (read_json(ROOT / r["run_dir"] / "config.json") for r in rows)
                if isinstance(c, dict)), None)
    if cfg is None:
        cfg = tomllib.loads((ROOT / arm.config).read_text())
    k = cfg.get("kdpp", {})
    return cfg["env"]["num_joints"], k.get("num_trajectories"), k.get("steps_per_trajectory")


def reproduce_commands(arm: Arm, rows: list[dict]) -> list[str]:
    """The reproduce.py command lines that made the rows (one per distinct seeds/--set)."""
    groups: dict[tuple, list[str]] = {}
    for r in rows:
        if "seeds" in r and "command" in r:
            key = (r["seeds"], tuple(r.get("sets", ())), r.get("out_root"))
            groups.setdefault(key, []).append(r["algo"])
    out = []
    for (seeds, sets, out_root), algos in groups.items():
        cmd = ["python3", "scripts/reproduce.py", "--only", arm.name]
        if tuple(algos) != ALGOS:
            cmd += ["--algos", ",".join(algos)]
        cmd += ["--seeds", str(seeds)] + (["--stretch"] if arm.scope == "stretch" else [])
        for s in sets:
            cmd += ["--set", s]
        if out_root and Path(out_root) != DEFAULT_OUT_ROOT:
            cmd += ["--out-root", out_root]
        out.append(shlex.join(cmd))
    return out


def render_arm_section(arm: Arm, rows: list[dict]) -> str:
    devices = sorted({r["device"] for r in rows if r.get("device")})
    n, i, j = arm_setting(arm, rows)
    text = f"### {n} DOF, {i} x {j} samples per iteration (`{arm.name}`)\n\n"
    text += f"- config: `{arm.config}`\n- machine: {'; '.join(devices) or 'none recorded'}\n"
    for cmd in reproduce_commands(arm, rows):
        text += f"- command: `{cmd}`\n"
    return text + "\n" + render_table(rows)


def render_block(rows: list[dict], report_command: str) -> str:
    """The text between the markers in results.md."""
    text = _wrap(
        "Generated by `scripts/reproduce.py` from the run records under the grid's output root. "
        "This section and its figures are regenerated from them, without running anything, by") \
        + f"    {report_command}\n\n" + _wrap(
        "Each row is one `kdpp-train` run (its command is in `grid.json` "
        "there). Success: the final-state reward of the greedy test rollout above -1. A seed that "
        "succeeds is frozen, so final-state rewards and dictionary sizes are at success, or at "
        "the last iteration. Time per iteration: the median over iterations (the first one "
        "includes compilation) and, in parentheses, the run's wall time over its iterations. "
        "DPP and LSPI rows give the primal feature count and the dual basis size. \"the paper\" "
        "is what Section IV-B reports; arm40 and arm100 go beyond it.")
    for arm in ARMS:
        arm_rows = [r for r in rows if r["arm"] == arm.name]
        if arm_rows:
            text += render_arm_section(arm, arm_rows) + "\n"
    text += f"![learning curves]({CURVES_PNG})\n\n" + _wrap(
        "Final-state reward of the greedy test rollout per iteration, one panel per arm (as "
        "the paper's Fig. 1): mean over seeds, band from the minimum to the maximum; a seed "
        "that met the criterion is frozen and its last value is carried forward to the end "
        "of the run. Dashed: the criterion, -1.")
    text += f"![dictionary size]({DICT_PNG})\n\n" + _wrap(
        "Dictionary size per arm (as the paper's Fig. 2): mean over seeds, whiskers from the "
        "minimum to the maximum, for KDPP and KLSPI; under each arm, DPP's and LSPI's primal "
        "feature count and dual basis size, and any run that failed or was intractable; "
        "dotted: the paper's bound for KDPP.")
    return text.rstrip("\n") + "\n"


def _wrap(paragraph: str) -> str:
    import textwrap

    return textwrap.fill(paragraph, 100, break_on_hyphens=False, break_long_words=False) + "\n\n"


# ------------------------------------------------------------------------------------ plotting


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _status_note(row: dict) -> str:
    return f"{LABEL[row['algo']]}: {row['status']}"


def _integer_ticks(ax) -> None:
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))


def plot_learning_curves(rows: list[dict], path: Path) -> None:
    """One panel per arm: final-state reward per iteration, a line and band per algorithm."""
    from kdpp_jax.plot import curves

    plt = _pyplot()
    arms = [a for a in ARMS if any(r["arm"] == a.name for r in rows)] or [ARMS[0]]
    ncols = min(3, len(arms))
    nrows = math.ceil(len(arms) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.6 * ncols, 3.6 * nrows), squeeze=False)
    for ax, arm in zip(axes.flat, arms, strict=False):
        notes = []
        for row in (r for r in rows if r["arm"] == arm.name):
            if row["status"] in ("failed", "intractable"):
                notes.append(_status_note(row))
            if row["status"] != "ok":
                continue
            try:
                a = curves(ROOT / row["run_dir"])["final_reward"]  # (iterations, seeds)
            except (OSError, ValueError, KeyError, json.JSONDecodeError):
                notes.append(f"{LABEL[row['algo']]}: no metrics")
                continue
            x = np.arange(1, a.shape[0] + 1)
            with np.errstate(all="ignore"):
                ax.plot(x, np.nanmean(a, 1), color=COLOR[row["algo"]],
                        label=f"{LABEL[row['algo']]} ({row['successes']}/{row['seeds']})")
                ax.fill_between(x, np.nanmin(a, 1), np.nanmax(a, 1), color=COLOR[row["algo"]],
                                alpha=0.2)
        ax.axhline(-1.0, color="k", ls="--", lw=1)
        ax.set_yscale("symlog", linthresh=1.0)
        n, i, j = arm_setting(arm, [r for r in rows if r["arm"] == arm.name])
        ax.set_title(f"{arm.name}: {n} DOF, {i} x {j}", fontsize=9)
        ax.set_xlabel("iteration")
        _integer_ticks(ax)
        ax.set_ylabel("final-state reward")
        ax.grid(alpha=0.3)
        if notes:
            ax.text(0.98, 0.02, "\n".join(notes), transform=ax.transAxes, ha="right",
                    va="bottom", fontsize=7, color="0.3")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper left")
    for ax in list(axes.flat)[len(arms):]:
        ax.set_visible(False)
    fig.text(0.5, 0.005, "mean over seeds, band min-max; a seed that met the criterion (dashed, "
             "-1) is frozen and its last value carried forward", ha="center", fontsize=8)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _tick_label(arm: Arm, arm_rows: dict) -> str:
    """The arm, then DPP's/LSPI's features and every failed or intractable run."""
    n, i, j = arm_setting(arm, list(arm_rows.values()))
    lines = [arm.name, f"{n} DOF, {i} x {j}"]
    for algo, row in arm_rows.items():
        features = features_cell(row) if algo not in KERNEL_ALGOS else "-"
        if row["status"] in ("failed", "intractable"):
            lines.append(_status_note(row) + ("" if features == "-" else f" ({features})"))
        elif row["status"] == "ok" and algo not in KERNEL_ALGOS:  # short: arms sit side by side
            lines.append(f"{LABEL[algo]}: " + features.replace(" primal", " features")
                         .replace("dual basis", "N ="))
    return "\n".join(lines)


def plot_dictionary_size(rows: list[dict], path: Path) -> None:
    """Mean dictionary size per arm (bars: KDPP, KLSPI; min-max whiskers), DPP/LSPI as labels."""
    plt = _pyplot()
    arms = [a for a in ARMS if any(r["arm"] == a.name for r in rows)] or [ARMS[0]]
    fig, ax = plt.subplots(figsize=(max(5.0, 2.3 * len(arms) + 1.5), 4.2))
    width, ticks, labelled = 0.36, [], set()

    def once(label):  # a legend entry the first time only
        return None if label in labelled or labelled.add(label) else label

    for i, arm in enumerate(arms):
        arm_rows = {r["algo"]: r for r in rows if r["arm"] == arm.name}
        for j, algo in enumerate(KERNEL_ALGOS):
            r = arm_rows.get(algo)
            if r is None or r["status"] != "ok" or r.get("dictionary_size_mean") is None:
                continue
            m = r["dictionary_size_mean"]
            err = [[m - r["dictionary_size_min"]], [r["dictionary_size_max"] - m]]
            ax.bar(i + (j - 0.5) * width, m, width, yerr=err, capsize=3, color=COLOR[algo],
                   label=once(LABEL[algo]))
        if arm.paper_bound:
            ax.plot([i - width, i + width], [arm.paper_bound] * 2, "k:", lw=1.5,
                    label=once("the paper's bound (KDPP)"))
        ticks.append(_tick_label(arm, arm_rows))
    ax.set_xticks(range(len(arms)), ticks, fontsize=7)
    ax.set_ylabel("dictionary size (features), mean over seeds")
    ax.grid(axis="y", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------- results.md


def previous_why(text: str) -> dict:
    """``{(arm, algo): text}`` of the filled "why it differs" cells in an existing block."""
    if BEGIN not in text or END not in text:
        return {}
    block = text.split(BEGIN, 1)[1].split(END, 1)[0]
    labels = {v: k for k, v in LABEL.items()}
    found, arm = {}, None
    for line in block.splitlines():
        m = re.match(r"^### .*\(`(\w+)`\)\s*$", line)
        if m:
            arm = m.group(1)
            continue
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]
        if not (arm and cells and cells[0] in labels):
            continue
        n = len(TABLE_HEADER)
        if len(cells) != n:  # a hand edit that added or lost a "|": keep what follows the paper
            print(f"reproduce.py: warning: the {arm} {cells[0]} row of results.md has "
                  f"{len(cells)} cells, not {n}; its note is read from the cells after the "
                  "paper's", file=sys.stderr)
        note = " ".join(c for c in cells[n - 1:] if c)
        if note:
            found[(arm, labels[cells[0]])] = note.replace("\\|", "|")
    return found


def replace_block(text: str, block: str) -> str:
    """``text`` with the marked block replaced, or a new section inserted before the hand's."""
    if BEGIN in text or END in text:
        if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
            raise ValueError(f"results.md must hold exactly one {BEGIN} ... {END} pair")
        head, rest = text.split(BEGIN, 1)
        return head + BEGIN + "\n" + block + END + rest.split(END, 1)[1]
    section = f"{SECTION_TITLE}\n\n{BEGIN}\n{block}{END}\n\n"
    m = re.search(r"^## The hand", text, re.M)
    if m:
        return text[:m.start()] + section + text[m.start():]
    return text.rstrip("\n") + "\n\n" + section


def write_report(out_root: Path, docs: Path, report_command: str) -> list[dict]:
    """Collects the grid; writes grid.json, the two figures and the results.md block."""
    from kdpp_jax.checkpoint import write_atomic

    rows = collect_grid(out_root)
    md = docs / "results.md"
    text = md.read_text() if md.exists() else "# Results\n"
    why = previous_why(text)  # a person's notes survive regeneration
    for row in rows:
        row["why_it_differs"] = why.get((row["arm"], row["algo"]), "")
    new = replace_block(text, render_block(rows, report_command))  # raises before any write
    docs.mkdir(parents=True, exist_ok=True)
    out_root.mkdir(parents=True, exist_ok=True)
    grid = {"report_command": report_command, "rows": rows}
    grid_text = json.dumps(grid, indent=2) + "\n"
    write_atomic(out_root / "grid.json", lambda f: f.write(grid_text.encode()))
    plot_learning_curves(rows, docs / CURVES_PNG)
    plot_dictionary_size(rows, docs / DICT_PNG)
    write_atomic(md, lambda f: f.write(new.encode()))
    return rows


# --------------------------------------------------------------------------------------- main


def one_line(row: dict) -> str:
    """A run's result in one line (the reason, for a run that did not complete)."""
    if row["status"] != "ok":
        return row.get("reason") or row["status"]
    its = "" if row["iterations_mean"] is None else f", iterations {row['iterations_mean']:.1f}"
    return (f"success {row['successes']}/{row['seeds']}{its}, final reward median "
            f"{_g(row['final_reward_median'])}, features {features_cell(row)}, "
            f"{_g(row['s_per_iteration'])} s/iteration")


def _names(text: str | None, valid, what: str) -> list[str] | None:
    if text is None:
        return None
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in valid]
    if bad or not names:
        raise ValueError(f"--{what}: unknown {', '.join(bad) or 'empty list'}; "
                         f"choose from {', '.join(valid)}")
    return names


def selected(args) -> list[tuple[Arm, str]]:
    """The (arm, algorithm) combinations this invocation runs, in grid order."""
    only = _names(args.only, list(ARM_BY_NAME), "only")
    algos = _names(args.algos, ALGOS, "algos") or list(ALGOS)
    if only and "arm100" in only and not args.stretch:
        raise ValueError("--only arm100 needs --stretch")
    arms = [a for a in ARMS if (a.scope != "stretch" or args.stretch)
            and (only is None or a.name in only)]
    return [(arm, algo) for arm in arms for algo in ALGOS if algo in algos]


def report_command(args) -> str:
    cmd = ["python3", "scripts/reproduce.py", "--report-only"]
    if Path(args.out_root) != DEFAULT_OUT_ROOT:
        cmd += ["--out-root", shown_path(Path(args.out_root))]
    if Path(args.docs) != DEFAULT_DOCS:
        cmd += ["--docs", shown_path(Path(args.docs))]
    return shlex.join(cmd)


def parse_args(argv):
    p = argparse.ArgumentParser(
        prog="reproduce.py",
        description="Runs the paper's Section IV grid (arms x algorithms x seeds), one kdpp-train "
                    "subprocess per combination, and writes its tables and figures.")
    p.add_argument("--seeds", type=int, default=10, help="seeds per run (default 10)")
    p.add_argument("--only", metavar="ARMS",
                   help=f"comma-separated arms ({', '.join(ARM_BY_NAME)}); default all but arm100")
    p.add_argument("--algos", metavar="ALGOS",
                   help=f"comma-separated algorithms ({', '.join(ALGOS)}); default all")
    p.add_argument("--stretch", action="store_true", help="also run arm100 (beyond the paper)")
    p.add_argument("--skip-existing", action="store_true",
                   help="reuse combinations whose summary.json exists (resume a grid)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override passed to every run; repeatable")
    p.add_argument("--resume", action="store_true",
                   help="continue the grid: reuse combinations whose summary.json exists, "
                        "continue those stopped with a checkpoint (a --timeout), run the rest")
    p.add_argument("--timeout", type=float, metavar="S",
                   help="stop a run after S seconds (a SIGTERM: it ends the iteration in progress "
                        "and saves a checkpoint) and record it as failed (default: none)")
    p.add_argument("--grace", type=float, default=300.0, metavar="S",
                   help="after a --timeout, kill a run that has not stopped within S seconds "
                        "(default 300)")
    p.add_argument("--out-root", default=str(DEFAULT_OUT_ROOT),
                   help="where the run directories go (default runs/reproduce)")
    p.add_argument("--docs", default=str(DEFAULT_DOCS),
                   help="directory of results.md and the figures (default docs)")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing; regenerate the docs and grid.json from every run record "
                        "under --out-root (--only/--algos/--seeds are then ignored)")
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error(f"--seeds must be >= 1, got {args.seeds}")
    if args.timeout is not None and args.timeout <= 0:
        p.error(f"--timeout must be > 0, got {args.timeout:g}")
    if args.grace < 0:
        p.error(f"--grace must be >= 0, got {args.grace:g}")
    try:
        args.combinations = selected(args)
    except ValueError as e:
        p.error(str(e))
    return args


def run_grid(args, out_root: Path) -> None:
    combos = args.combinations
    t_grid = time.perf_counter()
    for i, (arm, algo) in enumerate(combos, 1):
        tag = f"[{i}/{len(combos)}] {arm.name}-{algo}"
        run_dir = out_root / f"{arm.name}-{algo}"
        if (args.skip_existing or args.resume) and (run_dir / "summary.json").is_file():
            row = collect_row(run_dir, arm.name, algo)
            made = (row.get("seeds"), row.get("sets"))
            other = "" if made == (args.seeds, list(args.set)) else (
                f" [made with --seeds {made[0]} and --set {made[1]}, not this invocation's]")
            print(f"{tag}: exists, reused ({row['status']}){other}: {one_line(row)}",
                  file=sys.stderr, flush=True)
            continue
        resume = args.resume and has_checkpoint(run_dir)
        cmd = shlex.join(train_command(arm, algo, args.seeds, run_dir, args.set, resume=resume))
        print(f"{tag}: {'continuing' if resume else 'running'} {cmd}", file=sys.stderr,
              flush=True)
        record = run_combination(arm, algo, args, out_root, resume=resume)
        row = collect_row(run_dir, arm.name, algo)
        print(f"{tag}: {record['status']} after {record['elapsed_s']:.1f} s (grid "
              f"{time.perf_counter() - t_grid:.0f} s): {one_line(row)}", file=sys.stderr,
              flush=True)


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    out_root, docs = Path(args.out_root), Path(args.docs)
    code = 0
    if not args.report_only:
        try:
            run_grid(args, out_root)
        except KeyboardInterrupt:
            print("reproduce.py: interrupted; writing the report from what finished",
                  file=sys.stderr, flush=True)
            code = 130
    try:
        rows = write_report(out_root, docs, report_command(args))
    except ValueError as e:
        print(f"reproduce.py: error: {e}", file=sys.stderr)
        return 2
    counts = {s: sum(r["status"] == s for r in rows) for s in ("ok", "intractable", "failed")}
    print(f"reproduce.py: {len(rows)} rows ({', '.join(f'{v} {k}' for k, v in counts.items())}); "
          f"wrote {docs / 'results.md'}, {docs / CURVES_PNG}, {docs / DICT_PNG}, "
          f"{out_root / 'grid.json'}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
