#!/usr/bin/env bash
# a collecting checkpoint (PROTOCOL.md): $1 = model dir, $2 = the copy to make, $3 = its --min-loss;
# the copy carries the three-update validation rule, so `collect --adapt` runs it as validation did
set -euo pipefail
cd "$(dirname "$0")/../../.."
[ -f $2/config.json ] && exit 0
mkdir -p "$(dirname $2)" && cp -r $1 $2
.venv/bin/t3vf-rl set-ttt $2 --gate-mode history --max-updates 3 --max-drift 0.45 --min-loss $3 --familiarity 0.95
