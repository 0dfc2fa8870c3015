"""The arm's forward kinematics written four ways, side by side in the throughput rollout.

    python scripts/bench_arm_kinematics.py [--dofs 100,20] [--batches 65536,1048576] [--json OUT]

The planar arm's end effector is ``(1/N) sum_k (cos, sin)(theta_1 + ... + theta_k)``: a cumulative
sum and 2N transcendentals per step. ``envs.arm.end_effector`` uses ``jnp.cumsum``, which XLA lowers
to a windowed reduction. This script times the rollout of ``bench_envs.arm_rollout_program`` (T = 50
random steps, vmapped over the batch, rewards summed) with each of the forms below in its place,
and reports env steps/s and each form's returns against the cumulative sum's on the same keys.

Measured on an H100 (2026-12-21, docs/performance.md, "Environments"): no form faster at every size,
so the arm keeps the cumulative sum.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import bench_envs  # noqa: E402
import envs.arm as arm  # noqa: E402


def triangular_matmul(theta: jax.Array) -> jax.Array:
    """The cumulative sum as a product with an upper-triangular matrix of ones (true float32)."""
    n = theta.shape[-1]
    ones = jnp.triu(jnp.ones((n, n), theta.dtype))
    cumulative = jnp.matmul(theta, ones, precision=jax.lax.Precision.HIGHEST)
    return arm.end_effector_of_cumulative(cumulative)


def blocked_cumsum(theta: jax.Array) -> jax.Array:
    """The cumulative sum in blocks of about sqrt(N): within each block, then block offsets."""
    n = theta.shape[-1]
    b = max(1, int(round(n ** 0.5)))
    while n % b:
        b -= 1
    inner = jnp.cumsum(theta.reshape(*theta.shape[:-1], n // b, b), -1)
    offsets = jnp.cumsum(inner[..., -1], -1) - inner[..., -1]
    return arm.end_effector_of_cumulative((inner + offsets[..., None]).reshape(theta.shape))


def sequential_sum(theta: jax.Array) -> jax.Array:
    """The cumulative sum unrolled joint by joint, the cosines and sines accumulated as it goes."""
    n = theta.shape[-1]
    acc = theta[..., 0]
    x, y = jnp.cos(acc), jnp.sin(acc)
    for k in range(1, n):
        acc = acc + theta[..., k]
        x, y = x + jnp.cos(acc), y + jnp.sin(acc)
    return jnp.stack([x, y], -1) / n


FORMS = {"cumsum": arm.end_effector, "triangular matmul": triangular_matmul,
         "blocked cumsum": blocked_cumsum, "sequential": sequential_sum}


@contextlib.contextmanager
def arm_kinematics(fn):
    """``envs.arm.end_effector`` replaced by ``fn`` inside the block (read at trace time)."""
    original = arm.end_effector
    arm.end_effector = fn
    try:
        yield
    finally:
        arm.end_effector = original


def run(dofs=(100, 20), batches=(65536, 1 << 20), steps: int = 50, repeats: int = 5,
        budget_s: float = 2.0) -> list[dict]:
    key = jax.random.PRNGKey(0)
    spec = jax.ShapeDtypeStruct(key.shape, key.dtype)
    rows = []
    for dof in dofs:
        for batch in batches:
            reference = None
            for name, fn in FORMS.items():
                with arm_kinematics(fn):
                    program = bench_envs.arm_rollout_program(arm.PlanarArm(dof), batch, steps)
                    compiled, compile_s = bench_envs.compile_program(program, spec)
                _, walls, out = bench_envs.time_calls(
                    lambda i, c=compiled: jax.block_until_ready(c(key)), repeats, budget_s)
                returns = np.asarray(out[1], np.float64)
                reference = returns if reference is None else reference
                rows.append(dict(
                    bench="arm kinematics", form=name, dof=dof, batch=batch, steps=steps,
                    steps_per_s=batch * steps / statistics.median(walls), compile_s=compile_s,
                    repeats=len(walls), returns_rel_diff=float(
                        np.abs(returns - reference).max() / np.abs(reference).max())))
                r = rows[-1]
                print(f"dof {dof:4d} batch {batch:8d} {name:18s} {r['steps_per_s']:9.3g} steps/s"
                      f"  compile {compile_s:5.1f} s"
                      f"  returns vs cumsum {r['returns_rel_diff']:.1e}", flush=True)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dofs", type=bench_envs._int_list, default=(100, 20))
    p.add_argument("--batches", type=bench_envs._int_list, default=(65536, 1 << 20))
    p.add_argument("--json", default=str(ROOT / "runs" / "bench" / "arm_kinematics.json"))
    args = p.parse_args(argv)
    print(f"device {bench_envs.device()}, jax {jax.__version__}", flush=True)
    rows = run(args.dofs, args.batches)
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"device": bench_envs.device(), "jax": jax.__version__,
                               "rows": rows}, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
