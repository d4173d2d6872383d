#!/bin/bash
# held out, once (PROTOCOL.md): $1 = model dir, $2 = output prefix, $3 = max-drift, $4 = min-loss
set -e
cd "$(dirname "$0")/../../.."
M=$1; O=$2; R=$3; ML=$4
C="--num-envs 8 --no-progress --videos 0 --no-plots"
S="--gate-mode history --familiarity 0.95 --max-updates 3 --max-drift $R --min-loss $ML"
.venv/bin/t3vf-rl eval --checkpoint $M --split eval-dynamics --episodes 160 --methods base t3vf $S $C --output-dir $O-dyn
.venv/bin/t3vf-rl eval --checkpoint $M --split eval --episodes 64 --methods base t3vf $S $C --output-dir $O-t1
.venv/bin/t3vf-rl eval --checkpoint $M --split eval-dynamics --episodes 160 --methods oracle --max-drift $R $C --output-dir $O-oracle
