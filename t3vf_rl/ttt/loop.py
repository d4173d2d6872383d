"""The collector-driven TTT loop: ``for batch in collector: observe, update, end episodes``."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from t3vf_rl import keys as K
from t3vf_rl.ttt.trainer import TTTTrainer

__all__ = ["EpisodeRecord", "EpisodeTracker", "run_ttt", "ttt_step"]


@dataclass
class EpisodeRecord:
    """Per-episode report of a TTT (or base) run."""

    env: int
    """Index of the env that ran it."""
    episode_id: int
    """The env's episode id (``-1`` when the env does not report one)."""
    success: bool
    steps: int
    wall_time: float
    """Seconds between the env's previous episode end (or the loop start) and this one's end."""
    updates: int
    """Query updates applied to this env's slot during the episode."""
    skipped_updates: int
    """Updates of this env's slot skipped (non-finite loss, gradient or result; q kept as before)."""
    accept_rate: float
    """Fraction of the episode's steps the gate accepted."""
    ttt_loss: float
    """Mean L_TTT over the episode's updates (NaN when there was none)."""
    update_time: float
    """Seconds spent in updates of this env's slot (a batched update is split evenly)."""

    def to_dict(self) -> dict:
        return asdict(self)


class EpisodeTracker:
    """Per-env running counters (tensors ``[N]``), turned into :class:`EpisodeRecord` at episode ends.

    Args:
        num_envs: N.
        accept_key, success_key, done_key, episode_id_key: keys read from each step.
    """

    def __init__(
        self,
        num_envs: int,
        *,
        accept_key: NestedKey = ("next",) + tuple(K.ACCEPT_KEY),
        success_key: NestedKey = ("next", K.SUCCESS_KEY),
        done_key: NestedKey = ("next", "done"),
        episode_id_key: NestedKey = K.EPISODE_ID_KEY,
    ):
        self.num_envs = num_envs
        self.accept_key = accept_key
        self.success_key = success_key
        self.done_key = done_key
        self.episode_id_key = episode_id_key
        self.steps = torch.zeros(num_envs, dtype=torch.long)
        self.accepts = torch.zeros(num_envs, dtype=torch.long)
        self.success = torch.zeros(num_envs, dtype=torch.bool)
        self.updates = torch.zeros(num_envs, dtype=torch.long)
        self.skipped = torch.zeros(num_envs, dtype=torch.long)
        self.loss_sum = torch.zeros(num_envs, dtype=torch.float64)
        self.update_time = torch.zeros(num_envs, dtype=torch.float64)
        self.start = torch.full((num_envs,), time.perf_counter(), dtype=torch.float64)
        self._paused_at: float | None = None

    def pause(self) -> None:
        """Stop the episode clocks (e.g. while other methods run interleaved on the same machine)."""
        self._paused_at = time.perf_counter()

    def resume(self) -> None:
        """Restart the clocks; the paused time is not charged to any episode."""
        if self._paused_at is not None:
            self.start += time.perf_counter() - self._paused_at
            self._paused_at = None

    def record_step(self, step: TensorDictBase) -> torch.Tensor:
        """Count one step of every env; returns the ``done`` mask ``[N]``."""
        n = self.num_envs
        self.steps += 1
        accept = step.get(self.accept_key, None)
        if accept is not None:
            self.accepts += accept.reshape(n).long()
        success = step.get(self.success_key, None)
        if success is not None:
            self.success |= success.reshape(n).bool()
        return step.get(self.done_key).reshape(n).bool()

    def record_update(self, env_slots: torch.Tensor, slots: torch.Tensor, losses: torch.Tensor, seconds: float) -> None:
        """Credit an update of ``slots`` (with their losses) to the envs using them."""
        if slots.numel() == 0:
            return
        hit = env_slots.unsqueeze(1) == slots.unsqueeze(0)  # [N, R]
        per_env = hit.any(1)
        self.updates += per_env.long()
        self.loss_sum += (hit.double() * losses.double().unsqueeze(0)).sum(1)
        self.update_time += per_env.double() * (seconds / slots.numel())

    def record_skipped(self, env_slots: torch.Tensor, slots: torch.Tensor) -> None:
        """Count a skipped update of ``slots`` for the envs using them."""
        if slots.numel():
            self.skipped += (env_slots.unsqueeze(1) == slots.unsqueeze(0)).any(1).long()

    def finish(self, step: TensorDictBase, done: torch.Tensor) -> list[EpisodeRecord]:
        """Close the episodes of the envs in ``done`` and reset their counters."""
        envs = done.nonzero().squeeze(-1).tolist()
        if not envs:
            return []
        now = time.perf_counter()
        ids = step.get(self.episode_id_key, None)
        ids = ids.reshape(self.num_envs).tolist() if ids is not None else [-1] * self.num_envs
        records = []
        for i in envs:  # only at episode ends, for reporting
            steps = int(self.steps[i])
            updates = int(self.updates[i])
            records.append(
                EpisodeRecord(
                    env=i,
                    episode_id=int(ids[i]),
                    success=bool(self.success[i]),
                    steps=steps,
                    wall_time=now - float(self.start[i]),
                    updates=updates,
                    skipped_updates=int(self.skipped[i]),
                    accept_rate=int(self.accepts[i]) / max(steps, 1),
                    ttt_loss=float(self.loss_sum[i]) / updates if updates else float("nan"),
                    update_time=float(self.update_time[i]),
                )
            )
        for buf in (self.steps, self.accepts, self.updates, self.skipped):
            buf[done] = 0
        self.success[done] = False
        self.loss_sum[done] = 0
        self.update_time[done] = 0
        self.start[done] = now
        return records


def _live(pairs: TensorDictBase, step: TensorDictBase, num_envs: int,
          episode_id_key: NestedKey | None) -> torch.Tensor | None:
    """The pairs' validity, minus envs reporting id < 0 (past their episode list, idle): no update there."""
    valid = pairs.get("valid", None)
    ids = None if episode_id_key is None else step.get(episode_id_key, None)
    if ids is None:
        return valid
    live = ids.reshape(num_envs) >= 0
    if valid is None:
        return live
    return valid.reshape(num_envs) & live


def ttt_step(
    trainer: TTTTrainer | None,
    step: TensorDictBase,
    tracker: EpisodeTracker,
    *,
    pair_key: NestedKey = ("next",) + tuple(K.PAIR_KEY),
    slot_key: NestedKey = K.SLOT_KEY,
    idle_key: NestedKey | None = None,
) -> list[EpisodeRecord]:
    """One step ``[N]`` of every env (the step's ``"next"`` included): Algorithm 1's work after it.

    Count the step, add its valid pairs to the trainer's buffer, update every slot holding >= B pairs,
    apply the reset policy to the slots whose episode ended at this step; returns those episodes'
    records. ``trainer=None`` only counts. Shared by :func:`run_ttt` (a collector's batches) and
    :class:`~t3vf_rl.train.adapting.AdaptingStep` (rollouts that adapt while they are recorded);
    ``idle_key`` as in :func:`run_ttt`.

    Examples:
        >>> from tensordict import TensorDict
        >>> step = TensorDict({"next": TensorDict({"done": torch.tensor([[False], [True]])}, [2])}, [2])
        >>> [(r.env, r.steps) for r in ttt_step(None, step, EpisodeTracker(2))]  # env 1's episode ended
        [(1, 1)]
    """
    n = tracker.num_envs
    done = tracker.record_step(step)
    if trainer is not None:
        pairs = step.get(pair_key, None)
        if pairs is not None:
            trainer.observe(pairs, _live(pairs, step, n, idle_key))
        result = trainer.update()
        env_slots = step.get(slot_key).reshape(n)
        tracker.record_update(env_slots, result.slots, result.losses, result.seconds)
        tracker.record_skipped(env_slots, result.skipped)
        if done.any():
            trainer.end_episodes(env_slots[done])
    return tracker.finish(step, done)


def run_ttt(
    collector,
    trainer: TTTTrainer | None,
    *,
    num_envs: int,
    max_episodes: int | None = None,
    pair_key: NestedKey = ("next",) + tuple(K.PAIR_KEY),
    slot_key: NestedKey = K.SLOT_KEY,
    tracker: EpisodeTracker | None = None,
    idle_key: NestedKey | None = None,
    yield_steps: bool = False,
) -> Iterator[EpisodeRecord | None]:
    """Drive test-time training from a :class:`torchrl.collectors.Collector`; yield finished episodes.

    For every collected batch ``[N, T]`` and every time step t of it (in
    order): add the step's valid pairs to the trainer's buffer, update every
    slot holding >= B pairs, and apply the reset policy to the slots whose
    episode ended at t. ``trainer=None`` runs the base policy with the same
    bookkeeping. The collector uses the policy object itself, so an update is
    seen by the next batch: with ``frames_per_batch = N`` (one step per env per
    batch) q changes between consecutive steps, as in Algorithm 1.

    Args:
        collector: a collector over a batched env of ``num_envs`` envs.
        trainer: the :class:`TTTTrainer` (``None``: no adaptation).
        num_envs: N.
        max_episodes: stop after this many finished episodes (``None``: run the collector out).
        pair_key: where the pairs are in a collected step.
        slot_key: the envs' slot key in a collected step.
        tracker: per-episode counters (a default one is built).
        idle_key: an episode-id key whose negative values mark envs past their episode list (idle, not
            counted): their pairs are dropped, so they trigger no update. ``None``: every env adapts
            (free-running envs report no episode id, or -1 throughout).
        yield_steps: also yield ``None`` after every collected batch, so a caller can stop between
            steps (not only at episode ends).

    Yields:
        :class:`EpisodeRecord` for every finished episode, in completion order.
    """
    tracker = tracker or EpisodeTracker(num_envs)
    finished = 0
    for batch in collector:
        if batch.batch_dims == 1:
            batch = batch.unsqueeze(-1)  # a single step per env: [N] -> [N, 1]
        batch = batch.reshape(num_envs, -1)
        for t in range(batch.shape[1]):  # loop over time, never over envs
            for record in ttt_step(trainer, batch[:, t], tracker, pair_key=pair_key, slot_key=slot_key,
                                   idle_key=idle_key):
                yield record
                finished += 1
                if max_episodes is not None and finished >= max_episodes:
                    return
        if yield_steps:
            yield None
