"""Compare two run directories field by field (the before/after identity check of a refactor).

Usage::

    .venv/bin/python scripts/compare_runs.py RUN_A RUN_B

Compares ``episodes.jsonl`` record by record (keyed by method and episode key; diagnose
records by episode key) and the aggregated JSON (``eval_info.json`` or ``diagnose.json``)
leaf by leaf. Fields that measure time or name the run directory are ignored (they differ
between any two runs); every other field must be equal, floats bit for bit (both runs must
come from the same machine: across CPUs floats differ in the last bits). Exit code 0 when
identical, 1 with the differing fields listed.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

#: Leaf names that measure wall-clock time or name where/when the run was written.
IGNORED = {"wall_time", "update_time", "seconds", "started", "finished", "eval_s", "eval_ep_s",
           "output_dir", "wall_s", "time_s", "elapsed_s"}


def _leaves(obj: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(obj, dict):
        out: dict[str, Any] = {}
        for k, v in obj.items():
            if k in IGNORED or "time" in k or k.endswith("_seconds") or k.endswith("_s"):
                continue
            out.update(_leaves(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    if isinstance(obj, list):
        out = {}
        for i, v in enumerate(obj):
            out.update(_leaves(v, f"{prefix}[{i}]"))
        return out
    return {prefix: obj}


def _records(run: Path) -> dict[str, dict]:
    path = run / "episodes.jsonl"
    out = {}
    for line in path.read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            out[f"{rec.get('method', '')}/{rec['key']}"] = rec
    return out


def compare(a: Path, b: Path) -> list[str]:
    """The differing fields of runs ``a`` and ``b`` (empty: identical)."""
    diffs: list[str] = []
    ra, rb = _records(a), _records(b)
    for key in sorted(set(ra) | set(rb)):
        if key not in ra or key not in rb:
            diffs.append(f"episodes.jsonl {key}: only in {'b' if key not in ra else 'a'}")
            continue
        la, lb = _leaves(ra[key]), _leaves(rb[key])
        for f in sorted(set(la) | set(lb)):
            if la.get(f, "<missing>") != lb.get(f, "<missing>"):
                diffs.append(f"episodes.jsonl {key} {f}: {la.get(f, '<missing>')!r} != {lb.get(f, '<missing>')!r}")
    for name in ("eval_info.json", "diagnose.json"):
        if (a / name).exists() or (b / name).exists():
            ja = _leaves(json.loads((a / name).read_text())) if (a / name).exists() else {}
            jb = _leaves(json.loads((b / name).read_text())) if (b / name).exists() else {}
            for f in sorted(set(ja) | set(jb)):
                if ja.get(f, "<missing>") != jb.get(f, "<missing>"):
                    diffs.append(f"{name} {f}: {ja.get(f, '<missing>')!r} != {jb.get(f, '<missing>')!r}")
    return diffs


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[0], file=sys.stderr)
        print("usage: compare_runs.py RUN_A RUN_B", file=sys.stderr)
        return 2
    a, b = Path(argv[0]), Path(argv[1])
    for p in (a, b):
        if not (p / "episodes.jsonl").is_file():
            print(f"compare_runs.py: error: {p}: no episodes.jsonl (expected a run directory)", file=sys.stderr)
            return 2
    diffs = compare(a, b)
    n = len(_records(a))
    if diffs:
        print(f"{len(diffs)} differing fields:")
        print("\n".join(diffs[:200]))
        return 1
    print(f"identical: {n} episode records and the aggregated JSON, field by field (time fields ignored)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
