"""A small success evaluation of a trained backbone (base policy, no test-time training).

Used at the end of ``t3vf-rl train`` and for the model cards. The policy is
:func:`t3vf_rl.ttt.recipe.make_policy`: one backbone pass draws K action
chunks, the executed action is the first step of their mean (receding
horizon, re-planned every step). ``mode="random"`` samples the K chunks
(the rule every T3VF method executes); ``mode="deterministic"`` collapses
them to the flow's deterministic decode.

Examples:
    >>> from t3vf_rl.envs import get_episode_set
    >>> from t3vf_rl.modules.checkpoint import load_checkpoint
    >>> res = evaluate_episodes(load_checkpoint("tabletop-clean"), get_episode_set("clean")[:1], num_envs=1)
    >>> res["episodes"], 0.0 <= res["success_rate"] <= 1.0
    (1, True)
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Sequence
from functools import partial
from typing import Any

import torch
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.envs import Compose, SerialEnv, TransformedEnv

from t3vf_rl.modules.contract import VFBackbone

__all__ = ["evaluate_episodes", "evaluate_clean", "summarize", "level_slice"]

logger = logging.getLogger(__name__)


def summarize(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Success rate overall and per task / dimension / level from per-episode results."""

    def rate(rows: list[dict[str, Any]]) -> float:
        return sum(r["success"] for r in rows) / max(1, len(rows))

    groups: dict[str, dict[str, list]] = {"task": defaultdict(list), "dimension": defaultdict(list), "level": defaultdict(list)}
    for r in results:
        for g in groups:
            groups[g][str(r[g])].append(r)
    return {
        "episodes": len(results),
        "success_rate": rate(list(results)),
        **{f"by_{g}": {k: rate(v) for k, v in sorted(rows.items())} for g, rows in groups.items()},
    }


@torch.no_grad()
def evaluate_episodes(
    backbone: VFBackbone,
    episodes: Sequence[Any],
    *,
    num_envs: int = 8,
    mode: str = "random",
    seed: int = 0,
    image_size: int = 64,
    progress: bool = False,
) -> dict[str, Any]:
    """Run ``backbone``'s base policy on the given :class:`~t3vf_rl.envs.EpisodeSpec` list.

    Args:
        backbone: the trained model (its slot count is set to 1).
        episodes: the episodes to run (each exactly once).
        num_envs: envs stepped together.
        mode: ``"random"`` (mean of K sampled chunks) or ``"deterministic"``.
        seed: seed of the action-sampling noise.
        image_size: env image side.
        progress: show a progress bar.

    Returns:
        :func:`summarize` of the per-episode results, plus ``per_episode``.
    """
    from t3vf_rl.envs import TabletopEnv
    from t3vf_rl.transforms import AdaptationSlot, TokenizeInstruction
    from t3vf_rl.ttt.recipe import make_policy

    if mode not in ("random", "deterministic"):
        raise ValueError(f"mode={mode!r}; expected 'random' or 'deterministic'")
    episodes = list(episodes)
    n = max(1, min(num_envs, len(episodes)))
    per_env = [episodes[e::n] for e in range(n)]
    if backbone.num_slots != 1:
        backbone.set_num_slots(1)
    backbone.eval()
    max_len = getattr(backbone.config, "max_instruction_length", 64)
    from t3vf_rl.modules.tokenizer import ByteTokenizer

    env = TransformedEnv(
        SerialEnv(n, [partial(TabletopEnv, image_size=image_size, episodes=per_env[e]) for e in range(n)]),
        Compose(TokenizeInstruction(n, tokenizer=ByteTokenizer(max_len)), AdaptationSlot(n, shared=True)),
    )
    policy = make_policy(backbone)
    old_gen = getattr(backbone, "generator", None)
    backbone.generator = torch.Generator().manual_seed(seed)
    from tqdm.auto import tqdm

    bar = tqdm(total=len(episodes), desc=f"eval[{mode}]", disable=not progress, dynamic_ncols=True)
    results: list[dict[str, Any]] = []
    counts = [0] * n
    steps = [0] * n
    it = InteractionType.RANDOM if mode == "random" else InteractionType.DETERMINISTIC
    try:
        with set_interaction_type(it):
            td = env.reset()
            while any(counts[e] < len(per_env[e]) for e in range(n)):
                td = policy(td)
                td, root = env.step_and_maybe_reset(td)
                nxt = td["next"]
                done = nxt["done"].reshape(n).tolist()
                success = nxt["success"].reshape(n).tolist()
                for e in range(n):
                    if counts[e] >= len(per_env[e]):
                        continue
                    steps[e] += 1
                    if done[e]:
                        spec = per_env[e][counts[e]]
                        results.append(
                            {
                                "task": spec.task, "dimension": spec.dimension, "level": spec.level,
                                "seed": spec.seed, "success": bool(success[e]), "length": steps[e],
                            }
                        )
                        counts[e] += 1
                        steps[e] = 0
                        bar.update(1)
                        bar.set_postfix(success=f"{sum(r['success'] for r in results) / len(results):.2f}")
                td = root
    finally:
        bar.close()
        env.close()
        backbone.generator = old_gen
    out = summarize(results)
    out["mode"] = mode
    out["per_episode"] = results
    return out


def evaluate_clean(
    backbone: VFBackbone,
    *,
    episodes_per_task: int = 5,
    num_envs: int = 8,
    mode: str = "random",
    seed: int = 0,
    set_name: str = "validation",
    progress: bool = False,
) -> dict[str, Any]:
    """In-distribution check: the first ``episodes_per_task`` clean episodes per task of ``set_name``.

    ``validation`` (clean seeds 50000+) is disjoint from both the training seeds
    and the benchmark's ``clean`` set, so training-time checks never touch the
    benchmark.
    """
    from t3vf_rl.envs import get_episode_set

    chosen: dict[str, list] = defaultdict(list)
    for spec in get_episode_set(set_name):
        if len(chosen[spec.task]) < episodes_per_task:
            chosen[spec.task].append(spec)
    specs = [s for task in chosen for s in chosen[task]]
    out = evaluate_episodes(backbone, specs, num_envs=num_envs, mode=mode, seed=seed, progress=progress)
    out["set"] = set_name
    return out


def level_slice(set_name: str = "eval", level: int = 3) -> list:
    """The episodes of ``set_name`` at perturbation ``level`` (all dimensions)."""
    from t3vf_rl.envs import get_episode_set

    return [s for s in get_episode_set(set_name) if s.level == level]


def main(argv: list[str] | None = None) -> int:
    """``python -m t3vf_rl.train.evaluate CHECKPOINT [--level 3] [--out FILE]``: the model-card numbers.

    Runs the base policy on the benchmark's ``clean`` set (160 episodes) and on
    the ``eval`` set at one level (7 dims x 8 tasks x 4 seeds = 224), and
    reports the held-out foresight MSE against the copy baseline when
    ``--dataset`` is given.
    """
    import argparse
    import json
    import sys
    import time

    from t3vf_rl.envs import get_episode_set
    from t3vf_rl.modules.checkpoint import load_checkpoint

    p = argparse.ArgumentParser(prog="python -m t3vf_rl.train.evaluate", description=main.__doc__)
    p.add_argument("checkpoint", help="checkpoint directory or packaged name")
    p.add_argument("--level", type=int, default=3, help="perturbation level of the OOD slice")
    p.add_argument("--mode", default="random", choices=["random", "deterministic"])
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dataset", default="", help="dataset for the held-out foresight report")
    p.add_argument("--train-config", default="", help="train_config.json (held-out split seed/fraction)")
    p.add_argument("--skip-ood", action="store_true")
    p.add_argument("--out", default="", help="write the JSON report here")
    args = p.parse_args(argv)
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
        from t3vf_rl.train.bc import foresight_loss_report
        from t3vf_rl.train.dataset import DemoDataset, split_episodes

        held_out, split_seed = 0.05, 0
        if args.train_config:
            tc = json.loads(open(args.train_config).read())
            held_out, split_seed = tc["held_out"], tc["seed"]
        full = DemoDataset(args.dataset)
        _, held = split_episodes(full, held_out, seed=split_seed)
        report["held_out_foresight"] = foresight_loss_report(
            model, DemoDataset(args.dataset, episodes=held), gap=model.config.foresight_gap
        )
        print(f"held-out foresight: {report['held_out_foresight']}", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
