"""Hand-size float64 update (gram_inverse, gram_block 512, chunk 2560, growth projection reused)
returning the whole new state, variants side by side, each call on a fresh device copy of the
state (so a donated variant runs as training runs it):

  merge     the two per-chunk products without the optimisation barrier (XLA may merge them)
  barrier   the library's code
  :donate   the state donated (jit donate_argnums=0)
  :cN       N dictionary slots (default 4096; hand.toml 6144)

python gpujobs/ab46.py OUT.json --variants=merge,barrier,barrier:donate --rounds=3 [--profile] [--hlo DIR]
"""
import gzip, json, re, sys, tempfile, time
from pathlib import Path
ROOT = Path.cwd()
sys.path.insert(0, str(ROOT)); sys.path.insert(0, str(ROOT / "scripts"))
import profile_iteration as pi
if "--profile" in sys.argv:  # else XLA's defaults, as a user runs
    pi.without_command_buffers()
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
import bench
from kdpp_jax.dictionary import grow_dictionary
from kdpp_jax.learner import dpp_normal_equations
from kdpp_jax.regression import solve_dual_weights
from kdpp_jax.samples import append_samples
from kdpp_jax.train import device_description

sys.path.insert(0, str(ROOT / "gpujobs"))
import oldforms

args = [a for a in sys.argv[1:] if not a.startswith("--")]
out_path = Path(args[0])
opt = lambda name, default: ([a.split("=", 1)[1] for a in sys.argv if a.startswith(f"--{name}=")]
                             or [default])[0]
variants = opt("variants", "merge,barrier,barrier:donate").split(",")
rounds = int(opt("rounds", "3"))
hlo_dir = opt("hlo", "")
trace_dir = opt("traces", "")
quick = "--quick" in sys.argv
x = bench.build_update_inputs(jnp.float64, quick)
h = x["state"].hyper
eqs, _, _ = jax.jit(dpp_normal_equations, static_argnums=7)(
    x["state"].dictionary, x["state"].alpha, x["state"].samples, x["codes"], x["params"],
    h.gamma, h.eta, x["chunk"])
alpha64, _ = solve_dual_weights(x["state"].dictionary.chol, eqs, 0.01)
result = dict(device=device_description(), sizes=x["sizes"], rows=[], profiles=[])
chunk = 64 if quick else 2560

def fresh(state):
    return jax.tree_util.tree_map(lambda v: v.copy() if isinstance(v, jax.Array) else v, state)

def setup(variant):
    form, *flags = variant.split(":")
    donate = "donate" in flags
    caps = [int(f[1:]) for f in flags if f.startswith("c") and f[1:].isdigit()]
    src = x if not caps else bench.build_update_inputs(jnp.float64, quick, caps[0])
    base = src if chunk == src["chunk"] else bench.with_chunk_size(src, chunk)
    y = dict(base, **bench.update_learner(base, jnp.float64, "highest", "xla", 512, True))
    learner, new = y["learner"], y["new"]
    slots = learner.config.dictionary_capacity
    state = y["state"]._replace(alpha=jnp.pad(alpha64, (0, slots - alpha64.shape[0])))
    params, codes = x["params"], learner.action_codes

    def update(state, new):
        d, info = grow_dictionary(state.dictionary, new.obs, codes[new.action],
                                  jnp.ones(new.action.shape, bool), params, h.tol, h.jitter,
                                  precision=learner.precision, solve=learner.solve,
                                  inv=state.inv, block_sizes=learner.block_sizes)
        samples, dropped = append_samples(state.samples, new)
        alpha, gram, *_, inv = learner.regression_on_block(state, d, samples, new, dropped == 0,
                                                           info.projection)
        return state._replace(dictionary=d, samples=samples, alpha=alpha, gram=gram, inv=inv)

    oldforms.use(merge="merge" in form, oldsys="oldsys" in form)
    f = jax.jit(update, donate_argnums=(0,) if donate else ())
    compiled = f.lower(state, new).compile()
    oldforms.use(False, False)
    if hlo_dir:
        Path(hlo_dir).mkdir(parents=True, exist_ok=True)
        with gzip.open(Path(hlo_dir) / f"hlo-{variant.replace(':', '-')}.txt.gz", "wt") as fh:
            fh.write(compiled.as_text())
    r = jax.block_until_ready(compiled(fresh(state), new))
    print(variant, "compiled; count", int(r.dictionary.count), flush=True)
    return compiled, state, new, r

def timed(f, state, new):
    return bench.timeit_donated(f, state, new)

built = {v: setup(v) for v in variants}
a0 = np.asarray(built[variants[0]][3].alpha)
for rnd in range(rounds):
    for v in variants:
        f, state, new, r = built[v]
        t, tq = timed(f, state, new)
        ar = np.asarray(r.alpha)
        err = float(np.linalg.norm(ar - a0) / np.linalg.norm(a0)) if ar.shape == a0.shape else float("nan")
        result["rows"].append(dict(variant=v, round=rnd, seconds=t, seconds_queued=tq,
                                   count=int(r.dictionary.count), alpha_vs_first=err))
        print(f"round {rnd} {v}: {t*1e3:.2f} ms host, {tq*1e3:.2f} queued, count "
              f"{int(r.dictionary.count)}, alpha vs first {err:.2e}", flush=True)
if "--profile" in sys.argv:
    for vi, variant in enumerate(variants):
        f, state, new, r = built[variant]
        text = f.as_text()
        instructions = pi.hlo_instructions(text)
        module = re.match(r"HloModule ([\w.\-]+)", text)
        calls = 3
        copies = jax.block_until_ready([fresh(state) for _ in range(calls)])
        with tempfile.TemporaryDirectory() as dd:
            t0 = time.perf_counter()
            with jax.profiler.trace(dd, create_perfetto_trace=True):
                for s in copies:
                    out = f(s, new)
                jax.block_until_ready(out)
            host = time.perf_counter() - t0
            if trace_dir:
                import glob, shutil
                Path(trace_dir).mkdir(parents=True, exist_ok=True)
                src = glob.glob(f"{dd}/**/*.trace.json.gz", recursive=True)[0]
                shutil.copy(src, Path(trace_dir) / f"trace-{variant.replace(':', '-')}.json.gz")
            kernels = pi.device_events(pi.trace_events(dd), instructions, module and module.group(1))
        rows = pi.kernel_table(kernels, instructions, "Learner.regression")
        p = dict(variant=variant, host_traced=host / calls,
                 busy=sum(q["seconds"] for q in rows) / calls, kernel_count=len(kernels) / calls,
                 sources=pi.summed_by(rows, "source"), phases=pi.summed_by(rows, "phase"),
                 kernels=rows[:100])
        result["profiles"].append(p)
        print(f"# {variant}: per call traced {p['host_traced']*1e3:.2f}, busy "
              f"{p['busy']*1e3:.3f} ms in {p['kernel_count']:.0f} kernels", flush=True)
        for q in rows[:40]:
            print(f"  {q['seconds']/calls*1e3:7.3f} ms {q['calls']/calls:4.0f} {q['hlo'][:28]:28s} "
                  f"{q['shape'][:44]:44s} {q['source'] or '(none)'}")
out_path.parent.mkdir(parents=True, exist_ok=True)
out_path.write_text(json.dumps(result, indent=1) + "\n")
