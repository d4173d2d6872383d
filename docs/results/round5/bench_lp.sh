#!/bin/bash
# A/B of llvmpipe's render threads (LP_NUM_THREADS unset vs 0), alternating, same command otherwise
cd /work/main
for round in 1 2; do
  for lp in unset 0; do
    if [ $lp = unset ]; then E="env -u LP_NUM_THREADS"; else E="env LP_NUM_THREADS=0"; fi
    $E MUJOCO_GL=egl .venv-ray/bin/python benchmarks/bench_eval.py --episodes 32 --skip overhead --rounds 1 \
      --only "batched env" "group worker processes (groups" --ray-workers 1 2 --json runs/r5/bench_lp_${lp}_$round.json \
      > runs/r5/bench_lp_${lp}_$round.log 2>&1
    echo "round $round LP=$lp done $(date +%T)"
  done
done
