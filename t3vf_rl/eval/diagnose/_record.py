"""Closed-loop runs of the diagnosis: per-step trajectories, adapted-parameter versions, the expert oracle.

Both pieces are policy wrappers handed to :class:`~t3vf_rl.eval.runner.MethodRun`
(``wrap_policy``), so the diagnosis runs the evaluation's own episodes, env
assignment, per-episode seeded noise and collector loop:

* :class:`TrajectoryRecorder` keeps every step's raw model inputs, the executed
  action, the gate's decision and, for adapting methods, a copy of the adapted
  parameters each time they change (one *version* per applied update);
* :class:`ExpertOracle` adapts the same parameter group online with the
  scripted expert's action labels in place of L_img (the oracle ceiling).
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from t3vf_rl import keys as K
from t3vf_rl.eval.runner import EvalEpisode, MethodRun, Suite, assign_episodes, policy_seed
from t3vf_rl.ttt.trainer import TTTConfig, TTTTrainer

__all__ = ["Version", "Trajectory", "TrajectoryRecorder", "ExpertOracle", "expert_action_loss", "run_method",
           "chunk_shape", "draw_seed", "seeded_global_rng"]

logger = logging.getLogger(__name__)

STEP_COUNT_KEY = "step_count"


@dataclass
class Version:
    """The adapted parameters after ``k`` updates of an episode, first used to act at step ``first_step``."""

    k: int
    first_step: int
    params: dict[str, torch.Tensor]
    """One slot's rows of ``backbone.adapted_parameters(group)`` (no slot dimension)."""


@dataclass
class Trajectory:
    """One recorded episode: the inputs of every step 0..T-1 and what the policy did.

    The final observation o_T is not recorded (the policy never sees it), so the
    last pair (o_{T-n}, o_T) is missing from :meth:`pair_steps`.
    """

    episode: EvalEpisode | None
    inputs: TensorDictBase
    """``[T]`` raw backbone inputs (every ``in_key`` but the slot and the action noise)."""
    action: torch.Tensor
    """``[T, A]`` executed action."""
    accept: torch.Tensor
    """``[T]`` bool: the gate accepted step t (False for the last step: unknown)."""
    versions: list[Version] = field(default_factory=list)
    """Adapted-parameter versions, in order (closed-loop adapting runs only; version 0 = episode start)."""
    success: bool = False
    updates: int = 0

    @property
    def length(self) -> int:
        return int(self.inputs.shape[0])

    def pair_steps(self, gap: int) -> torch.Tensor:
        """Input steps s of the recorded pairs (o_s -> o_{s+gap})."""
        return torch.arange(max(self.length - gap, 0))


def chunk_shape(backbone: nn.Module) -> tuple[int, int]:
    """``(chunk, action_dim)`` of a backbone's action chunk (contract members ``chunk_size``, ``action_dim``)."""
    return int(backbone.chunk_size), int(backbone.action_dim)


def raw_input_keys(backbone: nn.Module) -> list[NestedKey]:
    """The env-provided inputs of a backbone (its ``in_keys`` without the slot and the noise)."""
    return [k for k in backbone.in_keys if k not in (K.SLOT_KEY, K.ACTION_NOISE_KEY)]


class TrajectoryRecorder(TensorDictModuleBase):
    """Policy wrapper that records every env's steps; :meth:`trajectories` splits them into episodes.

    Per call it keeps one batched copy of the raw inputs (``[N]``, no per-env
    loop); with ``group`` set it also compares each env's adapted parameters
    with those it acted with at its previous call and copies the rows that
    changed (an update happened in between, or an episode started).

    Args:
        policy: the policy to run.
        backbone: the backbone inside ``policy`` (its ``in_keys`` are recorded).
        num_envs: N.
        group: adapted parameter group to version (``None``: no versions).
    """

    def __init__(self, policy: TensorDictModuleBase, backbone: nn.Module, num_envs: int, *,
                 group: str | None = None):
        super().__init__()
        self.policy = policy
        self.backbone = [backbone]  # not a submodule: no second copy in the policy's state
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys)
        self.num_envs = num_envs
        self.group = group
        self.keys = raw_input_keys(backbone)
        self._calls: list[TensorDict] = []
        self._versions: list[tuple[int, int, int, dict[str, torch.Tensor]]] = []
        self._last: torch.Tensor | None = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        n = self.num_envs
        ids = tensordict.get(K.EPISODE_ID_KEY).reshape(n).long()
        steps = tensordict.get(STEP_COUNT_KEY).reshape(n).long()
        accept = tensordict.get(K.ACCEPT_KEY, None)  # the gate's decision of the previous step
        accept = torch.zeros(n, dtype=torch.bool) if accept is None else accept.reshape(n).bool()
        entry = TensorDict({
            "inputs": tensordict.select(*self.keys).clone().reshape(n),
            "action": tensordict.get(K.ACTION_KEY).reshape(n, -1).detach().clone(),
            "id": ids.clone(), "step": steps.clone(), "accept_prev": accept.clone(),
        }, [n])
        self._calls.append(entry.cpu())
        if self.group is not None:
            backbone = self.backbone[0]
            params = backbone.adapted_parameters(self.group)
            slots = tensordict.get(K.SLOT_KEY).reshape(n).long()
            flat = torch.cat([p.detach()[slots].reshape(n, -1) for p in params.values()], 1)
            changed = torch.ones(n, dtype=torch.bool) if self._last is None else (flat != self._last).any(1)
            changed = (changed | (steps == 0)) & (ids >= 0)
            for i in changed.nonzero().squeeze(-1).tolist():  # only at updates and episode starts
                rows = {name: p.detach()[slots[i]].clone().cpu() for name, p in params.items()}
                self._versions.append((i, int(ids[i]), int(steps[i]), rows))
            self._last = flat.clone()
        return tensordict

    def trajectories(self) -> dict[tuple[int, int], Trajectory]:
        """``(env, episode id) -> Trajectory`` of every recorded episode (a re-run step keeps its last call)."""
        if not self._calls:
            return {}
        calls = torch.stack(self._calls)  # [C, N]
        out: dict[tuple[int, int], Trajectory] = {}
        for env in range(self.num_envs):  # once per run, not per step
            col = calls[:, env]
            ids, steps = col["id"].tolist(), col["step"].tolist()
            rows: dict[int, dict[int, int]] = {}
            for c, (e, s) in enumerate(zip(ids, steps, strict=True)):
                if e >= 0:
                    rows.setdefault(e, {})[s] = c
            for e, by_step in rows.items():
                order = [by_step[s] for s in sorted(by_step)]
                if sorted(by_step) != list(range(len(order))):
                    logger.warning("env %d episode %d: recorded steps are not contiguous", env, e)
                idx = torch.tensor(order)
                seg = col[idx]
                accept = torch.zeros(len(order), dtype=torch.bool)
                accept[:-1] = seg["accept_prev"][1:]
                out[(env, e)] = Trajectory(None, seg["inputs"], seg["action"], accept)
        by_episode: dict[tuple[int, int], dict[int, dict[str, torch.Tensor]]] = {}
        for env, e, step, params in self._versions:
            by_episode.setdefault((env, e), {})[step] = params  # a re-run step keeps the last copy
        for key, by_step in by_episode.items():
            if key in out:
                out[key].versions = [Version(k, s, by_step[s]) for k, s in enumerate(sorted(by_step))]
        return out


def expert_action_loss(backbone: nn.Module, pairs: TensorDictBase, group: str) -> torch.Tensor:
    """``loss_fn`` of :class:`~t3vf_rl.ttt.TTTTrainer` for the oracle: the backbone's action loss on expert labels."""
    return backbone.action_loss(pairs.get("inputs"), pairs.get("target_action"), mask=pairs.get("target_mask"),
                                group=group)


def draw_seed(episode_seed: int, step: int, call: int) -> int:
    """The RNG seed of one oracle loss call: a hash of the episode's seed, the update's last step and the grad step.

    Examples:
        >>> draw_seed(7, 3, 1) == draw_seed(7, 3, 1) != draw_seed(7, 3, 2)
        True
    """
    digest = hashlib.blake2b(f"oracle|{episode_seed}|{step}|{call}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)


@contextlib.contextmanager
def seeded_global_rng(seed: int, device: torch.device):
    """torch's global RNG (the CPU's, and ``device``'s on CUDA) seeded with ``seed`` inside; restored on exit."""
    cuda = device.type == "cuda"
    index = (device.index if device.index is not None else torch.cuda.current_device()) if cuda else None
    with torch.random.fork_rng(devices=[index] if cuda else []):
        torch.default_generator.manual_seed(seed)
        if cuda:
            torch.cuda.default_generators[index].manual_seed(seed)
        yield


class ExpertOracle(TensorDictModuleBase):
    """Policy wrapper: test-time training of the same group and schedule with the expert's action labels.

    At each step, after the policy acted, the expert labels the current state
    of every env (from the true simulator state, :meth:`Suite.expert_actions`);
    the pair (inputs of step t, label) enters a :class:`~t3vf_rl.ttt.TTTTrainer`
    whose loss is ``backbone.action_loss`` (step 0 of the chunk labelled, the
    executed one) instead of L_img: one update of the group per B labelled
    states, used from the next step on, reset at every episode start.

    Departure: the schedule is always the unfiltered one (every state is
    labelled; the gate is not applied), as in the measurement the issue cites.

    Per-episode draws: ``backbone.action_loss`` samples its flow-matching
    (noise, time) from torch's global RNG. So that an episode's oracle does not
    depend on which episodes run beside it (the env batch, a Ray worker's
    shard), each ready slot's B pairs get their own loss call under the global
    RNG seeded by :func:`draw_seed` (the episode's policy seed, the update's
    last step, the grad step), restored afterwards. That is one call per ready
    slot at each update (every B steps), not one batched call; and the draws
    differ from the version that seeded the RNG once per run (same
    statistics, other samples).

    Args:
        policy: the policy to run.
        backbone: the backbone inside ``policy`` (must have ``action_loss``).
        env: the batched env the expert reads.
        expert: ``expert(env) -> [N, A]`` labels.
        config: the TTT hyperparameters (group, B, lr, ...).
        num_envs: N.
        seeds: int64 ``[N, E]``: the seed of the e-th episode of env i's list (default: zeros).
    """

    def __init__(self, policy: TensorDictModuleBase, backbone: nn.Module, env: Any,
                 expert: Callable[[Any], torch.Tensor], config: TTTConfig, num_envs: int,
                 seeds: torch.Tensor | None = None):
        super().__init__()
        if not hasattr(backbone, "action_loss"):
            raise TypeError(f"{type(backbone).__name__} has no action_loss(inputs, actions, mask, group): "
                            "the oracle ceiling needs one")
        self.policy = policy
        self.backbone = [backbone]
        self.env = [env]
        self.expert = expert
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys)
        self.num_envs = num_envs
        self.chunk, self.action_dim = chunk_shape(backbone)
        if hasattr(backbone, "prepare_group"):  # e.g. a prefix group needs the raw inputs in each pair
            backbone.prepare_group(config.group)
        self.seeds = torch.zeros(num_envs, 1, dtype=torch.long) if seeds is None else torch.as_tensor(seeds).long()
        self._calls = 0
        self.trainer = TTTTrainer(backbone, copy.copy(config), loss_fn=self._loss, pair_target_key="target_action")

    def _loss(self, backbone: nn.Module, pairs: TensorDictBase, group: str) -> torch.Tensor:
        b = self.trainer.config.batch_size
        seeds = pairs.get("rng_seed").tolist()
        last = pairs.get("rng_step").reshape(-1, b).amax(1).tolist()
        device = pairs.get("target_action").device
        self._calls += 1
        losses = []
        for r, step in enumerate(last):  # a ready slot's B consecutive pairs: one episode, one update
            with seeded_global_rng(draw_seed(seeds[r * b], step, self._calls), device):
                losses.append(expert_action_loss(backbone, pairs[r * b:(r + 1) * b], group))
        return torch.cat(losses)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.num_envs
        steps = tensordict.get(STEP_COUNT_KEY).reshape(n)
        slots = tensordict.get(K.SLOT_KEY).reshape(n).long()
        start = steps == 0
        if start.any():
            self.trainer.end_episodes(slots[start])  # the reset policy, at every episode start
        tensordict = self.policy(tensordict)
        label = self.expert(self.env[0]).to(torch.float32).reshape(n, self.action_dim)
        target = torch.zeros(n, self.chunk, self.action_dim)
        target[:, 0] = label
        mask = torch.zeros(n, self.chunk, dtype=torch.bool)
        mask[:, 0] = True
        backbone = self.backbone[0]
        ids = tensordict.get(K.EPISODE_ID_KEY).reshape(n).long()
        seed = self.seeds.gather(1, ids.clamp(min=0).unsqueeze(1)).squeeze(1)
        pairs = TensorDict({"inputs": tensordict.select(*backbone.pair_input_keys).clone().reshape(n),
                            "target_action": target, "target_mask": mask,
                            "rng_seed": seed, "rng_step": steps.long().cpu()}, [n])
        self.trainer.observe(pairs, valid=ids >= 0)
        self._calls = 0
        self.trainer.update()
        return tensordict


def run_method(name: str, method, episodes: Sequence[EvalEpisode], backbone: nn.Module, suite: Suite, config, *,
               record_group: str | None = None, oracle: TTTConfig | None = None) -> list[Trajectory]:
    """Run ``method`` over ``episodes`` through :class:`MethodRun`, recording every episode's trajectory.

    ``oracle`` (a :class:`TTTConfig`) wraps the policy in :class:`ExpertOracle`
    (the suite must have ``expert_actions``). Returns one :class:`Trajectory` per
    episode, in completion order, with ``episode``, ``success`` and ``updates`` set.
    """
    num_envs = min(config.num_envs, len(episodes))
    assignment = assign_episodes(episodes, num_envs)
    holder: dict[str, Any] = {}

    def wrap(policy, bb, env):
        rec = TrajectoryRecorder(policy, bb, num_envs, group=record_group)
        holder["recorder"] = rec
        if oracle is not None:
            seeds = torch.zeros(num_envs, max(len(a) for a in assignment), dtype=torch.long)
            for i, lst in enumerate(assignment):
                seeds[i, :len(lst)] = torch.tensor([policy_seed(e, config.seed) for e in lst], dtype=torch.long)
            holder["oracle"] = ExpertOracle(rec, bb, env, suite.expert_actions, oracle, num_envs, seeds=seeds)
            return holder["oracle"]
        return rec

    run = MethodRun(name, method, assignment, backbone, suite, config, wrap_policy=wrap)
    try:
        finished = run.take(run.total)
    finally:
        run.close()
    trajectories = holder["recorder"].trajectories()
    out = []
    for ep, stats, _ in finished:
        traj = trajectories.get((stats["env"], stats["episode_id"]))
        if traj is None:
            raise RuntimeError(f"{name}: episode {ep.key} finished but no step of it was recorded")
        traj.episode, traj.success = ep, bool(stats["success"])
        traj.updates = int(stats["updates"])
        if oracle is not None:
            traj.updates = -1  # counted by the oracle's own trainer, not the run's
        out.append(traj)
    return out
