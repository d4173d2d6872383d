#!/usr/bin/env bash
# Reproduce a shipped checkpoint from scratch: collect demonstrations, behaviour-clone, install.
#
#   scripts/reproduce_checkpoint.sh tabletop-clean       # clean demos only ("w/o perturbed train")
#   scripts/reproduce_checkpoint.sh tabletop-perturbed   # + train-pool perturbations ("w/ perturbed train")
#   scripts/reproduce_checkpoint.sh tabletop-meta        # tabletop-perturbed, then fine-tuned with --objective ttt-meta
#   scripts/reproduce_checkpoint.sh tabletop-onpolicy    # tabletop-meta meta-trained on its own on-policy rollouts
#   scripts/reproduce_checkpoint.sh tabletop-dynamics    # two more rounds of own rollouts from tabletop-onpolicy
#
# tabletop-meta starts from the tabletop-perturbed run of the same WORK directory (reproduced first when it is
# missing: ~35 min more); INIT=tabletop-perturbed starts from the shipped checkpoint instead (the same weights
# when the BC reproduction is byte-identical, as measured for tabletop-clean).
#
# Env vars: WORK (default runs/reproduce) holds the dataset and the run; INSTALL=1 copies the
# final model into t3vf_rl/checkpoints/<name>/ (default 0: leave the shipped one alone);
# T3VF_RL is the t3vf-rl to run (default: the clone's .venv/bin/t3vf-rl from the README's set-up line,
# else t3vf-rl on PATH, e.g. in an activated virtualenv). Run it from the clone's root.
# Budget on a 2-core CPU machine: ~3 min collection + <= 80 min training (--max-minutes guard) + ~1 min evaluation.
set -euo pipefail
t3vf="${T3VF_RL:-$(cd "$(dirname "$0")/.." && pwd)/.venv/bin/t3vf-rl}"
if [ -z "${T3VF_RL:-}" ] && [ ! -x "$t3vf" ]; then t3vf=t3vf-rl; fi
name="${1:?usage: $0 tabletop-clean|tabletop-perturbed}"
work="${WORK:-runs/reproduce}"
case "$name" in
  tabletop-clean)     pool=none;  seed=0 ;;
  tabletop-perturbed) pool=train; seed=0 ;;
  tabletop-meta)      pool=train; seed=0 ;;
  tabletop-onpolicy)  pool=train; seed=0 ;;
  tabletop-dynamics)  pool=train; seed=0 ;;
  *) echo "unknown checkpoint $name (expected tabletop-clean, tabletop-perturbed, tabletop-meta, tabletop-onpolicy or tabletop-dynamics)" >&2
     exit 2 ;;
esac
# INSTALL=1: copy the run's final model, configs and dataset meta into t3vf_rl/checkpoints/<name>/.
install_run() {
  if [ "${INSTALL:-0}" = "1" ]; then
    dest="t3vf_rl/checkpoints/$name"
    mkdir -p "$dest"
    cp "$run/model/model.safetensors" "$run/model/config.json" "$dest/"
    cp "$run/train_config.json" "$dest/train_config.json"
    cp "$data/meta.json" "$dest/dataset_meta.json"
    echo "installed $dest"
  fi
}
if [ "$name" = "tabletop-dynamics" ]; then
  # docs/adaptation.md sections 9-10: round 2 = rollouts of tabletop-onpolicy (rotation x3, bias and latency
  # x2), ttt-meta with 3 inner steps; round 3 = rollouts of round 2's model (gain x3, rotation and latency x2),
  # 500 more ttt-meta steps. Then the test-time schedule chosen on validation joins the model's ttt metadata.
  init="${INIT:-tabletop-onpolicy}"
  demos="$work/$name/demos"
  mkdir -p "$work/$name"
  start=$(date +%s)
  if [ ! -f "$demos/meta.json" ]; then
    "$t3vf" collect --pool train --output "$demos" --seed "$seed" --no-progress
  fi
  if [ ! -f "$work/$name/onpolicy2/meta.json" ]; then
    "$t3vf" collect --policy "$init" --beta 0.2 --pool train --episodes-per-task 128 --seed 1000 --clean-fraction 0.1 \
      --dimensions rotation rotation rotation bias bias latency latency camera robot language light background noise \
      layout --output "$work/$name/onpolicy2" --no-progress
  fi
  meta=(--model-overrides '{"change_weight": 2.0}' --batch-size 16 --lr 2e-4 --min-lr-ratio 0.05 --weight-decay 0.01
        --meta-inner-rule nsgd --meta-inner-lr 0.05 --meta-inner-steps 3 --meta-oracle-weight 1.0
        --meta-align-weight 0.5 --seed "$seed" --held-out 0.05 --no-progress)
  if [ ! -f "$work/$name/run2/model/model.safetensors" ]; then
    "$t3vf" train --objective ttt-meta --dataset "$work/$name/onpolicy2" --base-dataset "$demos" \
      --init-checkpoint "$init" --output "$work/$name/run2" --steps "${STEPS2:-800}" --warmup-steps 100 "${meta[@]}"
  fi
  if [ ! -f "$work/$name/onpolicy3/meta.json" ]; then
    "$t3vf" collect --policy "$work/$name/run2/model" --beta 0.2 --pool train --episodes-per-task 128 --seed 2000 \
      --clean-fraction 0.1 --dimensions gain gain gain rotation rotation latency latency bias camera robot language \
      light background noise layout --output "$work/$name/onpolicy3" --no-progress
  fi
  if [ ! -f "$work/$name/run/model/model.safetensors" ]; then
    "$t3vf" train --objective ttt-meta --dataset "$work/$name/onpolicy3" --base-dataset "$demos" \
      --init-checkpoint "$work/$name/run2/model" --output "$work/$name/run" --steps "${STEPS:-500}" \
      --warmup-steps 50 --eval-episodes 10 "${meta[@]}"
  fi
  "$t3vf" set-ttt "$work/$name/run/model" --max-drift 0.15 --max-updates 1 --min-loss 0.063 \
    --familiarity 0.95 --gate-mode history
  end=$(date +%s)
  # the model-card layout (install_run's card: `t3vf-rl model-card`); a resumed run counts only this call
  echo "{\"total_s\": $((end - start))}" | tee "$work/$name/wall_time.json"
  data="$work/$name/onpolicy3"
  run="$work/$name/run"
  install_run
  exit 0
fi
if [ "$name" = "tabletop-onpolicy" ]; then
  # DAgger-style data: the shipped tabletop-meta's own rollouts (beta 0.2 expert steps) under the train
  # pools, dynamics shifts weighted x2 beside the seven visual dimensions, labelled by the shift-aware
  # expert; expert demonstrations for the plain-loss batches; then ttt-meta from tabletop-meta.
  init="${INIT:-tabletop-meta}"
  data="$work/$name/onpolicy"
  demos="$work/$name/demos"
  run="$work/$name/run"
  mkdir -p "$work/$name"
  start=$(date +%s)
  if [ ! -f "$data/meta.json" ]; then
    "$t3vf" collect --policy "$init" --beta 0.2 --pool train --episodes-per-task 48 --seed "$seed" \
      --dimensions bias rotation latency bias rotation latency camera robot language light background noise layout \
      --output "$data" --no-progress
  fi
  if [ ! -f "$demos/meta.json" ]; then
    "$t3vf" collect --pool train --output "$demos" --seed "$seed" --no-progress
  fi
  collected=$(date +%s)
  "$t3vf" train --objective ttt-meta --dataset "$data" --base-dataset "$demos" --init-checkpoint "$init" \
    --model-overrides '{"change_weight": 2.0}' --output "$run" --steps "${STEPS:-1200}" --batch-size 16 \
    --lr 2e-4 --warmup-steps 100 --min-lr-ratio 0.05 --weight-decay 0.01 --log-every 25 --checkpoint-every 200 \
    --meta-inner-rule nsgd --meta-inner-lr 0.05 --meta-oracle-weight 1.0 --meta-align-weight 0.5 \
    --seed "$seed" --held-out 0.05 --eval-episodes 10 --max-minutes "${MAX_MINUTES:-60}" --no-progress
  end=$(date +%s)
  echo "{\"collect_s\": $((collected - start)), \"train_and_eval_s\": $((end - collected)), \"total_s\": $((end - start))}" \
    | tee "$work/$name/wall_time.json"
  install_run
  exit 0
fi
if [ "$name" = "tabletop-meta" ]; then
  init="${INIT:-$work/tabletop-perturbed/run/model}"
  if [ -z "${INIT:-}" ] && [ ! -f "$init/model.safetensors" ]; then
    WORK="$work" INSTALL=0 "$0" tabletop-perturbed
  fi
  data="$work/tabletop-perturbed/demos"
  run="$work/$name/run"
  mkdir -p "$work/$name"
  start=$(date +%s)
  "$t3vf" train --dataset "$data" --output "$run" --objective ttt-meta --init-checkpoint "$init" \
    --model-overrides '{"change_weight": 2.0}' --steps "${STEPS:-1200}" --batch-size 16 --lr 2e-4 \
    --warmup-steps 100 --min-lr-ratio 0.05 --weight-decay 0.01 --log-every 25 --checkpoint-every 200 \
    --meta-inner-rule nsgd --meta-inner-lr 0.05 --meta-oracle-weight 1.0 --meta-align-weight 0.5 \
    --seed "$seed" --held-out 0.05 --eval-episodes 10 --eval-mode random --max-minutes "${MAX_MINUTES:-40}"
  end=$(date +%s)
  echo "{\"collect_s\": 0, \"train_and_eval_s\": $((end - start)), \"total_s\": $((end - start))}" \
    | tee "$work/$name/wall_time.json"
  install_run
  exit 0
fi
data="$work/$name/demos"
run="$work/$name/run"
mkdir -p "$work/$name"
start=$(date +%s)
if [ ! -f "$data/meta.json" ]; then
  "$t3vf" collect --output "$data" --pool "$pool" --episodes-per-task 200 --clean-fraction 0.25 \
    --seed "$seed" --num-envs 8 --noise-std 0.2 --noise-fraction 0.5
fi
collected=$(date +%s)
"$t3vf" train --dataset "$data" --output "$run" --steps "${STEPS:-5000}" --batch-size 32 --lr 5e-4 \
  --warmup-steps 300 --min-lr-ratio 0.05 --weight-decay 0.01 --action-weight 1.0 --image-weight 1.0 \
  --seed "$seed" --held-out 0.05 --checkpoint-every 1000 --eval-episodes 10 --eval-mode random --max-minutes "${MAX_MINUTES:-80}"
end=$(date +%s)
echo "{\"collect_s\": $((collected - start)), \"train_and_eval_s\": $((end - collected)), \"total_s\": $((end - start))}" \
  | tee "$work/$name/wall_time.json"
install_run
