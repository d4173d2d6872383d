#!/usr/bin/env bash
set -euo pipefail
cd "$(dirname "$0")/../../.."
t=.venv/bin/t3vf-rl
start=$(date +%s)
[ -f runs/r6/demos/meta.json ] || $t collect --pool train --output runs/r6/demos --seed 0 --no-progress
mid=$(date +%s)
[ -f runs/r6/onpolicy/meta.json ] || $t collect --policy tabletop-dynamics --beta 0.2 --pool train --episodes-per-task 128 --seed 3000 \
  --clean-fraction 0.1 --dimensions gain gain gain rotation rotation latency latency bias camera robot language light \
  background noise layout --output runs/r6/onpolicy --no-progress
end=$(date +%s)
echo "{\"demos_s\": $((mid-start)), \"onpolicy_s\": $((end-mid))}" > runs/r6/collect_wall.json
