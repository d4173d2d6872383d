"""The oracle ceiling as a method: test-time training with the scripted expert's action labels.

:class:`ExpertOracle` adapts the same parameter group, with the same schedule
(one update per B states, the run's optimizer and step size), as TTT does, but
its loss is the backbone's action loss on the expert's label of each visited
state (:meth:`Suite.expert_actions`, read from the true simulator state) in
place of L_img. What it gains over ``base`` is the room an episode's own data
gives the adapted group: if even the expert's labels cannot move the outcome
through q, no self-supervised loss on q can.

Two users: ``t3vf-rl diagnose`` (the ceiling beside its replay diagnostics)
and the evaluator's ``oracle`` method (``t3vf-rl eval --methods base t3vf
oracle``, and the dynamics table of ``t3vf-rl reproduce``), which wraps the
policy with :func:`oracle_wrapper`. It reads the expert, so it is a
measurement, never a method a robot could run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from t3vf_rl import keys as K
from t3vf_rl.eval.selection import policy_seed
from t3vf_rl.eval.suites import EvalEpisode
from t3vf_rl.ttt.trainer import TTTConfig, TTTTrainer
from t3vf_rl.validation import ConfigError

__all__ = ["ExpertOracle", "expert_action_loss", "draw_seed", "seeded_global_rng", "chunk_shape",
           "ttt_config_of", "oracle_wrapper", "check_oracle", "STEP_COUNT_KEY"]

#: The per-episode step counter of the evaluation env (``StepCounter``'s key).
STEP_COUNT_KEY = "step_count"


def chunk_shape(backbone: nn.Module) -> tuple[int, int]:
    """``(chunk, action_dim)`` of a backbone's action chunk (contract members ``chunk_size``, ``action_dim``)."""
    return int(backbone.chunk_size), int(backbone.action_dim)


def ttt_config_of(config: Any) -> TTTConfig:
    """The :class:`TTTConfig` of an evaluation config's test-time options (after ``resolve_ttt_settings``)."""
    return TTTConfig(batch_size=config.batch_size, lr=config.lr, optimizer=config.optimizer,
                     weight_decay=config.weight_decay, grad_steps=config.grad_steps, group=config.group,
                     reset_policy=config.reset_policy, anchor_carry=config.anchor_carry,
                     max_drift=config.max_drift, max_updates=config.max_updates,
                     min_loss=config.min_loss)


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
        # min_loss gates on the image loss of (o_t, o_t+n) pairs; the oracle's pairs are (o_t, expert label) and
        # carry no attained image, so the oracle adapts wherever the schedule allows (a ceiling for that gate too)
        self.trainer = TTTTrainer(backbone, dataclasses.replace(config, min_loss=None), loss_fn=self._loss,
                                  pair_target_key="target_action")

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


def check_oracle(suite: Any, backbone: nn.Module) -> None:
    """Refuse (``ConfigError`` naming ``--methods``) a suite without an expert or a backbone without ``action_loss``."""
    if not hasattr(suite, "expert_actions"):
        raise ConfigError(f"--methods: 'oracle' needs a suite with expert_actions (the tabletop suite has them); "
                          f"{type(suite).__name__} has none")
    if not hasattr(backbone, "action_loss"):
        raise ConfigError(f"--methods: 'oracle' needs a backbone with action_loss(inputs, actions, mask, group); "
                          f"{type(backbone).__name__} has none")


def oracle_wrapper(suite: Any, config: Any, lists: Sequence[Sequence[EvalEpisode]],
                   inner: Callable[[Any, nn.Module, Any], Any] | None = None) -> Callable[[Any, nn.Module, Any], Any]:
    """``wrap_policy`` of a :class:`~t3vf_rl.eval.method_run.MethodRun` that runs the oracle on fixed ``lists``.

    ``inner`` (optional) wraps the policy first (the diagnosis' recorder); the
    oracle's loss draws are seeded per episode from the lists' policy seeds.
    """
    num_envs = len([lst for lst in lists if lst])
    seeds = torch.zeros(num_envs, max(len(a) for a in lists), dtype=torch.long)
    for i, lst in enumerate(a for a in lists if a):
        seeds[i, :len(lst)] = torch.tensor([policy_seed(e, config.seed) for e in lst], dtype=torch.long)

    def wrap(policy: Any, backbone: nn.Module, env: Any) -> ExpertOracle:
        if inner is not None:
            policy = inner(policy, backbone, env)
        return ExpertOracle(policy, backbone, env, suite.expert_actions, ttt_config_of(config), num_envs,
                            seeds=seeds)

    return wrap
