"""Ten seeds (and optionally one) of a config under BATCH_FORMS variants, alternated in one process.
Usage: forms.py CONFIG K ITERS VARIANT[,VARIANT...]   variants: none, chol, chol512, parts, both"""
import json, os, sys, time
import jax
if os.environ.get("JCACHE"):
    jax.config.update("jax_compilation_cache_dir", os.environ["JCACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
sys.path.insert(0, "scripts")
import bench
import kdpp_jax.linalg as L
FORMS = {"none": {}, "chol": {"cholesky": "blocked"}, "parts": {"inverse_parts": 4},
         "both": {"cholesky": "blocked", "inverse_parts": 4}, "rl": {"cholesky": "right_looking"}}
config, k, iters, variants = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4].split(",")
out = os.path.join(os.environ.get("OUT", "/tmp"), f"forms-{os.path.basename(config)}-{k}.json")
res, t00 = [], time.time()
for name in variants:
    L.BATCH_FORMS = {"gpu": dict(FORMS[name])}
    t0 = time.time()
    r = bench.bench_seeds([config], [k], iters, {})[-1]
    r["variant"] = name
    res.append(r)
    print(f"{name:6s} K={k} first {r['first_iteration_s']:.1f} s median {r['median_iteration_s']*1e3:.2f} ms "
          f"its {[round(x*1e3, 2) for x in r['iteration_s'][1:]]} dict {r['dictionary_size']} "
          f"({time.time()-t0:.0f} s, total {time.time()-t00:.0f} s)", flush=True)
    json.dump(dict(device=jax.devices()[0].device_kind, jax=jax.__version__,
                   flags=os.environ.get("XLA_FLAGS", ""), rows=res), open(out, "w"))
