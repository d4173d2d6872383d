#!/bin/bash
# validation of a round-6 candidate (PROTOCOL.md's test-time rule): $1 = model dir, $2 = output prefix,
# $3 = test-time updates (3: run9 / run10's rule, the default; 1: round 5's one-update rule, run11's)
set -e
cd "$(dirname "$0")/../../.."
M=$1; O=$2; U=${3:-3}
read S LR <<<$(.venv/bin/python -c "
import json; t=json.load(open('$M/config.json'))['metadata']['ttt']; print(t['grad_steps'], t['lr'])")
R1=$(.venv/bin/python -c "print(round($S*$LR,3))")
R=$(.venv/bin/python -c "print(round($U*$S*$LR,3))")
echo "grad_steps $S lr $LR one-update drift $R1 max-drift $R"
C="--num-envs 8 --no-progress --videos 0 --no-plots --gate-mode history --familiarity 0.95"
[ -f $O-clean/episodes.jsonl ] || .venv/bin/t3vf-rl eval --checkpoint $M --split clean-validation-dynamics --episodes 0 --methods ttt --max-updates 1 --max-drift $R1 $C --output-dir $O-clean
ML=$(.venv/bin/python -c "
import json,numpy as np
x=[json.loads(l)['ttt_loss'] for l in open('$O-clean/episodes.jsonl')]
x=[v for v in x if v is not None and v==v]; print(round(float(np.quantile(x,0.95)),4), round(float(np.median(x)),4), len(x))")
echo "clean first-batch loss q95 median n: $ML"
ML=${ML%% *}
[ -f $O-dyn/eval_info.json ] || .venv/bin/t3vf-rl eval --checkpoint $M --split validation-dynamics --episodes 160 --methods base t3vf --max-updates $U --max-drift $R --min-loss $ML $C --output-dir $O-dyn
.venv/bin/python benchmarks/paired_flips.py $O-dyn $O-dyn 2>&1 | tail -20
