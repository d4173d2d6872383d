"""LIBERO step + render time per env: one env vs SerialEnv / ParallelEnv of 2, at several image sizes.

Needs the ``libero`` extra (docs/libero.md). Every configuration runs in this one
process, side by side, with the same task, initial state and random actions;
the reset (scene build ~10 s, settle steps) is excluded from the timing.

    python benchmarks/bench_libero.py --sizes 128 224 --steps 20 --out runs/bench_libero.json

Reported: seconds per batched step, seconds per env-step (batched step / N), and
the per-env-step ratio to the single env of the same size (< 1: batching helps).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch


def _make(size: int):
    from t3vf_rl.eval.suites.libero import LiberoEnv

    return LiberoEnv("libero_spatial", task_id=0, image_size=size, seed=0)


def _time(env, steps: int, num_envs: int) -> float:
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    shape = env.action_spec.shape
    start = time.perf_counter()
    for _ in range(steps):
        td.set("action", torch.rand(shape, generator=gen) * 2 - 1)
        td = env.step(td)["next"]
    return (time.perf_counter() - start) / steps


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[128, 224])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--kinds", nargs="+", default=["single", "serial", "parallel"],
                        choices=["single", "serial", "parallel"])
    parser.add_argument("--out", type=str, default="")
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error(f"--steps: got {args.steps}; expected an integer >= 1")
    from functools import partial

    from torchrl.envs import ParallelEnv, SerialEnv

    torch.set_num_threads(1)
    rows = []
    for size in args.sizes:
        base = None
        for kind in args.kinds:
            n = 1 if kind == "single" else 2
            build = time.perf_counter()
            if kind == "single":
                env = _make(size)
            elif kind == "serial":
                env = SerialEnv(2, partial(_make, size))
            else:
                env = ParallelEnv(2, partial(_make, size), mp_start_method="spawn")
            per_step = _time(env, args.steps, n)
            setup = time.perf_counter() - build - per_step * args.steps
            env.close()
            torch.set_num_threads(1)  # closing a batched env resets torch's thread count
            per_env = per_step / n
            base = per_env if kind == "single" else base
            row = {"size": size, "kind": kind, "num_envs": n, "s_per_batched_step": per_step,
                   "s_per_env_step": per_env, "ratio_to_single": per_env / base if base else None,
                   "setup_s": setup}
            rows.append(row)
            ratio = f"{row['ratio_to_single']:.2f}x" if row["ratio_to_single"] else "-"
            print(f"{size:4d}px {kind:8s} N={n}  {1000 * per_step:7.1f} ms/step  {1000 * per_env:7.1f} ms/env-step"
                  f"  {ratio:>6s} of single  (build+reset {setup:.1f} s)", flush=True)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"steps": args.steps, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
