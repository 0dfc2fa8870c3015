"""How much new does exploration find? Per-iteration figures of a run's metrics, pooled over seeds.

From ``metrics.jsonl`` (one row per seed and iteration; a seed frozen at success has no rows after
it), over the seed-iterations of an early window (iterations 1-5 by default) and of a late one
(iterations 10 on):

* ``added``: the median number of points the ALD test admitted to the dictionary
  (``dictionary_added``); a seed whose exploring trajectories retrace the greedy path adds ~0;
* ``gap``: the median of ``|explore_return - test_return| / |test_return|``, the exploring
  trajectories' mean return against the greedy test rollout's (0 when exploration is greedy).

With ``--checkpoint`` it also reads the run's newest checkpoint (KDPP only) and reports, per seed,
at the states of the last iteration's samples: the median probability that Eq. 20's soft-max (at
the run's ``eta_explore`` and ``explore_schedule``, for the next iteration) gives the greedy
action, and the median gap between the best and the second-best preference. Usage::

    python3 scripts/exploration_stats.py RUN_DIR [RUN_DIR ...] [--checkpoint]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def read_rows(run_dir) -> list[dict]:
    """The rows of ``RUN_DIR/metrics.jsonl``; raises ``FileNotFoundError`` naming the file."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (not a kdpp-train run directory?)")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def window_stats(rows: list[dict], first: int, last: int | None = None) -> dict:
    """Medians of ``added`` and ``gap`` (module docstring) over rows with ``first <= iteration``
    (``<= last`` if given); ``None`` where the window is empty."""
    sel = [r for r in rows if r["iteration"] >= first and (last is None or r["iteration"] <= last)]
    if not sel:
        return {"rows": 0, "added": None, "gap": None}
    added = [r["dictionary_added"] for r in sel]
    gap = [abs(r["explore_return"] - r["test_return"]) / max(abs(r["test_return"]), 1e-12)
           for r in sel]
    return {"rows": len(sel), "added": float(np.median(added)), "gap": float(np.median(gap))}


def greedy_probability(prefs: np.ndarray, eta: float) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``prefs`` ``(n, |A|)``: the soft-max probability of the greedy action at inverse
    temperature ``eta``, and the gap between the best and the second-best preference."""
    z = eta * (prefs - prefs.max(1, keepdims=True))
    p = np.exp(z)
    p /= p.sum(1, keepdims=True)
    top2 = np.sort(prefs, 1)[:, -2:]
    return p.max(1), top2[:, 1] - top2[:, 0]


def checkpoint_stats(run_dir) -> list[dict]:
    """Per seed of the newest checkpoint (module docstring)."""
    import jax
    from greedy_at_goal import load_kdpp_checkpoint  # this script's directory

    from kdpp_jax.rollout import exploration_temperature

    cfg, learner, ck = load_kdpp_checkpoint(run_dir)
    per_iteration = cfg.kdpp.samples_per_iteration
    out = []
    for k in range(cfg.run.seeds):
        s = jax.tree_util.tree_map(lambda x, k=k: x[k], ck.state)
        n = int(s.samples.count)
        obs = s.samples.obs[max(0, n - per_iteration):n]
        prefs = np.asarray(learner.preferences_fn(s.dictionary, s.alpha, s.hyper.kernel)(obs))
        eta = float(exploration_temperature(s.hyper.eta_explore, s.iteration,
                                            cfg.kdpp.explore_schedule))
        p, gap = greedy_probability(prefs, eta)
        out.append({"seed": k, "success_at": ck.success_at[k], "iteration": int(s.iteration),
                    "eta": eta, "greedy_probability": float(np.median(p)),
                    "top_gap": float(np.median(gap))})
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="kdpp-train run directories")
    p.add_argument("--early", default="1-5", help="the early window of iterations (default 1-5)")
    p.add_argument("--late", type=int, default=10, help="the late window's first iteration")
    p.add_argument("--checkpoint", action="store_true", help="also read the newest checkpoint")
    args = p.parse_args(argv)
    try:
        lo, hi = (int(x) for x in args.early.split("-"))
    except ValueError:
        print(f"error: --early expects FIRST-LAST, got {args.early!r}", file=sys.stderr)
        return 2
    for run in args.runs:
        try:
            rows = read_rows(run)
        except FileNotFoundError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        early, late = window_stats(rows, lo, hi), window_stats(rows, args.late)

        def fmt(w):
            if not w["rows"]:
                return "no rows"
            return f"added {w['added']:g}, exploring return {100 * w['gap']:.0f}% from greedy"

        print(f"{run}: iterations {lo}-{hi}: {fmt(early)} ({early['rows']} seed-iterations); "
              f"from {args.late}: {fmt(late)} ({late['rows']})")
        if args.checkpoint:
            from kdpp_jax.config import ConfigError

            try:
                stats = checkpoint_stats(run)
            except ConfigError as e:
                print(f"error: {e}", file=sys.stderr)
                return 2
            for r in stats:
                print(f"  seed {r['seed']} (success at {r['success_at']}, t = {r['iteration']}, "
                      f"eta {r['eta']:.3g}): greedy probability {r['greedy_probability']:.2f}, "
                      f"best-second gap {r['top_gap']:.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
