#!/bin/bash
# on an H100: the chunk variants, then bench_checkpoint --device (cut by the call's time limit)
timeout 150 python3 docs/runs/cpu-2026-12-24-step-widths/scripts/prof_update.py --variants=2560:512,2048:512 --rounds=3 $OUT/prof3.json
timeout 220 python3 scripts/bench_checkpoint.py --synthetic --seeds 10 --capacity 6144 --points 1972 --samples 2000 --store 5000 --inverse --device --rounds 2 --json $OUT/bck2.json
