#!/usr/bin/env bash
# round-7 rollouts (PROTOCOL.md): run9 collecting with its round-6 validation rule, adapting (--adapt) and
# not (the control), on the same 1024 episodes; both beside each other; run from anywhere in the clone
set -euo pipefail
cd "$(dirname "$0")/../../.."
t=.venv/bin/t3vf-rl
P=runs/r7/collector9
bash docs/results/round7/collector.sh runs/r6/run9/model $P 0.0602
D="--policy $P --beta 0.2 --pool train --episodes-per-task 128 --seed 4000 --clean-fraction 0.1 \
  --dimensions gain gain gain rotation rotation latency latency bias camera robot language light background noise layout --no-progress"
start=$(date +%s)
( [ -f runs/r7/adapted/meta.json ] || $t collect $D --adapt --output runs/r7/adapted ) > runs/r7/collect-adapted.log 2>&1 &
( [ -f runs/r7/plain/meta.json ] || $t collect $D --output runs/r7/plain ) > runs/r7/collect-plain.log 2>&1 &
wait
end=$(date +%s)
echo "{\"both_s\": $((end-start))}" > runs/r7/collect_wall.json
