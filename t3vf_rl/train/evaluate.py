"""A small success evaluation of a trained backbone (base policy, no test-time training).

Used at the end of ``t3vf-rl train`` and for the model cards. The policy is
:func:`t3vf_rl.ttt.recipe.make_policy`: one backbone pass draws K action
chunks, the executed action is the first step of their mean (receding
horizon, re-planned every step). ``mode="random"`` samples the K chunks
(the rule every T3VF method executes); ``mode="deterministic"`` collapses
them to the flow's deterministic decode. The rollout is the evaluator's loop
(:func:`t3vf_rl.ttt.loop.run_ttt` over a TorchRL ``Collector``) without a trainer; the
action noise is one generator stream seeded by ``seed`` (the evaluator keys it per episode
and step instead), so these numbers are the model cards' own.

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
from torchrl.collectors import Collector
from torchrl.envs import Compose, EnvBase, SerialEnv, TransformedEnv

from t3vf_rl.modules.contract import VFBackbone

__all__ = ["evaluate_episodes", "evaluate_clean", "summarize", "level_slice", "policy_envs", "tabletop_envs"]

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
    from tqdm.auto import tqdm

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
    env = policy_envs(per_env, image_size=image_size, max_instruction_length=max_len)
    it = InteractionType.RANDOM if mode == "random" else InteractionType.DETERMINISTIC
    old_gen = getattr(backbone, "generator", None)
    bar = tqdm(total=len(episodes), desc=f"eval[{mode}]", disable=not progress, dynamic_ncols=True)
    collector = None
    try:
        # the collector runs the policy once while it is built (to learn its output keys): that draw comes
        # from a throwaway stream (not the caller's), and the episodes' stream is seeded after it
        backbone.generator = torch.Generator()
        collector = Collector(env, make_policy(backbone), frames_per_batch=n, total_frames=-1,
                              auto_register_policy_transforms=False, exploration_type=it)
        backbone.generator = torch.Generator().manual_seed(seed)  # one stream for every env's K samples
        with set_interaction_type(it):
            results = _rollout(collector, per_env, bar)
    finally:
        bar.close()
        if collector is not None:
            collector.shutdown(close_env=False)
        env.close()
        backbone.generator = old_gen
    out = summarize(results)
    out["mode"] = mode
    out["per_episode"] = results
    return out


def _rollout(collector: Any, per_env: Sequence[Sequence[Any]], bar: Any) -> list[dict[str, Any]]:
    """Collect until env ``e`` has run ``per_env[e]``; one result row per episode, in finishing order.

    The evaluator's loop (:func:`t3vf_rl.ttt.loop.run_ttt` over a TorchRL ``Collector``, as
    :class:`~t3vf_rl.eval.method_run.MethodRun` drives it) without a trainer. An env past its
    list keeps stepping; its replays are not counted.
    """
    from t3vf_rl.ttt.loop import run_ttt

    n = len(per_env)
    results: list[dict[str, Any]] = []
    counts = [0] * n
    total = sum(len(lst) for lst in per_env)
    for record in run_ttt(collector, None, num_envs=n):
        e = record.env
        if counts[e] >= len(per_env[e]):
            continue
        spec = per_env[e][counts[e]]
        results.append({"task": spec.task, "dimension": spec.dimension, "level": spec.level,
                        "seed": spec.seed, "success": record.success, "length": record.steps})
        counts[e] += 1
        bar.update(1)
        bar.set_postfix(success=f"{sum(r['success'] for r in results) / len(results):.2f}")
        if len(results) == total:
            break
    return results


def policy_envs(per_env: Sequence[Sequence[Any]], *, image_size: int, max_instruction_length: int,
                pool: str = "eval") -> EnvBase:
    """A ``SerialEnv`` of tabletop envs (env ``e`` runs the specs ``per_env[e]``) with a base policy's transforms.

    The instruction is tokenized for the backbone (``max_instruction_length``) and
    every env shares adaptation slot 0 (the policy runs without test-time training).
    Also the env of :func:`t3vf_rl.train.onpolicy.collect_onpolicy` (``pool="train"``).

    Examples:
        >>> from t3vf_rl.envs import EpisodeSpec
        >>> env = policy_envs([[EpisodeSpec("lift_red", "clean", 0, 7)]], image_size=32, max_instruction_length=64)
        >>> env.reset()["t3vf", "instruction_tokens"].shape
        torch.Size([1, 64])
        >>> env.close()
    """
    from t3vf_rl.modules.tokenizer import ByteTokenizer
    from t3vf_rl.transforms import AdaptationSlot, TokenizeInstruction

    n = len(per_env)
    return TransformedEnv(
        tabletop_envs(per_env, image_size=image_size, pool=pool),
        Compose(TokenizeInstruction(n, tokenizer=ByteTokenizer(max_instruction_length)),
                AdaptationSlot(n, shared=True)),
    )


def tabletop_envs(per_env: Sequence[Sequence[Any]], *, image_size: int, pool: str = "eval") -> SerialEnv:
    """A ``SerialEnv`` of tabletop envs, env ``e`` running the specs ``per_env[e]`` (no transforms).

    Examples:
        >>> from t3vf_rl.envs import EpisodeSpec
        >>> env = tabletop_envs([[EpisodeSpec("lift_red", "clean", 0, 7)]] * 2, image_size=32)
        >>> env.batch_size, env.reset()["done"].shape
        (torch.Size([2]), torch.Size([2, 1]))
        >>> env.close()
    """
    from t3vf_rl.envs import TabletopEnv

    return SerialEnv(len(per_env), [partial(TabletopEnv, image_size=image_size, pool=pool, episodes=per_env[e])
                                    for e in range(len(per_env))])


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
