"""Tile and launch sweep of the fused preferences kernel (``preferences.preferences_fused``).

    python scripts/tune_fused.py [--n 1000000] [--actions 41] [--m 20000] [--precision tf32x3]
        [--configs 64x64:4:1,128x64:4:1,...] [--json OUT] [--quick]

Times the kernel at one size for every configuration, ``STATESxPOINTS[:WARPS[:STAGES]]`` (states
per program, dictionary points per step, Triton's ``num_warps`` and ``num_stages``; a missing or
``-`` field: Triton's default), beside the library's defaults (``fused_blocks``, ``fused_launch``),
and prints one line per configuration (time from the host, time per call with calls queued, the
largest error against the XLA form in true float32 on the first 4096 states), then the fastest.
The library's defaults come from such a sweep on an H200 (docs/performance.md, "Tuning the fused
kernel"); on another GPU this finds its own. The action tile is the library's for ``--actions``.

Off a GPU the kernel is interpreted: the launch settings do nothing and the times mean nothing,
so ``--quick`` (tiny sizes, a few configurations) only checks the machinery.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import bench  # noqa: E402
from kdpp_jax.kernels import KernelParams  # noqa: E402
from kdpp_jax.preferences import (  # noqa: E402
    FUSED_PRECISIONS,
    action_preferences_streamed,
    action_weights,
    fused_blocks,
    fused_launch,
    preferences_fused,
)
from kdpp_jax.train import device_description  # noqa: E402

#: the sweep of docs/performance.md ("Tuning the fused kernel"), run at N = 1e6, |A| = 41, M = 2e4
DEFAULT_CONFIGS = (
    [f"{n}x{m}:{w}" for n, m in [(128, 64), (64, 128), (128, 128), (128, 32), (256, 64), (64, 32),
                                  (32, 64), (256, 32)] for w in (4, 8)]
    + [f"{n}x64:4:{s}" for s in (1, 2, 3, 4) for n in (128, 64)] + ["64x64"])
QUICK_CONFIGS = ["16x16", "32x16:4:1"]


class Config(tuple):
    """``(states, points, warps, stages)``, warps and stages None for Triton's defaults."""

    def label(self) -> str:
        n, m, w, s = self
        return f"{n}x{m}:{'-' if w is None else w}:{'-' if s is None else s}"


def parse_config(text: str) -> Config:
    """``"128x64:4:1"`` -> ``Config((128, 64, 4, 1))``; ``ValueError`` for anything else."""
    parts = text.strip().split(":")
    try:
        n, m = (int(v) for v in parts[0].split("x"))
        rest = [None if v in ("", "-") else int(v) for v in parts[1:]]
    except ValueError:
        raise ValueError(f"a configuration is STATESxPOINTS[:WARPS[:STAGES]], got {text!r}") \
            from None
    if len(rest) > 2 or min(n, m) < 1 or any(v is not None and v < 1 for v in rest):
        raise ValueError(f"a configuration is STATESxPOINTS[:WARPS[:STAGES]], got {text!r}")
    w, s = (rest + [None, None])[:2]
    return Config((n, m, w, s))


def sweep(n: int, actions: int, m: int, precision: str, configs, ds: int = 24, da: int = 12,
          repeats: int = 3, log=print) -> list[dict]:
    """One row per configuration (the library's defaults first), float32, random data."""
    if precision not in FUSED_PRECISIONS:
        raise ValueError(f"precision must be one of {tuple(FUSED_PRECISIONS)}, got {precision!r}")
    params = KernelParams(4.0, 4.0)
    d, alpha, codes = bench.synthetic_dictionary(m, ds, da, actions, jnp.float32)
    states = jnp.asarray(np.random.default_rng(1).normal(size=(n, ds)), jnp.float32)
    check = min(n, 4096)
    ref = np.asarray(jax.jit(lambda s: action_preferences_streamed(
        s, d, alpha, codes, params, min(check, 2048), jax.lax.Precision.HIGHEST))(states[:check]))
    w = jax.jit(lambda: action_weights(d, alpha, codes, params))()
    bn0, bm0, ba = fused_blocks(actions, precision)
    default = Config((bn0, bm0, *fused_launch(actions, precision)))
    rows = []
    for cfg in [default] + [c for c in configs if c != default]:
        bn, bm, nw, ns = cfg
        f = jax.jit(lambda s, ww, b=(bn, bm, ba), nw=nw, ns=ns: preferences_fused(
            s, d, ww, params, blocks=b, precision=precision, num_warps=nw, num_stages=ns))
        try:
            t, first = bench.timeit(f, states, w, repeats=repeats, budget_s=5.0)
            tq = bench.timeit_queued(f, states, w, latency_s=t, budget_s=2.0, most=5)
            got = np.asarray(f(states[:check], w))
        except Exception as e:  # noqa: BLE001 - a configuration Triton cannot build is reported
            log(f"  {cfg.label():14s} failed: {type(e).__name__}: {str(e)[:160]}")
            continue
        err = float(np.abs(got - ref).max() / np.abs(ref).max())
        rows.append(dict(states=bn, points=bm, actions=ba, num_warps=nw, num_stages=ns,
                         default=cfg == default, seconds=t, seconds_queued=tq,
                         first_call_s=first, rel_err_vs_float32=err))
        log(f"  {cfg.label():14s}{' (default)' if cfg == default else '          '} "
            f"{t * 1e3:9.2f} ms  queued {tq * 1e3:9.2f} ms  err {err:.1e}")
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=1_000_000, help="states")
    p.add_argument("--actions", type=int, default=41)
    p.add_argument("--m", type=int, default=20_000, help="dictionary points")
    p.add_argument("--precision", default="tf32x3", choices=tuple(FUSED_PRECISIONS))
    p.add_argument("--configs", help="comma-separated STATESxPOINTS[:WARPS[:STAGES]]")
    p.add_argument("--json", type=Path, default=ROOT / "runs" / "bench" / "tune_fused.json")
    p.add_argument("--quick", action="store_true", help="tiny sizes: checks the machinery only")
    a = p.parse_args(argv)
    for key in ("n", "actions", "m"):
        if getattr(a, key) < 1:
            p.error(f"--{key} must be >= 1, got {getattr(a, key)}")
    if a.quick:
        a.n, a.m = min(a.n, 300), min(a.m, 100)
    try:
        configs = [parse_config(c) for c in (a.configs.split(",") if a.configs else
                                            QUICK_CONFIGS if a.quick else DEFAULT_CONFIGS)]
    except ValueError as e:
        p.error(str(e))
    device = device_description()
    print(f"# fused preferences sweep on {device}: N {a.n}, |A| {a.actions}, M {a.m}, "
          f"{a.precision}" + ("" if jax.default_backend() == "gpu" else
                               " (interpreted: times mean nothing here)"), flush=True)
    rows = sweep(a.n, a.actions, a.m, a.precision, configs,
                 log=lambda s: print(s, flush=True))
    if rows:
        best = min(rows, key=lambda r: r["seconds_queued"])
        label = Config((best["states"], best["points"], best["num_warps"],
                        best["num_stages"])).label()
        default = next((r for r in rows if r["default"]), None)
        than = ("" if default is None else " (the defaults)" if best is default else
                f" ({default['seconds_queued'] / best['seconds_queued']:.2f}x faster than the "
                f"defaults)")
        print(f"fastest: {label}, {best['seconds_queued'] * 1e3:.2f} ms queued{than}")
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(dict(device=device, n=a.n, actions=a.actions, m=a.m,
                                      precision=a.precision, rows=rows), indent=1))
    print(f"wrote {a.json}")
    return 0 if rows else 1


if __name__ == "__main__":
    raise SystemExit(main())
