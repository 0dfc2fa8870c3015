#!/bin/bash
set -u
T0=$(date +%s); el() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
nvidia-smi --query-gpu=name --format=csv,noheader; lscpu | grep 'Model name'
el ab; timeout 200 python3 gpujobs/ab46.py $OUT/ab.json --variants=merge:donate,barrier:donate,barrier --rounds=4 2>&1 | grep -v Warning


el done
