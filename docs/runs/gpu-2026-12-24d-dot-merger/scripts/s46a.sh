#!/bin/bash
set -u
T0=$(date +%s); el() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
nvidia-smi --query-gpu=name --format=csv,noheader; lscpu | grep 'Model name'
el ab; timeout 250 python3 gpujobs/ab46.py $OUT/ab.json --variants=merge,barrier,barrier:donate --rounds=3 --profile --hlo=$OUT/hlo 2>&1 | grep -v Warning
el seeds; timeout $(( 575 - ($(date +%s) - T0) )) python3 scripts/bench.py --parts seeds --e2e-configs configs/arm4.toml --e2e-set arm4:run.gram_inverse=true --json $OUT/seeds.json 2>&1 | grep -v Warning | tail -25
el done
