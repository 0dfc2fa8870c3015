"""Time the hand-size float64 update (gram_inverse) for variants CHUNK:GRAM_BLOCK[:reuse] side by
side (host / queued, rounds alternated), then with --profile trace three calls of each variant by
kernel and source line (busy time, kernel count). ``:reuse`` passes the growth's projection
(``GrowthInfo.projection``) to the kept P P^T, as ``Learner.iteration`` does; ``:cN`` builds the
inputs at a dictionary capacity of N slots (bench.py's default 4096). From the repository
root:

    python docs/runs/gpu-2026-12-24c-growth-projection/scripts/prof_ab.py [--quick] \
        [--variants=2560:512:reuse,2560:512] [--rounds=2] [--profile] OUT.json
"""
import json, re, sys, tempfile, time
from pathlib import Path
ROOT = Path.cwd()  # run from the repository root
sys.path.insert(0, str(ROOT)); sys.path.insert(0, str(ROOT / "scripts"))
import profile_iteration as pi
pi.without_command_buffers()
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
import bench
from kdpp_jax.dictionary import grow_dictionary
from kdpp_jax.learner import dpp_normal_equations
from kdpp_jax.regression import solve_dual_weights
from kdpp_jax.samples import append_samples
from kdpp_jax.train import device_description

quick = "--quick" in sys.argv
out_path = Path([a for a in sys.argv[1:] if not a.startswith("--")][0])
variants = [a.split("=", 1)[1] for a in sys.argv if a.startswith("--variants=")]
variants = variants[0].split(",") if variants else ["2048:512"]
rounds = int(([a.split("=", 1)[1] for a in sys.argv if a.startswith("--rounds=")] or ["1"])[0])
x = bench.build_update_inputs(jnp.float64, quick)
h = x["state"].hyper
eqs, _, _ = jax.jit(dpp_normal_equations, static_argnums=7)(
    x["state"].dictionary, x["state"].alpha, x["state"].samples, x["codes"], x["params"],
    h.gamma, h.eta, x["chunk"])
alpha64, _ = solve_dual_weights(x["state"].dictionary.chol, eqs, 0.01)
result = dict(device=device_description(), sizes=x["sizes"], rows=[])
def setup(variant):
    chunk, gblock, *flags = variant.split(":")
    fixed, reuse = "fixed" in flags, "reuse" in flags
    chunk, gblock = int(chunk), int(gblock)
    caps = [int(f[1:]) for f in flags if f.startswith("c") and f[1:].isdigit()]
    src = x if not caps else bench.build_update_inputs(jnp.float64, quick, caps[0])
    base = src if chunk == src["chunk"] else bench.with_chunk_size(src, chunk)
    y = dict(base, **bench.update_learner(base, jnp.float64, "highest", "xla", gblock, True))
    learner, new = y["learner"], y["new"]
    if fixed:  # every step gram_block wide (before the last step's widths)
        learner.gram_widths = (learner.gram_block,)
    print(variant, "reuse", reuse, flush=True)
    slots = learner.config.dictionary_capacity
    state = y["state"]._replace(alpha=jnp.pad(alpha64, (0, slots - alpha64.shape[0])))
    params, codes = x["params"], learner.action_codes

    def growth(d, new, inv):
        return grow_dictionary(d, new.obs, codes[new.action], jnp.ones(new.action.shape, bool),
                               params, h.tol, h.jitter, precision=learner.precision,
                               solve=learner.solve, inv=inv, block_sizes=learner.block_sizes)

    def update(state, new):
        d, info = growth(state.dictionary, new, state.inv)
        samples, dropped = append_samples(state.samples, new)
        out = learner.regression_on_block(state, d, samples, new, dropped == 0,
                                          info.projection if reuse else None)
        return out[0], out[1], d.count, info.added

    f = jax.jit(update)
    r = jax.block_until_ready(f(state, new))
    return f, state, new, r

built = {v: setup(v) for v in variants}
for rnd in range(rounds):
    for v in variants:
        f, state, new, r = built[v]
        t, _ = bench.timeit(f, state, new, repeats=10, budget_s=20.0)
        tq = bench.timeit_queued(f, state, new, latency_s=t, budget_s=5.0)
        a0 = np.asarray(built[variants[0]][3][0])
        ar = np.asarray(r[0])
        err = (float(np.linalg.norm(ar - a0) / np.linalg.norm(a0)) if ar.shape == a0.shape
               else float("nan"))  # another capacity: another dictionary
        result["rows"].append(dict(variant=v, round=rnd, seconds=t, seconds_queued=tq,
                                   count=int(r[2]), added=int(r[3]), alpha_vs_first=err))
        print(f"round {rnd} chunk:gram_block {v}: {t*1e3:.2f} ms host, {tq*1e3:.2f} queued, "
              f"count {int(r[2])}, added {int(r[3])}, alpha vs first {err:.2e}", flush=True)
if "--profile" in sys.argv:
  result["profiles"] = []
  for vi, variant in enumerate(variants):
    f, state, new, r = built[variant]
    text = f.lower(state, new).compile().as_text()
    instructions = pi.hlo_instructions(text)
    module = re.match(r"HloModule ([\w.\-]+)", text)
    calls = 3
    with tempfile.TemporaryDirectory() as dd:
        t0 = time.perf_counter()
        with jax.profiler.trace(dd, create_perfetto_trace=True):
            for _ in range(calls):
                out = f(state, new)
            jax.block_until_ready(out)
        host = time.perf_counter() - t0
        kernels = pi.device_events(pi.trace_events(dd), instructions, module and module.group(1))
    rows = pi.kernel_table(kernels, instructions, "Learner.regression")
    p = dict(variant=variant, host_traced=host / calls,
             busy=sum(q["seconds"] for q in rows) / calls, kernel_count=len(kernels) / calls,
             sources=pi.summed_by(rows, "source"), phases=pi.summed_by(rows, "phase"),
             kernels=rows[:80])
    result["profiles"].append(p)
    print(f"# {variant}: per call traced {p['host_traced']*1e3:.2f}, busy "
          f"{p['busy']*1e3:.3f} ms in {p['kernel_count']:.0f} kernels", flush=True)
    if vi == 0:
        for q in p["sources"][:30]:
            print(f"  src   {q['seconds']/calls*1e3:8.3f} ms {q['calls']/calls:5.0f}  {q['where'] or '(none)'}")
out_path.parent.mkdir(parents=True, exist_ok=True)
out_path.write_text(json.dumps(result, indent=1) + "\n")
