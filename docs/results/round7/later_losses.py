"""Does the image loss tell a helping later update from a harmful one? (docs/adaptation.md section 14)

For the four three-update models (run9, run12, run13, run14), each episode that took one update in the
one-update run and two or more in the three-update run: the mean first-step loss of updates 2..u
(from the three-update record's mean and the one-update record's single loss), against the first
update's, by what updates 2..u did to the outcome. Then a replay: later updates only where that ratio is
below r (the other episodes run as with one update). Post hoc, on validation episodes.

    python docs/results/round7/later_losses.py
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path

HERE = Path(__file__).resolve().parent
RUNS = [(HERE.parent / "round6" / "val9u1-dyn", HERE.parent / "round6" / "val9-dyn"),
        (HERE / "val12u1-dyn", HERE / "val12-dyn"), (HERE / "val13u1-dyn", HERE / "val13-dyn"),
        (HERE / "round8" / "val14u1-dyn", HERE / "round8" / "val14-dyn")]


def _t3vf(run: Path) -> dict[str, dict]:
    rows = (json.loads(x) for x in (run / "episodes.jsonl").read_text().splitlines() if x.strip())
    return {r["key"]: r for r in rows if r["method"] == "t3vf"}


def main() -> int:
    groups: dict[str, list[float]] = {"gained": [], "lost": [], "both succeed": [], "both fail": []}
    for one_run, three_run in RUNS:
        one, three = _t3vf(one_run), _t3vf(three_run)
        for key, r in three.items():
            o = one.get(key)
            if o is None or o["updates"] != 1 or r["updates"] < 2:
                continue
            u, first = r["updates"], o["ttt_loss"]
            later = (u * r["ttt_loss"] - first) / (u - 1)
            what = ("gained" if r["success"] and not o["success"] else "lost" if o["success"] and not r["success"]
                    else "both succeed" if r["success"] else "both fail")
            groups[what].append(later / first)
    for what, ratios in groups.items():
        print(f"{what:12s} n={len(ratios):4d}  later / first loss, median {statistics.median(ratios):.3f}")
    for cut in (0.6, 0.7, 0.8, 0.9, 1.0, float("inf")):
        g = sum(x < cut for x in groups["gained"])
        lo = sum(x < cut for x in groups["lost"])
        print(f"later updates only where the ratio < {cut:g}: +{g} / -{lo}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
