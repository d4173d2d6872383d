"""``t3vf-rl evaluate-checkpoint``: the model-card numbers of a checkpoint (base policy, no test-time training).

Runs the base policy on the benchmark's ``clean`` set (160 episodes) and on
the ``eval`` set at one level (7 dims x 8 tasks x 4 seeds = 224), and
reports the held-out foresight MSE against the copy baseline when
``--dataset`` is given; prints the JSON report (``--out`` also writes it).
The rollouts are :func:`t3vf_rl.train.evaluate.evaluate_episodes`. Formerly
``python -m t3vf_rl.train.evaluate``.
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any

from t3vf_rl.cli._args import Parser, configure_logging, run_command, scalar_type
from t3vf_rl.validation import (
    check_choice,
    check_input_file,
    check_int,
    check_output_file,
)

PROG = "t3vf-rl evaluate-checkpoint"
MODES = ("random", "deterministic")


def parser() -> Parser:
    """The command's argument parser."""
    p = Parser(prog=PROG, description=__doc__.splitlines()[0].split(": ", 1)[1])
    p.add_argument("checkpoint", help="checkpoint directory or packaged name")
    p.add_argument("--level", type=scalar_type(int), default=3, help="perturbation level of the OOD slice (1-5)")
    p.add_argument("--mode", default="random", help=f"action rule: {' or '.join(MODES)}")
    p.add_argument("--num-envs", type=scalar_type(int), default=16, help="envs stepped together")
    p.add_argument("--seed", type=scalar_type(int), default=0, help="seed of the action noise")
    p.add_argument("--dataset", default="", help="dataset for the held-out foresight report")
    p.add_argument("--train-config", default="", help="train_config.json (held-out split seed/fraction)")
    p.add_argument("--skip-ood", action="store_true", help="only the clean set")
    p.add_argument("--out", default="", help="write the JSON report here")
    p.add_argument("--verbose", action="store_true", help="show library and third-party log lines")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``t3vf-rl evaluate-checkpoint``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return run_command(PROG, lambda: _main(argv))


def _main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    check_int("--level", args.level, min=1, max=5)
    check_choice("--mode", args.mode, MODES)
    check_int("--num-envs", args.num_envs, min=1)
    check_int("--seed", args.seed, min=0)
    if args.dataset:
        check_input_file("--dataset", f"{args.dataset}/meta.json", what="a dataset written by t3vf-rl collect")
    if args.train_config:
        check_input_file("--train-config", args.train_config, what="a train_config.json")
    if args.out:
        check_output_file("--out", args.out)
    configure_logging(args.verbose)
    import torch

    from t3vf_rl.envs import get_episode_set
    from t3vf_rl.modules.checkpoint import load_checkpoint
    from t3vf_rl.train.evaluate import evaluate_episodes, level_slice

    torch.set_num_threads(1)
    model = load_checkpoint(args.checkpoint)
    report: dict[str, Any] = {"checkpoint": args.checkpoint, "mode": args.mode}
    t0 = time.time()
    clean = evaluate_episodes(model, get_episode_set("clean"), num_envs=args.num_envs, mode=args.mode, seed=args.seed,
                              progress=sys.stderr.isatty())
    report["clean"] = {k: v for k, v in clean.items() if k != "per_episode"}
    report["clean_wall_s"] = round(time.time() - t0, 1)
    print(f"clean: {clean['success_rate']:.3f} ({clean['episodes']} episodes)", flush=True)
    if not args.skip_ood:
        t0 = time.time()
        ood = evaluate_episodes(model, level_slice("eval", args.level), num_envs=args.num_envs, mode=args.mode,
                                seed=args.seed, progress=sys.stderr.isatty())
        report[f"level{args.level}"] = {k: v for k, v in ood.items() if k != "per_episode"}
        report[f"level{args.level}_wall_s"] = round(time.time() - t0, 1)
        dims = ood["by_dimension"]
        report["seven_dim_average"] = sum(dims.values()) / len(dims)
        print(f"level {args.level}: {json.dumps(dims)}; 7-dim average {report['seven_dim_average']:.3f}", flush=True)
    if args.dataset:
        report["held_out_foresight"] = _held_out_foresight(model, args.dataset, args.train_config)
        print(f"held-out foresight: {report['held_out_foresight']}", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)
    print(json.dumps(report, indent=2))
    return 0


def _held_out_foresight(model: Any, dataset: str, train_config: str) -> dict[str, Any]:
    """The held-out image-loss report on the run's own held-out episodes (the split of ``train_config``)."""
    from t3vf_rl.train.bc import foresight_loss_report
    from t3vf_rl.train.dataset import DemoDataset, split_episodes

    held_out, split_seed = 0.05, 0
    if train_config:
        tc = json.loads(open(train_config).read())
        held_out, split_seed = tc["held_out"], tc["seed"]
    full = DemoDataset(dataset)
    _, held = split_episodes(full, held_out, seed=split_seed)
    return foresight_loss_report(model, DemoDataset(dataset, episodes=held), gap=model.config.foresight_gap)


if __name__ == "__main__":
    raise SystemExit(main())
