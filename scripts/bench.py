"""The benchmark suite: prints tables, writes JSON; every figure is measured in this one run.

    python scripts/bench.py [--quick] [--parts ceilings,prefs,update,envs,e2e] [--json OUT]

Parts (all side by side on the same device, whose name heads the output):

* ``ceilings``: this device's own matmul rates (float32 at HIGHEST / HIGH / DEFAULT precision,
  float64), the fused ``exp`` rate and the copy bandwidth; the roofline floors below use these.
* ``prefs``: all-action preferences Psi(s, .) for N states x |A| actions against M dictionary points,
  the factored product-kernel form (:func:`kdpp_jax.preferences.action_preferences_streamed`)
  against the direct kernel on concatenated [s, a]; each time beside its roofline floor (FLOPs
  and bytes counted, over the ceilings) and the achieved fraction; the relative error of each
  float32 precision against float64 on the first rows.
* ``update``: one whole KDPP learning update at hand size (DPP targets and normal equations over
  every stored sample, dictionary growth, the solve), in parts and whole, float64 and float32,
  with the float32 errors against float64.
* ``envs``: environment throughput (``scripts/bench_envs.py``).
* ``e2e``: ``kdpp-train`` wall time per iteration and to success, one seed and 10 seeds.

A figure is a median over repeats after a warm-up call (compilation is reported apart). The size
grid is in ``SIZES``; ``--quick`` shrinks everything to run on a laptop CPU in about a minute.
"""

from __future__ import annotations

import argparse
import json
import math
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


def rel_err(x, ref) -> float:
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    return float(np.linalg.norm(x - ref) / max(np.linalg.norm(ref), 1e-300))


def precision_of(name):
    import jax

    return getattr(jax.lax.Precision, name.upper())


# ---------------------------------------------------------------------------------------------
# ceilings

def measure_ceilings(quick: bool) -> dict:
    import jax
    import jax.numpy as jnp

    n = 1024 if quick else 8192
    out = {}
    key = jax.random.PRNGKey(0)
    for dtype, prec in [("float32", p) for p in PRECISIONS] + [("float64", "highest")]:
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
    from kdpp_jax.preferences import action_preferences_direct, action_preferences_streamed

    params = KernelParams(4.0, 4.0)  # wide enough that the kernel is not ~0 in 24 dimensions
    rows = []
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
        variants = [("factored", "float32", p) for p in PRECISIONS
                    if not (big and p == "highest")]
        if n * m <= 5e7:
            variants.append(("factored", "float64", "highest"))
        if n * a * m <= 2e10:  # the direct form is O(N |A| M): only at hand size
            variants += [("direct", "float32", "highest"), ("direct", "float32", "default")]
        for form, dtype, prec in variants:
            args = ((states64, d64, alpha64, codes64) if dtype == "float64"
                    else (states32, d32, alpha32, codes32))
            p = precision_of(prec)
            if form == "factored":
                f = jax.jit(lambda s, dd, al, co, p=p, ch=chunk: action_preferences_streamed(
                    s, dd, al, co, params, ch, p))
                flops, exps = mm_flops, float(n) * m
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
            rate = ceilings[f"matmul_{dtype}_{prec}"]
            floor = floor_seconds(flops, exps, nbytes * (2 if dtype == "float64" else 1), rate,
                                  ceilings)
            err = rel_err(f(*(x[:check] if i == 0 else x for i, x in enumerate(args))), ref) \
                if dtype == "float32" else 0.0
            rows.append(dict(bench="prefs", size=name, n=n, actions=a, m=m, form=form,
                             dtype=dtype, precision=prec, seconds=t, first_call_s=first,
                             floor_s=floor, fraction_of_floor=floor / t, flops=flops,
                             rel_err_vs_float64=err))
            print(f"  prefs {name:11s} {form:8s} {dtype} {prec:7s} {t * 1e3:10.2f} ms  floor "
                  f"{floor * 1e3:9.2f} ms  ({floor / t:5.1%})  err {err:.1e}",
                  file=sys.stderr, flush=True)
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


def build_update_inputs(dtype, quick: bool):
    import jax
    import jax.numpy as jnp

    from kdpp_jax.dictionary import empty_dictionary, grow_dictionary
    from kdpp_jax.kernels import KernelParams
    from kdpp_jax.rollout import Transitions
    from kdpp_jax.samples import append_samples, empty_store

    n, m_target, b, ds, a, da = (600, 360, 100, 24, 625, 12) if quick else (
        5000, 3600, 500, 24, 625, 12)
    capacity, chunk = (512, 256) if quick else (4096, 2048)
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
    s, act, rew, nxt = hand_like_data(n, ds, a, da, seed=1)
    store = empty_store(-(-n // chunk) * chunk, ds, dtype)
    store, _ = append_samples(store, Transitions(jnp.asarray(s, dtype), jnp.asarray(act, jnp.int32),
                                                 jnp.asarray(rew, dtype), jnp.asarray(nxt, dtype)))
    cs, cact, _, _ = hand_like_data(b, ds, a, da, seed=2)
    cand = (jnp.asarray(cs, dtype), codes[cact], jnp.ones(b, bool))
    return dict(d=d, store=store, codes=codes, cand=cand, params=params, chunk=chunk,
                sizes=dict(n=n, m=int(d.count), b=b, actions=a, capacity=capacity))


def bench_update(quick: bool) -> list[dict]:
    import jax
    import jax.numpy as jnp

    from kdpp_jax.dictionary import grow_dictionary
    from kdpp_jax.learner import dpp_normal_equations
    from kdpp_jax.regression import solve_dual_weights

    gamma, eta, sigma, tol, jitter = 0.95, 1e-4, 0.01, 1e-4, 1e-6
    rows, results = [], {}
    inputs64 = build_update_inputs(jnp.float64, quick)
    # a non-trivial alpha: one regression from alpha = 0
    x = inputs64
    eqs, _, _ = dpp_normal_equations(x["d"], jnp.zeros(x["d"].capacity), x["store"], x["codes"],
                                     x["params"], gamma, eta, x["chunk"])
    alpha64, _ = solve_dual_weights(x["d"].chol, eqs, sigma)
    for dtype in (jnp.float64, jnp.float32):
        cast = lambda t, dt=dtype: jax.tree_util.tree_map(  # noqa: E731
            lambda v: v.astype(dt) if jnp.issubdtype(jnp.asarray(v).dtype, jnp.floating) else v, t)
        x = dict(inputs64, **cast({k: inputs64[k] for k in ("d", "store", "codes", "cand")}))
        alpha = alpha64.astype(dtype)
        params, chunk = x["params"], x["chunk"]

        def targets_and_equations(d, alpha, store):
            return dpp_normal_equations(d, alpha, store, x["codes"], params, gamma, eta, chunk)

        def growth(d, cand):
            return grow_dictionary(d, *cand, params, tol, jitter)

        def solve(chol, eqs):
            return solve_dual_weights(chol, eqs, sigma)

        def update(d, alpha, store, cand):
            d, info = growth(d, cand)
            eqs, finite, _ = targets_and_equations(d, alpha, store)
            new_alpha, _ = solve(d.chol, eqs)
            return new_alpha, d.count, info.added

        targets_jit, update_jit = jax.jit(targets_and_equations), jax.jit(update)
        eqs_now = targets_jit(x["d"], alpha, x["store"])[0]
        parts = {
            "targets+normal equations": (targets_jit, (x["d"], alpha, x["store"])),
            "dictionary growth": (jax.jit(growth), (x["d"], x["cand"])),
            "solve": (jax.jit(solve), (x["d"].chol, eqs_now)),
            "whole update": (update_jit, (x["d"], alpha, x["store"], x["cand"])),
        }
        name = jnp.dtype(dtype).name
        for part, (f, args) in parts.items():
            t, first = timeit(f, *args, repeats=10, budget_s=20.0)
            rows.append(dict(bench="update", dtype=name, part=part, seconds=t,
                             first_call_s=first, **x["sizes"]))
            print(f"  update {name} {part:26s} {t * 1e3:9.2f} ms", file=sys.stderr, flush=True)
        new_alpha, count, added = update_jit(x["d"], alpha, x["store"], x["cand"])
        results[name] = dict(alpha=np.asarray(new_alpha, np.float64), count=int(count),
                             added=int(added), eqs=jax.device_get(eqs_now))
    # float32 errors against float64, on the quantities that matter
    r64, r32 = results["float64"], results["float32"]
    x = inputs64
    from kdpp_jax.kernels import product_gram

    store = x["store"]
    n = int(store.count)
    knm = product_gram(store.obs[:n], x["codes"][store.action[:n]], x["d"].states,
                       x["d"].actions, x["params"])
    mask = np.arange(x["d"].capacity) < min(r64["count"], r32["count"])
    fit64 = np.asarray(knm) @ np.where(mask, r64["alpha"], 0)
    fit32 = np.asarray(knm) @ np.where(mask, r32["alpha"], 0)
    errs = dict(
        bench="update_errors",
        dictionary_added_float64=r64["added"], dictionary_added_float32=r32["added"],
        fitted_values_rel_err=rel_err(fit32, fit64) if r64["count"] == r32["count"] else None,
        normal_equations_rel_err=rel_err(r32["eqs"].gram, r64["eqs"].gram),
        rhs_rel_err=rel_err(r32["eqs"].rhs, r64["eqs"].rhs),
        **x["sizes"],
    )
    # the default (float64) solve against an independent float64 reference: the unwhitened
    # subset-of-regressors system solved by numpy's least squares on the host
    m = r64["count"]
    g = np.asarray(r64["eqs"].gram, np.float64)[:m, :m]
    rhs = np.asarray(r64["eqs"].rhs, np.float64)[:m]
    beta_ref = np.linalg.lstsq(g + sigma**2 * np.eye(m), rhs, rcond=None)[0]
    beta = np.asarray(jax.jit(lambda c, e: solve_dual_weights(c, e, sigma)[0])(
        x["d"].chol, r64["eqs"]))
    chol = np.asarray(x["d"].chol)[:m, :m]
    errs["float64_solve_rel_err"] = rel_err(chol.T @ beta[:m], beta_ref)
    rows.append(errs)
    print(f"  update errors {json.dumps(errs)}", file=sys.stderr, flush=True)
    return rows


# ---------------------------------------------------------------------------------------------
# end to end

def bench_e2e(configs, seeds_list, extra_sets, out_root: Path) -> list[dict]:
    rows = []
    for config in configs:
        for seeds in seeds_list:
            out = out_root / f"e2e-{Path(config).stem}-{seeds}"
            cmd = [sys.executable, "-m", "kdpp_jax.train", config, "--seeds", str(seeds), "--out",
                   str(out), "--quiet", "--checkpoint-every", "0"]
            for s in extra_sets.get(Path(config).stem, []):
                cmd += ["--set", s]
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


# ---------------------------------------------------------------------------------------------

def print_tables(device, ceilings, rows):
    print(f"# kdpp-jax benchmarks on {device}")
    if ceilings:
        print("\nceilings: " + ", ".join(
            f"{k} {v:.3g}" for k, v in ceilings.items()))
    prefs = [r for r in rows if r["bench"] == "prefs"]
    if prefs:
        print("\n| size | N | A | M | form | dtype | precision | time (ms) | floor (ms) | of floor |"
              " rel. err vs f64 |")
        print("|" + "---|" * 11)
        for r in prefs:
            print(f"| {r['size']} | {r['n']} | {r['actions']} | {r['m']} | {r['form']} | "
                  f"{r['dtype']} | {r['precision']} | {r['seconds'] * 1e3:.2f} | "
                  f"{r['floor_s'] * 1e3:.2f} | {r['fraction_of_floor']:.0%} | "
                  f"{r['rel_err_vs_float64']:.1e} |")
    upd = [r for r in rows if r["bench"] == "update"]
    if upd:
        s = upd[0]
        print(f"\nlearning update, N = {s['n']} stored samples, M = {s['m']} dictionary points "
              f"(capacity {s['capacity']}), {s['b']} candidates, |A| = {s['actions']}")
        print("\n| part | float64 (ms) | float32 (ms) |\n|---|---|---|")
        for part in dict.fromkeys(r["part"] for r in upd):
            t = {r["dtype"]: r["seconds"] for r in upd if r["part"] == part}
            print(f"| {part} | {t.get('float64', math.nan) * 1e3:.2f} | "
                  f"{t.get('float32', math.nan) * 1e3:.2f} |")
    for r in rows:
        if r["bench"] == "update_errors":
            print("\nfloat32 vs float64: " + ", ".join(f"{k} {v}" for k, v in r.items()
                                                      if k != "bench"))
    env_rows = [r for r in rows if r["bench"] in ("arm", "hand_mjx", "hand_c")]
    if env_rows:
        print("\n| env | dof / batch | steps/s | compile (s) |\n|---|---|---|---|")
        for r in env_rows:
            size = r.get("dof", "")
            print(f"| {r['bench']} | {size} / {r.get('batch', '')} | {r['steps_per_s']:.3g} | "
                  f"{r.get('compile_s') or 0:.1f} |")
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
    p.add_argument("--sizes", help="comma-separated names from SIZES (default: all)")
    p.add_argument("--json", default=str(ROOT / "runs" / "bench" / "bench.json"))
    p.add_argument("--e2e-configs", default="configs/arm4.toml,configs/arm10.toml,configs/hand.toml")
    p.add_argument("--e2e-seeds", default="1,10")
    p.add_argument("--e2e-set", action="append", default=[], metavar="CONFIG:SECTION.KEY=VALUE",
                   help="an override for one e2e config, e.g. hand:kdpp.max_iterations=4")
    args = p.parse_args(argv)
    parts = set(args.parts.split(","))
    unknown = parts - {"ceilings", "prefs", "update", "envs", "e2e"}
    if unknown:
        p.error(f"unknown parts {sorted(unknown)}")

    import jax

    jax.config.update("jax_enable_x64", True)
    from kdpp_jax.train import device_description

    device = device_description()
    print(f"benchmarks on {device}", file=sys.stderr, flush=True)
    rows, ceilings = [], {}
    if parts & {"ceilings", "prefs"}:
        ceilings = measure_ceilings(args.quick)
        print(f"  ceilings {ceilings}", file=sys.stderr, flush=True)
    if "prefs" in parts:
        sizes = QUICK_SIZES if args.quick else SIZES
        if args.sizes:
            sizes = [s for s in SIZES + QUICK_SIZES if s[0] in args.sizes.split(",")]
        rows += bench_preferences(sizes, ceilings, args.quick)
    if "update" in parts:
        rows += bench_update(args.quick)
    if "envs" in parts:
        import bench_envs

        rows += bench_envs.run(quick=args.quick)
    if "e2e" in parts:
        sets = {}
        for item in args.e2e_set:
            name, _, s = item.partition(":")
            sets.setdefault(name, []).append(s)
        if args.quick:
            for name in ("arm4", "arm10", "hand"):
                sets.setdefault(name, []).extend(["kdpp.max_iterations=2"])
        rows += bench_e2e(args.e2e_configs.split(","), [int(s) for s in args.e2e_seeds.split(",")],
                          sets, ROOT / "runs" / "bench")
    print_tables(device, ceilings, rows)
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"device": device, "jax": jax.__version__, "ceilings": ceilings,
                               "rows": rows, "argv": sys.argv[1:]}, indent=1) + "\n")
    print(f"\nwrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
