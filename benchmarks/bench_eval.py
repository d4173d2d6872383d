"""Evaluation speed: T3VF / TTT overhead vs base (interleaved) and batched-env throughput.

Two measurements, both through the real evaluation pipeline (``run_evaluation``):

1. **Overhead**: base, unfiltered TTT and T3VF on the same Robot episodes,
   interleaved in one run (methods alternate every ``--num-envs`` episodes),
   time per episode as a ratio to base. Bars (issue 6): T3VF <= 1.20x,
   TTT <= 1.50x.
2. **Scaling**: the same episodes in-process with 1 env and ``--batch-envs``
   (default 8) envs (with fixed per-env lists, ``--assignment static``, and
   with the default shared episode queue), in ``ParallelEnv`` worker
   processes (``--env-processes``), overlapped (``--overlap`` groups of those envs stepped
   concurrently), each group's simulations in one worker process (``--env-backend process``), in one
   batched env (``--env-backend batched``), and on Ray with ``--ray-workers`` (default 1 and 2) workers
   of ``--batch-envs`` envs each: episodes/hour, the ratio to 1 env, and
   whether every episode's result (success, steps, updates, accept rate) is
   identical to the 1-env run. Goals (issue 12): best configuration >= 3x one
   env, Ray W=2 >= 1.7x Ray W=1. The Ray rows are skipped without the extra.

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
                     num_envs=args.overhead_envs, videos=0, plots=False, progress=False, env_backend="serial",
                     output_dir=str(work / "overhead")).validate()
    res = run_evaluation(cfg, episodes=eps, backbone=backbone)
    return {"episodes": len(eps), "num_envs": cfg.num_envs, "efficiency": efficiency(res.records, dimension=None),
            "active_seconds": res.seconds}


def _scale_configs(args) -> list[tuple[str, dict]]:
    n = args.batch_envs
    # "serial" written out: the rows that name no backend are SerialEnv runs (--env-backend auto, the
    # default since, would step the tabletop suite's batched env and change what those rows measure)
    serial = {"env_backend": "serial"}
    configs = [("in-process, 1 env", {"num_envs": 1, **serial}),
               (f"in-process, {n} envs, fixed lists", {"num_envs": n, "assignment": "static", **serial}),
               (f"in-process, {n} envs", {"num_envs": n, **serial}),
               (f"overlapped, {n} envs ({args.overlap} groups)", {"num_envs": n, "overlap": args.overlap, **serial}),
               (f"{n} envs in worker processes", {"num_envs": n, "env_processes": True}),
               (f"overlapped, {n} envs in worker processes ({args.overlap} groups)",
                {"num_envs": n, "env_processes": True, "overlap": args.overlap}),
               # each group's simulations in one worker process, pipelined with the other groups' forward
               (f"{n} envs in {args.overlap} group worker processes",
                {"num_envs": n, "env_backend": "process", "overlap": args.overlap}),
               (f"{n} envs in group worker processes (groups from the cores)",
                {"num_envs": n, "env_backend": "process"})]
    configs += [(f"in-process, {n} envs, batched env", {"num_envs": n, "env_backend": "batched"})]
    if args.only:
        configs = [configs[0], *[c for c in configs[1:] if any(s in c[0] for s in args.only)]]
    for w in args.ray_workers:
        configs.append((f"Ray W={w}, {n} envs each", {"num_envs": n, "backend": "ray", "workers": w, **serial}))
    return configs


def batching(args, backbone, work: Path) -> dict:
    """Every configuration of :func:`_scale_configs` on the same episodes, one after the other in this run."""
    suite = load_suite(args.suite)
    eps = _episodes(suite, args.split, args.dimension, args.episodes)
    configs = _scale_configs(args)
    if any(kw.get("backend") == "ray" for _, kw in configs):
        try:
            import ray
        except ImportError:
            print('ray not installed (pip install -e ".[ray]"): the Ray rows are skipped', file=sys.stderr)
            configs = [(name, kw) for name, kw in configs if kw.get("backend") != "ray"]
        else:
            # the cluster itself starts before the clock (a real run joins one with --address); the
            # workers' start, imports and checkpoint loading are timed
            ray.init(num_cpus=args.ray_cpus or None, include_dashboard=False, log_to_driver=False,
                     logging_level="WARNING")
    out, results = {}, {}
    # R rounds of every configuration in turn; each keeps its best round (min wall, max steady rate): on a
    # shared machine slow phases only ever add time, and alternating spreads them over all configurations
    rounds = [(r, i, name, kw) for r in range(args.rounds) for i, (name, kw) in enumerate(configs)]
    for r, i, name, kw in rounds:
        cfg = EvalConfig(checkpoint=args.checkpoint, suite=args.suite, methods=tuple(args.methods), videos=0,
                         plots=False, progress=False, output_dir=str(work / f"run{i}-{r}"), **kw).validate()
        stamps: list[float] = []
        start = time.perf_counter()
        res = run_evaluation(cfg, episodes=eps, backbone=None if kw.get("backend") == "ray" else backbone,
                             on_record=lambda r, stamps=stamps: stamps.append(time.perf_counter()))
        wall = time.perf_counter() - start
        count = len(res.records)
        # steady rate: from the c-th to the last finished episode, c = episodes in flight at once (envs x
        # workers; 1 for one env): excludes start-up (envs, workers, checkpoint loading) and the ramp, where
        # c episodes progress before the first finishes and would count as free work
        c = min(len(stamps) - 2, kw.get("num_envs", 1) * max(1, kw.get("workers", 1)))
        c = max(c, 1)
        span = stamps[-1] - stamps[c - 1] if len(stamps) > c else float("nan")
        steady = 3600 * (len(stamps) - c) / span
        prev = out.get(name)
        out[name] = {"episodes": count, "wall_seconds": min(wall, prev["wall_seconds"]) if prev else wall,
                     "steady_per_hour": max(steady, prev["steady_per_hour"]) if prev else steady,
                     "walls": [*(prev["walls"] if prev else []), round(wall, 2)], **kw}
        out[name]["episodes_per_hour"] = 3600 * count / out[name]["wall_seconds"]
        got = {(x["method"], x["key"]): (x["success"], x["steps"], x["updates"], x["accept_rate"])
               for x in res.records}
        if name in results and got != results[name]:
            raise RuntimeError(f"{name}: round {r + 1} gave other per-episode results than round 1")
        results[name] = got
        print(f"  round {r + 1}, {name}: {count} episodes in {wall:.1f} s", file=sys.stderr)
    first = configs[0][0]
    for name in out:
        out[name]["ratio"] = out[name]["episodes_per_hour"] / out[first]["episodes_per_hour"]
        out[name]["steady_ratio"] = out[name]["steady_per_hour"] / out[first]["steady_per_hour"]
        out[name]["identical"] = sum(results[first][k] == results[name].get(k) for k in results[first])
        out[name]["successes"] = sum(v[0] for v in results[name].values())
    return {"runs": out, "compared": len(results[first])}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="tabletop-perturbed")
    p.add_argument("--suite", default="tabletop")
    p.add_argument("--split", default="eval")
    p.add_argument("--dimension", default="robot")
    p.add_argument("--episodes", type=int, default=16, help="episodes of the batching comparison")
    p.add_argument("--methods", nargs="+", default=["base", "t3vf"], help="methods of the batching comparison")
    p.add_argument("--batch-envs", type=int, default=8)
    p.add_argument("--rounds", type=int, default=1, help="rounds of every configuration (best round kept)")
    p.add_argument("--overlap", type=int, default=2, help="env groups of the overlapped configuration")
    p.add_argument("--ray-workers", type=int, nargs="*", default=[1, 2], help="Ray configurations (workers)")
    p.add_argument("--ray-cpus", type=int, default=0, help="CPUs of the local Ray cluster (0: all)")
    p.add_argument("--overhead-episodes", type=int, default=16)
    p.add_argument("--overhead-envs", type=int, default=8)
    p.add_argument("--skip", nargs="*", default=[], choices=["overhead", "batching"])
    p.add_argument("--only", nargs="*", default=[],
                   help="scaling configurations to run besides 1 env: those whose name contains one of these")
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
            lines += [f"## Scaling ({', '.join(args.methods)}; {b['compared']} episodes per configuration, "
                      f"same episodes, one run, best of {args.rounds} round(s))\n",
                      "| configuration | episodes | wall s (rounds) | episodes / hour | vs 1 env | steady episodes / hour |"
                      " steady vs 1 env | identical results | successes |",
                      "|---|---|---|---|---|---|---|---|---|"]
            for name, r in b["runs"].items():
                rounds_s = ", ".join(f"{w:.1f}" for w in r["walls"])
                lines.append(f"| {name} | {r['episodes']} | {r['wall_seconds']:.1f} ({rounds_s}) | "
                             f"{r['episodes_per_hour']:.0f} | "
                             f"{r['ratio']:.2f}x | {r['steady_per_hour']:.0f} | {r['steady_ratio']:.2f}x | "
                             f"{r['identical']}/{b['compared']} | {r['successes']} |")
            runs = b["runs"]
            ray_rows = [r for r in runs.values() if r.get("backend") == "ray"]
            best = max(runs, key=lambda k: runs[k]["episodes_per_hour"])
            lines += ["", f"Best configuration: {best}, {runs[best]['ratio']:.2f}x one env "
                      f"(steady {runs[best]['steady_ratio']:.2f}x; goal >= 3x)."]
            if len(ray_rows) >= 2:
                a, z = ray_rows[0], ray_rows[1]
                lines.append(f"Ray W={z['workers']} / W={a['workers']}: "
                             f"{z['episodes_per_hour'] / a['episodes_per_hour']:.2f}x wall, "
                             f"{z['steady_per_hour'] / a['steady_per_hour']:.2f}x steady (goal >= 1.7x).")
            lines.append("Wall: the whole run_evaluation call (Ray rows include worker start-up and checkpoint "
                         "loading; the local Ray cluster is started before the clock). Steady: from the c-th to "
                         "the last finished episode, c = envs x workers in flight (start-up and ramp excluded). "
                         "Identical = same (success, steps, updates, accept rate) as the 1-env run.\n")
    text = "\n".join(lines)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
