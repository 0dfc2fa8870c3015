#!/bin/bash
set -u
T0=$(date +%s); el() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
nvidia-smi --query-gpu=name --format=csv,noheader
el bench; timeout 240 python3 scripts/bench_checkpoint.py --synthetic --seeds 10 --capacity 6144 --points 1972 --samples 2000 --store 5000 --inverse --device --rounds 2 --json $OUT/bck.json 2>&1 | tail -8
H="python3 -m kdpp_jax.train configs/hand.toml --seeds 10 --quiet --compile-cache /tmp/cc --set kdpp.max_iterations=4"
for e in 0 1 0 1; do
  el hand every$e; timeout 150 $H --checkpoint-every $e --out $OUT/h$e > $OUT/h$e.log 2>&1; echo rc=$?
  python3 -c "
import json; s=json.load(open('$OUT/h$e/summary.json')); m=[json.loads(l) for l in open('$OUT/h$e/metrics.jsonl')]
print('every$e', round(s['wall_s'],2), sorted(set(round(x.get('wall_s',0),3) for x in m)))"; ls $OUT/h$e | grep npz | tr '\n' ' '; echo
  rm -rf $OUT/h$e
  [ $(( $(date +%s) - T0 )) -gt 420 ] && break
done
el prof; [ $(( $(date +%s) - T0 )) -lt 400 ] && timeout $(( 560 - $(date +%s) + T0 )) python3 docs/runs/cpu-2026-12-24-step-widths/scripts/prof_update.py --variants=2560:512,2048:512,3072:512 --rounds=2 $OUT/prof2.json 2>&1 | grep round
el done
