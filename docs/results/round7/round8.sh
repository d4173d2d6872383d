#!/usr/bin/env bash
# round 8 (PROTOCOL.md's 16:21 addendum): run12 collects adapting, run14 = run12's command from run12 on it,
# then validation with three updates and with one (round 6's val.sh); run from anywhere in the clone
set -euo pipefail
cd "$(dirname "$0")/../../.."
t=.venv/bin/t3vf-rl
P=runs/r8/collector12
bash docs/results/round7/collector.sh runs/r7/run12/model $P 0.0636
[ -f runs/r8/adapted/meta.json ] || $t collect --policy $P --adapt --beta 0.2 --pool train --episodes-per-task 128 \
  --seed 5000 --clean-fraction 0.1 --dimensions gain gain gain rotation rotation latency latency bias camera robot \
  language light background noise layout --output runs/r8/adapted --no-progress
start=$(date +%s)
[ -f runs/r8/run14/model/config.json ] || $t train --objective ttt-meta --dataset runs/r8/adapted \
  --base-dataset runs/r6/demos --init-checkpoint runs/r7/run12/model --output runs/r8/run14 --steps 300 \
  --batch-size 16 --lr 2e-4 --warmup-steps 30 --min-lr-ratio 0.05 --weight-decay 0.01 --meta-inner-rule nsgd \
  --meta-inner-lr 0.05 --meta-inner-steps 3 --meta-inner-updates 3 --shared-lr-ratio 0.1 --meta-oracle-weight 1.0 \
  --meta-align-weight 0.5 --seed 0 --held-out 0.05 --log-every 25 --checkpoint-every 50 --eval-episodes 10 --no-progress
end=$(date +%s)
echo "{\"train_s\": $((end-start))}" > runs/r8/run14/wall_time.json
V=docs/results/round6/val.sh
bash $V runs/r8/run14/model runs/r8/val14 3 > runs/r8/val14.log 2>&1
[ -d runs/r8/val14u1-clean ] || cp -r runs/r8/val14-clean runs/r8/val14u1-clean
bash $V runs/r8/run14/model runs/r8/val14u1 1 > runs/r8/val14u1.log 2>&1
.venv/bin/python benchmarks/paired_flips.py runs/r8/val14u1-dyn runs/r8/val14-dyn --base-method t3vf \
  --pool bias rotation latency gain | head -1
