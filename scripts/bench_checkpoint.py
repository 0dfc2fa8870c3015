"""A checkpoint's write and read, format 1 (every leaf as it is) against format 2 (large leaves
packed), side by side on the same state.

    python scripts/bench_checkpoint.py CKPT [--device] [--rounds 3] [--json OUT]
    python scripts/bench_checkpoint.py --synthetic [--seeds 10] [--capacity 2048] [--points 1552]
        [--samples 23000] [--store 30720] [--inverse] [--device] [--rounds 3] [--json OUT]

The state is a checkpoint's (any format ``kdpp-train`` wrote) or a synthetic one shaped like a
KDPP state: per seed a ``capacity x capacity`` factor (lower triangular, identity past ``points``),
``P P^T`` (symmetric, zero past ``points``), with ``--inverse`` the factor's inverse, and a store of
``store`` rows of which ``samples`` are filled. Each round writes both formats to a temporary
directory beside each other (format 1 as ``numpy.savez`` with its digest, as the code before
format 2 wrote it; format 2 through ``kdpp_jax.checkpoint``) and reads each back, verifying it;
it prints seconds per write and read, the file sizes and the ratios, and checks that both read
back bit for bit. Writes include the fsync, so the disk is in the figures.

With ``--device`` the state is put on JAX's default device first (float64 enabled) and each
write starts from there, as ``kdpp-train``'s do: its time includes the copy to the host, and a
third variant, format 2 with each large leaf trimmed of its padding on the device before the copy
(``kdpp_jax.checkpoint.DEVICE_TRIM``, a GPU's way), is timed beside the others; the copies' own
times are printed too.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from kdpp_jax import checkpoint as ck  # noqa: E402
from kdpp_jax.train import cpu_model  # noqa: E402


def synthetic_leaves(seeds, capacity, points, samples, store, inverse, seed=0):
    rng = np.random.default_rng(seed)
    leaves = []
    factor = np.broadcast_to(np.eye(capacity), (seeds, capacity, capacity)).copy()
    low = np.tril(rng.standard_normal((points, points)))
    factor[:, :points, :points] = low
    leaves.append(factor)
    if inverse:
        leaves.append(factor.copy())
    g = np.zeros((seeds, capacity, capacity))
    x = rng.standard_normal((points, points))
    g[:, :points, :points] = x + x.T
    leaves.append(g)
    for width in (4, 4):
        s = np.zeros((seeds, store, width))
        s[:, :samples] = rng.standard_normal((samples, width))
        leaves.append(s)
    leaves.append(np.zeros((seeds, capacity)))
    return leaves


def write_format_1(path, leaves, meta):
    meta = dict(meta, format_version=1)
    meta["sha256"] = ck._digest(leaves, meta)
    arrays = {f"leaf_{i:04d}": a for i, a in enumerate(leaves)}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    ck.write_atomic(path, lambda f: np.savez(f, **arrays))


def write_format_2(path, leaves, meta):
    ck._write_checkpoint(path.parent, leaves, dict(meta, format_version=2))


def trimmed_host_copy(leaves):
    """The device leaves' host copies, each large one trimmed of its padding on the device."""
    return ck._trimmed_on_device(leaves)


def same_bits(a, b):
    return (a.dtype == b.dtype and a.shape == b.shape
            and np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", nargs="?", type=Path)
    ap.add_argument("--synthetic", action="store_true")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--capacity", type=int, default=2048)
    ap.add_argument("--points", type=int, default=1552)
    ap.add_argument("--samples", type=int, default=23000)
    ap.add_argument("--store", type=int, default=30720)
    ap.add_argument("--inverse", action="store_true")
    ap.add_argument("--device", action="store_true",
                    help="write from the state on JAX's default device, trimmed there too")
    ap.add_argument("--trim-max-fraction", type=float, default=ck.TRIM_MAX_FRACTION,
                    help="with --device: cut a leaf only where the part kept is at most this "
                         "fraction of it (kdpp_jax.checkpoint.TRIM_MAX_FRACTION)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if not 0.0 < args.trim_max_fraction <= 1.0:
        ap.error("--trim-max-fraction must be in (0, 1]")
    ck.TRIM_MAX_FRACTION = args.trim_max_fraction
    if (args.checkpoint is None) == (not args.synthetic):
        ap.error("give a checkpoint file or --synthetic (one of them)")
    if args.synthetic:
        if not 0 <= args.points <= args.capacity or not 0 <= args.samples <= args.store:
            ap.error("need 0 <= points <= capacity and 0 <= samples <= store")
        leaves = synthetic_leaves(args.seeds, args.capacity, args.points, args.samples,
                                  args.store, args.inverse)
        source = (f"synthetic: {args.seeds} seeds, capacity {args.capacity}, {args.points} "
                  f"points, {args.samples} of {args.store} samples"
                  + (", with the inverse" if args.inverse else ""))
    else:
        try:
            _, leaves = ck._read(args.checkpoint)
        except (OSError, ValueError) as e:
            ap.error(f"cannot read {args.checkpoint}: {e}")
        source = str(args.checkpoint)
    raw = sum(a.nbytes for a in leaves)
    meta = {"iteration": 1, "success_at": [], "extra": {}, "config": {},
            "num_leaves": len(leaves)}
    machine = f"{cpu_model()} ({os.cpu_count()} cores)"  # the host packs and writes
    variants = [("format 1", write_format_1, None), ("format 2", write_format_2, None)]
    source_leaves = leaves
    if args.device:
        import jax

        jax.config.update("jax_enable_x64", True)
        source_leaves = [jax.device_put(a) for a in leaves]
        jax.block_until_ready(source_leaves)
        machine += f", from {jax.devices()[0].device_kind}"
        variants = [(n, w, ck.host_copies) for n, w, _ in variants]
        variants.append(("format 2, trimmed", write_format_2, trimmed_host_copy))
    print(f"{source}: {len(leaves)} leaves, {raw / 1e6:.1f} MB; {machine}")
    times = {name: {"write": [], "read": [], "copy": []} for name, _, _ in variants}
    sizes = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for name, write, copy in variants:
                d = Path(tmp) / name.replace(" ", "-").replace(",", "")
                d.mkdir(exist_ok=True)
                path = ck.checkpoint_path(d, 1)
                if copy is not None:  # new device arrays: jax keeps an array's host copy
                    source_leaves = [jax.numpy.copy(x) for x in source_leaves]
                    jax.block_until_ready(source_leaves)
                t = time.perf_counter()
                host = source_leaves if copy is None else copy(source_leaves)
                times[name]["copy"].append(time.perf_counter() - t)
                write(path, host, meta)
                times[name]["write"].append(time.perf_counter() - t)
                del host
                sizes[name] = path.stat().st_size
                t = time.perf_counter()
                _, back = ck._read(path)
                times[name]["read"].append(time.perf_counter() - t)
                if not all(same_bits(a, b) for a, b in zip(leaves, back)):
                    raise SystemExit(f"{name}: read back differs from what was written")
                del back
    print(f"{'':18} {'size MB':>9} {'write s (min, max)':>20} {'read s (min, max)':>20}"
          + (f" {'of the write, host copy s':>26}" if args.device else ""))
    for name in times:
        w, rd, c = times[name]["write"], times[name]["read"], times[name]["copy"]
        print(f"{name:18} {sizes[name] / 1e6:9.1f} {min(w):9.3f} {max(w):9.3f}  "
              f"{min(rd):9.3f} {max(rd):9.3f}"
              + (f" {min(c):13.3f} {max(c):12.3f}" if args.device else ""))

    def faster(a, b):
        return min(times[a]["write"]) / min(times[b]["write"])

    print(f"format 2: {sizes['format 1'] / sizes['format 2']:.2f}x smaller, written "
          f"{faster('format 1', 'format 2'):.2f}x faster (best of {args.rounds}); "
          + (f"trimmed on the device, written {faster('format 2', 'format 2, trimmed'):.2f}x "
             f"faster than format 2 copied whole; " if args.device else "")
          + f"{'all' if args.device else 'both'} read back bit for bit")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"source": source, "machine": machine, "raw_bytes": raw,
                                         "sizes": sizes, "times": times,
                                         "trim_max_fraction": ck.TRIM_MAX_FRACTION}, indent=2) + "\n")


if __name__ == "__main__":
    main()
