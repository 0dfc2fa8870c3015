#!/bin/bash
# arm4 and the hand, with and without checkpoints every iteration; the compiler options recorded
set -u
nvidia-smi --query-gpu=name --format=csv,noheader
T0=$(date +%s)
el() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
C="python3 -m kdpp_jax.train configs/arm4.toml --seeds 10 --quiet --compile-cache /tmp/cc --set kdpp.max_iterations=8"
el arm every0; $C --checkpoint-every 0 --out $OUT/every0 > $OUT/every0.log 2>&1; echo rc=$?
el arm every1; $C --out $OUT/every1 > $OUT/every1.log 2>&1; echo rc=$?
el arm every0 again; $C --checkpoint-every 0 --out $OUT/every0b > $OUT/every0b.log 2>&1; echo rc=$?
el arm every1 again; $C --out $OUT/every1b > $OUT/every1b.log 2>&1; echo rc=$?
for d in every0 every1 every0b every1b; do
  python3 - $OUT/$d <<'PY'
import json,sys,os
d=sys.argv[1]
s=json.load(open(os.path.join(d,"summary.json")))
m=[json.loads(l) for l in open(os.path.join(d,"metrics.jsonl"))]
it=sum(r.get("wall_s",0) for r in m)
print(os.path.basename(d), "wall_s", s.get("wall_s"), "iter sum", round(it,3), "keys", [k for k in s if "compil" in k or "xla" in k])
for k in s:
  if "compil" in k: print("  ", k, s[k])
PY
done
ls -la $OUT/every1 | head -20
find $OUT -name '*.npz' -delete
H="python3 -m kdpp_jax.train configs/hand.toml --seeds 10 --quiet --compile-cache /tmp/cc --set kdpp.max_iterations=4"
el hand every0; timeout 200 $H --checkpoint-every 0 --out $OUT/hand0 > $OUT/hand0.log 2>&1; echo rc=$?
el hand every1; timeout 200 $H --out $OUT/hand1 > $OUT/hand1.log 2>&1; echo rc=$?
el done
for d in hand0 hand1; do
  python3 -c "
import json,sys
s=json.load(open('$OUT/$d/summary.json')); m=[json.loads(l) for l in open('$OUT/$d/metrics.jsonl')]
print('$d', 'wall_s', s.get('wall_s'), 'iters', [round(r.get('wall_s',0),2) for r in m])
" 2>&1 | tail -2
done
ls -la $OUT/hand1 | head
find $OUT -name '*.npz' -delete
