"""Prove the room of the dynamics family (issue 17, item 2a/2b): base drop vs clean, expert success.

Per dynamics dimension and level, on the VALIDATION sets (train pool; the
eval sets are never used to tune magnitudes):

* the base policy of each checkpoint (no test-time training; the executed
  action is the mean of K = 5 sampled chunks, as every method executes) on
  ``validation-<dim>`` at that level and on the paired clean episodes
  (``clean-validation-dynamics``, same (task, seed)), so the drop is paired;
* the shift-aware scripted expert (the compensated command,
  :meth:`~t3vf_rl.envs.dynamics.DynamicsShift.compensate`) and, for reference,
  the same expert sending its intended action uncompensated.

``--seeds`` picks the first S of the 4 seeds per (task, level) of the set.

Run (2 shared cores: nice, one torch thread)::

    nice -n 10 python benchmarks/dynamics_room.py --checkpoints tabletop-perturbed \\
        tabletop-clean tabletop-meta --seeds 2 --out runs/dynamics_room.json
    python benchmarks/dynamics_room.py --merge runs/a.json runs/b.json   # tables of several runs
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import torch

from t3vf_rl.envs import (
    DYNAMICS_DIMENSIONS,
    LEVELS,
    EpisodeSpec,
    TabletopSim,
    expert_action,
    expert_command,
    get_episode_set,
)


def _episodes(dim: str, levels: Sequence[int], seeds: int, split: str) -> list[EpisodeSpec]:
    eps = [e for e in get_episode_set(f"{split}-{dim}") if e.level in levels]
    by_group: dict[tuple, list[EpisodeSpec]] = defaultdict(list)
    for e in eps:
        by_group[e.task, e.level].append(e)
    return [e for g in by_group.values() for e in sorted(g, key=lambda x: x.seed)[:seeds]]


def _expert(sim: TabletopSim, spec: EpisodeSpec, compensate: bool) -> bool:
    sim.reset(spec)
    while True:
        a = expert_command(sim) if compensate else expert_action(sim.task, sim.scene_state())
        _, _, terminated, truncated = sim.step(a)
        if terminated or truncated:
            return bool(terminated)


def _rate(xs: Sequence[bool]) -> float:
    return 100.0 * sum(xs) / max(1, len(xs))


def measure(checkpoints: Sequence[str], dims: Sequence[str], levels: Sequence[int], seeds: int,
            split: str = "validation", num_envs: int = 8) -> dict:
    """All the numbers: ``{"expert": {dim: {level: {...}}}, "base": {ckpt: {...}}}`` (percent)."""
    from t3vf_rl.modules.checkpoint import load_checkpoint
    from t3vf_rl.train.evaluate import evaluate_episodes

    shifted = {d: _episodes(d, levels, seeds, split) for d in dims}
    pairs = sorted({(e.task, e.seed) for eps in shifted.values() for e in eps})
    clean = [EpisodeSpec(t, "clean", 0, s) for t, s in pairs]
    out: dict = {"split": split, "seeds_per_level": seeds, "expert": {}, "base": {}}
    sim = TabletopSim()
    for d, eps in shifted.items():
        out["expert"][d] = {}
        for lv in levels:
            cell = [e for e in eps if e.level == lv]
            out["expert"][d][lv] = {"compensated": _rate([_expert(sim, e, True) for e in cell]),
                                    "uncompensated": _rate([_expert(sim, e, False) for e in cell])}
    sim.close()
    for ckpt in checkpoints:
        model = load_checkpoint(ckpt)
        t0 = time.perf_counter()
        ok_clean = {(r["task"], r["seed"]): r["success"]
                    for r in evaluate_episodes(model, clean, num_envs=num_envs)["per_episode"]}
        res: dict = {"clean": _rate(list(ok_clean.values())), "episodes_clean": len(clean)}
        for d, eps in shifted.items():
            rows = evaluate_episodes(model, eps, num_envs=num_envs)["per_episode"]
            res[d] = {}
            for lv in levels:
                cell = [r for r in rows if r["level"] == lv]
                base = [bool(r["success"]) for r in cell]
                paired = [bool(ok_clean[r["task"], r["seed"]]) for r in cell]
                res[d][lv] = {"base": _rate(base), "clean": _rate(paired),
                              "drop": _rate(paired) - _rate(base), "episodes": len(cell)}
        res["seconds"] = time.perf_counter() - t0
        out["base"][ckpt] = res
    return out


def merge(datas: Sequence[dict]) -> dict:
    """Several :func:`measure` results (other dims, levels or checkpoints) as one; later cells win."""
    out: dict = {"split": datas[0]["split"], "seeds_per_level": sorted({d["seeds_per_level"] for d in datas}),
                 "expert": {}, "base": {}}
    for d in datas:
        for dim, cells in d["expert"].items():
            out["expert"].setdefault(dim, {}).update({int(k): v for k, v in cells.items()})
        for ckpt, res in d["base"].items():
            tgt = out["base"].setdefault(ckpt, {})
            for dim, cells in res.items():
                if isinstance(cells, dict):
                    tgt.setdefault(dim, {}).update({int(k): v for k, v in cells.items()})
    return out


def to_markdown(data: dict) -> str:
    """The expert table and one table per checkpoint: base success (drop vs the paired clean, points)."""
    seeds = data["seeds_per_level"]
    seeds = seeds if isinstance(seeds, list) else [seeds]
    lines = [f"Split `{data['split']}-<dim>` (train pool), 8 tasks x {' or '.join(map(str, seeds))} seeds per "
             "cell; success %."]
    dims = list(data["expert"])
    levels = sorted({int(lv) for cells in data["expert"].values() for lv in cells})
    head = "| | " + " | ".join(f"L{lv}" for lv in levels) + " |"
    sep = "|---|" + "---:|" * len(levels)

    def cell(cells: dict, lv: int, fmt) -> str:
        c = cells.get(lv, cells.get(str(lv)))
        return "-" if c is None else fmt(c)

    lines += ["", "Shift-aware expert, compensated / uncompensated:", "", head, sep]
    for d in dims:
        cells = [cell(data["expert"][d], lv, lambda c: f"{c['compensated']:.0f} / {c['uncompensated']:.0f}")
                 for lv in levels]
        lines.append(f"| {d} | " + " | ".join(cells) + " |")
    for ckpt, res in data["base"].items():
        lines += ["", f"`{ckpt}` base (base - paired clean, points):", "", head, sep]
        for d in dims:
            if d not in res:
                continue
            cells = [cell(res[d], lv, lambda c: f"{c['base']:.0f} ({-c['drop']:+.0f}, n={c['episodes']})")
                     for lv in levels]
            lines.append(f"| {d} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoints", nargs="*", default=["tabletop-perturbed", "tabletop-clean", "tabletop-meta"])
    p.add_argument("--dims", nargs="*", default=list(DYNAMICS_DIMENSIONS), choices=DYNAMICS_DIMENSIONS)
    p.add_argument("--levels", nargs="*", type=int, default=list(LEVELS), choices=LEVELS)
    p.add_argument("--seeds", type=int, default=2, choices=(1, 2, 3, 4), help="seeds per (task, level)")
    p.add_argument("--split", default="validation", choices=("validation",),
                   help="only validation: magnitudes are never tuned on eval")
    p.add_argument("--out", default="", help="write the JSON here (and the table next to it as .md)")
    p.add_argument("--merge", nargs="*", default=[], help="only print the tables of these JSON results, merged")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if args.merge:
        print(to_markdown(merge([json.loads(Path(f).read_text()) for f in args.merge])))
        return 0
    data = measure(args.checkpoints, args.dims, args.levels, args.seeds, args.split)
    md = to_markdown(data)
    print(md)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(data, indent=1))
        Path(args.out).with_suffix(".md").write_text(md + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
