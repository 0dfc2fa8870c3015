"""First-iteration cost split into trace (lower) and XLA compile, then the iteration's time, for
K seeds of a config, in one process. Usage: ctime.py CONFIG K1,K2 ITERS TAG"""
import json, os, re, sys, time
t_start = time.time()
import jax
import numpy as np
sys.path.insert(0, "scripts")
import bench
from kdpp_jax.train import stack_states
config, ks, iters, tag = sys.argv[1], [int(k) for k in sys.argv[2].split(",")], int(sys.argv[3]), sys.argv[4]
out = os.path.join(os.environ.get("OUT", "/tmp"), f"ctime-{tag}.json")
rows = []
t0 = time.time()
sets = [x for x in os.environ.get("SETS", "").split(",") if x]
cfg, learner, step = bench.seeded_run(config, sets, iters)
build_s = time.time() - t0
print(f"[{tag}] import {t0 - t_start:.1f} s, build_learner {build_s:.1f} s  flags={os.environ.get('XLA_FLAGS','')} sets={sets} blocks={learner.block_sizes}", flush=True)
for k in ks:
    state = stack_states([learner.init()] * k)
    keys_at = bench.iteration_keys(cfg.run.seed, k)
    t0 = time.time(); low = step.lower(state, keys_at(0)); t1 = time.time()
    comp = low.compile(); t2 = time.time()
    txt = comp.as_text() or ""
    counts = {n: len(re.findall(p, txt)) for n, p in [
        ("cublas_gemm", r'custom_call_target="__cublas\$gemm"'), ("cublaslt", r'__cublas\$lt'),
        ("triton", r'__triton'), ("while", r' while\('), ("conditional", r' conditional\('),
        ("cusolver", r'cusolver|potrf'), ("trsm", r'triangular-solve|trsm'), ("fusion", r' fusion\(')]}
    rec = dict(tag=tag, seeds=k, lower_s=t1 - t0, compile_s=t2 - t1, hlo_chars=len(txt), counts=counts)
    print(f"[{tag}] K={k} lower {t1-t0:.1f} s compile {t2-t1:.1f} s hlo {len(txt)/1e6:.2f}M {counts}", flush=True)
    times = []
    for t in range(iters):
        kt = keys_at(t)
        a = time.perf_counter()
        state, metrics = comp(state, kt)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - a)
    rec.update(iteration_s=times, median_s=float(np.median(times[1:])),
               dictionary_size=np.asarray(metrics["dictionary_size"]).tolist())
    print(f"[{tag}] K={k} median {rec['median_s']*1e3:.2f} ms its {[round(x*1e3,2) for x in times]} dict {rec['dictionary_size']}", flush=True)
    rows.append(rec)
    json.dump(dict(device=jax.devices()[0].device_kind, jax=jax.__version__, flags=os.environ.get("XLA_FLAGS", ""), rows=rows), open(out, "w"), indent=1)
    del state
