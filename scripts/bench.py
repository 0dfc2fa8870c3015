"""The benchmark suite: prints tables, writes JSON; every figure is measured in this one run.

    python scripts/bench.py [--quick] [--parts ceilings,prefs,update,envs,e2e] [--json OUT]

Parts (all side by side on the same device, whose name heads the output):

* ``ceilings``: this device's own matmul rates (float32 at HIGHEST / HIGH / DEFAULT precision,
  float64), the fused ``exp`` rate and the copy bandwidth; the roofline floors below use these.
* ``prefs``: all-action preferences Psi(s, .) for N states x |A| actions against M dictionary points,
  the factored product-kernel form (:func:`kdpp_jax.preferences.action_preferences_streamed`)
  against the direct kernel on concatenated [s, a], and on a GPU the same factored form as one
  Pallas kernel that keeps each block of K_s on chip
  (:func:`kdpp_jax.preferences.action_preferences_fused`); each time beside its roofline floor (FLOPs
  and bytes counted, over the ceilings) and the achieved fraction; the relative error of each
  float32 precision against float64 on the first rows.
* ``update``: one whole KDPP learning update at hand size (DPP targets and normal equations over
  every stored sample, dictionary growth, the solve), in parts and whole, float64 and float32,
  with the float32 errors against float64.
* ``klspi`` (not in the default set): KLSPI's LSTD-Q normal equations over every stored sample,
  whitened each chunk (float32's order) against whitened once at the end (float64's), arm10-sized.
* ``dpp`` (not in the default set): one DPP iteration (10-DOF arm, 20 x 50 samples, float64)
  with T - 1 batches already stored, refactoring the dual system against keeping its Cholesky
  factor and extending it (``algo.incremental_factor``), side by side, with the weights'
  relative difference and XLA's memory analysis of each (the state donated, as ``kdpp-train``
  runs it).
* ``lspi`` (not in the default set): the pieces of one LSPI iteration (``LSPI_SIZES``: the 40 and
  100-DOF configs at the stores of their last iterations, float64): one grid-kernel evaluation,
  the state-kernel matrix and the dual LSTD-Q system from it (``algo.state_gram = "matrix"``),
  the system streamed with the greedy policy reading the next states' kernel rows and with the
  policy evaluating its own, the LU solve, the Bellman residual from the matrix and streamed.
* ``envs``: environment throughput (``scripts/bench_envs.py``).
* ``e2e``: ``kdpp-train`` wall time per iteration and to success, one seed and 10 seeds.
* ``seeds`` (not in the default set): 10 seeds in one program against one seed, every seed running
  the same iterations, so the ratio compares equal work (``e2e``'s runs stop at success).

A figure is a median over repeats after a warm-up call (compilation is reported apart). The size
grid is in ``SIZES``; ``--quick`` shrinks everything to run on a laptop CPU in about a minute.
Stopped by SIGTERM (``timeout``) or Ctrl-C, the run writes the rows measured by then to the JSON
with ``"partial": true`` and exits with 143 (130 for Ctrl-C); the ``envs`` part's rows count only
once the part is done.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

# (name, N states, |A| actions, M dictionary points, state dim, action-code dim)
SIZES = [
    ("hand", 5_000, 625, 3_600, 24, 12),
    ("scale-1e5", 100_000, 625, 10_000, 24, 12),
    # |A| = 41 (the 20-DOF arm's actions) at N = 1e6: with the hand's 625 the matmul alone is
    # 2.5e16 FLOPs, over a minute at the TF32 ceiling, per pass
    ("scale-1e6", 1_000_000, 41, 20_000, 24, 12),
]
QUICK_SIZES = [("hand-small", 500, 625, 360, 24, 12), ("scale-small", 4_000, 41, 1_000, 24, 12)]
PRECISIONS = ("highest", "high", "default")

#: every part's rows in the order measured: each ``bench_*`` appends to the list
#: :func:`part_rows` gave it, so a run stopped at its time limit writes what it measured
_MEASURED: list[list[dict]] = []


def part_rows() -> list[dict]:
    """A new part's row list, registered in ``_MEASURED`` (returned by the part when done)."""
    rows: list[dict] = []
    _MEASURED.append(rows)
    return rows


@functools.lru_cache(maxsize=None)
def bench_precisions() -> tuple[str, ...]:
    """:data:`PRECISIONS`, and on a GPU the float32 dot algorithms that compile there
    (``kdpp_jax.kernels.FLOAT32_ALGORITHMS``: split bfloat16 / TF32 products on the tensor
    cores; off a GPU they would run as ``highest``, so they are not benchmarked there)."""
    import jax

    from kdpp_jax.kernels import FLOAT32_ALGORITHMS, MATMUL_PRECISIONS, precision_runs_here

    if jax.default_backend() != "gpu":
        return PRECISIONS
    return PRECISIONS + tuple(a for a in FLOAT32_ALGORITHMS
                              if precision_runs_here(MATMUL_PRECISIONS[a]) is None)


def timeit(f, *args, repeats: int = 5, budget_s: float = 20.0):
    """(median seconds, first-call seconds) of ``f(*args)``; repeats shrink to fit ``budget_s``."""
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t0)
        if sum(times) > budget_s:
            break
    return float(np.median(times)), first


def timeit_queued(f, *args, latency_s: float, budget_s: float = 10.0, most: int = 20) -> float:
    """Seconds per call of ``f(*args)`` with calls dispatched back to back and one wait at the
    end: the device's time per call once the host's dispatch and wait overlap it, as inside a
    larger program (``timeit``'s figure is the latency of one call from the host, dispatch and
    wait included). ``latency_s``: that figure, to fit the calls in ``budget_s``."""
    import jax

    calls = int(max(3, min(most, budget_s / max(latency_s, 1e-6))))
    jax.block_until_ready(f(*args))
    t0 = time.perf_counter()
    out = None
    for _ in range(calls):
        out = f(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / calls


def fresh_copy(tree):
    """A device copy of every array of ``tree``: the argument of one call that donates it."""
    import jax

    return jax.tree_util.tree_map(lambda v: v.copy() if isinstance(v, jax.Array) else v, tree)


def timeit_donated(f, state, *rest, repeats: int = 8, queued: int = 12):
    """(median seconds from the host, seconds per call queued) of ``f(state, *rest)`` where ``f``
    donates ``state``, as the training loop's step does: every call gets its own fresh copy,
    made before its clock starts (the queued calls' copies all made first)."""
    import jax

    jax.block_until_ready(f(jax.block_until_ready(fresh_copy(state)), *rest))
    host = []
    for _ in range(repeats):
        s = jax.block_until_ready(fresh_copy(state))
        t0 = time.perf_counter()
        jax.block_until_ready(f(s, *rest))
        host.append(time.perf_counter() - t0)
    copies = jax.block_until_ready([fresh_copy(state) for _ in range(queued)])
    t0 = time.perf_counter()
    out = None
    for s in copies:
        out = f(s, *rest)
    jax.block_until_ready(out)
    return float(np.median(host)), (time.perf_counter() - t0) / queued


def rel_err(x, ref) -> float:
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    return float(np.linalg.norm(x - ref) / max(np.linalg.norm(ref), 1e-300))


def precision_of(name):
    from kdpp_jax.kernels import MATMUL_PRECISIONS

    return MATMUL_PRECISIONS[name]


# ---------------------------------------------------------------------------------------------
# ceilings

def measure_ceilings(quick: bool) -> dict:
    import jax
    import jax.numpy as jnp

    n = 1024 if quick else 8192
    out = {}
    key = jax.random.PRNGKey(0)
    for dtype, prec in [("float32", p) for p in bench_precisions()] + [("float64", "highest")]:
        a = jax.random.normal(key, (n, n), dtype)
        f = jax.jit(lambda x, y, p=precision_of(prec): jnp.matmul(x, y, precision=p))
        t, _ = timeit(f, a, a, repeats=5)
        out[f"matmul_{dtype}_{prec}"] = 2 * n**3 / t
    m = (1 << 20) if quick else (1 << 28)
    x = jax.random.uniform(key, (m // 4096, 4096), jnp.float32)
    t, _ = timeit(jax.jit(lambda v: jnp.sum(jnp.exp(-v), axis=1)), x)
    out["exp_per_s"] = m / t
    t, _ = timeit(jax.jit(lambda v: v * 2.0), x)
    out["bandwidth_bytes_per_s"] = 2 * 4 * m / t  # read + write
    return out


def floor_seconds(mm_flops, exps, nbytes, matmul_rate, c) -> float:
    """The roofline floor: the slowest of the matmul units, the exp units and memory."""
    return max(mm_flops / matmul_rate, exps / c["exp_per_s"], nbytes / c["bandwidth_bytes_per_s"])


# ---------------------------------------------------------------------------------------------
# all-action preferences

def synthetic_dictionary(m, ds, da, num_actions, dtype, seed=0, capacity=None):
    """A dictionary of m random points (states ~ N(0, 1), codes in {-1, 0, 1}), its factor the
    identity (the preferences never read it), random alpha and an action table."""
    import jax.numpy as jnp

    from kdpp_jax.dictionary import Dictionary

    rng = np.random.default_rng(seed)
    c = capacity or m
    states = np.zeros((c, ds))
    states[:m] = rng.normal(size=(m, ds))
    codes = rng.integers(-1, 2, size=(num_actions, da)).astype(float)
    actions = np.zeros((c, da))
    actions[:m] = codes[rng.integers(0, num_actions, size=m)]
    d = Dictionary(jnp.asarray(states, dtype), jnp.asarray(actions, dtype),
                   jnp.eye(1, dtype=dtype), jnp.asarray(m, jnp.int32))
    alpha = jnp.asarray(rng.normal(size=c), dtype)
    return d, alpha, jnp.asarray(codes, dtype)


def bench_preferences(sizes, ceilings, quick: bool) -> list[dict]:
    import jax
    import jax.numpy as jnp

    from kdpp_jax.kernels import KernelParams
    from kdpp_jax.preferences import (
        action_preferences_direct,
        action_preferences_fused,
        action_preferences_streamed,
        fused_agrees,
        fused_blocks,
    )

    def fused_here(dtype, precision="highest"):
        if jax.default_backend() != "gpu":
            return False  # interpret mode elsewhere: a correctness check, not a benchmark
        return fused_agrees(dtype, precision=precision)

    params = KernelParams(4.0, 4.0)  # wide enough that the kernel is not ~0 in 24 dimensions
    rows = part_rows()
    for name, n, a, m, ds, da in sizes:
        chunk = min(n, 2048 if m > 5000 else 5000)
        check = min(n, 512)  # rows compared against float64
        d64, alpha64, codes64 = synthetic_dictionary(m, ds, da, a, jnp.float64)
        states64 = jnp.asarray(np.random.default_rng(1).normal(size=(n, ds)))
        ref = action_preferences_streamed(states64[:check], d64, alpha64, codes64, params,
                                          chunk=check)
        cast = lambda t: jax.tree_util.tree_map(lambda x: x.astype(jnp.float32)  # noqa: E731
                                                if x.dtype == jnp.float64 else x, t)
        d32, alpha32, codes32, states32 = cast((d64, alpha64, codes64, states64))
        mm_flops = 2.0 * n * m * ds + 2.0 * n * m * a
        nbytes = 4.0 * (n * ds + m * (ds + da) + a * m + n * a)
        big = mm_flops > 2e14
        variants = [("factored", "float32", p) for p in bench_precisions()
                    if not (big and p == "highest")]
        if n * m <= 5e7:
            variants.append(("factored", "float64", "highest"))
        if n * a * m <= 2e10:  # the direct form is O(N |A| M): only at hand size
            variants += [("direct", "float32", "highest"), ("direct", "float32", "default")]
        if fused_here("float32"):  # one Pallas kernel, K_s kept on chip (GPU only)
            variants.append(("fused", "float32", "highest"))
        if fused_here("float32", "tf32x3"):  # the same with Triton's TF32x3 tensor-core dots
            variants.append(("fused", "float32", "tf32x3"))
        if n * m <= 5e7 and fused_here("float64"):
            variants.append(("fused", "float64", "highest"))
        for form, dtype, prec in variants:
            args = ((states64, d64, alpha64, codes64) if dtype == "float64"
                    else (states32, d32, alpha32, codes32))
            p = precision_of(prec)
            if form == "factored":
                f = jax.jit(lambda s, dd, al, co, p=p, ch=chunk: action_preferences_streamed(
                    s, dd, al, co, params, ch, p))
                flops, exps = mm_flops, float(n) * m
            elif form == "fused":
                f = jax.jit(lambda s, dd, al, co, pr=prec: action_preferences_fused(
                    s, dd, al, co, params, precision=pr))
                tiles = -(-a // fused_blocks(a, prec)[2])  # each action tile recomputes its exps
                flops, exps = 2.0 * n * m * ds * tiles + 2.0 * n * m * a, float(n) * m * tiles
            else:
                dchunk = max(1, min(n, int(2e8 // (a * m))))

                def f(s, dd, al, co, p=p, ch=dchunk):
                    rows = s.shape[0]
                    ch = min(ch, rows)
                    pad = -rows % ch
                    s = jnp.concatenate([s, jnp.zeros((pad, s.shape[1]), s.dtype)])
                    out = jax.lax.map(lambda x: action_preferences_direct(x, dd, al, co, params, p),
                                      s.reshape(-1, ch, s.shape[1]))
                    return out.reshape(-1, a)[:rows]

                f = jax.jit(f)
                flops, exps = 2.0 * n * a * m * (ds + da) + 2.0 * n * a * m, float(n) * a * m
            t, first = timeit(f, *args, repeats=3 if quick else 5, budget_s=30.0)
            tq = timeit_queued(f, *args, latency_s=t, budget_s=5.0 if quick else 15.0)
            rate = ceilings[f"matmul_{dtype}_{prec}"]
            floor = floor_seconds(flops, exps, nbytes * (2 if dtype == "float64" else 1), rate,
                                  ceilings)
            err = rel_err(f(*(x[:check] if i == 0 else x for i, x in enumerate(args))), ref) \
                if dtype == "float32" else 0.0
            rows.append(dict(bench="prefs", size=name, n=n, actions=a, m=m, form=form,
                             dtype=dtype, precision=prec, seconds=t, first_call_s=first,
                             seconds_queued=tq, floor_s=floor, fraction_of_floor=floor / t,
                             fraction_of_floor_queued=floor / tq, flops=flops,
                             rel_err_vs_float64=err))
            print(f"  prefs {name:11s} {form:8s} {dtype} {prec:7s} {t * 1e3:10.2f} ms  queued "
                  f"{tq * 1e3:10.2f} ms  floor {floor * 1e3:9.2f} ms  ({floor / t:5.1%}, queued "
                  f"{floor / tq:5.1%})  err {err:.1e}", file=sys.stderr, flush=True)
    return rows


# ---------------------------------------------------------------------------------------------
# one learning update at hand size

def hand_like_data(n, ds, num_actions, da, seed):
    """Trajectory-like states (random walks of 50 steps, like the hand's normalised observations)
    with random discrete actions and rewards."""
    rng = np.random.default_rng(seed)
    t = 50
    walks = np.cumsum(0.15 * rng.normal(size=(n // t + 1, t, ds)), axis=1)
    walks += rng.normal(scale=0.5, size=(n // t + 1, 1, ds))
    s = walks.reshape(-1, ds)[:n]
    nxt = np.concatenate([s[1:], s[-1:]])
    act = rng.integers(0, num_actions, size=n)
    rew = rng.normal(size=n)
    return s, act, rew, nxt


def build_update_inputs(dtype, quick: bool, capacity: int | None = None):
    """A hand-sized learner state just before an update: an ALD dictionary of about M points
    grown from trajectory-like states, N - B stored samples with ``P P^T`` over them, and B new
    samples (the iteration's rollouts) that are both offered to the dictionary and stored.
    ``capacity``: the dictionary's slots (default 4096; ``configs/hand.toml`` has 6144)."""
    import jax
    import jax.numpy as jnp

    from kdpp_jax.dictionary import empty_dictionary, grow_dictionary
    from kdpp_jax.gram import stored_gram
    from kdpp_jax.kernels import KernelParams
    from kdpp_jax.learner import LearnerConfig
    from kdpp_jax.rollout import Transitions
    from kdpp_jax.samples import append_samples, empty_store

    n, m_target, b, ds, a, da = (600, 360, 100, 24, 625, 12) if quick else (
        5000, 3600, 500, 24, 625, 12)
    default_capacity, chunk = (512, 256) if quick else (4096, 2048)
    capacity = capacity or default_capacity
    params = KernelParams(1.0, 4.0)
    rng = np.random.default_rng(0)
    codes = jnp.asarray(rng.integers(-1, 2, size=(a, da)), dtype)
    d = empty_dictionary(capacity, ds, da, dtype)
    pool = 0
    # an ALD dictionary of about m_target points from trajectory-like samples
    step = b // 2  # small steps, so the dictionary stops near m_target with room to grow
    grow = jax.jit(grow_dictionary)  # set-up, not timed: one compilation for every step
    while int(d.count) < m_target and pool < 400:
        s, act, _, _ = hand_like_data(step, ds, a, da, seed=100 + pool)
        d, _ = grow(d, jnp.asarray(s, dtype), codes[act], jnp.ones(step, bool), params, 1e-4,
                    1e-6)
        pool += 1

    def transitions(k, seed):
        s, act, rew, nxt = hand_like_data(k, ds, a, da, seed=seed)
        return Transitions(jnp.asarray(s, dtype), jnp.asarray(act, jnp.int32),
                           jnp.asarray(rew, dtype), jnp.asarray(nxt, dtype))

    store, _ = append_samples(empty_store(-(-n // chunk) * chunk, ds, dtype), transitions(n - b, 1))
    new = transitions(b, 2)
    cfg = LearnerConfig(dictionary_capacity=capacity, chunk_size=chunk, num_trajectories=b // 50,
                        steps_per_trajectory=50, max_iterations=-(-n // b), tol=1e-4,
                        jitter=1e-6, state_length_scale=params.state_length_scale,
                        action_length_scale=params.action_length_scale)
    gram = jax.jit(stored_gram, static_argnums=4)(d, store, codes, params, chunk)
    out = dict(config=cfg, d=d, store=store, gram=gram, new=new, codes=codes, params=params,
               chunk=chunk, sizes=dict(n=n, m=int(d.count), b=b, actions=a, capacity=capacity))
    return dict(out, **update_learner(out, dtype))


def update_learner(x, dtype, precision="highest", solve="xla", gram_block=None,
                   gram_inverse=False, factor=None):
    """The learner (matmuls at ``precision``, a name of ``kdpp_jax.kernels.MATMUL_PRECISIONS``;
    triangular solves and the system's factorisation in the form ``solve``, ``kdpp_jax.linalg``,
    or the factorisation in the form ``factor`` if given;
    ``gram_block`` new points per step of the kept ``P P^T``'s update, None: the default;
    ``gram_inverse``: ``run.gram_inverse``) and its state for ``build_update_inputs``'s data cast
    to ``dtype``."""
    import types

    import jax
    import jax.numpy as jnp

    from kdpp_jax.learner import make_learner

    def cast(t):
        return jax.tree_util.tree_map(
            lambda v: v.astype(dtype) if jnp.issubdtype(v.dtype, jnp.floating) else v, t)

    codes = cast(x["codes"])
    env = types.SimpleNamespace(action_codes=codes, observation_size=x["d"].states.shape[1])
    from kdpp_jax.gram import GRAM_BLOCK

    learner = make_learner(env, x["config"], precision_of(precision), dtype=dtype, solve=solve,
                           factor=factor or solve, gram_block=gram_block or GRAM_BLOCK,
                           gram_inverse=gram_inverse)
    d = cast(x["d"])
    state = learner.init()._replace(dictionary=d, samples=cast(x["store"]), gram=cast(x["gram"]),
                                    inv=learner.kept_inverse(d))
    return dict(learner=learner, state=state, new=cast(x["new"]))


def with_chunk_size(x, chunk: int):
    """``build_update_inputs``'s data for a learner that streams the store ``chunk`` samples at a
    time: the same samples, the store padded with empty rows to whole chunks."""
    import dataclasses

    import jax.numpy as jnp

    store = x["store"]
    pad = -(-store.capacity // chunk) * chunk - store.capacity
    padded = store._replace(**{f: jnp.pad(getattr(store, f), [(0, pad)] + [(0, 0)] * (
        getattr(store, f).ndim - 1)) for f in ("obs", "action", "reward", "next_obs")})
    return dict(x, store=padded, chunk=chunk,
                config=dataclasses.replace(x["config"], chunk_size=chunk))


def update_parts(learner, state, new, growth, grow_jit, params, sigma, d1, samples,
                 projection) -> dict:
    """``{part: (jitted function, arguments)}`` of :func:`bench_update`'s parts before the whole
    update, each on every dictionary slot: the growth (``growth(d, new, inv, inner=, group=)``,
    ``grow_jit`` its jitted default form) in its forms, and from the grown dictionary ``d1``,
    the appended store ``samples`` and the growth's ``projection`` (its ``P0``, which the kept
    ``P P^T`` reuses) the regression's pieces (the kept ``P P^T``'s in float64, the recomputed
    equations in float32)."""
    import jax
    import jax.numpy as jnp

    from kdpp_jax.linalg import factor_solve
    from kdpp_jax.regression import dual_weights, factor_system, solve_dual_weights

    h = state.hyper
    parts = {"dictionary growth": (grow_jit, (state.dictionary, new, state.inv))}
    if jax.default_backend() == "gpu":  # both in-block forms side by side
        from kdpp_jax.dictionary import pallas_agrees

        forms = ("xla", "pallas") if pallas_agrees(jnp.dtype(learner.dtype).name) else ("xla",)
        for inner in forms:
            parts[f"  growth, {inner} in-block pass"] = (
                jax.jit(functools.partial(growth, inner=inner)),
                (state.dictionary, new, state.inv))
        # the loop's host waits: one block per step instead of GPU_GROWTH_GROUP
        parts["  growth, one block per loop step"] = (
            jax.jit(functools.partial(growth, group=1)), (state.dictionary, new, state.inv))

    def equations(d1, alpha, samples):
        return learner.normal_equations(d1, alpha, samples, params, h.gamma, h.eta)

    if learner.incremental_gram:
        # with run.gram_inverse, the inverse of the grown factor (None without), extended from
        # the state's, is its own part, and the parts after it take it as an input
        inverse_jit = jax.jit(learner.factor_inverse)
        inv1 = inverse_jit(state.inv, state.dictionary, d1)

        def gram_update(state, d1, samples, new, inv, projection):
            return learner.update_gram(state.gram, state.dictionary, d1, samples, new, True,
                                       params, inv, projection)

        def targets(d1, alpha, samples, inv):
            u, finite, _ = learner.targets(d1, alpha, samples, params, h.gamma, h.eta)
            return factor_solve(d1.chol, u, learner.precision, learner.solve, inv=inv), finite

        gram1 = jax.jit(gram_update)(state, d1, samples, new, inv1, projection)
        rhs1 = jax.jit(targets)(d1, state.alpha, samples, inv1)[0]

        def solve(gram, chol, rhs, inv):
            factor, info = factor_system(gram, sigma, learner.factor, learner.precision)
            return (dual_weights(chol, factor, rhs, learner.precision, learner.solve, inv),
                    info.ok)

        if learner.gram_inverse:
            from kdpp_jax.linalg import lower_inverse_by_solve

            parts["inverse of the grown factor"] = (inverse_jit,
                                                    (state.inv, state.dictionary, d1))
            parts["(the inverse from scratch instead, recursive halving)"] = (
                jax.jit(learner.kept_inverse), (d1,))
            parts["(the inverse by one solve against the identity instead)"] = (
                jax.jit(lambda d: lower_inverse_by_solve(d.chol, learner.precision,
                                                         learner.solve)), (d1,))
        parts["P P^T update (new samples, new points)"] = (
            jax.jit(gram_update), (state, d1, samples, new, inv1, projection))
        parts["targets + P y"] = (jax.jit(targets), (d1, state.alpha, samples, inv1))
        parts["factor + solve"] = (jax.jit(solve), (gram1, d1.chol, rhs1, inv1))
        # what the kept P P^T and its update replace: the normal equations from scratch
        parts["(recomputing the normal equations instead)"] = (
            jax.jit(equations), (d1, state.alpha, samples))
    else:
        eqs1 = jax.jit(equations)(d1, state.alpha, samples)[0]
        parts["targets + normal equations (recomputed)"] = (
            jax.jit(equations), (d1, state.alpha, samples))
        parts["factor + solve"] = (jax.jit(lambda c, e: solve_dual_weights(
            c, e, sigma, learner.precision, learner.solve, learner.factor)), (d1.chol, eqs1))
    return parts

def bench_update(quick: bool) -> list[dict]:
    """One learning update as the learner does it (``Learner.regression`` after growth), in its
    parts. Float64 keeps ``P P^T`` and updates it; float32 recomputes the normal equations. Both
    run with one triangular solve per wide solve and one factorisation, and with the blocked forms
    of both (``kdpp_jax.linalg``); float32 also, on a GPU, at each float32 dot algorithm that
    compiles there (blocked, as the learner runs those)."""
    import jax
    import jax.numpy as jnp

    from kdpp_jax.dictionary import grow_dictionary
    from kdpp_jax.gram import stored_gram
    from kdpp_jax.learner import dpp_normal_equations
    from kdpp_jax.regression import solve_dual_weights
    from kdpp_jax.samples import append_samples

    sigma = 0.01
    rows, results = part_rows(), {}
    inputs64 = build_update_inputs(jnp.float64, quick)
    # a non-trivial alpha: one regression from alpha = 0
    x = inputs64
    h = x["state"].hyper
    eqs, _, _ = jax.jit(dpp_normal_equations, static_argnums=7)(
        x["state"].dictionary, x["state"].alpha, x["state"].samples, x["codes"], x["params"],
        h.gamma, h.eta, x["chunk"])
    alpha64, _ = solve_dual_weights(x["state"].dictionary.chol, eqs, sigma)
    from kdpp_jax.kernels import FLOAT32_ALGORITHMS

    # in the order of interest, so that a run cut by its time limit has these first: the
    # defaults, float64 with the kept P P^T updated 512 new points per step (run.gram_block: one
    # step for the hand's 346 new points, 3 triangular solves against the factor instead of 7)
    # and float32 with every stored sample in one chunk (one C x C triangular solve per sweep
    # instead of three; docs/performance.md, "The kept P P^T's block"), float64 with the solves
    # of the update as products with the factor's inverse (run.gram_inverse), alone and with 512
    # new points a step (of both the P P^T update and the inverse's extension)
    wide = 4 * int(inputs64["chunk"])
    # ``configs/hand.toml``'s learner: its 6144 slots, of which the regression takes the leading
    # block that holds the points (3840 of them for about 3750 points: 8 sizes, 768 apart), and
    # its chunks of 2560 stored samples (the 5000 in two chunks instead of three)
    hand_capacity, hand_chunk = (1024, 320) if quick else (6144, 2560)
    variants = [(jnp.float64, "highest", "xla", None, None, False, None),
                (jnp.float64, "highest", "xla", None, None, True, None),
                (jnp.float64, "highest", "xla", 512, None, True, None),
                (jnp.float64, "highest", "xla", 512, hand_chunk, True, hand_capacity),
                (jnp.float64, "highest", "xla", 512, None, False, None),
                (jnp.float32, "highest", "xla", None, None, False, None),
                (jnp.float32, "highest", "xla", None, wide, False, None),
                (jnp.float64, "highest", "blocked", None, None, False, None),
                (jnp.float32, "highest", "blocked", None, None, False, None)] + [
        (jnp.float32, p, "blocked", None, None, False, None) for p in bench_precisions()
        if p in FLOAT32_ALGORITHMS]
    for dtype, prec, tri, gram_block, chunk, inverse, capacity in variants:
        name = jnp.dtype(dtype).name + ("" if prec == "highest" else f" {prec}") + (
            " blocked" if tri == "blocked" and prec == "highest" else "") + (
            f" gram {gram_block}" if gram_block else "") + (f" chunk {chunk}" if chunk else "") + (
            " inverse" if inverse else "") + (f" capacity {capacity}" if capacity else "")
        base = inputs64 if capacity is None else build_update_inputs(jnp.float64, quick,
                                                                     capacity)
        base = base if chunk is None else with_chunk_size(base, chunk)
        x = dict(base, **update_learner(base, dtype, prec, tri, gram_block, inverse))
        learner, new = x["learner"], x["new"]
        slots = learner.config.dictionary_capacity
        state = x["state"]._replace(alpha=jnp.pad(alpha64, (0, slots - alpha64.shape[0])).astype(
            dtype))
        h, params = state.hyper, x["params"]
        codes = learner.action_codes

        def growth(d, new, inv, inner=None, group=None):  # inv: kept with run.gram_inverse
            return grow_dictionary(d, new.obs, codes[new.action], jnp.ones(new.action.shape, bool),
                                   params, h.tol, h.jitter, precision=learner.precision,
                                   inner=inner, solve=learner.solve, inv=inv, group=group,
                                   block_sizes=learner.block_sizes)

        def update_state(state, new):  # as Learner.iteration does it, lines 7-20: the new
            # state (which the donated row's caller donates, as kdpp-train does: XLA then writes
            # the grown factor, P P^T and the inverse into the old ones' buffers instead of
            # copying them first) and the points added
            d, info = growth(state.dictionary, new, state.inv)
            samples, dropped = append_samples(state.samples, new)
            alpha, gram, *_, inv = learner.regression_on_block(state, d, samples, new,
                                                               dropped == 0, info.projection)
            return state._replace(dictionary=d, samples=samples, alpha=alpha, gram=gram,
                                  inv=inv), info.added

        def update(state, new):
            s, added = update_state(state, new)
            return s.alpha, s.gram, s.dictionary.count, added

        grow_jit = jax.jit(growth)
        d1, info1 = grow_jit(state.dictionary, new, state.inv)
        samples = append_samples(state.samples, new)[0]
        # the hand.toml-sized column times the learner's whole update (on the leading block)
        # alone
        parts = {} if capacity else update_parts(learner, state, new, growth, grow_jit, params,
                                                 sigma, d1, samples, info1.projection)
        update_jit = jax.jit(update)
        parts["whole update"] = (update_jit, (state, new))

        def record(part, t, tq, **extra):
            rows.append(dict(bench="update", dtype=jnp.dtype(dtype).name, precision=prec,
                             solve=tri, gram_block=learner.gram_block,
                             gram_inverse=learner.gram_inverse,
                             chunk_size=learner.config.chunk_size, part=part, seconds=t,
                             seconds_queued=tq, **extra, **x["sizes"]))
            print(f"  update {name:16s} {part:40s} {t * 1e3:9.2f} ms  queued {tq * 1e3:9.2f} ms",
                  file=sys.stderr, flush=True)

        for part, (f, args) in parts.items():
            t, first = timeit(f, *args, repeats=10, budget_s=20.0)
            record(part, t, timeit_queued(f, *args, latency_s=t, budget_s=5.0),
                   first_call_s=first)
        record("whole update, state donated",
               *timeit_donated(jax.jit(update_state, donate_argnums=0), state, new), donated=True)
        new_alpha, gram, count, added = update_jit(state, new)
        for r in rows[len(rows) - len(parts) - 1:]:  # the problem each column solved: a capacity
            # that fills during the growth stops it (4096 slots: 346 of 500 candidates join)
            r.update(points_after_growth=int(count), points_added=int(added))
        print(f"  update {name:16s} {int(added)} points added, {int(count)} after the growth",
              file=sys.stderr, flush=True)
        results[name] = dict(alpha=np.asarray(new_alpha, np.float64), count=int(count),
                             added=int(added), gram=np.asarray(gram, np.float64),
                             d1=jax.device_get(d1), samples=jax.device_get(samples))
    # errors: the float64 update against recomputation, and float32 against float64
    r64, r32 = results["float64"], results["float32"]
    x = inputs64
    from kdpp_jax.kernels import product_gram

    d1, samples = r64["d1"], r64["samples"]
    full = np.asarray(jax.jit(stored_gram, static_argnums=4)(d1, samples, x["codes"], x["params"],
                                                              x["chunk"]))
    n = int(samples.count)
    knm = np.asarray(product_gram(samples.obs[:n], x["codes"][samples.action[:n]], d1.states,
                                  d1.actions, x["params"]))
    mask = np.arange(d1.states.shape[0]) < min(r64["count"], r32["count"])
    fit64 = knm @ np.where(mask, r64["alpha"], 0)
    fit32 = knm @ np.where(mask, r32["alpha"], 0)
    errs = dict(
        bench="update_errors",
        dictionary_added_float64=r64["added"], dictionary_added_float32=r32["added"],
        gram_update_vs_recomputed_float64=rel_err(r64["gram"], full),
        fitted_values_float32_vs_float64=(rel_err(fit32, fit64)
                                          if r64["count"] == r32["count"] else None),
        gram_float32_vs_float64=rel_err(r32["gram"], r64["gram"]),
        **x["sizes"],
    )
    for name, r in results.items():  # blocked solves, and the float32 dot algorithms (GPU)
        if " " in name:
            key = name.replace(" ", "_")
            errs[f"dictionary_added_{key}"] = r["added"]
            errs[f"fitted_values_{key}_vs_float64"] = (  # alpha is zero past the 4096 slots
                rel_err(knm @ np.where(mask, r["alpha"][:mask.shape[0]], 0), fit64)
                if r["count"] == r64["count"] else None)
    # the float64 update's alpha against an independent float64 reference: the same
    # subset-of-regressors problem, min |K_NM alpha - y|^2 + sigma^2 alpha^T K_MM alpha, solved
    # by numpy's dense solves with P = L^-1 K_MN from scratch on the host
    m = r64["count"]
    eqs_ref, _, _ = jax.jit(dpp_normal_equations, static_argnums=7)(
        jax.device_put(d1), jnp.asarray(alpha64), jax.device_put(samples), x["codes"],
        x["params"], x["state"].hyper.gamma, x["state"].hyper.eta, x["chunk"])
    chol = np.asarray(d1.chol)[:m, :m]
    p = np.linalg.solve(chol, knm[:, :m].T)  # (m, n)
    beta_ref = np.linalg.solve(p @ p.T + sigma**2 * np.eye(m), np.asarray(eqs_ref.rhs)[:m])
    alpha_ref = np.linalg.solve(chol.T, beta_ref)
    fit_ref = knm[:, :m] @ alpha_ref
    errs["fitted_values_float64_vs_reference"] = rel_err(knm[:, :m] @ r64["alpha"][:m], fit_ref)
    rows.append(errs)
    print(f"  update errors {json.dumps(errs)}", file=sys.stderr, flush=True)
    return rows


# ---------------------------------------------------------------------------------------------
# the dense linear algebra of an update, one operation at a time, one seed and ten

# (name, capacity C, columns n, batch): at hand size a chunk of the float32 recomputation, the
# growth's candidates and a block of new points (the float64 update's narrow solves, 1.4 TFLOP/s
# on an H100 as one triangular solve); an arm iteration's new samples for one seed and for ten
# seeds vmapped (as ``kdpp-train --seeds 10`` runs them)
LINALG_SIZES = [("hand chunk", 4096, 2048, 1), ("hand growth", 4096, 500, 1),
                ("hand new points", 4096, 128, 1), ("arm 1 seed", 2048, 1000, 1),
                ("arm 10 seeds", 2048, 1000, 10)]
QUICK_LINALG_SIZES = [("small", 256, 128, 1), ("small 3 seeds", 256, 128, 3)]


def linalg_problem(c, n, batch, seed=0):
    """An ill-conditioned SPD system like K_MM's (a Gaussian Gram of points along a random walk,
    jitter 1e-6), its float64 Cholesky factor, and a right-hand side like K_MN's, stacked
    ``batch`` times (different per batch element)."""
    rng = np.random.default_rng(seed)
    chols, rhs = [], []
    for _ in range(batch):
        x = np.cumsum(0.15 * rng.normal(size=(c, 8)), axis=0) / 3
        sq = np.sum(x * x, 1)
        k = np.exp(-0.5 * np.maximum(sq[:, None] + sq[None] - 2 * x @ x.T, 0) / 2.0)
        chols.append(np.linalg.cholesky(k + 1e-6 * np.eye(c)))
        y = x[rng.integers(0, c, n)] + 0.1 * rng.normal(size=(n, 8))
        sy = np.sum(y * y, 1)
        rhs.append(np.exp(-0.5 * np.maximum(sy[:, None] + sq[None] - 2 * y @ x.T, 0) / 2.0).T)
    return np.stack(chols), np.stack(rhs)


def bench_linalg(quick: bool, names=None) -> list[dict]:
    """Triangular solve ``L^-1 K_MN`` (one solve, and :func:`kdpp_jax.linalg.blocked_lower_solve`
    with matmuls at each precision), the ``P P^T`` product and the Cholesky factorisation (one
    call, and :func:`kdpp_jax.linalg.blocked_cholesky` at each precision), at one seed and at ten
    vmapped: where the update's time goes, and whether batching over seeds costs
    more than the batch's FLOPs (batched triangular solves and factorisations). ``names``: only
    the sizes of these names (``--sizes``)."""
    import jax
    import jax.numpy as jnp
    from jax.scipy.linalg import solve_triangular

    from kdpp_jax.kernels import FLOAT32_ALGORITHMS
    from kdpp_jax.linalg import (SOLVE_BLOCK, block_substitution, blocked_cholesky,
                                 blocked_lower_solve, lower_triangular_product)

    rows = part_rows()
    variants = [("float64", "highest"), ("float32", "highest")] + [
        ("float32", p) for p in bench_precisions() if p in FLOAT32_ALGORITHMS]
    sizes = QUICK_LINALG_SIZES if quick else LINALG_SIZES
    if names:
        sizes = [v for v in LINALG_SIZES + QUICK_LINALG_SIZES if v[0] in names]
    for size, c, n, batch in sizes:
        chol64, rhs64 = linalg_problem(c, n, batch)
        p64 = np.stack([np.linalg.solve(chol64[i], rhs64[i]) for i in range(batch)])
        g64 = np.einsum("bij,bkj->bik", p64, p64)
        a64 = g64 + 1e-4 * np.eye(c)
        l64 = np.linalg.cholesky(a64)
        inv64 = np.stack([np.tril(np.linalg.inv(m)) for m in chol64])  # run.gram_inverse's
        vec64 = np.stack([np.linalg.solve(a64[i], rhs64[i, :, 0]) for i in range(batch)])
        for dtype, prec in variants:
            dt = jnp.dtype(dtype)
            pr = precision_of(prec)
            chol, rhs, p, a, inv = (jnp.asarray(v, dt) for v in (chol64, rhs64, p64, a64, inv64))
            ops = {f"blocked solve, {k} rows" if k != SOLVE_BLOCK else "blocked solve": (
                jax.vmap(lambda l, b, k=k: blocked_lower_solve(l, b, pr, block=k)), (chol, rhs),
                c * c * n, p64) for k in (SOLVE_BLOCK, SOLVE_BLOCK // 2)}
            ops["P P^T"] = (jax.vmap(lambda x: jnp.matmul(x, x.T, precision=pr)), (p,),
                            2 * c * c * n, g64)
            # L^-1 K_MN as the product with the kept inverse (run.gram_inverse): one matmul, and
            # in 4 row blocks that skip the triangle's zeros (kdpp_jax.linalg.INVERSE_PARTS);
            # both counted at the full product's FLOPs, so their rates compare as times do
            for parts in (1, 4):
                ops["inverse product" + (f", {parts} parts" if parts > 1 else "")] = (
                    jax.vmap(lambda t, b, parts=parts: lower_triangular_product(t, b, pr, parts)),
                    (inv, rhs), 2 * c * c * n, p64)
            ops["blocked cholesky"] = (jax.vmap(lambda x: blocked_cholesky(x, pr)), (a,),
                                       c ** 3 / 3, l64)
            if prec == "highest":  # the ops without a precision argument, once per dtype
                ops["triangular solve"] = (
                    jax.vmap(lambda l, b: solve_triangular(l, b, lower=True)), (chol, rhs),
                    c * c * n, p64)
                ops["cholesky"] = (jax.vmap(jnp.linalg.cholesky), (a,), c ** 3 / 3, l64)
                # the system's two vector solves L^-T L^-1 b (regression.dual_weights): one
                # triangular solve each, and by diagonal-block inverses (the GPU's form,
                # kdpp_jax.linalg.VECTOR_SOLVE_BLOCKS)
                lsys, bvec = jnp.asarray(l64, dt), jnp.asarray(rhs64[:, :, 0], dt)
                ops["vector solves"] = (jax.vmap(lambda l, b: solve_triangular(
                    l, solve_triangular(l, b, lower=True), lower=True, trans=1)), (lsys, bvec),
                    2 * c * c, vec64)
                for k in (128, 256):
                    ops[f"vector solves, {k}-row block inverses"] = (jax.vmap(
                        lambda l, b, k=k: block_substitution(
                            l, block_substitution(l, b, k, False, pr), k, True, pr)),
                        (lsys, bvec), 2 * c * c, vec64)
            for op, (f, args, flops, ref) in ops.items():
                f = jax.jit(f)
                t, first = timeit(f, *args, repeats=3 if quick else 10, budget_s=20.0)
                err = rel_err(f(*args), ref) if ref is not None and dtype == "float32" else None
                rows.append(dict(bench="linalg", size=size, capacity=c, n=n, batch=batch, op=op,
                                 dtype=dtype, precision=prec, seconds=t, first_call_s=first,
                                 flops=float(flops) * batch, tflops=float(flops) * batch / t / 1e12,
                                 rel_err_vs_float64=err))
                print(f"  linalg {size:14s} {op:16s} {dtype} {prec:8s} {t * 1e3:9.3f} ms "
                      f"{rows[-1]['tflops']:7.2f} TFLOP/s err {err}", file=sys.stderr, flush=True)
    return rows


# ---------------------------------------------------------------------------------------------
# KLSPI's LSTD-Q normal equations: the two orders of the whitening

# (name, capacity C, dictionary points M, stored samples N): about KLSPI's dictionary size at arm10,
# early and late in a 30-iteration run of 1000 samples per iteration (arm10's capacity is 4096)
KLSPI_SIZES = [("arm10 first", 3072, 800, 2048), ("arm10 early", 3072, 800, 8192),
               ("arm10 late", 3072, 800, 24576)]
QUICK_KLSPI_SIZES = [("small", 256, 100, 1024)]


def bench_klspi(quick: bool, names=None) -> list[dict]:
    """:func:`kdpp_jax.baselines.lspi.klspi_normal_equations` over a store of N samples, whitening
    each chunk against whitening once at the end (float64's default), in float64 and float32, on
    a dictionary of M random-walk states (10 joints, the arm's 21 single-joint actions) in a
    capacity of C. Errors are against the float64 whiten-each-chunk result. ``names``: only the
    sizes of these names (``--sizes``)."""
    import jax
    import jax.numpy as jnp

    from kdpp_jax.baselines.lspi import klspi_normal_equations
    from kdpp_jax.dictionary import empty_dictionary, grow_dictionary
    from kdpp_jax.kernels import KernelParams
    from kdpp_jax.samples import SampleStore

    ds, chunk = 10, 2048 if not quick else 256
    codes64 = np.concatenate([np.zeros((1, ds)), np.eye(ds), -np.eye(ds)])
    rows = part_rows()
    sizes = QUICK_KLSPI_SIZES if quick else KLSPI_SIZES
    if names:
        sizes = [v for v in KLSPI_SIZES + QUICK_KLSPI_SIZES if v[0] in names]
    for size, c, m, n in sizes:
        rng = np.random.default_rng(0)
        obs = np.cumsum(0.0875 * rng.integers(-1, 2, size=(n, ds)), axis=0) % np.pi - np.pi / 2
        nxt = obs + 0.0875 * rng.integers(-1, 2, size=(n, ds))
        act, rew = rng.integers(0, len(codes64), n), -rng.uniform(0, 50, n)
        ref = None
        for dtype in ("float64", "float32"):
            dt = jnp.dtype(dtype)
            params = KernelParams(jnp.asarray(1.5, dt), jnp.asarray(4.0, dt))
            codes = jnp.asarray(codes64, dt)
            store = SampleStore(jnp.asarray(obs, dt), jnp.asarray(act, jnp.int32),
                                jnp.asarray(rew, dt), jnp.asarray(nxt, dt), jnp.int32(n))
            d, _ = jax.jit(grow_dictionary)(
                empty_dictionary(c, ds, ds, dt), store.obs[:m], codes[store.action[:m]],
                jnp.ones(m, bool), params, jnp.asarray(1e-4, dt), jnp.asarray(1e-6, dt))
            policy = lambda st: (jnp.abs(st[:, 0]) * 13).astype(jnp.int32)  # noqa: E731
            for each in (True, False):
                f = jax.jit(lambda d, st, each=each: klspi_normal_equations(
                    d, st, codes, params, policy, 0.95, chunk, whiten_each_chunk=each)[0])
                t, first = timeit(f, d, store, repeats=2 if quick else 3, budget_s=60.0)
                eqs = f(d, store)
                if ref is None:
                    ref = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), eqs)
                err = max(rel_err(eqs.gram, ref.gram), rel_err(eqs.rhs, ref.rhs))
                flops = (n // chunk + (n % chunk > 0)) * 2 * c * c * chunk * (2 if each else 1)
                flops += 0 if each else 2 * c ** 3
                rows.append(dict(bench="klspi", size=size, capacity=c, m=int(d.count), n=n,
                                 dtype=dtype, order="each chunk" if each else "once",
                                 seconds=t, first_call_s=first, flops=float(flops),
                                 tflops=flops / t / 1e12, rel_err_vs_float64=err))
                print(f"  klspi {size:12s} {dtype} whiten {rows[-1]['order']:10s} "
                      f"{t * 1e3:9.1f} ms err {err:.1e}", file=sys.stderr, flush=True)
    return rows


# ---------------------------------------------------------------------------------------------
# DPP: refactoring the dual system against extending the kept factor

#: iterations T of the 10-DOF arm's DPP (store capacity T x 1000 rounded up to 2048-sample chunks);
#: the benchmarked iteration is the last, with (T - 1) x 1000 samples stored before it
DPP_ITERATIONS = (8, 16)
QUICK_DPP_ITERATIONS = (2,)


def dpp_store_before_last(learner, iterations: int, seed: int = 0):
    """A DPP state with the samples of ``iterations - 1`` uniform exploration batches stored,
    weights 0 (the start of the benchmarked iteration; both forms get the same)."""
    import jax

    state, key = learner.init(), jax.random.PRNGKey(seed)
    explore = jax.jit(lambda st, k: learner._explore(st, k)[2])
    for t in range(iterations - 1):
        state = state._replace(samples=explore(state, jax.random.fold_in(key, t)))
    return state


def factor_of_store(learner, state):
    """The kept factor of ``state``'s stored samples (by one float64 Cholesky), as
    :meth:`DppLinearLearner.iteration` with ``algo.incremental_factor`` keeps it."""
    import jax
    import jax.numpy as jnp

    from kdpp_jax.baselines.dpp_linear import dpp_dual_system

    h, c = state.hyper, learner.config
    k = int(state.samples.count)
    system, _, _ = jax.jit(lambda st: dpp_dual_system(
        st, state.weights, learner.state_kernel(st), learner.action_table, h.gamma, h.eta,
        h.sigma, c.chunk_size))(state.samples)
    chol = jnp.linalg.cholesky(system[:k, :k])
    del system
    return state._replace(factor=state.factor.at[:k, :k].set(chol))


LSPI_SIZES = [("arm40 late", "configs/arm40.toml", 40960, 2048),
              ("arm100 late", "configs/arm100.toml", 51200, 2048)]
QUICK_LSPI_SIZES = [("small", "configs/arm10.toml", 2048, 512)]


def lspi_fit_times(t: dict) -> tuple[float, float, float] | None:
    """From one size's ``{part: seconds}`` of :func:`bench_lspi`: the system and Bellman residual
    from the state-kernel matrix (the matrix included), streamed, and streamed with the policy
    evaluating its own kernel rows; None if a part is missing (a stopped run)."""
    need = ("state-kernel matrix", "system from the matrix", "Bellman residual from the matrix",
            "system, policy from the kernel rows", "Bellman residual, streamed",
            "system, policy evaluating its own")
    if not all(k in t for k in need):
        return None
    residual = t["Bellman residual, streamed"]
    return (t["state-kernel matrix"] + t["system from the matrix"]
            + t["Bellman residual from the matrix"],
            t["system, policy from the kernel rows"] + residual,
            t["system, policy evaluating its own"] + residual)


def bench_lspi(quick: bool, names=None) -> list[dict]:
    """The pieces of one LSPI iteration of a config (float64, its grid and actions) at a store of
    N samples (random walks of the config's trajectory length, stored in order as the rollouts
    store them): one grid-kernel evaluation (chunk x N); the state-kernel matrix K_s(S, S)
    (``algo.state_gram = "matrix"``) and the dual LSTD-Q system from it; the system streamed, with
    the greedy policy reading the next states' kernel rows and with the policy evaluating its own
    (one kernel evaluation more per chunk); the LU solve; the Bellman residual from the matrix and
    streamed. ``names``: only the sizes of these names (``--sizes``)."""
    import jax
    import jax.numpy as jnp

    from kdpp_jax.baselines.lspi import (
        dual_bellman_residual,
        dual_greedy_actions,
        lstdq_dual_solve,
        lstdq_dual_system,
        stored_state_gram,
    )
    from kdpp_jax.config import load_config
    from kdpp_jax.samples import SampleStore
    from kdpp_jax.train import build_learner

    rows = part_rows()
    sizes = QUICK_LSPI_SIZES if quick else LSPI_SIZES
    if names:
        sizes = [z for z in LSPI_SIZES + QUICK_LSPI_SIZES if z[0] in names]
    for name, path, n, chunk in sizes:
        cfg = load_config(ROOT / path, ["algo.name=lspi", f"kdpp.chunk_size={chunk}",
                                        "algo.max_dual_gb=1000"])
        learner = build_learner(cfg)
        grid, table, gamma, ridge = (learner.state_grid, learner.action_table, cfg.kdpp.gamma,
                                     learner.algo.ridge)
        ds, na = grid.centers.shape[0], table.shape[0]
        rng = np.random.default_rng(0)
        low, high = np.asarray(grid.centers.min(1)), np.asarray(grid.centers.max(1))
        steps = cfg.kdpp.steps_per_trajectory  # random walks stored trajectory by trajectory
        walks = np.empty((-(-n // steps), steps + 1, ds))
        walks[:, 0] = rng.uniform(low, high, (walks.shape[0], ds))
        for t in range(steps):
            walks[:, t + 1] = np.clip(walks[:, t] + 0.05 * (high - low)
                                      * rng.normal(size=(walks.shape[0], ds)), low, high)
        obs = walks[:, :-1].reshape(-1, ds)[:n]
        nxt = walks[:, 1:].reshape(-1, ds)[:n]
        store = SampleStore(jnp.asarray(obs), jnp.asarray(rng.integers(0, na, n), jnp.int32),
                            jnp.asarray(rng.normal(size=n)), jnp.asarray(nxt),
                            jnp.asarray(n, jnp.int32))
        c = jnp.asarray(rng.normal(size=n) / n)
        kern, prec = learner.state_kernel, learner.precision

        def system(store, c, form, gram=None):
            k = kern(store)
            pi = dual_greedy_actions(k, store, c, table, prec)
            policy = (lambda x: pi(x)) if form == "own" else pi
            return lstdq_dual_system(store, k, table, policy, gamma, ridge, chunk, prec, gram,
                                     learner.next_piece)[:2]

        def residual(store, c, gram=None):
            return dual_bellman_residual(store, c, kern(store), table, gamma, chunk, prec,
                                         learner.next_piece, gram)

        # (part, function, its arguments from the results so far)
        pieces = [
            ("grid kernel, one chunk", jax.jit(lambda st: kern(st)(st.obs[:chunk])),
             lambda out: (store,)),
            ("state-kernel matrix", jax.jit(lambda st: stored_state_gram(st, kern(st), chunk)),
             lambda out: (store,)),
            ("system from the matrix", jax.jit(lambda st, c, g: system(st, c, "matrix", g)),
             lambda out: (store, c, out["state-kernel matrix"])),
            ("system, policy from the kernel rows", jax.jit(lambda st, c: system(st, c, "rows")),
             lambda out: (store, c)),
            ("system, policy evaluating its own", jax.jit(lambda st, c: system(st, c, "own")),
             lambda out: (store, c)),
            ("LU solve", jax.jit(lstdq_dual_solve), lambda out: out["system from the matrix"]),
            ("Bellman residual from the matrix", jax.jit(residual),
             lambda out: (store, c, out["state-kernel matrix"])),
            ("Bellman residual, streamed", jax.jit(residual), lambda out: (store, c)),
        ]
        streamed_forms = {"system, policy from the kernel rows": "system from the matrix",
                          "system, policy evaluating its own": "system from the matrix",
                          "Bellman residual, streamed": "Bellman residual from the matrix"}
        out, by_part = {}, {}
        for part, f, inputs in pieces:
            args = inputs(out)
            t, first = timeit(f, *args, repeats=1 if quick else 2, budget_s=30.0)
            res = f(*args)
            flops = {"grid kernel, one chunk": 2 * chunk * n * ds * grid.centers.shape[1],
                     "LU solve": 2 * n ** 3 / 3}.get(part)
            row = by_part[part] = dict(
                bench="lspi", size=name, config=path, n=n, state_dim=ds, actions=na,
                chunk_size=chunk, part=part, seconds=t, first_call_s=first,
                tflops=flops / t / 1e12 if flops else None)
            if part in streamed_forms:  # against the matrix form's result: the system, or
                ref = streamed_forms[part]  # the residual's two sums
                a, b = ((res[0], out[ref][0]) if part.startswith("system")
                        else (jnp.asarray(res), jnp.asarray(out[ref])))
                row["rel_diff_vs_matrix"] = float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))
                row["matrix_speedup"] = t / by_part[ref]["seconds"]
            else:
                out[part] = res
            rows.append(row)
            print(f"  lspi {name} N={n} ds={ds} {part:38s} {t * 1e3:10.1f} ms", file=sys.stderr,
                  flush=True)
            del res
        del out
    return rows


def bench_dpp(quick: bool) -> list[dict]:
    """The last iteration of the 10-DOF arm's DPP, refactoring against the kept factor."""
    import jax
    import jax.numpy as jnp

    from envs.arm import PlanarArm
    from kdpp_jax.baselines import DppLinearLearner
    from kdpp_jax.config import AlgoConfig
    from kdpp_jax.learner import LearnerConfig
    from kdpp_jax.train import compiled_bytes

    rows = part_rows()
    for t_max in QUICK_DPP_ITERATIONS if quick else DPP_ITERATIONS:
        # quick: half the trajectories (500 samples an iteration; a smoke test's sizes)
        cfg = LearnerConfig(num_trajectories=10 if quick else 20, steps_per_trajectory=50,
                            test_steps=50, max_iterations=t_max, chunk_size=256 if quick else 2048)
        weights = {}
        blocks = 1 if quick else AlgoConfig().num_block_sizes  # quick: one branch to compile
        for form, algo in (("refactor", AlgoConfig(jitter_tries=0, num_block_sizes=blocks)),
                           ("kept factor", AlgoConfig(incremental_factor=True,
                                                      num_block_sizes=blocks))):
            learner = DppLinearLearner(PlanarArm(10), cfg, algo, dtype=jnp.float64)
            state = dpp_store_before_last(learner, t_max)
            if algo.incremental_factor:
                state = factor_of_store(learner, state)
            start = int(state.samples.count)
            step = jax.jit(learner.iteration).lower(state, jax.random.PRNGKey(1)).compile()
            # memory as kdpp-train compiles it, the state donated (the kept factor then counts
            # once); the timed program keeps its input, so that it can be called again. Not in
            # the quick run (a smoke test: one compilation per form saved)
            need = None if quick else compiled_bytes(jax.jit(
                learner.iteration, donate_argnums=0).lower(state, jax.random.PRNGKey(1)).compile())
            t, first = timeit(lambda s, f=step: f(s, jax.random.PRNGKey(1)), state,
                              repeats=1 if quick else 3, budget_s=120.0)
            new, m = step(state, jax.random.PRNGKey(1))
            weights[form] = np.asarray(new.weights)
            n = cfg.store_capacity
            rows.append(dict(bench="dpp", capacity=n, batch=cfg.samples_per_iteration,
                             stored_before=start,
                             stored_after=int(m["samples"]), form=form, seconds=t,
                             first_call_s=first, xla_bytes=need,
                             xla_square_arrays=need / (n * n * 8) if need else None,
                             solve_ok=bool(m["solve_ok"])))
            print(f"  dpp N={n} stored {start} {form:12s} {t:8.2f} s "
                  f"({need / 1e9 if need else float('nan'):.2f} GB by XLA)", file=sys.stderr,
                  flush=True)
            del state, new, step
        ref = weights["refactor"]
        rows[-1]["rel_diff_vs_refactor"] = float(np.abs(weights["kept factor"] - ref).max()
                                                 / np.abs(ref).max())
        rows[-1]["speedup_vs_refactor"] = rows[-2]["seconds"] / rows[-1]["seconds"]
    return rows


# ---------------------------------------------------------------------------------------------
# the learner at scale: N = 1e6 stored samples, M = 2e4 dictionary points

def scale_inputs(n, m, b, new_points, ds, da, num_actions, chunk, dtype, seed=0):
    """A learner state at scale, without running the N / b iterations that would fill it: a store
    of ``n`` random transitions (``b`` of them this iteration's), a dictionary of ``m`` random
    points with its true factor, of which the last ``new_points`` were added this iteration, and
    random alpha. The kept ``P P^T`` is left at the learner's initial zeros: its values do not
    change the time of anything the benchmark runs."""
    import types

    import jax
    import jax.numpy as jnp

    from kdpp_jax.dictionary import Dictionary
    from kdpp_jax.kernels import KernelParams, product_gram
    from kdpp_jax.learner import LearnerConfig, make_learner
    from kdpp_jax.rollout import Transitions
    from kdpp_jax.samples import SampleStore

    params = KernelParams(4.0, 4.0)  # wide enough that K_MM is not nearly the identity
    rng = np.random.default_rng(seed)
    cap_m = -(-m // 512) * 512
    codes = jnp.asarray(rng.integers(-1, 2, size=(num_actions, da)), dtype)
    states = np.zeros((cap_m, ds))
    states[:m] = rng.normal(size=(m, ds))
    acts = np.zeros((cap_m, da))
    acts[:m] = np.asarray(codes)[rng.integers(0, num_actions, size=m)]
    states, acts = jnp.asarray(states, dtype), jnp.asarray(acts, dtype)

    @jax.jit
    def factor(states, acts):  # chol(K_MM + jitter I) on the points, identity on the padding
        live = jnp.arange(cap_m) < m
        k = product_gram(states, acts, states, acts, params, jax.lax.Precision.HIGHEST)
        eye = jnp.eye(cap_m, dtype=dtype)
        return jnp.linalg.cholesky(jnp.where(live[:, None] & live[None, :], k + 1e-6 * eye, eye))

    chol1 = factor(states, acts)
    m0 = m - new_points
    keep = jnp.arange(cap_m) < m0
    chol0 = jnp.where(keep[:, None] & keep[None, :], chol1, jnp.eye(cap_m, dtype=dtype))
    d1 = Dictionary(states, acts, chol1, jnp.asarray(m, jnp.int32))
    d0 = Dictionary(states, acts, chol0, jnp.asarray(m0, jnp.int32))
    cap_n = -(-n // chunk) * chunk
    obs = np.zeros((cap_n, ds))
    obs[:n] = rng.normal(size=(n, ds))
    nxt = np.zeros((cap_n, ds))
    nxt[:n] = obs[:n] + 0.1 * rng.normal(size=(n, ds))
    action = np.zeros(cap_n, np.int32)
    action[:n] = rng.integers(0, num_actions, size=n)
    reward = np.zeros(cap_n)
    reward[:n] = -np.sum(obs[:n] ** 2, axis=1)
    store = SampleStore(jnp.asarray(obs, dtype), jnp.asarray(action), jnp.asarray(reward, dtype),
                        jnp.asarray(nxt, dtype), jnp.asarray(n, jnp.int32))
    new = Transitions(store.obs[n - b:n], store.action[n - b:n], store.reward[n - b:n],
                      store.next_obs[n - b:n])
    cfg = LearnerConfig(dictionary_capacity=cap_m, chunk_size=chunk, num_trajectories=b // 50,
                        steps_per_trajectory=50, max_iterations=-(-n // b), tol=1e-4,
                        state_length_scale=params.state_length_scale,
                        action_length_scale=params.action_length_scale)
    env = types.SimpleNamespace(action_codes=codes, observation_size=ds)
    learner = make_learner(env, cfg, dtype=dtype)
    alpha = jnp.asarray(np.where(np.arange(cap_m) < m, rng.normal(size=cap_m), 0.0), dtype)
    old = store._replace(count=jnp.asarray(n - b, jnp.int32))
    state = learner.init()._replace(dictionary=d0, samples=old, alpha=alpha)
    return dict(learner=learner, state=state, d1=d1, store=store, new=new, params=params,
                sizes=dict(n=n, m=m, b=b, new_points=new_points, actions=num_actions, ds=ds,
                           capacity_n=cap_n, capacity_m=cap_m, chunk=chunk))


def bench_scale(quick: bool) -> list[dict]:
    """One iteration's regression at N = 1e6 stored samples and M = 2e4 dictionary points
    (float64, as the learner runs by default): the kept ``P P^T`` updated with the iteration's
    samples and points, the targets and ``P y`` over all N, the M x M solve; and, once, ``P P^T``
    from scratch (what keeping it saves). Peak device memory is read from the allocator."""
    import jax
    import jax.numpy as jnp

    n, m, b, new_points, chunk = (20000, 1000, 1000, 128, 2048) if quick else (
        1_000_000, 20000, 1000, 128, 8192)
    x = scale_inputs(n, m, b, new_points, 24, 12, 41, chunk, jnp.float64)
    learner, state, d1, store, new = x["learner"], x["state"], x["d1"], x["store"], x["new"]
    h, params = state.hyper, x["params"]
    stats = getattr(jax.devices()[0], "memory_stats", lambda: None)
    gram_fn = jax.jit(learner.full_gram)
    rows = part_rows()

    def row(part, f, args, once=False):
        if once:  # one call, compilation included (it is seconds against a sub-second compile)
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args))
            t = first = time.perf_counter() - t0
        else:
            t, first = timeit(f, *args, repeats=5, budget_s=30.0)
        mem = stats() or {}
        rows.append(dict(bench="scale", dtype="float64", part=part, seconds=t, first_call_s=first,
                         once=once, peak_bytes_in_use=mem.get("peak_bytes_in_use"), **x["sizes"]))
        print(f"  scale {part:44s} {t * 1e3:10.1f} ms", file=sys.stderr, flush=True)

    # the kept P P^T's values do not change the time of anything below (its correctness at hand
    # size is bench update's gram_update_vs_recomputed and tests/test_gram.py), so it starts at 0
    # rather than from a second from-scratch pass
    row("P P^T from scratch (all N, all M; replaced)", gram_fn,
        (state._replace(dictionary=d1, samples=store),), once=True)

    def regression(state, d1, store, new):
        return learner.regression(state, d1, store, new, jnp.array(True))[0]

    def gram_update(state, d1, store, new):
        return learner.update_gram(state.gram, state.dictionary, d1, store, new, True, params)

    def targets(d1, alpha, store):
        return learner.targets(d1, alpha, store, params, h.gamma, h.eta)[0]

    row("P P^T update (b new samples, new points)", jax.jit(gram_update), (state, d1, store, new))
    row("targets + K_MN y (per sweep)", jax.jit(targets), (d1, state.alpha, store))
    row("regression: update + sweep + factor + solve", jax.jit(regression),
        (state, d1, store, new))
    return rows


# ---------------------------------------------------------------------------------------------
# end to end

def e2e_command(config, seeds: int, out: Path, sets) -> list[str]:
    """The ``kdpp-train`` command line of one e2e row: no checkpoints, no progress bar, and no
    persistent compilation cache (kdpp-train's default keeps one), so that the first
    iteration's figure is a compilation, not a cache hit of an earlier run."""
    cmd = [sys.executable, "-m", "kdpp_jax.train", str(config), "--seeds", str(seeds), "--out",
           str(out), "--quiet", "--checkpoint-every", "0", "--no-compile-cache"]
    for s in sets:
        cmd += ["--set", s]
    return cmd


def bench_e2e(configs, seeds_list, extra_sets, out_root: Path) -> list[dict]:
    rows = part_rows()
    for config in configs:
        for seeds in seeds_list:
            out = out_root / f"e2e-{Path(config).stem}-{seeds}"
            cmd = e2e_command(config, seeds, out, extra_sets.get(Path(config).stem, []))
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
            wall = time.perf_counter() - t0
            if proc.returncode != 0:
                rows.append(dict(bench="e2e", config=config, seeds=seeds, error=proc.stderr[-500:]))
                continue
            summary = json.loads((out / "summary.json").read_text())
            per_it = {}
            for line in (out / "metrics.jsonl").read_text().splitlines():
                r = json.loads(line)
                per_it[r["iteration"]] = r["wall_s"]
            its = [per_it[k] for k in sorted(per_it)]
            done = [s for s in summary["iterations_to_success"] if s is not None]
            rows.append(dict(
                bench="e2e", config=Path(config).stem, seeds=seeds, process_wall_s=wall,
                run_wall_s=summary["wall_s"], first_iteration_s=its[0],
                median_iteration_s=float(np.median(its[1:])) if len(its) > 1 else its[0],
                iterations=len(its), success_rate=summary["success_rate"],
                mean_iterations_to_success=float(np.mean(done)) if done else None,
                sets=extra_sets.get(Path(config).stem, [])))
            print(f"  e2e {rows[-1]}", file=sys.stderr, flush=True)
    return rows


def seeded_run(config, sets, iterations: int):
    """``(cfg, learner, step)`` for ``iterations`` iterations of ``config`` with ``sets``
    (``kdpp.max_iterations`` raised to them if below: the store holds max_iterations x I x J),
    ``step`` the iteration over a leading seed axis as ``kdpp-train`` batches it, its state
    donated as there (since 2026-12-23, second session; the caller must not reuse a state it
    passed in). Without donation each call copied the state's three C x C arrays: the compiled
    program has three such copies without it and none with it (a small arm, CPU), and ten arm4
    seeds' profile on an H100 three copies of 10 x 2048 x 2048, 0.66 of 31.3 ms."""
    from kdpp_jax.config import load_config
    from kdpp_jax.train import build_learner, seed_batched

    cfg = load_config(config, list(sets))
    if cfg.kdpp.max_iterations < iterations:
        cfg = load_config(config, list(sets) + [f"kdpp.max_iterations={iterations}"])
    learner = build_learner(cfg)
    return cfg, learner, seed_batched(learner, learner.iteration, donate=True)


def iteration_keys(seed: int, k: int):
    """``t -> (k,)`` keys of iteration t for ``k`` seeds, as ``kdpp-train`` makes them
    (``fold_in`` of each seed's key)."""
    import jax

    keys = jax.random.split(jax.random.PRNGKey(seed), k)
    return lambda t: jax.vmap(lambda kk: jax.random.fold_in(kk, t))(keys)


def bench_seeds(configs, seeds_list, iterations: int, extra_sets) -> list[dict]:
    """Seconds per iteration of ``K`` seeds in one program against one seed, on the same work.

    ``e2e`` runs to success, so its seeds stop at different iterations and a one-seed run that
    succeeds early does less work than ten seeds that go on. Here every seed runs the same
    ``iterations`` iterations (nothing frozen), batched as ``kdpp-train`` batches them (``vmap``,
    or ``lax.map`` where the learner's ``seed_batching`` says so), so the stored samples and
    dictionaries grow alike and iteration t costs the same per seed in every run. The ratio of
    the medians over iterations 2.. (the first compiles) is the cost of ``K`` seeds in units of one.
    """
    import jax

    from kdpp_jax.train import compiler_options_of, stack_states

    rows = part_rows()
    for config in configs:
        path = ROOT / config if not Path(config).is_absolute() else config
        cfg, learner, step = seeded_run(path, extra_sets.get(Path(config).stem, []), iterations)
        batching = getattr(learner, "seed_batching", "vmap")
        per_k = {}
        for k in seeds_list:
            state = stack_states([learner.init()] * k)
            keys_at = iteration_keys(cfg.run.seed, k)
            times = []
            for t in range(iterations):
                kt = keys_at(t)
                t0 = time.perf_counter()
                state, metrics = step(state, kt)
                jax.block_until_ready(metrics)
                times.append(time.perf_counter() - t0)
            per_k[k] = times
            rows.append(dict(
                bench="seeds", config=Path(config).stem, seeds=k, iterations=iterations,
                batching=batching, first_iteration_s=times[0],
                median_iteration_s=float(np.median(times[1:])) if iterations > 1 else times[0],
                iteration_s=times, dictionary_size=np.asarray(metrics["dictionary_size"]).tolist(),
                samples=np.asarray(metrics["samples"]).tolist(),
                compiler_options=compiler_options_of(learner)))
            print(f"  seeds {config} K={k}: median {rows[-1]['median_iteration_s']:.4f} s/it",
                  file=sys.stderr, flush=True)
        base = [r for r in rows if r["config"] == Path(config).stem and r["seeds"] == seeds_list[0]]
        for r in rows:
            if r["config"] == Path(config).stem and r["bench"] == "seeds":
                r["cost_vs_first"] = r["median_iteration_s"] / base[0]["median_iteration_s"]
    return rows


# ---------------------------------------------------------------------------------------------

#: the preferences' error against float64 at which a float32 form counts as accurate enough for
#: the target (float32's own 4e-7 to 4e-6 passes; TF32's 2.4e-4 to 9.5e-4, above the ALD
#: threshold TOL = 1e-4, does not: docs/performance.md, "All-action preferences")
PREFS_TARGET_ERR = 1e-5


def prefs_target_lines(prefs: list[dict]) -> list[str]:
    """Per size, among the float32 rows within :data:`PREFS_TARGET_ERR` of float64 (any form but
    the direct baseline): the row nearest its own floor with calls queued (each row's floor is
    that of its own matmul precision), its multiple of that floor from the host and queued,
    whether the target's 2x holds from the host (for any such row) or only queued, the row
    nearest its floor from the host if it is another, and the fastest such row if another."""
    lines = []
    for size in dict.fromkeys(r["size"] for r in prefs):
        ok = [r for r in prefs if r["size"] == size and r["dtype"] == "float32"
              and r["form"] != "direct" and r["rel_err_vs_float64"] <= PREFS_TARGET_ERR]
        if not ok:
            lines.append(f"{size}: no float32 row within {PREFS_TARGET_ERR:.0e} of float64")
            continue
        best = min(ok, key=lambda r: r["seconds_queued"] / r["floor_s"])
        host = min(ok, key=lambda r: r["seconds"] / r["floor_s"])
        x, xq = best["seconds"] / best["floor_s"], best["seconds_queued"] / best["floor_s"]
        xh = host["seconds"] / host["floor_s"]
        verdict = ("within 2x" if xh <= 2 else "within 2x queued only" if xq <= 2
                   else "not within 2x")
        line = (f"{size}: nearest its floor {best['form']} {best['precision']} "
                f"{best['seconds_queued'] * 1e3:.2f} ms queued, {x:.2f}x the floor from the host, "
                f"{xq:.2f}x queued: {verdict}")
        if host is not best:
            line += f" (from the host: {host['form']} {host['precision']} {xh:.2f}x)"
        fastest = min(ok, key=lambda r: r["seconds_queued"])
        if fastest is not best:
            line += (f" (fastest: {fastest['form']} {fastest['precision']} "
                     f"{fastest['seconds_queued'] * 1e3:.2f} ms queued)")
        lines.append(line)
    return [""] + lines if lines else []


def print_tables(device, ceilings, rows):
    print(f"# kdpp-jax benchmarks on {device}")
    if ceilings:
        print("\nceilings: " + ", ".join(
            f"{k} {v:.3g}" for k, v in ceilings.items()))
    prefs = [r for r in rows if r["bench"] == "prefs"]
    if prefs:
        print("\n| size | N | A | M | form | dtype | precision | time (ms) | queued (ms) | "
              "floor (ms) | of floor | queued, of floor | rel. err vs f64 |")
        print("|" + "---|" * 13)
        for r in prefs:
            print(f"| {r['size']} | {r['n']} | {r['actions']} | {r['m']} | {r['form']} | "
                  f"{r['dtype']} | {r['precision']} | {r['seconds'] * 1e3:.2f} | "
                  f"{r['seconds_queued'] * 1e3:.2f} | {r['floor_s'] * 1e3:.2f} | "
                  f"{r['fraction_of_floor']:.0%} | {r['fraction_of_floor_queued']:.0%} | "
                  f"{r['rel_err_vs_float64']:.1e} |")
        for line in prefs_target_lines(prefs):
            print(line)
    dpp = [r for r in rows if r["bench"] == "dpp"]
    if dpp:
        print("\nDPP iteration (10-DOF arm, float64), refactoring vs the kept factor")
        print("\n| capacity N | stored before | form | time (s) | XLA memory (N^2 x 8 B) |"
              " speed-up | weights rel. diff |")
        print("|" + "---|" * 7)
        for r in dpp:
            sq = r["xla_square_arrays"]
            print(f"| {r['capacity']} | {r['stored_before']} | {r['form']} | "
                  f"{r['seconds']:.2f} | {'-' if sq is None else f'{sq:.2f}'} | "
                  f"{r.get('speedup_vs_refactor', 1.0):.2f}x | "
                  f"{r.get('rel_diff_vs_refactor', 0.0):.1e} |")
    lspi = [r for r in rows if r["bench"] == "lspi"]
    if lspi:
        print("\nLSPI iteration pieces (float64, random stores)")
        print("\n| size | N | state dims | actions | part | time (ms) | TFLOP/s | note |")
        print("|" + "---|" * 8)
        for r in lspi:
            note = (f"{r['matrix_speedup']:.2f}x the matrix's time, rel. diff "
                    f"{r['rel_diff_vs_matrix']:.1e}" if "matrix_speedup" in r else "")
            tf = "-" if r["tflops"] is None else f"{r['tflops']:.3g}"
            print(f"| {r['size']} | {r['n']} | {r['state_dim']} | {r['actions']} | {r['part']} | "
                  f"{r['seconds'] * 1e3:.1f} | {tf} | {note} |")
        for size in dict.fromkeys(r["size"] for r in lspi):
            t = {r["part"]: r["seconds"] for r in lspi if r["size"] == size}
            forms = lspi_fit_times(t)
            if forms:
                m, rows_, own = forms
                print(f"\n{size}: the fit's kernel pieces (system + Bellman residual), from the "
                      f"matrix {m * 1e3:.1f} ms (with the matrix itself), streamed "
                      f"{rows_ * 1e3:.1f} ms ({rows_ / m:.2f}x), streamed with the policy "
                      f"evaluating its own {own * 1e3:.1f} ms ({own / m:.2f}x); the LU "
                      f"{t['LU solve'] * 1e3:.1f} ms besides")
    upd = [r for r in rows if r["bench"] == "update"]
    if upd:
        s = upd[0]
        print(f"\nlearning update, N = {s['n']} stored samples, M = {s['m']} dictionary points "
              f"(capacity {s['capacity']}), {s['b']} candidates, |A| = {s['actions']}")
        from kdpp_jax.gram import GRAM_BLOCK

        def column(r):
            return (r["dtype"], r["precision"], r["solve"], r["gram_block"], r["chunk_size"],
                    r["gram_inverse"], r["capacity"])

        cols = list(dict.fromkeys(column(r) for r in upd))
        print("\n| part | " + " | ".join(
            d + ("" if p == "highest" else f" {p}") + (" blocked" if v == "blocked" else "")
            + ("" if g == GRAM_BLOCK else f" gram {g}")
            + ("" if c == s["chunk_size"] else f" chunk {c}") + (" inverse" if i else "")
            + ("" if k == s["capacity"] else f" capacity {k}")
            + " (ms)" for d, p, v, g, c, i, k in cols) + " |")
        print("|---" * (len(cols) + 1) + "|")
        for part in dict.fromkeys(r["part"] for r in upd):
            t = {column(r): r["seconds"] for r in upd if r["part"] == part}
            print(f"| {part} | " + " | ".join(f"{t.get(c, math.nan) * 1e3:.2f}" for c in cols)
                  + " |")
        # the device's time per update with calls queued (no dispatch and wait between them)
        for part in ("whole update", "whole update, state donated"):
            t = {column(r): r.get("seconds_queued", math.nan) for r in upd if r["part"] == part}
            print(f"| {part}, calls queued | " + " | ".join(
                f"{t.get(c, math.nan) * 1e3:.2f}" for c in cols) + " |")
    for r in rows:
        if r["bench"] == "update_errors":
            print("\nfloat32 vs float64: " + ", ".join(f"{k} {v}" for k, v in r.items()
                                                      if k != "bench"))
    lin = [r for r in rows if r["bench"] == "linalg"]
    if lin:
        print("\ndense linear algebra of an update (C x C factor, C x n right-hand side, batch "
              "vmapped)\n\n| size | C | n | batch | operation | dtype | precision | ms | TFLOP/s | "
              "error vs float64 |\n|---|---|---|---|---|---|---|---|---|---|")
        for r in lin:
            err = "-" if r["rel_err_vs_float64"] is None else f"{r['rel_err_vs_float64']:.1e}"
            print(f"| {r['size']} | {r['capacity']} | {r['n']} | {r['batch']} | {r['op']} | "
                  f"{r['dtype']} | {r['precision']} | {r['seconds'] * 1e3:.3f} | "
                  f"{r['tflops']:.2f} | {err} |")
    kl = [r for r in rows if r["bench"] == "klspi"]
    if kl:
        print("\nKLSPI's LSTD-Q normal equations over N stored samples (C x C, whitened each chunk or"
              " once)\n\n| size | C | M | N | dtype | whiten | ms | TFLOP/s | error vs float64 "
              "each chunk |\n|---|---|---|---|---|---|---|---|---|")
        for r in kl:
            print(f"| {r['size']} | {r['capacity']} | {r['m']} | {r['n']} | {r['dtype']} | "
                  f"{r['order']} | {r['seconds'] * 1e3:.1f} | {r['tflops']:.3f} | "
                  f"{r['rel_err_vs_float64']:.1e} |")
    sc = [r for r in rows if r["bench"] == "scale"]
    if sc:
        s = sc[0]
        print(f"\nat scale (float64), N = {s['n']} stored samples, M = {s['m']} dictionary points, "
              f"{s['b']} new samples and {s['new_points']} new points, |A| = {s['actions']}")
        print("\n| part | time (ms) | peak device memory (GB) |\n|---|---|---|")
        for r in sc:
            peak = r["peak_bytes_in_use"]
            print(f"| {r['part']}{' (one call)' if r['once'] else ''} | {r['seconds'] * 1e3:.1f} | "
                  f"{'-' if peak is None else f'{peak / 1e9:.2f}'} |")
    env_rows = [r for r in rows if r["bench"] in ("arm", "hand_mjx", "hand_c")]
    if env_rows:
        print("\n| env | dof / batch | steps/s | compile (s) |\n|---|---|---|---|")
        for r in env_rows:
            size = r.get("dof", "")
            print(f"| {r['bench']} | {size} / {r.get('batch', '')} | {r['steps_per_s']:.3g} | "
                  f"{r.get('compile_s') or 0:.1f} |")
    sd = [r for r in rows if r["bench"] == "seeds"]
    if sd:
        print("\n| config | seeds | batching | iterations | first it (s) | median it (s) | "
              "cost in one-seed units |\n|---|---|---|---|---|---|---|")
        for r in sd:
            print(f"| {r['config']} | {r['seeds']} | {r['batching']} | {r['iterations']} | "
                  f"{r['first_iteration_s']:.2f} | {r['median_iteration_s']:.4f} | "
                  f"{r['cost_vs_first']:.2f}x |")
    e2e = [r for r in rows if r["bench"] == "e2e"]
    if e2e:
        print("\n| config | seeds | first it (s) | median it (s) | iterations | success | "
              "wall (s) |\n|---|---|---|---|---|---|---|")
        for r in e2e:
            if "error" in r:
                print(f"| {r['config']} | {r['seeds']} | error: {r['error'][-80:]} |")
                continue
            print(f"| {r['config']} | {r['seeds']} | {r['first_iteration_s']:.2f} | "
                  f"{r['median_iteration_s']:.3f} | {r['iterations']} | "
                  f"{r['success_rate']:.0%} | {r['run_wall_s']:.1f} |")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small sizes (CPU smoke run)")
    p.add_argument("--parts", default="ceilings,prefs,update,envs,e2e")
    p.add_argument("--sizes", help="comma-separated names from SIZES, LINALG_SIZES and "
                                   "KLSPI_SIZES (default: all)")
    p.add_argument("--json", default=str(ROOT / "runs" / "bench" / "bench.json"))
    p.add_argument("--e2e-configs", default="configs/arm4.toml,configs/arm10.toml,configs/hand.toml")
    p.add_argument("--e2e-seeds", default="1,10")
    p.add_argument("--seeds-iterations", type=int, default=8,
                   help="iterations per run of the seeds part (every seed runs all of them)")
    p.add_argument("--e2e-set", action="append", default=[], metavar="CONFIG:SECTION.KEY=VALUE",
                   help="an override for one e2e config, e.g. hand:kdpp.max_iterations=4")
    args = p.parse_args(argv)
    parts = set(args.parts.split(","))
    unknown = parts - {"ceilings", "prefs", "update", "linalg", "klspi", "scale", "envs", "e2e",
                       "seeds", "dpp", "lspi"}
    if unknown:
        p.error(f"unknown parts {sorted(unknown)}")

    import jax

    jax.config.update("jax_enable_x64", True)
    from kdpp_jax.train import device_description

    device = device_description()
    print(f"benchmarks on {device}", file=sys.stderr, flush=True)
    out = Path(args.json)
    ceilings = {}
    _MEASURED.clear()  # this run's rows only (main called twice in one process)

    def write(partial: bool):
        out.parent.mkdir(parents=True, exist_ok=True)
        rows = [r for part in _MEASURED for r in part]
        tmp = out.with_name(out.name + ".tmp")  # a file that is there is whole
        tmp.write_text(json.dumps({"device": device, "jax": jax.__version__, "ceilings": ceilings,
                                   "rows": rows, "argv": sys.argv[1:], "partial": partial},
                                  indent=1) + "\n")
        os.replace(tmp, out)
        return rows

    stops = (signal.SIGTERM, signal.SIGINT)

    def on_signal(signum, frame):
        # SIGTERM (what ``timeout`` sends at a time limit) or Ctrl-C: the rows are written and the
        # process ends here. Python runs the handler between bytecodes, so a signal during a long
        # XLA call takes effect when the call returns (``timeout -k`` kills after that). The
        # handler does not raise: an exception from it can land where Python ignores exceptions
        # (once in the suite, jax's garbage-collection callback), and the run then went on.
        for s in stops:  # a second signal must not interrupt the writing
            signal.signal(s, signal.SIG_IGN)
        name = signal.Signals(signum).name
        rows = write(partial=True)
        print(f"\nstopped by {name} in the middle of the run: wrote the {len(rows)} rows "
              f"measured by then to {out} (\"partial\": true)", file=sys.stderr)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(128 + signal.SIGTERM if name == "SIGTERM" else 130)

    previous = {s: signal.signal(s, on_signal) for s in stops}
    try:
        run_parts(args, parts, ceilings)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    rows = write(partial=False)
    print_tables(device, ceilings, rows)
    print(f"\nwrote {out}", file=sys.stderr)
    return 0


def run_parts(args, parts, ceilings: dict) -> None:
    """Runs the chosen parts in order; their rows land in ``_MEASURED``, the device's ceilings in
    ``ceilings`` (filled in place, so that a run stopped later still writes them)."""
    if parts & {"ceilings", "prefs"}:
        ceilings.update(measure_ceilings(args.quick))
        print(f"  ceilings {ceilings}", file=sys.stderr, flush=True)
    if "prefs" in parts:
        sizes = QUICK_SIZES if args.quick else SIZES
        if args.sizes:
            sizes = [s for s in SIZES + QUICK_SIZES if s[0] in args.sizes.split(",")]
        bench_preferences(sizes, ceilings, args.quick)
    if "update" in parts:
        bench_update(args.quick)
    if "linalg" in parts:
        bench_linalg(args.quick, args.sizes.split(",") if args.sizes else None)
    if "klspi" in parts:
        bench_klspi(args.quick, args.sizes.split(",") if args.sizes else None)
    if "scale" in parts:
        bench_scale(args.quick)
    if "dpp" in parts:
        bench_dpp(args.quick)
    if "lspi" in parts:
        bench_lspi(args.quick, args.sizes.split(",") if args.sizes else None)
    if "envs" in parts:
        import bench_envs

        part_rows().extend(bench_envs.run(quick=args.quick))
    sets = {}
    for item in args.e2e_set:
        name, _, s = item.partition(":")
        sets.setdefault(name, []).append(s)
    if args.quick:
        for name in ("arm4", "arm10", "hand"):
            sets.setdefault(name, []).extend(["kdpp.max_iterations=2"])
    seeds_list = [int(s) for s in args.e2e_seeds.split(",")]
    if "seeds" in parts:
        bench_seeds(args.e2e_configs.split(","), seeds_list,
                    2 if args.quick else args.seeds_iterations, sets)
    if "e2e" in parts:
        bench_e2e(args.e2e_configs.split(","), seeds_list, sets, ROOT / "runs" / "bench")


if __name__ == "__main__":
    sys.exit(main())
