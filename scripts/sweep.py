"""Hyperparameter sweep: every combination of the given values x K seeds in ONE vmapped program.

The real-valued hyperparameters (gamma, eta, sigma, tol, eta_explore, state_length_scale,
action_length_scale, jitter) live in the learner state, so a whole grid compiles once.

    python scripts/sweep.py configs/arm4.toml --seeds 10 \\
        --grid kdpp.eta=1e-4,1e-3 --grid kdpp.eta_explore=0.03,0.1 [--set kdpp.max_iterations=30] \\
        [--out runs/sweep-arm4]

Prints one row per combination (success rate, iterations to success, median final reward,
dictionary size) and writes ``sweep.json`` to the output directory.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

from kdpp_jax.config import ConfigError, load_config
from kdpp_jax.learner import HYPERPARAMETERS
from kdpp_jax.train import build_learner, device_description, run_batched, stack_states


def parse_grid(items):
    grid = {}
    for item in items:
        lhs, _, values = item.partition("=")
        section, _, key = lhs.partition(".")
        if section != "kdpp" or key not in HYPERPARAMETERS:
            raise ConfigError(f"--grid takes kdpp.<{'|'.join(HYPERPARAMETERS)}>, got {lhs!r}")
        try:
            grid[key] = [float(v) for v in values.split(",")]
        except ValueError:
            raise ConfigError(f"--grid {lhs}: values must be numbers, got {values!r}") from None
    return grid


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("config")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--grid", action="append", default=[])
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--out")
    args = p.parse_args(argv)
    try:
        cfg = load_config(args.config, args.set)
        grid = parse_grid(args.grid)
        for key, values in grid.items():  # every grid value passes the same checks as a config
            for v in values:
                load_config(args.config, [*args.set, f"kdpp.{key}={v!r}"])
    except ConfigError as e:
        print(f"sweep: error: {e}", file=sys.stderr)
        return 2
    import jax

    learner = build_learner(cfg)
    combos = [dict(zip(grid, vals)) for vals in itertools.product(*grid.values())] or [{}]
    k = args.seeds
    states = [learner.init(**combo) for combo in combos for _ in range(k)]
    keys = jax.random.split(jax.random.PRNGKey(cfg.run.seed), k)
    keys = jax.numpy.concatenate([keys] * len(combos))
    curves = []
    out = Path(args.out) if args.out else Path("runs") / f"sweep-{Path(args.config).stem}"
    out.mkdir(parents=True, exist_ok=True)

    def on_iteration(t, metrics, active, wall):
        curves.append(np.where(active, metrics["final_reward"], np.nan).tolist())
        print(f"iteration {t + 1}: {int((~active).sum())}/{len(active)} done, {wall:.2f} s",
              file=sys.stderr, flush=True)
        # partial results survive an interrupted sweep
        (out / "partial.json").write_text(json.dumps(
            {"combos": combos, "seeds": k, "curves": curves,
             "dictionary_size": np.asarray(metrics["dictionary_size"]).tolist()}) + "\n")

    t0 = time.perf_counter()
    state, success_at = run_batched(learner, stack_states(states), keys, cfg.kdpp.max_iterations,
                                    on_iteration)
    wall = time.perf_counter() - t0
    final = jax.device_get(state)
    rows = []
    for c, combo in enumerate(combos):
        sl = slice(c * k, (c + 1) * k)
        its = [s for s in success_at[sl] if s is not None]
        last = np.array(curves)[:, sl]
        final_reward = [float(col[~np.isnan(col)][-1]) for col in last.T]
        rows.append({
            **combo,
            "success_rate": len(its) / k,
            "iterations_to_success": success_at[sl],
            "mean_iterations": float(np.mean(its)) if its else None,
            "median_final_reward": float(np.median(final_reward)),
            "dictionary_size": [int(x) for x in final.dictionary.count[sl]],
        })
    print(f"{len(combos)} settings x {k} seeds, {wall:.1f} s on {device_description()}")
    header = list(grid) + ["success", "mean it", "median final", "dict"]
    print("  ".join(f"{h:>12}" for h in header))
    for r in sorted(rows, key=lambda r: (-r["success_rate"], r["mean_iterations"] or 1e9)):
        vals = [f"{r[g]:12.4g}" for g in grid] + [
            f"{r['success_rate']:12.2f}",
            f"{r['mean_iterations']:12.1f}" if r["mean_iterations"] else f"{'-':>12}",
            f"{r['median_final_reward']:12.3g}", f"{np.mean(r['dictionary_size']):12.0f}"]
        print("  ".join(vals))
    (out / "sweep.json").write_text(json.dumps(
        {"config": cfg.to_dict(), "grid": grid, "seeds": k, "wall_s": wall,
         "device": device_description(), "rows": rows, "curves": curves}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
