"""Paired outcome flips of adapted runs against a base run, per dimension and level group.

    python benchmarks/paired_flips.py BASE_RUN RUN [RUN ...] [--thresholds 0.06 0.063] [--familiarity 0.95]
                                      [--base-method t3vf]

``BASE_RUN`` is a run directory (or its ``episodes.jsonl``) holding the ``base``
method's episodes; each ``RUN`` is compared method by method on the episodes it
shares with the base (same key: task, dimension, level, seed): episodes gained
(base failed, the method succeeded), lost, the net in points, the exact McNemar
p-value and the updates per episode; over all levels, levels 1-2 and levels 3-5.
The last column pools the dimensions named by ``--pool`` (the ones whose room the
oracle showed).

``--thresholds X ...`` replays the once-per-episode surprise test
(``--min-loss X``) on a run made with ``--max-updates 1`` and no test: an episode
whose single update had a loss (its record's ``ttt_loss``) below ``X`` would have
taken none, and an episode without an update runs exactly as the base episode
(the same seeded draws), so its flip is dropped. That is how ``docs/adaptation.md``
section 10 chose ``X`` on validation before running it.

``--familiarity Q ...`` replays the first-frame familiarity test (``--familiarity Q``)
the same way on a run made without it: the first frame of each episode is rendered
(the run's ``config.json`` names its split, so the episode's variation pool is
known) and scored against the tabletop suite's clean reference frames; an episode
above the threshold would have taken no update, so its flip is dropped. Both
replays may be given together (an episode counts only if it passes both).

``--base-method M`` compares against ``BASE_RUN``'s episodes of method ``M`` instead of ``base``
(each ``RUN``'s own ``base`` episodes are then left out): e.g. a three-update T3VF run against the
one-update T3VF run of the same model, which measures what the later updates did
(``docs/adaptation.md`` section 14).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable, Sequence
from pathlib import Path

from t3vf_rl.eval.stats import mcnemar_exact as mcnemar

LEVEL_GROUPS: tuple[tuple[str, tuple[int, ...]], ...] = (("all", (1, 2, 3, 4, 5)), ("L1-2", (1, 2)),
                                                         ("L3-5", (3, 4, 5)))


def load(path: str | Path) -> list[dict]:
    p = Path(path)
    p = p / "episodes.jsonl" if p.is_dir() else p
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


def flips(base: dict[str, dict], records: Iterable[dict], threshold: float | None = None,
          unfamiliar: frozenset[str] = frozenset()) -> tuple[int, int]:
    """``(gained, lost)`` of ``records`` against ``base`` (key -> record); with ``threshold``, only episodes
    whose update loss reached it count, and never those in ``unfamiliar`` (the others would have run as the
    base episode)."""
    gained = lost = 0
    for r in records:
        b = base.get(r["key"])
        if b is None or r["key"] in unfamiliar or (
                threshold is not None and (r.get("ttt_loss") or 0.0) < threshold):
            continue
        gained += bool(r["success"] and not b["success"])
        lost += bool(b["success"] and not r["success"])
    return gained, lost


def _familiarity_gate(quantile: float = 1.0, image_size: int = 64):
    """The ``--familiarity quantile`` test of the tabletop suite (its clean reference frames)."""
    from t3vf_rl.eval.suites.tabletop import TabletopSuite
    from t3vf_rl.transforms import FamiliarityGate

    reference, calibration = TabletopSuite().familiarity_frames(image_size=image_size)
    return FamiliarityGate.calibrate(1, reference, calibration, quantile=quantile)


def familiarity_scores(run: str | Path, keys: Iterable[str]) -> dict[str, float]:
    """The first-frame familiarity score of each episode ``key`` of the run directory ``run`` (its split from
    its ``config.json``), against the tabletop suite's clean reference frames."""
    from t3vf_rl.eval.suites.tabletop import TabletopSuite, first_frames

    p = Path(run)
    p = p if p.is_dir() else p.parent
    split = json.loads((p / "config.json").read_text())["config"]["split"]
    specs = {e.key: e.spec for e in TabletopSuite().episodes(split)}
    wanted = [k for k in dict.fromkeys(keys) if k in specs]
    scores = _familiarity_gate().scores(first_frames([specs[k] for k in wanted]))
    return dict(zip(wanted, scores.tolist(), strict=True))


def familiarity_thresholds(quantiles: Sequence[float], image_size: int = 64) -> dict[float, float]:
    """``--familiarity Q`` -> the score threshold it calibrates to (the tabletop suite's clean frames)."""
    return {q: _familiarity_gate(q, image_size).threshold for q in quantiles}


def table(base_records: Sequence[dict], runs: Sequence[tuple[str, Sequence[dict]]], pool: Sequence[str],
          thresholds: Sequence[float | None] = (None,),
          familiarity: Sequence[tuple[float | None, frozenset[str]]] = ((None, frozenset()),),
          base_method: str = "base") -> list[str]:
    """The report's lines, one per (run, method, threshold, familiarity quantile, level group);
    ``familiarity`` pairs a quantile with the keys of the episodes it finds unfamiliar; ``base_method``
    is the method of ``base_records`` compared against."""
    base = {r["key"]: r for r in base_records if r["method"] == base_method}
    lines = []
    for name, records in runs:
        for method in sorted({r["method"] for r in records} - {"base"}):
            mine = [r for r in records if r["method"] == method and r["key"] in base]
            dims = list(dict.fromkeys(r["dimension"] for r in mine))
            for threshold, (quantile, unfamiliar) in ((t, f) for t in thresholds for f in familiarity):
                for group, levels in LEVEL_GROUPS:
                    cells, pooled = [], [0, 0]
                    for d in dims:
                        x = [r for r in mine if r["dimension"] == d and r["level"] in levels]
                        if not x:
                            continue
                        g, lo = flips(base, x, threshold, unfamiliar)
                        if d in pool:
                            pooled[0] += g
                            pooled[1] += lo
                        ups = sum(r.get("updates", 0) for r in x) / len(x)
                        cells.append(f"{d} {100 * (g - lo) / len(x):+.1f} (+{g}/-{lo}, p={mcnemar(g, lo):.2g}, "
                                     f"{ups:.1f} upd)")
                    tag = "" if threshold is None else f" min-loss {threshold:g}"
                    tag += "" if quantile is None else f" familiarity {quantile:g}"
                    lines.append(f"{name} {method}{tag} {group}: " + " | ".join(cells)
                                 + f" || pooled +{pooled[0]}/-{pooled[1]} (p={mcnemar(*pooled):.2g})")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("base", help="run directory (or episodes.jsonl) with the base method's episodes")
    p.add_argument("runs", nargs="+", help="run directories (or episodes.jsonl) to compare")
    p.add_argument("--pool", nargs="*", default=["bias", "rotation", "latency"],
                   help="dimensions pooled in the last column")
    p.add_argument("--thresholds", nargs="*", type=float, default=[],
                   help="replay --min-loss X on a --max-updates 1 run without it")
    p.add_argument("--familiarity", nargs="*", type=float, default=[],
                   help="replay --familiarity Q on a run without it (renders the episodes' first frames)")
    p.add_argument("--base-method", default="base",
                   help="the method of BASE_RUN to compare against (default: base)")
    args = p.parse_args(argv)
    thresholds = args.thresholds or [None]
    if any(t < 0 for t in args.thresholds):
        p.error(f"--thresholds: got {args.thresholds}; expected image losses >= 0")
    if any(not 0 < q <= 1 for q in args.familiarity):
        p.error(f"--familiarity: got {args.familiarity}; expected quantiles in (0, 1]")
    runs = [(Path(r).name if Path(r).is_dir() else Path(r).parent.name, load(r)) for r in args.runs]
    familiarity: list[tuple[float | None, frozenset[str]]] = [(None, frozenset())]
    if args.familiarity:
        scores: dict[str, float] = {}
        for r, (_, records) in zip(args.runs, runs, strict=True):
            scores.update(familiarity_scores(r, (x["key"] for x in records if x["key"] not in scores)))
        cut = familiarity_thresholds(args.familiarity)
        familiarity = [(q, frozenset(k for k, s in scores.items() if s > cut[q])) for q in args.familiarity]
    base = load(args.base)
    if not any(r["method"] == args.base_method for r in base):
        p.error(f"--base-method: got {args.base_method!r}, but {args.base} holds no episode of that method "
                f"(it has {sorted({r['method'] for r in base})})")
    for line in table(base, runs, args.pool, thresholds, familiarity, args.base_method):
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
