"""Plots a per-step trace of the greedy test rollout for every iteration of a run.

    python scripts/plot_trace.py RUN_DIR [--metric cap_angle] [--seed 0] [--out FILE.png]

``RUN_DIR/metrics.jsonl`` rows carry ``trace_<metric>`` lists (one value per test step). For the
hand, ``cap_angle`` is plotted in degrees with the 120-degree success line; for the arm use
``--metric distance``. Needs matplotlib.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir")
    p.add_argument("--metric", default="cap_angle")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out")
    args = p.parse_args(argv)
    path = Path(args.run_dir) / "metrics.jsonl"
    if not path.is_file():
        print(f"plot_trace: error: {path} not found", file=sys.stderr)
        return 2
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    rows = [r for r in rows if r.get("seed") == args.seed]
    key = f"trace_{args.metric}"
    if not rows or key not in rows[0]:
        have = sorted(k[6:] for k in rows[0] if k.startswith("trace_")) if rows else []
        print(f"plot_trace: error: no {key} for seed {args.seed} (traces: {have})", file=sys.stderr)
        return 2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    angle = args.metric == "cap_angle"
    fig, ax = plt.subplots(figsize=(7, 4.2))
    cmap = plt.get_cmap("viridis")
    n = len(rows)
    for i, r in enumerate(rows):
        ys = [math.degrees(v) if angle else v for v in r[key]]
        label = f"iteration {r['iteration'] + 1}" + (" (success)" if r["success"] else "")
        ax.plot(range(1, len(ys) + 1), ys, color=cmap(i / max(n - 1, 1)), label=label, lw=1.6)
    if angle:
        ax.axhline(120, color="crimson", ls="--", lw=1, label="120 deg (success)")
        ax.set_ylabel("cap angle (deg)")
    else:
        ax.set_ylabel(args.metric)
    ax.set_xlabel("test rollout step (0.25 s each)" if angle else "test rollout step")
    ax.set_title(f"greedy test rollout after each iteration, seed {args.seed}")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(args.out) if args.out else Path(args.run_dir) / f"trace_{args.metric}.png"
    fig.savefig(out, dpi=120)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
