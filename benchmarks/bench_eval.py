"""Evaluation speed: T3VF / TTT overhead vs base (interleaved) and batched-env throughput.

Two measurements, both through the real evaluation pipeline (``run_evaluation``):

1. **Overhead**: base, unfiltered TTT and T3VF on the same Robot episodes,
   interleaved in one run (methods alternate every ``--num-envs`` episodes),
   time per episode as a ratio to base. Bars (issue 6): T3VF <= 1.20x,
   TTT <= 1.50x.
2. **Batching**: the same episodes with ``--num-envs 1`` and ``--batch-envs``
   (default 8): episodes/hour and whether every episode's result (success,
   steps, updates) is identical. Bar: >= 3x episodes/hour.

Usage::

    python benchmarks/bench_eval.py                       # shipped perturbed checkpoint
    python benchmarks/bench_eval.py --checkpoint DIR --episodes 16 --out docs/bench_eval.md
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

from t3vf_rl.eval.config import EvalConfig
from t3vf_rl.eval.report import efficiency, efficiency_table
from t3vf_rl.eval.runner import load_backbone, load_suite, select_episodes
from t3vf_rl.eval.session import run_evaluation


def _episodes(suite, split: str, dimension: str, n: int):
    return select_episodes(suite.episodes(split), dimensions=[dimension], per_dimension=n)


def overhead(args, backbone, work: Path) -> dict:
    suite = load_suite(args.suite)
    eps = _episodes(suite, args.split, args.dimension, args.overhead_episodes)
    cfg = EvalConfig(checkpoint=args.checkpoint, suite=args.suite, methods=("base", "ttt", "t3vf"),
                     num_envs=args.overhead_envs, videos=0, plots=False, progress=False,
                     output_dir=str(work / "overhead")).validate()
    res = run_evaluation(cfg, episodes=eps, backbone=backbone)
    return {"episodes": len(eps), "num_envs": cfg.num_envs, "efficiency": efficiency(res.records, dimension=None),
            "active_seconds": res.seconds}


def batching(args, backbone, work: Path) -> dict:
    suite = load_suite(args.suite)
    eps = _episodes(suite, args.split, args.dimension, args.episodes)
    out = {}
    results = {}
    for n in (1, args.batch_envs):
        cfg = EvalConfig(checkpoint=args.checkpoint, suite=args.suite, methods=tuple(args.methods), num_envs=n,
                         videos=0, plots=False, progress=False, output_dir=str(work / f"envs{n}")).validate()
        start = time.perf_counter()
        res = run_evaluation(cfg, episodes=eps, backbone=backbone)
        wall = time.perf_counter() - start
        count = len(res.records)
        out[n] = {"episodes": count, "wall_seconds": wall, "episodes_per_hour": 3600 * count / wall,
                  "active_seconds": sum(res.seconds.values()),
                  "episodes_per_hour_active": 3600 * count / max(sum(res.seconds.values()), 1e-9)}
        results[n] = {(r["method"], r["key"]): (r["success"], r["steps"], r["updates"]) for r in res.records}
    same = sum(results[1][k] == results[args.batch_envs].get(k) for k in results[1])
    return {"runs": out, "speedup": out[args.batch_envs]["episodes_per_hour"] / out[1]["episodes_per_hour"],
            "identical_results": same, "compared": len(results[1]),
            "success_1": sum(v[0] for v in results[1].values()),
            "success_n": sum(v[0] for v in results[args.batch_envs].values())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="tabletop-perturbed")
    p.add_argument("--suite", default="tabletop")
    p.add_argument("--split", default="eval")
    p.add_argument("--dimension", default="robot")
    p.add_argument("--episodes", type=int, default=16, help="episodes of the batching comparison")
    p.add_argument("--methods", nargs="+", default=["base", "t3vf"], help="methods of the batching comparison")
    p.add_argument("--batch-envs", type=int, default=8)
    p.add_argument("--overhead-episodes", type=int, default=16)
    p.add_argument("--overhead-envs", type=int, default=8)
    p.add_argument("--skip", nargs="*", default=[], choices=["overhead", "batching"])
    p.add_argument("--out", default="", help="also write the markdown report here")
    p.add_argument("--json", default="", help="also write the raw numbers here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    backbone = load_backbone(args.checkpoint)
    report = {"checkpoint": args.checkpoint, "command": "python benchmarks/bench_eval.py " + " ".join(sys.argv[1:]),
              "threads": torch.get_num_threads()}
    lines = [f"# Evaluation speed (`{report['command'].strip()}`)\n",
             f"Checkpoint `{args.checkpoint}`, {args.dimension} episodes of `{args.split}`, 1 torch thread.\n"]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if "overhead" not in args.skip:
            ov = overhead(args, backbone, work)
            report["overhead"] = ov
            e = ov["efficiency"]
            lines += [f"## Overhead vs base (interleaved, {ov['num_envs']} envs, {ov['episodes']} episodes each)\n",
                      efficiency_table(e), "",
                      f"T3VF {e['t3vf']['ratio']:.2f}x (bar <= 1.20x), TTT {e['ttt']['ratio']:.2f}x (bar <= 1.50x) "
                      "per episode.\n"]
        if "batching" not in args.skip:
            b = batching(args, backbone, work)
            report["batching"] = b
            r1, rn = b["runs"][1], b["runs"][args.batch_envs]
            lines += [f"## Batched envs ({', '.join(args.methods)}; {args.episodes} episodes)\n",
                      "| envs | episodes | wall s | episodes / hour |", "|---|---|---|---|",
                      f"| 1 | {r1['episodes']} | {r1['wall_seconds']:.1f} | {r1['episodes_per_hour']:.0f} |",
                      f"| {args.batch_envs} | {rn['episodes']} | {rn['wall_seconds']:.1f} | "
                      f"{rn['episodes_per_hour']:.0f} |", "",
                      f"Speed-up {b['speedup']:.2f}x (bar >= 3x); identical per-episode results "
                      f"{b['identical_results']}/{b['compared']} (successes {b['success_1']} vs {b['success_n']}).\n"]
    text = "\n".join(lines)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
