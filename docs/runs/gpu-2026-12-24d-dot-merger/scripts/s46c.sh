#!/bin/bash
set -u
T0=$(date +%s); el() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
nvidia-smi --query-gpu=name --format=csv,noheader; lscpu | grep 'Model name'
el ab; timeout 240 python3 gpujobs/ab46.py $OUT/ab.json --variants=merge:donate,barrier:donate,barrier,merge:donate:c6144,barrier:donate:c6144 --rounds=4 2>&1 | grep -v Warning
el bench-update; timeout $(( 570 - ($(date +%s) - T0) )) python3 scripts/bench.py --parts update --json $OUT/bench-update.json > $OUT/bench-update.log 2>&1; echo rc=$?
grep -v Warning $OUT/bench-update.log | grep "whole update\|points added" | head -30
el done
