#!/usr/bin/env bash
# The map of docs/adaptation.md section 10 (one update per episode, section 10's model) from the runs kept in
# docs/results/round3: held-out per-episode cells (eval-dynamics, Table 1), the continual protocol's cells
# (train pool, level 3, 48 episodes, 2 slots: per episode, deferred, never; base from the deferred run), the
# oracle on the paper's schedule beside each dynamics dimension; and, from docs/results/round4, the held-out
# cells with section 11's first-frame familiarity test (--familiarity 0.95). Run from the clone's root.
set -euo pipefail
py="${PYTHON:-.venv/bin/python}"
r=docs/results/round3
f=docs/results/round4
args=()
for d in bias rotation latency gain; do
  args+=(--cell "$d" held-out "$r/heldout-dynamics" "$r/heldout-dynamics"
         --cell "$d" "held-out, familiarity" "$f/heldout-dynamics-familiarity" "$f/heldout-dynamics-familiarity"
         --cell "$d" "per episode (protocol)" "$r/continual/$d-deferred" "$r/continual/$d-episode"
         --cell "$d" "continual: deferred" "$r/continual/$d-deferred" "$r/continual/$d-deferred"
         --cell "$d" "continual: never" "$r/continual/$d-deferred" "$r/continual/$d-never"
         --oracle "$d" "$r/heldout-oracle-paper-schedule")
done
for d in robot language noise layout background camera light; do
  args+=(--cell "$d" held-out "$r/heldout-table1" "$r/heldout-table1"
         --cell "$d" "held-out, familiarity" "$f/heldout-table1-familiarity" "$f/heldout-table1-familiarity")
done
"$py" benchmarks/adaptation_map.py "${args[@]}" --out "${OUT:-docs/adaptation_map_onestep.png}"
