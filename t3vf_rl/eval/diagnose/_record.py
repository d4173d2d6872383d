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

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from t3vf_rl import keys as K
from t3vf_rl.eval.oracle import (  # re-exported: the diagnosis' public names
    STEP_COUNT_KEY,
    ExpertOracle,
    chunk_shape,
    draw_seed,
    expert_action_loss,
    oracle_wrapper,
    seeded_global_rng,
)
from t3vf_rl.eval.runner import EvalEpisode, MethodRun, Suite, assign_episodes

__all__ = ["Version", "Trajectory", "TrajectoryRecorder", "ExpertOracle", "expert_action_loss", "run_method",
           "chunk_shape", "draw_seed", "seeded_global_rng"]

logger = logging.getLogger(__name__)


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


def run_method(name: str, method, episodes: Sequence[EvalEpisode], backbone: nn.Module, suite: Suite, config, *,
               record_group: str | None = None, oracle: bool = False) -> list[Trajectory]:
    """Run ``method`` over ``episodes`` through :class:`MethodRun`, recording every episode's trajectory.

    ``oracle`` wraps the recording policy in :class:`ExpertOracle` with the
    test-time options of ``config`` (the suite must have ``expert_actions``).
    Returns one :class:`Trajectory` per episode, in completion order, with
    ``episode``, ``success`` and ``updates`` set.
    """
    num_envs = min(config.num_envs, len(episodes))
    assignment = assign_episodes(episodes, num_envs)
    holder: dict[str, Any] = {}

    def record(policy, bb, env):
        holder["recorder"] = TrajectoryRecorder(policy, bb, num_envs, group=record_group)
        return holder["recorder"]

    wrap = oracle_wrapper(suite, config, assignment, inner=record) if oracle else record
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
        if oracle:
            traj.updates = -1  # counted by the oracle's own trainer, not the run's
        out.append(traj)
    return out
