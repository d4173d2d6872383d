#!/usr/bin/env bash
# round-7 training (PROTOCOL.md): $1 = run number (12, 13), $2 = dataset (runs/r7/adapted, runs/r7/plain);
# run9's command (round 6) from run9, on the given rollouts
set -euo pipefail
cd "$(dirname "$0")/../../.."
start=$(date +%s)
.venv/bin/t3vf-rl train --objective ttt-meta --dataset $2 --base-dataset runs/r6/demos \
  --init-checkpoint runs/r6/run9/model --output runs/r7/run$1 --steps 300 \
  --batch-size 16 --lr 2e-4 --warmup-steps 30 --min-lr-ratio 0.05 --weight-decay 0.01 --meta-inner-rule nsgd \
  --meta-inner-lr 0.05 --meta-inner-steps 3 --meta-inner-updates 3 --shared-lr-ratio 0.1 --meta-oracle-weight 1.0 \
  --meta-align-weight 0.5 --seed 0 --held-out 0.05 --log-every 25 --checkpoint-every 50 --eval-episodes 10 --no-progress
end=$(date +%s)
echo "{\"train_s\": $((end-start))}" > runs/r7/run$1/wall_time.json
