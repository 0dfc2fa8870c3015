"""Forms of the learner's M x M Cholesky factorisation, side by side, float64.

    python scripts/bench_cholesky.py [--sizes hand,arm,arm-seeds] [--blocks 256,512] [--json OUT]
        [--quick]

The system KDPP factors every iteration is ``P P^T + sigma^2 I`` over its dictionary slots
(4096 at the hand's bench size, 2048 for the arm, one per seed when seeds are vmapped). This
times, on systems of that kind (``P`` from the linalg part's Gaussian Gram of a random walk,
as the learner's), each form of ``kdpp_jax.linalg``: XLA's one call (``cholesky``, LAPACK on the
CPU, cuSOLVER on a GPU, a batched routine under vmap), the left-looking blocked form
(``blocked_cholesky``,
``run.cholesky = "blocked"``), the right-looking form with panel solves
(``right_looking_cholesky``) and the right-looking form whose panels are products with the
diagonal blocks' inverses (``right_looking_cholesky_by_products``), at each block size. One line
per form and size: time from the host, time per call with calls queued, the factor's largest
error against numpy's (relative to its largest entry) and the queued rate in TFLOP/s
(``batch x C^3 / 3``). ``--quick``: small sizes (a CPU smoke run).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import bench  # noqa: E402
from kdpp_jax.checkpoint import write_atomic  # noqa: E402
from kdpp_jax.kernels import HIGHEST  # noqa: E402
from kdpp_jax.linalg import (  # noqa: E402
    blocked_cholesky,
    cholesky,
    right_looking_cholesky,
    right_looking_cholesky_by_products,
)
from kdpp_jax.train import device_description  # noqa: E402

#: (name, order C, batch): the hand's bench system, one arm seed's, ten arm seeds vmapped
SIZES = {"hand": (4096, 1), "arm": (2048, 1), "arm-seeds": (2048, 10)}
QUICK_SIZES = {"small": (192, 1), "small-seeds": (192, 3)}
#: the smallest block size taken: the Python loop over blocks is unrolled into the program
MIN_BLOCK = 16


def systems(c: int, batch: int) -> np.ndarray:
    """``batch`` systems ``P P^T + 1e-2 I``, ``P = L^-1 K_MN`` over half as many samples as
    slots, from :func:`bench.linalg_problem` (the linalg part's Gaussian Gram of a random walk,
    jitter 1e-6): the learner's kind of system."""
    chols, rhs = bench.linalg_problem(c, c // 2, batch)
    p = np.stack([np.linalg.solve(chols[i], rhs[i]) for i in range(batch)])
    return np.einsum("bij,bkj->bik", p, p) + 1e-2 * np.eye(c)


def forms(blocks) -> dict:
    out = {"xla": lambda m: cholesky(m, HIGHEST, "xla")}
    for b in blocks:
        out[f"left-looking {b}"] = lambda m, b=b: blocked_cholesky(m, HIGHEST, b)
        out[f"right-looking, solves {b}"] = lambda m, b=b: right_looking_cholesky(m, b)
        out[f"right-looking, products {b}"] = (
            lambda m, b=b: right_looking_cholesky_by_products(m, b))
    return out


def run(sizes: dict, blocks=(256, 512), repeats: int = 10, log=print,
        on_row=lambda rows: None) -> list[dict]:
    """Every form at every size; ``on_row(rows)`` after each row (the rows so far), so that a
    run cut by a time limit keeps what it measured."""
    rows = []
    for name, (c, batch) in sizes.items():
        a = systems(c, batch)
        ref = np.stack([np.linalg.cholesky(m) for m in a])
        x = jnp.asarray(a if batch > 1 else a[0])
        for form, f in forms(blocks).items():
            if form != "xla" and int(form.rsplit(" ", 1)[1]) >= c:
                continue  # one block: the same as one call
            g = jax.jit(jax.vmap(f) if batch > 1 else f)
            t, first = bench.timeit(g, x, repeats=repeats, budget_s=5.0)
            tq = bench.timeit_queued(g, x, latency_s=t, budget_s=2.0)
            got = np.asarray(g(x)).reshape(ref.shape)
            err = float(np.abs(got - ref).max() / np.abs(ref).max())
            rate = batch * c ** 3 / 3 / tq / 1e12
            rows.append(dict(size=name, c=c, batch=batch, form=form, seconds=t,
                             seconds_queued=tq, first_call_s=first, rel_err_vs_numpy=err,
                             tflops_queued=rate))
            on_row(rows)
            log(f"  {name:11s} C {c:5d} x {batch:2d}  {form:26s} {t * 1e3:9.3f} ms  queued "
                f"{tq * 1e3:9.3f} ms  err {err:.1e}  {rate:6.2f} TFLOP/s")
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", help=f"comma-separated names of {tuple(SIZES)}, with --quick of "
                   f"{tuple(QUICK_SIZES)} (default: all)")
    p.add_argument("--blocks", default="256,512", help="block sizes of the blocked forms")
    p.add_argument("--json", type=Path, default=ROOT / "runs" / "bench" / "cholesky.json")
    p.add_argument("--quick", action="store_true", help="small sizes (CPU smoke run)")
    a = p.parse_args(argv)
    table = QUICK_SIZES if a.quick else SIZES
    names = a.sizes.split(",") if a.sizes else list(table)
    unknown = [n for n in names if n not in table]
    if unknown:
        p.error(f"unknown sizes {unknown}; choose from {tuple(table)}")
    try:
        blocks = tuple(int(b) for b in a.blocks.split(","))
    except ValueError:
        p.error(f"--blocks takes comma-separated integers, got {a.blocks!r}")
    if min(blocks) < MIN_BLOCK:
        p.error(f"block sizes must be >= {MIN_BLOCK} (each block is an unrolled step), "
                f"got {a.blocks!r}")
    if a.quick:
        blocks = tuple(min(b, 64) for b in blocks)
    device = device_description()
    print(f"# Cholesky forms on {device}, float64", flush=True)
    a.json.parent.mkdir(parents=True, exist_ok=True)

    def write(rows, partial=True):  # whole after every row: a file that is there is whole
        text = json.dumps(dict(device=device, rows=rows, partial=partial), indent=1)
        write_atomic(a.json, lambda f: f.write(text.encode()))

    rows = run({n: table[n] for n in names}, blocks, repeats=3 if a.quick else 10,
               log=lambda s: print(s, flush=True), on_row=write)
    write(rows, partial=False)
    print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
