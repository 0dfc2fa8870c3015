#!/bin/bash
set -u
T0=$(date +%s); el() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
nvidia-smi --query-gpu=name --format=csv,noheader; lscpu | grep 'Model name'
el prof; timeout 240 python3 docs/runs/gpu-2026-12-24c-growth-projection/scripts/prof_ab.py --variants=2560:512:reuse,2560:512 --rounds=4 --profile $OUT/prof.json 2>&1 | grep -v Warning | grep -v '^  src' 
H="python3 -m kdpp_jax.train configs/hand.toml --seeds 10 --quiet --compile-cache /tmp/cc --set kdpp.max_iterations=4"
for e in 0 1; do
  el hand every$e; timeout $([ $e = 0 ] && echo 150 || echo 110) $H --checkpoint-every $e --out $OUT/h$e > $OUT/h$e.log 2>&1; echo rc=$?
  python3 -c "
import json; s=json.load(open('$OUT/h$e/summary.json')); m=[json.loads(l) for l in open('$OUT/h$e/metrics.jsonl')]
print('every$e', round(s['wall_s'],2), sorted(set(round(x.get('wall_s',0),3) for x in m)))"; ls $OUT/h$e | grep npz | tr '\n' ' '; echo
  cp $OUT/h$e/summary.json $OUT/h$e-summary.json; rm -rf $OUT/h$e
done
for f in 0.9 0.5; do
  [ $(( $(date +%s) - T0 )) -gt 500 ] && break
  el bck-arm $f; timeout 60 python3 scripts/bench_checkpoint.py --synthetic --seeds 10 --capacity 2048 --points 1500 --samples 10000 --store 30720 --inverse --device --rounds 2 --trim-max-fraction $f --json $OUT/bck-arm-$f.json 2>&1 | tail -5
done
el done
