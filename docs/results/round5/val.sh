#!/bin/bash
# validation of a round-5 candidate: $1 = model dir, $2 = output prefix. Round 5's rule is the one-update
# rule, which round 6's script runs with its third argument 1 (the same commands: the clean quantile with
# one update and max-drift = grad_steps x lr, then validation-dynamics base + t3vf, then the flips).
exec "$(dirname "$0")/../round6/val.sh" "$1" "$2" 1
