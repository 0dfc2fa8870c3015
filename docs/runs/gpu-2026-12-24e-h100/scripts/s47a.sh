#!/bin/bash
set -u
T0=$(date +%s); el() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
nvidia-smi --query-gpu=name --format=csv,noheader; lscpu | grep 'Model name'
el ab; timeout 200 python3 gpujobs/ab46.py $OUT/ab.json --variants=merge:donate,barrier:donate,barrier --rounds=4 2>&1 | grep -v Warning | grep -v "^  "
el update; timeout 200 python3 scripts/bench.py --parts update --json $OUT/update.json 2>&1 | grep -v Warning | tail -30
el seeds; timeout $(( 580 - ($(date +%s) - T0) )) python3 scripts/bench.py --parts seeds --e2e-configs configs/arm4.toml --e2e-set arm4:run.gram_inverse=true --json $OUT/seeds.json 2>&1 | grep -v Warning | grep "seeds configs\|arm4 |"
el done
