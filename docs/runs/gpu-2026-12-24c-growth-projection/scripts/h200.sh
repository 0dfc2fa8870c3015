#!/bin/bash
set -u
T0=$(date +%s); el() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
nvidia-smi --query-gpu=name --format=csv,noheader
el prof; timeout 200 python3 docs/runs/gpu-2026-12-24c-growth-projection/scripts/prof_ab.py --variants=2560:512:reuse,2560:512 --rounds=3 --profile $OUT/prof.json 2>&1 | grep -v Warning | tail -75
el bck-hand; timeout 100 python3 scripts/bench_checkpoint.py --synthetic --seeds 10 --capacity 6144 --points 1972 --samples 2000 --store 5000 --inverse --device --rounds 2 --json $OUT/bck-hand.json 2>&1 | tail -6
for f in 0.5 0.9; do
el bck-arm $f; timeout 60 python3 scripts/bench_checkpoint.py --synthetic --seeds 10 --capacity 2048 --points 1500 --samples 10000 --store 30720 --inverse --device --rounds 2 --trim-max-fraction $f --json $OUT/bck-arm-$f.json 2>&1 | tail -6
done
H="python3 -m kdpp_jax.train configs/hand.toml --seeds 10 --quiet --compile-cache /tmp/cc --set kdpp.max_iterations=4"
for e in 0 1 0 1; do
  [ $(( $(date +%s) - T0 )) -gt 480 ] && break
  el hand every$e; timeout 110 $H --checkpoint-every $e --out $OUT/h$e > $OUT/h$e.log 2>&1; echo rc=$?
  python3 -c "
import json; s=json.load(open('$OUT/h$e/summary.json')); m=[json.loads(l) for l in open('$OUT/h$e/metrics.jsonl')]
print('every$e', round(s['wall_s'],2), sorted(set(round(x.get('wall_s',0),3) for x in m)))"; ls $OUT/h$e | grep npz | tr '\n' ' '; echo
  rm -rf $OUT/h$e
done
el done
