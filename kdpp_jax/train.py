"""``kdpp-train CONFIG [--seeds K] [--out DIR] [--set section.key=value ...]``.

Runs KDPP (Algorithm 1) on the configured environment for K independent seeds, vmapped in one
jitted program, until every seed meets the environment's success criterion in its greedy test
rollout or ``kdpp.max_iterations`` is reached. A seed that has succeeded is frozen (its state stops
changing), so its dictionary size is the one at success.

Writes to DIR (default ``runs/<config name>``):

* ``config.json``: the resolved configuration;
* ``metrics.jsonl``: one line per (iteration, seed);
* ``summary.json``: success rate, iterations to success per seed (null where not reached), dictionary
  sizes, wall time, and whether any buffer filled.

Exit codes: 0 on a completed run (whatever its success rate), 2 on a bad config or command line.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from kdpp_jax.config import Config, ConfigError, load_config

PRECISIONS = {"highest": "HIGHEST", "high": "HIGH", "default": "DEFAULT"}


def build_env(cfg: Config):
    """Constructs the configured environment; constructor errors become :class:`ConfigError`."""
    module = importlib.import_module(cfg.env["module"])
    try:
        return module.make(cfg.env_name, **cfg.env_kwargs)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"env: {e}") from None


def device_description() -> str:
    import jax

    dev = jax.devices()[0]
    if dev.platform == "cpu":
        cpu = platform.processor() or "cpu"
        try:
            for line in Path("/proc/cpuinfo").read_text().splitlines():
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
        except OSError:
            pass
        return f"cpu: {cpu} ({os.cpu_count()} cores)"
    return f"{dev.platform}: {dev.device_kind}"


class Progress:
    """A one-line progress bar on stderr (redrawn in place on a terminal, a line per update else)."""

    def __init__(self, total: int, label: str, stream=sys.stderr):
        self.total, self.label, self.stream = total, label, stream
        self.tty = stream.isatty()

    def update(self, done: int, text: str) -> None:
        width = 24
        filled = int(width * done / self.total)
        bar = "#" * filled + "-" * (width - filled)
        line = f"{self.label} [{bar}] {done}/{self.total} {text}"
        if self.tty:
            self.stream.write("\r" + line[:200] + "\033[K")
            if done == self.total:
                self.stream.write("\n")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _jsonable(x):
    x = np.asarray(x)
    if x.dtype == bool:
        return bool(x)
    if np.issubdtype(x.dtype, np.integer):
        return int(x)
    v = float(x)
    return v if math.isfinite(v) else None


def run_batched(learner, state, seed_keys, max_iterations: int, on_iteration=None):
    """Runs a batch of independent learners (leading axis B of ``state`` and ``seed_keys``) in one
    vmapped, jitted program until each succeeds or ``max_iterations`` pass.

    A learner that has succeeded is frozen: its state stops changing. ``on_iteration(t, metrics,
    active, wall_s)`` is called after every iteration with host copies of the ``(B,)`` metrics.
    Returns ``(final_state, success_at)`` with ``success_at[b]`` the 1-based iteration of the first
    successful test rollout, or None.
    """
    import jax
    import jax.numpy as jnp

    def masked_iteration(state, key, active):
        new, metrics = learner.iteration(state, key)
        new = jax.tree_util.tree_map(lambda n, o: jnp.where(active, n, o), new, state)
        return new, metrics

    step = jax.jit(jax.vmap(masked_iteration))
    b = seed_keys.shape[0]
    success_at = [None] * b
    for t in range(max_iterations):
        active = np.array([s is None for s in success_at])
        keys = jax.vmap(lambda kk: jax.random.fold_in(kk, t))(seed_keys)
        t0 = time.perf_counter()
        state, metrics = step(state, keys, jnp.asarray(active))
        metrics = jax.device_get(metrics)
        wall = time.perf_counter() - t0
        for i in np.flatnonzero(active & np.asarray(metrics["success"])):
            success_at[i] = t + 1
        if on_iteration is not None:
            on_iteration(t, metrics, active, wall)
        if all(s is not None for s in success_at):
            break
    return state, success_at


def stack_states(states):
    """Stacks learner states (e.g. one per seed or hyperparameter setting) along a new axis."""
    import jax
    import jax.numpy as jnp

    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)


def build_learner(cfg: Config):
    import jax
    import jax.numpy as jnp

    if cfg.run.x64:
        jax.config.update("jax_enable_x64", True)
    from kdpp_jax.learner import make_learner

    precision = getattr(jax.lax.Precision, PRECISIONS[cfg.run.precision])
    dtype = jnp.float64 if cfg.run.x64 else jnp.float32
    return make_learner(build_env(cfg), cfg.kdpp, precision, dtype)


def train(cfg: Config, out_dir: Path, label: str = "kdpp", quiet: bool = False) -> dict:
    """Runs the configured experiment; returns the summary (also written to ``out_dir``)."""
    import jax

    learner = build_learner(cfg)
    k = cfg.run.seeds
    state = stack_states([learner.init()] * k)
    seed_keys = jax.random.split(jax.random.PRNGKey(cfg.run.seed), k)

    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
    final_reward = [None] * k
    test_return = [None] * k
    dict_size = [0] * k
    successes = [False] * k
    progress = Progress(cfg.kdpp.max_iterations, label, open(os.devnull, "w") if quiet else sys.stderr)
    warned = []
    log = open(out_dir / "metrics.jsonl", "w")

    def on_iteration(t, metrics, active, wall):
        for i in np.flatnonzero(active):
            row = {name: _jsonable(v[i]) for name, v in metrics.items()}
            row.update(seed=int(i), wall_s=wall)
            log.write(json.dumps(row) + "\n")
            final_reward[i], dict_size[i] = row["final_reward"], row["dictionary_size"]
            test_return[i] = row["test_return"]
            successes[i] = successes[i] or row["success"]
        log.flush()
        if np.any(metrics["dictionary_full"]) and not warned:
            warned.append(t)
            print(f"{label}: warning: the dictionary reached its capacity "
                  f"({cfg.kdpp.dictionary_capacity}) at iteration {t + 1}; the run continues "
                  "without adding points (see dictionary_rejected_full in metrics.jsonl)",
                  file=sys.stderr)
        rewards = [r for r in final_reward if r is not None] or [float("nan")]
        progress.update(
            t + 1,
            f"success {sum(successes)}/{k} final reward median {np.median(rewards):.3g} "
            f"best {np.max(rewards):.3g} dict {int(np.mean(dict_size))} "
            f"samples {int(metrics['samples'].max())} {wall:.2f}s/it",
        )

    t_start = time.perf_counter()
    try:
        state, success_at = run_batched(learner, state, seed_keys, cfg.kdpp.max_iterations,
                                        on_iteration)
    finally:
        log.close()
        progress.close()
    wall_s = time.perf_counter() - t_start
    final = jax.device_get(state)
    iterations_run = int(np.max(final.iteration))
    summary = {
        "config": label,
        "env": cfg.env_name,
        "seeds": k,
        "success_rate": sum(s is not None for s in success_at) / k,
        "iterations_to_success": success_at,
        "final_reward": final_reward,
        "test_return": test_return,
        "dictionary_size": [int(c) for c in final.dictionary.count],
        "iterations_run": iterations_run,
        "wall_s": wall_s,
        "wall_s_per_iteration": wall_s / iterations_run,
        "dictionary_full": [bool(c >= cfg.kdpp.dictionary_capacity) for c in final.dictionary.count],
        "dictionary_rejected_full": [int(x) for x in final.rejected_full],
        "samples_dropped": [int(x) for x in final.dropped_samples],
        "device": device_description(),
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def parse_args(argv):
    p = argparse.ArgumentParser(prog="kdpp-train", description="Train KDPP from a TOML config.")
    p.add_argument("config", help="TOML config file (see configs/)")
    p.add_argument("--seeds", type=int, help="number of independent seeds (overrides run.seeds)")
    p.add_argument("--out", help="output directory (default runs/<config name>)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value; repeatable")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    overrides = list(args.set)
    if args.seeds is not None:
        overrides.append(f"run.seeds={args.seeds}")
    label = Path(args.config).stem
    out = Path(args.out) if args.out else Path("runs") / label
    try:
        cfg = load_config(args.config, overrides)
        build_env(cfg)  # fail fast on constructor errors, before any compilation
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {str(out)!r} exists and is not a directory")
        try:
            out.mkdir(parents=True, exist_ok=True)
            probe = out / ".write-test"
            probe.write_text("")
            probe.unlink()
        except OSError as e:
            raise ConfigError(f"--out {str(out)!r} is not writable: {e.strerror}") from None
    except ConfigError as e:
        print(f"kdpp-train: error: {e}", file=sys.stderr)
        return 2
    summary = train(cfg, out, label, quiet=args.quiet)
    its = [s for s in summary["iterations_to_success"] if s is not None]
    print(
        f"{label}: success {len(its)}/{summary['seeds']}"
        + (f", iterations to success mean {np.mean(its):.1f} (min {min(its)}, max {max(its)})" if its else "")
        + f", dictionary size mean {np.mean(summary['dictionary_size']):.0f}"
        + f", {summary['wall_s']:.1f} s ({summary['wall_s_per_iteration']:.2f} s/iteration) on "
        + summary["device"]
        + f"; results in {out}/"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
