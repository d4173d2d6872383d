"""Offline measurements on recorded trajectories: held-out foresight gain, action shift, early error.

Everything here goes through the backbone contract only (``forward``,
``image_loss``, ``adapted_parameters``, ``set_num_slots``): parameter versions
are loaded into the slots of an evaluation copy of the checkpoint, so one
batched call evaluates many versions at once and slot 0 stays the checkpoint.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from t3vf_rl import keys as K
from t3vf_rl.eval.diagnose._record import Trajectory, Version
from t3vf_rl.eval.runner import policy_seed
from t3vf_rl.eval.seeding import hash_normal, noise_dim
from t3vf_rl.ttt.recipe import make_policy
from t3vf_rl.ttt.trainer import TTTConfig, TTTTrainer

__all__ = ["SlotBank", "replay_versions", "heldout_gains", "action_shifts", "pair_inputs"]

#: Pairs / steps per batched evaluation call (bounds memory whatever the episode count).
BATCH = 256


class SlotBank:
    """An evaluation copy of the checkpoint whose slots 1..S-1 hold chosen parameter versions (slot 0: checkpoint).

    Examples:
        >>> import sys; sys.path.insert(0, "tests")
        >>> from mocks import TinyBackbone
        >>> bank = SlotBank(TinyBackbone(), "image_queries", 3)
        >>> row = {n: p[0] + 1 for n, p in bank.model.adapted_parameters("image_queries").items()}
        >>> bank.load(2, row)
        >>> w = bank.model.adapted_parameters("image_queries")["image_queries.weight"]
        >>> bool(torch.equal(w[2], w[0] + 1)), bool(torch.equal(w[1], w[0]))
        (True, True)
    """

    def __init__(self, backbone: nn.Module, group: str, num_slots: int):
        self.model = copy.deepcopy(backbone).eval()
        _prepare(self.model, group)
        self.model.set_num_slots(num_slots)
        self.group = group
        self.num_slots = num_slots

    @torch.no_grad()
    def load(self, slot: int, params: dict[str, torch.Tensor]) -> None:
        for name, p in self.model.adapted_parameters(self.group).items():
            p[slot].copy_(params[name])


def _prepare(model: nn.Module, group: str) -> None:
    """``prepare_group`` where the backbone has it (a prefix group then keeps raw inputs in its pairs)."""
    if hasattr(model, "prepare_group"):
        model.prepare_group(group)


def _with_slot(inputs: TensorDictBase, slot: torch.Tensor) -> TensorDictBase:
    out = inputs.clone(False)
    out.set(K.SLOT_KEY, slot.reshape(-1).long())
    return out


@torch.no_grad()
def pair_inputs(model: nn.Module, inputs: TensorDictBase) -> TensorDictBase:
    """What the pairing would store for these steps: ``model.pair_input_keys`` (a forward writes e.g. a prefix cache)."""
    td = _with_slot(inputs, torch.zeros(inputs.shape[0], dtype=torch.long))
    keys = list(model.pair_input_keys)
    if all(k in td.keys(include_nested=True) for k in keys):
        return td.select(*keys)
    outs = [model(td[i:i + BATCH].clone()).select(*keys) for i in range(0, td.shape[0], BATCH)]
    return torch.cat(outs)


@torch.no_grad()
def _losses(model: nn.Module, inputs: TensorDictBase, targets: torch.Tensor, slots: torch.Tensor,
            group: str) -> torch.Tensor:
    # ``group`` (not None): a backbone then knows whether its prefix cache is valid for other slots
    out = []
    for i in range(0, inputs.shape[0], BATCH):
        td = _with_slot(inputs[i:i + BATCH], slots[i:i + BATCH])
        out.append(model.image_loss(td, targets[i:i + BATCH], group=group).float())
    return torch.cat(out) if out else torch.zeros(0)


def _image(traj: Trajectory) -> torch.Tensor:
    return traj.inputs.get(K.IMAGE_KEY)


def heldout_gains(backbone: nn.Module, trajectories: Sequence[Trajectory], versions: Sequence[Sequence[Version]],
                  *, group: str, gap: int, ks: Sequence[int], early_steps: int) -> list[dict]:
    """Per trajectory: L_img of the checkpoint on every pair, and the held-out gain after each k in ``ks``.

    The held-out pairs of version k (first used at step u_k) are the pairs whose
    input step is >= u_k: none of them had reached the trainer when q_k was made.
    gain_k = 1 - mean L(q_k) / mean L(q_0) over those pairs.

    Returns one dict per trajectory: ``{"gain": {k: g}, "pairs": {k: n}, "early_error": e, "losses": [P]}``.
    """
    bank = SlotBank(backbone, group, 1 + len(ks))
    out = []
    for traj, vers in zip(trajectories, versions, strict=True):
        steps = traj.pair_steps(gap)
        res: dict = {"gain": {}, "pairs": {}, "early_error": None, "losses": torch.zeros(0)}
        if steps.numel() == 0:
            out.append(res)
            continue
        inputs = pair_inputs(bank.model, traj.inputs[: steps.numel()])
        targets = _image(traj)[gap:]
        base = _losses(bank.model, inputs, targets, torch.zeros(steps.numel(), dtype=torch.long), group)
        res["losses"] = base
        early = base[: early_steps]
        res["early_error"] = float(early.mean()) if early.numel() else None
        by_k = {v.k: v for v in vers}
        rows, slots, owners = [], [], []
        for j, k in enumerate(ks):
            v = by_k.get(k)
            if v is None or v.first_step >= steps.numel():
                continue
            bank.load(j + 1, v.params)
            idx = torch.arange(v.first_step, steps.numel())
            rows.append(idx)
            slots.append(torch.full_like(idx, j + 1))
            owners.append((k, idx))
        if rows:
            idx = torch.cat(rows)
            adapted = _losses(bank.model, inputs[idx], targets[idx], torch.cat(slots), group)
            start = 0
            for k, kidx in owners:
                la = adapted[start:start + kidx.numel()].mean()
                start += kidx.numel()
                l0 = base[kidx].mean()
                res["gain"][k] = float(1 - la / l0) if l0 > 0 else None
                res["pairs"][k] = int(kidx.numel())
        out.append(res)
    return out


@torch.no_grad()
def _actions(policy: nn.Module, inputs: TensorDictBase, steps: torch.Tensor, slots: torch.Tensor,
             seeds: torch.Tensor, num_samples: int, flat: int) -> torch.Tensor:
    out = []
    for i in range(0, inputs.shape[0], BATCH):
        td = _with_slot(inputs[i:i + BATCH], slots[i:i + BATCH])
        b = td.shape[0]
        noise = hash_normal(seeds[i:i + BATCH], steps[i:i + BATCH], num_samples * flat)
        td.set(K.ACTION_NOISE_KEY, noise.reshape(b, num_samples, flat))
        with set_exploration_type(ExplorationType.RANDOM):
            out.append(policy(td).get(K.ACTION_KEY).reshape(b, -1).float())
    return torch.cat(out) if out else torch.zeros(0)


def action_shifts(backbone: nn.Module, trajectories: Sequence[Trajectory], versions: Sequence[Sequence[Version]],
                  *, group: str, ks: Sequence[int], window: int, run_seed: int) -> list[dict]:
    """Per trajectory: mean ||a_bar(q_k) - a_bar(q_{k-1})|| and the shift from another noise seed, same steps.

    For every k in ``ks`` with both versions known, the executed action (the
    K-sample mean, with the episode's own seeded noise) is recomputed on the
    ``window`` steps from u_k on under q_k and q_{k-1}; the noise shift is the
    change of the q_{k-1} action when the episode's noise seed is replaced by
    that of run seed ``run_seed + 1``. Norms are L2 over the action dimensions.
    """
    bank = SlotBank(backbone, group, 2 * len(ks))
    policy = make_policy(bank.model)
    k_samples, flat = noise_dim(bank.model)
    out = []
    for traj, vers in zip(trajectories, versions, strict=True):
        by_k = {v.k: v for v in vers}
        seed = policy_seed(traj.episode, run_seed) if traj.episode is not None else run_seed
        other = policy_seed(traj.episode, run_seed + 1) if traj.episode is not None else run_seed + 1
        rows, pairs = [], []
        for j, k in enumerate(ks):
            after, before = by_k.get(k), by_k.get(k - 1)
            if after is None or before is None or after.first_step >= traj.length:
                continue
            bank.load(2 * j, before.params)
            bank.load(2 * j + 1, after.params)
            idx = torch.arange(after.first_step, min(after.first_step + window, traj.length))
            rows.append(idx)
            pairs.append(j)
        if not rows:
            out.append({"action_shift": None, "noise_shift": None, "steps": 0})
            continue
        idx = torch.cat(rows)
        before_slot = torch.cat([torch.full_like(r, 2 * j) for r, j in zip(rows, pairs, strict=True)])
        n = idx.numel()
        inputs = traj.inputs[idx]
        all_inputs = torch.cat([inputs, inputs, inputs])
        slots = torch.cat([before_slot, before_slot + 1, before_slot])
        seeds = torch.cat([torch.full((n,), seed), torch.full((n,), seed), torch.full((n,), other)]).long()
        acts = _actions(policy, all_inputs, torch.cat([idx, idx, idx]), slots, seeds, k_samples, flat)
        a_before, a_after, a_other = acts[:n], acts[n:2 * n], acts[2 * n:]
        out.append({"action_shift": float((a_after - a_before).norm(dim=-1).mean()),
                    "noise_shift": float((a_other - a_before).norm(dim=-1).mean()), "steps": n})
    return out


def replay_versions(backbone: nn.Module, trajectories: Sequence[Trajectory], config: TTTConfig, *, gap: int,
                    max_updates: int, use_gate: bool) -> list[list[Version]]:
    """Re-run test-time training on recorded (base) trajectories; versions after updates 1..max_updates.

    Episode e adapts slot e of a copy of the checkpoint with a
    :class:`~t3vf_rl.ttt.TTTTrainer` (the run's own hyperparameters). At
    replay time j the pair (inputs of step j - gap, o_j) of every episode still
    running enters the trainer (if the recorded gate accepted step j - gap and
    ``use_gate``), then one batched update runs, exactly as in the collector
    loop; the version it makes is first used at step j. Stops once every
    episode has ``max_updates`` updates or has no pair left.
    """
    e = len(trajectories)
    if e == 0:
        return []
    model = copy.deepcopy(backbone).eval()
    _prepare(model, config.group)
    model.set_num_slots(e)
    trainer = TTTTrainer(model, copy.copy(config))
    lengths = torch.tensor([t.length for t in trajectories])
    t_max = int(lengths.max())
    padded = torch.stack([_pad(t.inputs, t_max) for t in trajectories])  # [E, T]
    accept = torch.stack([_pad_tensor(t.accept, t_max) for t in trajectories])
    images = padded.get(K.IMAGE_KEY)
    versions: list[list[Version]] = [[Version(0, 0, _row(model, config.group, i))] for i in range(e)]
    slots = torch.arange(e)
    for j in range(gap, t_max):
        s = j - gap
        valid = lengths > j
        if use_gate:
            valid &= accept[:, s]
        inputs = _with_slot(padded[:, s], slots)
        trainer.observe(TensorDict({"inputs": inputs, "target_image": images[:, j], "valid": valid}, [e]))
        result = trainer.update()
        for slot in result.slots.tolist():  # only at updates
            k = int(trainer.num_updates[slot])
            if k <= max_updates:
                versions[slot].append(Version(k, j, _row(model, config.group, slot)))
        if bool(((trainer.num_updates >= max_updates) | (lengths <= j + 1)).all()):
            break
    return versions


def _row(model: nn.Module, group: str, slot: int) -> dict[str, torch.Tensor]:
    return {n: p.detach()[slot].clone() for n, p in model.adapted_parameters(group).items()}


def _pad(td: TensorDictBase, length: int) -> TensorDictBase:
    if td.shape[0] >= length:
        return td[:length]
    pad = td[-1:].expand(length - td.shape[0]).clone()
    return torch.cat([td, pad])


def _pad_tensor(t: torch.Tensor, length: int) -> torch.Tensor:
    out = torch.zeros(length, *t.shape[1:], dtype=t.dtype)
    out[: t.shape[0]] = t[:length]
    return out
