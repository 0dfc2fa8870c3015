#!/bin/bash
# the hand with and without checkpoints every iteration, twice, then the chunk variants
H="python3 -m kdpp_jax.train configs/hand.toml --seeds 10 --quiet --compile-cache /tmp/cc --set kdpp.max_iterations=4"
for r in a b; do for e in 1 0; do
  /usr/bin/time -f "$r$e maxrss_kb %M" timeout 150 $H --checkpoint-every $e --out $OUT/h$e$r > $OUT/h$e$r.log 2>&1
  tail -1 $OUT/h$e$r.log
  python3 -c "
import json; s=json.load(open('$OUT/h$e$r/summary.json')); m=[json.loads(l) for l in open('$OUT/h$e$r/metrics.jsonl')]
w=sorted(set(round(x.get('wall_s',0),3) for x in m)); print('h$e$r', s['wall_s'], w)"
  ls -la $OUT/h$e$r | grep npz; find $OUT -name '*.npz' -delete
done; done
timeout 300 python3 docs/runs/cpu-2026-12-24-step-widths/scripts/prof_update.py --variants=2048:512,2560:512,2048:384 --rounds=2 $OUT/prof.json
