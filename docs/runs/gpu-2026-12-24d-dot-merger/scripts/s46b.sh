#!/bin/bash
set -u
T0=$(date +%s); el() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
nvidia-smi --query-gpu=name --format=csv,noheader; lscpu | grep 'Model name'
el ab; timeout 300 python3 gpujobs/ab46.py $OUT/ab.json --variants=merge+oldsys:donate,barrier+oldsys:donate,barrier:donate --rounds=4 --profile --hlo=$OUT/hlo --traces=$OUT/traces 2>&1 | grep -v Warning | grep -v "^  "
for v in new old; do
el seeds $v; S=scripts/bench.py; [ $v = old ] && S=gpujobs/bench_old.py
timeout 120 python3 $S --parts seeds --e2e-configs configs/arm4.toml --e2e-set arm4:run.gram_inverse=true --json $OUT/seeds-$v.json 2>&1 | grep -v Warning | grep "seeds configs\|arm4 |"
done
el done
