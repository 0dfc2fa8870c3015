"""Draws the learned arm reaching: its links at several steps of the greedy test rollout.

    python scripts/draw_arm.py RUN_DIR [--seed 0] [--iteration last] [--out FILE.png]

Reads ``trace_obs`` (the joint angles after each test step) from ``RUN_DIR/metrics.jsonl`` and the
target from ``RUN_DIR/config.json``. Needs matplotlib.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def link_points(theta: np.ndarray) -> np.ndarray:
    """Joint positions of the planar arm (base at the origin, links of 1/N), ``(N + 1, 2)``."""
    cum = np.cumsum(theta)
    steps = np.stack([np.cos(cum), np.sin(cum)], 1) / len(theta)
    return np.vstack([[0.0, 0.0], np.cumsum(steps, 0)])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--iteration", type=int, help="0-based; default: the seed's last logged one")
    p.add_argument("--out")
    args = p.parse_args(argv)
    run = Path(args.run_dir)
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r["seed"] == args.seed and "trace_obs" in r]
    if args.iteration is not None:
        rows = [r for r in rows if r["iteration"] == args.iteration]
    if not rows:
        print(f"draw_arm: error: no trace_obs for seed {args.seed} in {run}", file=sys.stderr)
        return 2
    row = rows[-1]
    env = json.loads((run / "config.json").read_text())["env"]
    target = env.get("target", (0.6830, 0.0))
    traj = np.asarray(row["trace_obs"])
    start = np.zeros(traj.shape[1])
    frames = [start] + [traj[k] for k in np.linspace(0, len(traj) - 1, 6).round().astype(int)]

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    cmap = plt.get_cmap("viridis")
    for i, theta in enumerate(frames):
        pts = link_points(theta)
        ax.plot(pts[:, 0], pts[:, 1], "-o", color=cmap(i / (len(frames) - 1)), ms=3, lw=2,
                label="start" if i == 0 else None)
    tip = np.array([link_points(t)[-1] for t in traj])
    ax.plot(tip[:, 0], tip[:, 1], ":", color="gray", lw=1, label="end-effector path")
    ax.add_patch(plt.Circle(target, 1e-3**0.5, color="crimson", alpha=0.25,
                            label="success region (reward > -1)"))
    ax.plot(*target, "x", color="crimson")
    ax.set_aspect("equal")
    ax.set_xlim(-0.2, 1.1)
    ax.set_ylim(-0.65, 0.65)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    ax.set_title(f"{traj.shape[1]}-DOF arm, greedy test rollout after iteration "
                 f"{row['iteration'] + 1} (seed {args.seed}),\nfinal-state reward "
                 f"{row['final_reward']:.2f}", fontsize=10)
    fig.tight_layout()
    out = Path(args.out) if args.out else run / "arm_reaching.png"
    fig.savefig(out, dpi=120)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
