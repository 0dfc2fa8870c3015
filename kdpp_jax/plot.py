"""``kdpp-plot RUN_DIR [RUN_DIR ...] [--out FILE.png]``: learning curves of one or more runs.

One figure with four panels: greedy test return, final-state reward, dictionary size and wall time
per iteration, each as the mean over seeds with a min-max band. A seed that met the stopping
criterion is frozen, so its last logged value is carried forward. Wall time is that of one
iteration of every seed: shared by the seeds of a batched run, summed over the seeds of a run
whose seeds ran one after another (its summary's ``seeds_run``), as ``scripts/reproduce.py``
reads it. Several run directories share the figure (one colour each), for comparisons. Needs
matplotlib (``pip install kdpp-jax[plot]``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

PANELS = (("test_return", "greedy test return"), ("final_reward", "final-state reward"),
          ("dictionary_size", "dictionary size"), ("wall_s", "wall time per iteration (s)"))


def curves(run_dir: Path) -> dict:
    """``{metric: (iterations, seeds) array}`` with frozen seeds carried forward (not wall time)."""
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    if not rows:
        raise ValueError(f"{run_dir}/metrics.jsonl is empty")
    iterations = max(r["iteration"] for r in rows) + 1
    seeds = max(r["seed"] for r in rows) + 1
    out = {}
    for key, _ in PANELS:
        a = np.full((iterations, seeds), np.nan)
        for r in rows:
            v = r.get(key)
            a[r["iteration"], r["seed"]] = np.nan if v is None else v
        if key != "wall_s":  # carry frozen seeds forward (wall time is per iteration, not per seed)
            for t in range(1, iterations):
                a[t] = np.where(np.isnan(a[t]), a[t - 1], a[t])
        out[key] = a
    try:
        in_turn = "seeds_run" in json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        in_turn = False
    if in_turn:  # each row its own seed's time: the iteration of every seed is their sum
        total = np.nansum(out["wall_s"], axis=1, keepdims=True)
        out["wall_s"] = np.broadcast_to(total, out["wall_s"].shape).copy()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="kdpp-plot", description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="run directories written by kdpp-train")
    p.add_argument("--out", help="PNG path (default RUN_DIR/learning_curves.png for one run)")
    args = p.parse_args(argv)
    data = {}
    for run in map(Path, args.runs):
        if not (run / "metrics.jsonl").is_file():
            print(f"kdpp-plot: error: {run}/metrics.jsonl not found", file=sys.stderr)
            return 2
        try:
            data[run] = curves(run)
        except (ValueError, KeyError, json.JSONDecodeError) as e:
            print(f"kdpp-plot: error: {run}: unreadable metrics ({e})", file=sys.stderr)
            return 2
    if args.out is None and len(data) > 1:
        print("kdpp-plot: error: --out is needed when comparing several runs", file=sys.stderr)
        return 2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for (run, c), color in zip(data.items(), plt.rcParams["axes.prop_cycle"].by_key()["color"] * 9):
        for ax, (key, title) in zip(axes.flat, PANELS):
            a = c[key]
            x = np.arange(1, a.shape[0] + 1)
            with np.errstate(all="ignore"):
                ax.plot(x, np.nanmean(a, 1), color=color, label=f"{run.name} ({a.shape[1]} seeds)")
                ax.fill_between(x, np.nanmin(a, 1), np.nanmax(a, 1), color=color, alpha=0.2)
            ax.set_title(title, fontsize=10)
            ax.set_xlabel("iteration")
            ax.grid(alpha=0.3)
    axes[0, 1].set_yscale("symlog", linthresh=1.0)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    out = Path(args.out) if args.out else next(iter(data)) / "learning_curves.png"
    fig.savefig(out, dpi=110)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
