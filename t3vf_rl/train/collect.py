"""Scripted demonstrations -> an on-disk, memory-mapped demonstration dataset.

:func:`rollout_episodes` steps a batched env (a ``SerialEnv`` or a single env)
with a policy and yields every finished episode as one TensorDict of ``T + 1``
rows: rows ``0..T-1`` hold ``o_t`` and the action taken, row ``T`` the final
observation (``has_action`` False). Keeping the last frame lets the dataset
pair any step with ``o_{t+n}`` up to the episode's very end.

:func:`write_dataset` (:mod:`t3vf_rl.train._writer`, re-exported here) streams
those episodes into a TensorDict memmap under a
temporary directory and renames it into place only when every file is written,
so a killed run never leaves a half-written dataset at ``output`` (atomic
finalisation). Only successful episodes are kept: a failed expert episode
would teach the policy to fail.

On-disk layout (``<output>/``)::

    meta.json        format version, counts, config, field list
    episodes.jsonl   one line per kept episode: start row, length, task, dimension, level, seed, instruction
    steps/           TensorDict memmap, one row per frame (see :data:`STEP_FIELDS`)

Examples:
    >>> import sys, tempfile; sys.path.insert(0, "tests")
    >>> from mocks import CountingVLAEnv
    >>> from torchrl.envs import SerialEnv
    >>> env = SerialEnv(2, lambda: CountingVLAEnv(lengths=(3,)))
    >>> eps = list(rollout_episodes(env, None, num_episodes=[2, 2]))
    >>> [ep.batch_size[0] for _, ep in eps]  # 3 actions + the final frame
    [4, 4, 4, 4]
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from t3vf_rl import keys as K
from t3vf_rl.modules.tokenizer import ByteTokenizer
from t3vf_rl.train._writer import FORMAT_VERSION, STEP_FIELDS, EpisodeInfo, write_dataset
from t3vf_rl.train.config import CollectConfig  # re-exported: the torch-free config lives there
from t3vf_rl.validation import ConfigError

__all__ = [
    "FORMAT_VERSION",
    "STEP_FIELDS",
    "EpisodeInfo",
    "rollout_episodes",
    "write_dataset",
    "CollectConfig",
    "NoisyExpert",
    "episode_specs",
    "split_over_envs",
    "episode_info",
    "collect",
]

logger = logging.getLogger(__name__)

def _text_of(td: TensorDictBase, i: int, key=K.INSTRUCTION_KEY) -> str:
    if key not in td.keys(include_nested=True):
        return ""
    value = td[key]
    if isinstance(value, str):
        return value
    value = value.tolist() if hasattr(value, "tolist") else list(value)
    return str(value[i]) if isinstance(value, (list, tuple)) else str(value)


def rollout_episodes(
    env: EnvBase,
    policy: TensorDictModuleBase | Callable[[TensorDictBase], TensorDictBase] | None,
    num_episodes: Sequence[int],
    *,
    max_steps: int = 10_000,
    tokenizer: ByteTokenizer | None = None,
    on_step: Callable[[], None] | None = None,
    label_key=K.ACTION_KEY,
) -> Iterator[tuple[tuple[int, int, str], TensorDict]]:
    """Step ``env`` until sub-env ``i`` has finished ``num_episodes[i]`` episodes.

    Args:
        env: a batched env ``[N]`` (or an unbatched one, N = 1) that resets its
            finished sub-envs itself (``step_and_maybe_reset``).
        policy: writes ``"action"``; ``None`` draws random actions from the spec.
        num_episodes: episodes to take from each sub-env (later ones are ignored).
        max_steps: safety bound on batched steps.
        tokenizer: instruction tokenizer (default ``ByteTokenizer()``, L = 64).
        on_step: called once per batched step (progress bars).
        label_key: the action recorded as the demonstration label (e.g. the
            clean expert action when a noisy one is executed).

    Yields:
        ``((env_index, episode_index_in_env, instruction), episode)`` with
        ``episode`` a TensorDict ``[T + 1]`` holding image, state, tokens,
        action, ``step``, ``has_action`` and ``success``.
    """
    tokenizer = tokenizer or ByteTokenizer()
    n = max(1, env.batch_size.numel())
    if len(num_episodes) != n:
        raise ValueError(f"num_episodes has {len(num_episodes)} entries for a batch of {n} envs")
    done_count = [0] * n
    rows: list[list[TensorDict]] = [[] for _ in range(n)]
    td = env.reset()
    ft = _flat(td, n)
    texts = [_text_of(ft, i) for i in range(n)]
    for _ in range(max_steps):
        if all(done_count[i] >= num_episodes[i] for i in range(n)):
            return
        if policy is None:
            td.update(env.full_action_spec.rand())
        else:
            td = policy(td)
        td, next_root = env.step_and_maybe_reset(td)
        if on_step is not None:
            on_step()
        ft, nxt = _flat(td, n), _flat(td.get("next"), n)
        done = nxt["done"].reshape(n)
        success = nxt.get(K.SUCCESS_KEY, torch.zeros(n, 1, dtype=torch.bool)).reshape(n)
        action = ft[label_key].reshape(n, -1)
        for i in range(n):
            if done_count[i] >= num_episodes[i]:
                continue
            rows[i].append(_row(ft, i, action[i].float().clone(), success[i]))
            if not bool(done[i]):
                continue
            last = _row(nxt, i, torch.zeros_like(action[i], dtype=torch.float32), success[i])
            yield (i, done_count[i], texts[i]), _episode(rows[i] + [last], tokenizer([texts[i]])[0])
            done_count[i] += 1
            rows[i] = []
        td = next_root
        ft = _flat(td, n)
        for i in range(n):
            if bool(done[i]):  # the sub-env was reset: read its new instruction
                texts[i] = _text_of(ft, i)
    raise RuntimeError(f"rollout_episodes: max_steps={max_steps} reached with episodes {done_count} of {list(num_episodes)}")


def _flat(td: TensorDictBase, n: int) -> TensorDictBase:
    """``td`` as a flat batch of ``n`` envs (an unbatched env's output gets a batch of one)."""
    return td.reshape(n) if td.batch_dims else td.unsqueeze(0)


def _row(src: TensorDictBase, i: int, action: torch.Tensor, success: torch.Tensor) -> TensorDict:
    """One frame of env ``i``: its image and state, the recorded action and the success flag."""
    return TensorDict(
        {
            K.IMAGE_KEY: src[K.IMAGE_KEY][i].clone(),
            K.STATE_KEY: src[K.STATE_KEY][i].float().clone(),
            "action": action,
            "success": success.clone(),
        },
        batch_size=[],
    )


def _episode(rows: list[TensorDict], tokens: torch.Tensor) -> TensorDict:
    """The frames of one episode stacked ``[T + 1]``, with ``step``, ``has_action`` and the instruction tokens."""
    episode = torch.stack(rows)
    t = episode.batch_size[0]
    episode["step"] = torch.arange(t)
    has_action = torch.ones(t, dtype=torch.bool)
    has_action[-1] = False
    episode["has_action"] = has_action
    episode[K.INSTRUCTION_TOKENS_KEY] = tokens.expand(t, -1).clone()
    return episode


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(asdict(obj) if hasattr(obj, "__dataclass_fields__") else obj, default=str))


# ---------------------------------------------------------------------- the tabletop recipe
#: ``label`` written by :class:`NoisyExpert` next to the executed action.
EXPERT_ACTION_KEY = (K.T3VF_KEY, "expert_action")


class NoisyExpert(TensorDictModuleBase):
    """Executes the scripted expert's action plus Gaussian xyz noise; records the clean action as the label.

    Executing perturbed actions while labelling with the expert's clean action
    (DART, Laskey et al. 2017) shows the learner how to recover from its own
    drift; the experts are stateless so the label is valid in any state.

    Args:
        env: the (batched) tabletop env the expert reads.
        noise_std: per-env noise std ``[N]`` (0 for noise-free envs), in action units.
        seed: seed of the noise.

    Examples:
        >>> from t3vf_rl.envs import TabletopEnv
        >>> env = TabletopEnv("lift_red", seed=0)
        >>> td = NoisyExpert(env, torch.tensor([0.2]))(env.reset())
        >>> td["action"].shape, td["t3vf", "expert_action"].shape
        (torch.Size([4]), torch.Size([4]))
    """

    def __init__(self, env: EnvBase, noise_std: torch.Tensor, seed: int = 0):
        super().__init__()
        self.env = [env]  # not a submodule
        self.noise_std = torch.as_tensor(noise_std, dtype=torch.float32).reshape(-1)
        self.generator = torch.Generator().manual_seed(seed)
        self.in_keys = []
        self.out_keys = [K.ACTION_KEY, EXPERT_ACTION_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from t3vf_rl.envs import expert_actions

        clean = expert_actions(self.env[0])
        noise = torch.randn(clean.shape, generator=self.generator) * self.noise_std[:, None]
        noise[:, 3] = 0  # gripper commands stay clean: noise there only drops blocks
        executed = (clean + noise).clamp(-1, 1)
        shape = (*tensordict.batch_size, clean.shape[-1])
        tensordict.set(K.ACTION_KEY, executed.reshape(shape))
        tensordict.set(EXPERT_ACTION_KEY, clean.reshape(shape))
        return tensordict


def episode_specs(cfg: CollectConfig) -> list:
    """The :class:`~t3vf_rl.envs.EpisodeSpec` list ``cfg`` collects (task-major, deterministic).

    Seeds come from the training ranges of :mod:`t3vf_rl.envs.benchmark_sets`
    (disjoint from every evaluation and validation seed).
    """
    from t3vf_rl.envs import DIMENSIONS, LEVELS, TASKS, EpisodeSpec, get_task
    from t3vf_rl.envs.perturbations import validate_dimension

    tasks = list(TASKS) if cfg.tasks in (["all"], "all") else [get_task(t).name for t in cfg.tasks]
    if cfg.pool not in ("none", "train"):
        raise ValueError(f"pool={cfg.pool!r}; expected 'none' or 'train'")
    chosen = cfg.dimensions not in (["all"], "all")
    dims = tuple(cfg.dimensions) if chosen else DIMENSIONS
    for d in dims:
        validate_dimension(d)
    n_dims, n_levels = len(dims), len(LEVELS)
    period = n_dims * n_levels // math.gcd(n_dims, n_levels)
    specs = []
    for t, task in enumerate(tasks):
        n_clean = cfg.episodes_per_task if cfg.pool == "none" else int(round(cfg.clean_fraction * cfg.episodes_per_task))
        for j in range(cfg.episodes_per_task):
            if j < n_clean:
                specs.append(EpisodeSpec(task, "clean", 0, 100_000 + cfg.seed + j))
                continue
            k = j - n_clean
            if chosen:
                # dimension and level both change every episode, and each task goes on where the previous
                # one stopped, so even a few episodes per task cover every (dimension, level) pair
                k += t * (cfg.episodes_per_task - n_clean)
                dim, level = dims[k % n_dims], LEVELS[(k + k // period) % n_levels]
            else:  # the order every shipped dataset was collected in (kept: byte-identical datasets)
                dim, level = dims[k % n_dims], LEVELS[(k // n_dims) % n_levels]
            specs.append(EpisodeSpec(task, dim, level, 200_000 + cfg.seed + j, "train"))
    return specs


def split_over_envs(specs: Sequence, num_envs: int, episodes_per_task: int) -> list[list]:
    """The episode list of each of ``min(num_envs, len(specs))`` envs, tasks interleaved over the envs.

    Interleaving makes every env finish at about the same time (``specs`` is task-major).

    Examples:
        >>> split_over_envs(["a0", "a1", "a2", "b0", "b1", "b2"], num_envs=3, episodes_per_task=3)
        [['a0', 'b1'], ['b0', 'a2'], ['a1', 'b2']]
    """
    n = max(1, min(num_envs, len(specs)))
    order = sorted(range(len(specs)), key=lambda i: (i % episodes_per_task, i))
    return [[specs[i] for i in order[e::n]] for e in range(n)]


def episode_info(spec: Any, extra: dict[str, Any]) -> EpisodeInfo:
    """The :class:`EpisodeInfo` of an :class:`~t3vf_rl.envs.EpisodeSpec` (a clean spec's dimension is ``none``)."""
    return EpisodeInfo(spec.task, "none" if spec.dimension == "clean" else spec.dimension, spec.level, spec.seed,
                       extra=extra)


def dimension_vocabulary(specs: Sequence) -> list[str]:
    """``meta["dimensions"]`` of a dataset of ``specs``: ``none``, the seven visual dimensions (their
    indices as in every expert dataset so far), then any other dimension of ``specs`` (sorted)."""
    from t3vf_rl.envs import DIMENSIONS

    return ["none", *DIMENSIONS, *sorted({s.dimension for s in specs} - {"clean", *DIMENSIONS})]


def collect(cfg: CollectConfig) -> dict[str, Any]:
    """Collect ``cfg``'s expert episodes into ``cfg.output``; return its meta.

    On-policy episodes (``cfg.policy`` set) are :func:`t3vf_rl.train.onpolicy.collect_onpolicy`'s
    (``t3vf-rl collect --policy`` picks it): that module builds on this one, not the reverse.
    """
    if cfg.policy:
        raise ConfigError(f"--policy: got {cfg.policy!r}; on-policy collection is "
                          "t3vf_rl.train.onpolicy.collect_onpolicy (collect() runs the experts)")
    from functools import partial

    from torchrl.envs import SerialEnv

    from t3vf_rl.envs import TASKS, TabletopEnv

    torch.set_num_threads(1)
    specs = episode_specs(cfg)
    per_env = split_over_envs(specs, cfg.num_envs, cfg.episodes_per_task)
    n = len(per_env)
    env = SerialEnv(
        n,
        [partial(TabletopEnv, image_size=cfg.image_size, pool="train", episodes=per_env[e]) for e in range(n)],
    )
    g = torch.Generator().manual_seed(cfg.seed)
    # episode-level noise switch: env e's k-th episode is noisy iff flags[e][k]
    flags = [(torch.rand(len(p), generator=g) < cfg.noise_fraction).tolist() for p in per_env]
    policy = NoisyExpert(env, torch.zeros(n), seed=cfg.seed)
    counts = [0] * n

    def set_noise() -> None:
        policy.noise_std = torch.tensor(
            [cfg.noise_std if counts[e] < len(flags[e]) and flags[e][counts[e]] else 0.0 for e in range(n)]
        )

    from tqdm.auto import tqdm

    horizon = max(TASKS[s.task].horizon for s in specs)
    bar = tqdm(total=len(specs), desc="collect", disable=not cfg.progress, dynamic_ncols=True)
    kept = 0

    def episodes() -> Iterator[tuple[EpisodeInfo, str, TensorDict]]:
        nonlocal kept
        set_noise()
        for (e, k, text), ep in rollout_episodes(
            env, policy, [len(p) for p in per_env], max_steps=horizon * (max(map(len, per_env)) + 2),
            label_key=EXPERT_ACTION_KEY,
        ):
            spec = per_env[e][k]
            counts[e] += 1
            set_noise()
            ok = bool(ep["success"].any())
            kept += ok
            bar.update(1)
            bar.set_postfix(kept=kept)
            yield episode_info(spec, {"noisy": bool(flags[e][k]), "pool": spec.pool or "train"}), text, ep

    capacity = sum(TASKS[s.task].horizon + 1 for s in specs)
    try:
        meta = write_dataset(
            cfg.output, episodes(), capacity=capacity, tasks=list(TASKS), dimensions=dimension_vocabulary(specs),
            config=_jsonable(cfg), overwrite=cfg.overwrite,
        )
    finally:
        bar.close()
        if not env.is_closed:  # a failed write may have closed it; closing twice would hide the real error
            env.close()
    return meta
