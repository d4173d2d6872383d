#!/usr/bin/env bash
# round-7 validation (PROTOCOL.md): run12 and run13 with round 6's three-update rule, beside each other,
# then each with one update (the same clean first-batch run: its test-time rule does not depend on U)
set -euo pipefail
cd "$(dirname "$0")/../../.."
V=docs/results/round6/val.sh
for r in 12 13; do bash $V runs/r7/run$r/model runs/r7/val$r 3 > runs/r7/val$r.log 2>&1 & done; wait
for r in 12 13; do
  [ -d runs/r7/val${r}u1-clean ] || cp -r runs/r7/val$r-clean runs/r7/val${r}u1-clean
  bash $V runs/r7/run$r/model runs/r7/val${r}u1 1 > runs/r7/val${r}u1.log 2>&1 &
done; wait
for r in 12 13; do
  echo "== run$r: three updates against one (what updates 2-3 did)"
  .venv/bin/python benchmarks/paired_flips.py runs/r7/val${r}u1-dyn runs/r7/val$r-dyn --base-method t3vf \
    --pool bias rotation latency gain | head -1
done
