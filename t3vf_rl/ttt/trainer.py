"""The TTT trainer: pairs in, one query update per B accepted pairs per slot (paper Eq. 4)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from t3vf_rl import keys as K
from t3vf_rl.data.pair_buffer import PairBuffer
from t3vf_rl.modules.contract import VFBackbone
from t3vf_rl.ttt.config import RESET_POLICIES, TTTConfig
from t3vf_rl.ttt.query_optimizer import SlotQueryOptimizer

__all__ = ["TTTConfig", "TTTTrainer", "UpdateResult", "RESET_POLICIES"]

logger = logging.getLogger(__name__)


@dataclass
class UpdateResult:
    """What one call of :meth:`TTTTrainer.update` did."""

    slots: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.long))
    """Slots whose q was updated."""
    losses: torch.Tensor = field(default_factory=lambda: torch.zeros(0))
    """L_TTT of each updated slot (first gradient step)."""
    skipped: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.long))
    """Slots whose update was skipped (non-finite loss, gradient or result); their state is as before it."""
    unchanged: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.long))
    """Slots whose update moved no adapted value (e.g. an all-zero gradient): not counted as updated,
    their optimizer state restored as well (as if the update had not happened)."""
    seconds: float = 0.0
    """Wall time of the update."""


class TTTTrainer:
    """Test-time training of a :class:`~t3vf_rl.modules.contract.VFBackbone`'s queries, slot by slot.

    :meth:`observe` adds the valid pairs of a step to the :class:`PairBuffer`;
    :meth:`update` takes, for every slot holding >= B pairs, exactly B of them
    and minimises ``L_TTT = (1/B) sum L_img`` over that slot's queries, all slots
    in one batched forward/backward (slots never mix, so this equals separate
    per-slot updates). Only ``backbone.adapted_parameters(group)`` receive
    gradients (``torch.autograd.grad`` with those inputs), everything else stays
    bit-identical. An update is all-or-nothing per slot: a slot with a
    non-finite loss or gradient at any of its ``grad_steps`` steps, or with
    non-finite adapted tensors after them, is skipped and its q and optimizer
    state are restored to what they were before the update's first step. A
    slot whose update left every adapted value as it was (a gradient that is
    identically zero) is restored too and reported as ``unchanged``, never
    counted as an update. :meth:`end_episodes` applies the reset policy.

    Built with the default loss, the trainer refuses (``ValueError``, naming
    the group and the loss) a group the image loss cannot move
    (``backbone.check_group(group, loss="image_loss")``: the reference model's
    ``action_queries``) and one whose loss needs inputs the pairs do not store
    (``backbone.check_pair_inputs``: a prefix group without ``prepare_group``),
    before the first pair arrives.

    Args:
        backbone: the VF backbone (its slots must already be allocated).
        config: :class:`TTTConfig`.
        pair_inputs_key: inside a pair, the sub-tensordict of stored inputs.
        pair_target_key: inside a pair, the attained image.
        slot_key: the slot key (inside the stored inputs).
        loss_fn: optional replacement of L_img: ``loss_fn(backbone, pairs, group) -> [P]``, one loss
            per pair of the flat batch ``pairs`` (which holds whatever :meth:`observe` was given, e.g.
            expert action labels). ``None`` (default, the paper): ``backbone.image_loss`` on
            ``pair_inputs_key`` / ``pair_target_key``. Used by ``t3vf-rl diagnose`` for the oracle
            ceiling (the expert's action loss in place of L_img).

    Examples:
        >>> import sys; sys.path.insert(0, "tests")
        >>> from mocks import TinyBackbone
        >>> from tensordict import TensorDict
        >>> backbone = TinyBackbone(num_slots=2)
        >>> trainer = TTTTrainer(backbone, TTTConfig(batch_size=2))
        >>> pairs = TinyBackbone.random_pairs(4, slots=[0, 0, 1, 0])
        >>> trainer.observe(pairs)  # returns how many pairs were valid
        4
        >>> trainer.update().slots.tolist()
        [0]
    """

    def __init__(
        self,
        backbone: VFBackbone,
        config: TTTConfig | None = None,
        *,
        pair_inputs_key: NestedKey = "inputs",
        pair_target_key: NestedKey = "target_image",
        slot_key: NestedKey = K.SLOT_KEY,
        loss_fn: Callable[[VFBackbone, TensorDictBase, str], torch.Tensor] | None = None,
    ):
        self.backbone = backbone
        self.loss_fn = loss_fn
        self.config = config or TTTConfig()
        # a custom loss_fn is the caller's: only the name is checked (a no-op update is still never counted)
        backbone.check_group(self.config.group, loss="image_loss" if loss_fn is None else None)
        if loss_fn is None:
            backbone.check_pair_inputs(self.config.group)
        self.params = backbone.adapted_parameters(self.config.group)
        self.optimizer = SlotQueryOptimizer(
            self.params,
            optimizer=self.config.optimizer,
            lr=self.config.lr,
            weight_decay=self.config.weight_decay,
        )
        self.num_slots = self.optimizer.num_slots
        self.pair_inputs_key = pair_inputs_key
        self.pair_target_key = pair_target_key
        inputs = (pair_inputs_key,) if isinstance(pair_inputs_key, str) else tuple(pair_inputs_key)
        slot = (slot_key,) if isinstance(slot_key, str) else tuple(slot_key)
        self.buffer = PairBuffer(
            self.num_slots,
            batch_size=self.config.batch_size,
            capacity=self.config.capacity,
            slot_key=inputs + slot,
        )
        # ``deferred``: the offset each slot carries into its episode, held back until its first update
        deferred = self.config.reset_policy == "deferred"
        self._held = {n: torch.zeros_like(p, requires_grad=False) for n, p in self.params.items()} if deferred else {}
        self._holding = torch.zeros(self.num_slots, dtype=torch.bool)
        self.num_updates = torch.zeros(self.num_slots, dtype=torch.long)
        self.episode_updates = torch.zeros(self.num_slots, dtype=torch.long)  # since the slot's episode began
        self.num_skipped = 0
        self.num_unchanged = 0  # slot updates that moved nothing (not in num_updates)
        self.num_quiet = 0  # episodes whose first batch was below min_loss (they take no update)
        self._decided = torch.zeros(self.num_slots, dtype=torch.bool)  # min_loss: the episode's test was made
        self._quiet = torch.zeros(self.num_slots, dtype=torch.bool)  # ... and it said "not shifted"

    # -- pairs -----------------------------------------------------------------------------
    def observe(self, pairs: TensorDictBase, valid: torch.Tensor | None = None) -> int:
        """Add the pairs flagged ``valid`` (default: the pairs' own ``"valid"`` entry); returns how many."""
        pairs = pairs.reshape(-1)
        if valid is None:
            valid = pairs.get("valid", None)
        self.buffer.extend(pairs.exclude("valid", "age"), valid)
        return pairs.shape[0] if valid is None else int(valid.sum())

    # -- the update --------------------------------------------------------------------------
    def _slot_losses(self, batch: TensorDictBase, num_ready: int) -> torch.Tensor:
        flat = batch.reshape(-1)
        if self.loss_fn is None:
            losses = self.backbone.image_loss(
                flat.get(self.pair_inputs_key), flat.get(self.pair_target_key), group=self.config.group
            )
        else:
            losses = self.loss_fn(self.backbone, flat, self.config.group)
        if losses.shape != (flat.shape[0],):
            who = "image_loss" if self.loss_fn is None else "loss_fn"
            raise ValueError(
                f"{type(self.backbone).__name__}.{who} returned shape {tuple(losses.shape)}; "
                f"expected one loss per pair [{flat.shape[0]}]"
            )
        return losses.reshape(num_ready, self.config.batch_size).mean(1)

    def update(self) -> UpdateResult:
        """One optimizer step per ready slot (``grad_steps`` steps on the same B pairs)."""
        slots, batch = self.buffer.pop_ready()
        if batch is None:
            return UpdateResult()
        if self.config.max_updates is not None:  # a slot at its episode's limit drops its batch
            room = self.episode_updates[slots] < self.config.max_updates
            if not bool(room.all()):
                slots, batch = slots[room], batch[room]
                if slots.numel() == 0:
                    return UpdateResult()
        if self.config.min_loss is not None:  # the episode's surprise test, made on its first ready batch
            slots, batch = self._surprising(slots, batch)
            if slots.numel() == 0:
                return UpdateResult()
        start = time.perf_counter()
        current = self.backbone.adapted_parameters(self.config.group)
        if any(current[n] is not p for n, p in self.params.items()):
            raise RuntimeError(
                "TTTTrainer: the backbone's adapted parameters were replaced (set_num_slots after the "
                "trainer was built?); build the trainer after allocating the slots"
            )
        self._release(slots)
        names = list(self.params)
        first_losses = None
        skipped = torch.zeros(self.num_slots, dtype=torch.bool)
        was_training = self.backbone.training
        self.backbone.eval()
        # all-or-nothing per slot: a slot skipped at any step (or ending non-finite) gets these back
        snapshot = self.optimizer.snapshot(slots)
        with torch.enable_grad():
            for _ in range(self.config.grad_steps):
                losses = self._slot_losses(batch, slots.numel())
                finite = torch.isfinite(losses.detach())
                if first_losses is None:
                    first_losses = losses.detach().clone()
                if finite.any():
                    grads = torch.autograd.grad(
                        losses[finite].sum(), [self.params[n] for n in names], allow_unused=True
                    )
                else:
                    grads = [None] * len(names)
                ok = finite & ~skipped[slots]
                for name, grad in zip(names, grads, strict=True):
                    g = torch.zeros_like(self.params[name]) if grad is None else grad
                    # a slot is ok only if all its gradient rows are finite
                    g_ok = torch.isfinite(g[slots].flatten(1)).all(1)
                    ok &= g_ok.to(ok.device)
                    self.params[name].grad = g
                skipped[slots[~ok]] = True
                self.optimizer.step(slots[ok])
                self.optimizer.zero_grad()
                if self.config.max_drift is not None:
                    self.optimizer.project(slots[ok], self.config.max_drift)
        still = self._settle(slots, snapshot, skipped)
        self.backbone.train(was_training)
        counted = ~skipped[slots] & ~still[slots]
        done = slots[counted]
        self.num_updates[done] += 1
        self.episode_updates[done] += 1
        return UpdateResult(
            slots=done,
            losses=first_losses[counted],
            skipped=skipped.nonzero().squeeze(-1),
            unchanged=still.nonzero().squeeze(-1),
            seconds=time.perf_counter() - start,
        )

    @torch.no_grad()
    def _surprising(self, slots: torch.Tensor, batch: TensorDictBase) -> tuple[torch.Tensor, TensorDictBase]:
        """The slots (and their pairs) that may update: decided once per episode, on its first ready batch.

        A slot whose first batch has a loss below ``min_loss`` under q0 is *quiet* until its episode ends
        (its batches are dropped); one at or above it adapts as without the test. Why once: over a whole
        episode some batch (a grasp, a contact) exceeds any threshold, so a per-batch test would let almost
        every episode adapt; the question is whether the episode is shifted, which its first pairs answer.
        """
        first = ~self._decided[slots]
        if first.any():
            was_training = self.backbone.training
            self.backbone.eval()
            try:
                losses = self._slot_losses(batch[first], int(first.sum()))
            finally:
                self.backbone.train(was_training)
            quiet = ~(losses >= self.config.min_loss).to(slots.device)  # NaN: quiet too
            self._quiet[slots[first][quiet]] = True
            self._decided[slots[first]] = True
            self.num_quiet += int(quiet.sum())
        keep = ~self._quiet[slots]
        return slots[keep], batch[keep]

    def _settle(self, slots: torch.Tensor, snapshot: dict, skipped: torch.Tensor) -> torch.Tensor:
        """After the steps: mark the slots that ended non-finite as ``skipped`` (in place), find those
        that moved nothing, restore both from ``snapshot``; returns the latter, ``bool [num_slots]``."""
        moved = torch.zeros(slots.numel(), dtype=torch.bool, device=skipped.device)
        for name, p in self.params.items():  # the result must be finite too (a huge step can overflow)
            after = p.detach()[slots]
            res_ok = torch.isfinite(after.flatten(1)).all(1).to(skipped.device)
            skipped[slots[~res_ok]] = True
            moved |= (after != snapshot["params"][name]).flatten(1).any(1).to(skipped.device)
        # an update that moved nothing is no update: restored (optimizer state too), never counted
        still = torch.zeros_like(skipped)
        still[slots[~moved & ~skipped[slots]]] = True
        if (skipped | still).any():
            self.optimizer.restore(snapshot, (skipped | still).nonzero().squeeze(-1))
        n_skip, n_still = int(skipped.sum()), int(still.sum())
        if n_skip:
            self.num_skipped += n_skip
            logger.warning("TTT: skipped %d slot update(s) with a non-finite loss or gradient", n_skip)
        if n_still:
            if not self.num_unchanged:  # once per trainer: the cause is the group or the loss, not the step
                logger.warning("TTT: %d slot update(s) of group %r changed nothing (zero gradient?); not "
                               "counted as updates", n_still, self.config.group)
            self.num_unchanged += n_still
        return still

    # -- episodes ----------------------------------------------------------------------------
    @torch.no_grad()
    def _release(self, slots: torch.Tensor) -> None:
        """``deferred``: add the held offset to the slots about to take their episode's first update."""
        if not self._held:
            return
        take = slots[self._holding[slots.to(self._holding.device)]]
        if take.numel() == 0:
            return
        for name, p in self.params.items():
            idx = take.to(p.device)
            p.data[idx] += self._held[name][idx]
            self._held[name][idx] = 0
        self._holding[take] = False

    @torch.no_grad()
    def _hold(self, slots: torch.Tensor) -> None:
        """``deferred``: hold ``carry`` x the slots' offset from q0 (held part included) and restore q0."""
        carry = self.config.anchor_carry
        for name, p in self.params.items():
            idx = slots.to(p.device)
            offset = p.data[idx] - self.optimizer.initial[name][idx] + self._held[name][idx]
            self._held[name][idx] = carry * offset
        self.optimizer.reset(slots)
        self._holding[slots] = True

    def _new_episode(self, slots: torch.Tensor | slice) -> None:
        """Clear the per-episode schedule state of ``slots`` (update count, surprise test), whatever the reset policy."""
        self.episode_updates[slots] = 0
        self._decided[slots] = False
        self._quiet[slots] = False

    def end_episodes(self, slots: torch.Tensor) -> None:
        """Apply the reset policy to the slots whose episode ended."""
        slots = torch.as_tensor(slots, dtype=torch.long).reshape(-1).unique()
        if slots.numel() == 0:
            return
        self._new_episode(slots)
        if self.config.reset_policy == "never":
            return
        if self.config.reset_policy == "deferred":
            # Why: the losses of anchor's continual runs were episodes the base policy solves in a few
            # steps (the per-episode run updates them 0-1 times), started from the offset carried in. Here
            # each episode starts at q0 exactly, as under the paper's reset, and the head start joins q
            # only when the gate has accepted B pairs of this episode: an episode that is never updated
            # runs exactly as with ``episode``; the carried offset keeps anchor's bound max|d| / (1 - c).
            self._hold(slots)
        elif self.config.reset_policy == "anchor":
            # Why this is safe by construction: after episodes with drifts d_1..d_k the carried offset is
            # sum_j carry^(k-j) d_j, bounded by max|d| / (1 - carry): q never wanders further from q0 than a
            # few single episodes' adaptation (which the paper's per-episode reset already runs), while a
            # shift that persists across episodes keeps being re-learned from a head start.
            self.optimizer.shrink(slots, self.config.anchor_carry)
        else:
            self.optimizer.reset(slots)
        self.buffer.clear(slots)

    def reset(self) -> None:
        """Restore every slot and empty the buffer."""
        self.optimizer.reset()
        self._new_episode(slice(None))
        for held in self._held.values():
            held.zero_()
        self._holding.zero_()
        self.buffer.clear()
