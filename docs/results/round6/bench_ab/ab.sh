#!/bin/bash
# The A/B of docs/scale.md (2026-12-25, fifth session): bench_eval on three trees, alternating, three rounds.
# old = 9baf135 (before the scene cache and return_same_td), mid = now without return_same_td, new = now.
#   git worktree add /tmp/old 9baf135; git worktree add /tmp/mid HEAD (then drop return_same_td=True there)
cd "$(dirname "$0")/../../../.."
mkdir -p runs/ab
for r in 1 2 3; do
  for v in mid new old; do
    case $v in old) T=/tmp/old;; mid) T=/tmp/mid;; new) T=$PWD;; esac
    .venv/bin/python docs/results/round6/bench_ab/run_tree.py $T $T/benchmarks/bench_eval.py --episodes 32 \
      --skip overhead --rounds 1 --only "batched env" --ray-workers --json runs/ab/$v-$r.json
  done
done
