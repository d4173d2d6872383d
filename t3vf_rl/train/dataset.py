"""The on-disk demonstration dataset and a deterministic, episode-aware batch sampler.

A dataset written by :func:`t3vf_rl.train.collect.write_dataset` stores every
episode as ``T + 1`` consecutive rows (``T`` actions, then the final frame).
:class:`DemoDataset` reads it back (memory-mapped) and builds training
batches for any foresight gap ``n`` and chunk length ``c``:

* ``o_t``, ``state_t``, instruction tokens (the forward inputs);
* the expert chunk ``a_t .. a_{t+c-1}`` at ``ACTION_CHUNK_KEY`` with a validity
  mask at ``CHUNK_MASK_KEY``: steps past the episode's last action are padded
  with that last action and masked out;
* ``o_{t+n}`` at ``FUTURE_IMAGE_KEY``, never taken from another episode: when
  ``t + n > T`` it is the episode's final frame (the scene is at rest after
  success), and ``FUTURE_VALID_KEY`` tells whether it is the exact ``t + n``.

:class:`EpisodeSampler` draws row indices as a pure function of
``(seed, step)`` (a seeded permutation per epoch), so a resumed run sees the
very same batches as an uninterrupted one.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from t3vf_rl import keys as K
from t3vf_rl.modules.reference import CHUNK_MASK_KEY, FUTURE_IMAGE_KEY
from t3vf_rl.train.collect import FORMAT_VERSION

__all__ = ["DemoDataset", "EpisodeSampler", "FUTURE_VALID_KEY", "split_episodes"]

logger = logging.getLogger(__name__)

#: True iff the target frame is exactly ``o_{t+n}`` (False: clamped to the episode's last frame).
FUTURE_VALID_KEY = (K.T3VF_KEY, "future_valid")


class DemoDataset:
    """A collected demonstration dataset (memory-mapped; see :mod:`t3vf_rl.train.collect`).

    Args:
        path: the dataset directory (with ``meta.json``, ``episodes.jsonl``, ``steps/``).
        episodes: restrict to these episode indices (e.g. a train/held-out split).
        in_memory: copy the rows into RAM (faster random access; the default
            keeps them memory-mapped and lets the page cache do the work).

    Examples:
        >>> import tempfile
        >>> from t3vf_rl.train.collect import CollectConfig, collect
        >>> tmp = tempfile.TemporaryDirectory()
        >>> _ = collect(CollectConfig(output=f"{tmp.name}/demos", tasks=["lift_red"], episodes_per_task=1,
        ...                           num_envs=1, image_size=16, progress=False))
        >>> ds = DemoDataset(f"{tmp.name}/demos")
        >>> batch = ds.batch(EpisodeSampler(ds, batch_size=8).rows(0), gap=4, chunk=4)
        >>> batch["t3vf", "future_image"].shape
        torch.Size([8, 3, 16, 16])
        >>> tmp.cleanup()
    """

    def __init__(self, path: str | os.PathLike, *, episodes: Sequence[int] | None = None, in_memory: bool = False):
        self.path = Path(path)
        meta_path = self.path / "meta.json"
        if not meta_path.exists():
            raise FileNotFoundError(f"path={str(self.path)!r} is not a dataset: {meta_path} is missing")
        with open(meta_path) as f:
            self.meta: dict[str, Any] = json.load(f)
        if self.meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"dataset {self.path} has format_version={self.meta.get('format_version')}; expected {FORMAT_VERSION}"
            )
        with open(self.path / "episodes.jsonl") as f:
            self.all_episodes: list[dict[str, Any]] = [json.loads(line) for line in f if line.strip()]
        self.steps: TensorDictBase = TensorDict.load_memmap(self.path / "steps")
        if in_memory:
            self.steps = self.steps.clone()
        n = self.steps.batch_size[0]
        starts = torch.tensor([e["start"] for e in self.all_episodes], dtype=torch.long)
        lengths = torch.tensor([e["length"] for e in self.all_episodes], dtype=torch.long)
        episode = self.steps["episode"].clone()
        #: Per row: first row of its episode and its number of actions T.
        self.row_start = starts[episode]
        self.row_length = lengths[episode]
        self.row_step = self.steps["step"].clone()
        if not torch.equal(self.row_start + self.row_step, torch.arange(n)):
            raise ValueError(f"dataset {self.path}: rows are not contiguous per episode (corrupt?)")
        chosen = range(len(self.all_episodes)) if episodes is None else list(episodes)
        self.episode_indices = sorted(int(e) for e in chosen)
        keep = torch.zeros(len(self.all_episodes), dtype=torch.bool)
        keep[self.episode_indices] = True
        #: Rows that carry an action (valid ``t``), restricted to the selected episodes.
        self.action_rows = torch.nonzero(self.steps["has_action"].clone() & keep[episode]).squeeze(-1)

    def __len__(self) -> int:
        """Number of (o_t, a_t) transitions available for sampling."""
        return int(self.action_rows.numel())

    @property
    def num_episodes(self) -> int:
        return len(self.episode_indices)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(path={str(self.path)!r}, episodes={self.num_episodes}, "
            f"transitions={len(self)})"
        )

    def episode(self, index: int) -> TensorDictBase:
        """All ``T + 1`` rows of episode ``index``."""
        e = self.all_episodes[index]
        return self.steps[e["start"] : e["start"] + e["length"] + 1]

    def future_rows(self, rows: torch.Tensor, gap: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Row of ``o_{t+gap}`` in the same episode (clamped to its final frame) and whether it is exact."""
        step = self.row_step[rows]
        length = self.row_length[rows]
        target = step + gap
        valid = target <= length
        return self.row_start[rows] + torch.minimum(target, length), valid

    def chunk_rows(self, rows: torch.Tensor, chunk: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows ``[B, chunk]`` of ``a_t .. a_{t+chunk-1}`` (padded with the last action) and their mask."""
        step = self.row_step[rows][:, None] + torch.arange(chunk)[None]
        length = self.row_length[rows][:, None]
        mask = step < length
        step = torch.minimum(step, length - 1)
        return self.row_start[rows][:, None] + step, mask

    def batch(self, rows: torch.Tensor, *, gap: int = 4, chunk: int = 4) -> TensorDict:
        """The training batch for step rows ``rows`` (``[B]`` indices into ``steps``).

        Returns:
            TensorDict ``[B]`` with image, state, instruction tokens, action chunk,
            chunk mask, future image and ``FUTURE_VALID_KEY``.
        """
        rows = torch.as_tensor(rows, dtype=torch.long)
        if gap < 0 or chunk < 1:
            raise ValueError(f"gap={gap} must be >= 0 and chunk={chunk} >= 1")
        if not bool(self.steps["has_action"][rows].all()):
            raise ValueError("batch: some rows are final frames without an action (use action_rows)")
        cur = self.steps[rows]
        future, fvalid = self.future_rows(rows, gap)
        crow, cmask = self.chunk_rows(rows, chunk)
        actions = self.steps["action"][crow.reshape(-1)].reshape(*crow.shape, -1)
        return TensorDict(
            {
                K.IMAGE_KEY: cur[K.IMAGE_KEY],
                K.STATE_KEY: cur[K.STATE_KEY].float(),
                K.INSTRUCTION_TOKENS_KEY: cur[K.INSTRUCTION_TOKENS_KEY].long(),
                K.ACTION_CHUNK_KEY: actions.float(),
                CHUNK_MASK_KEY: cmask,
                FUTURE_IMAGE_KEY: self.steps[K.IMAGE_KEY][future],
                FUTURE_VALID_KEY: fvalid,
                "episode": cur["episode"],
                "step": cur["step"],
            },
            batch_size=[rows.numel()],
        )


class EpisodeSampler:
    """Deterministic batches of transition rows: a pure function of ``(seed, step)``.

    Epoch ``e`` is a permutation of the dataset's action rows drawn from a
    generator seeded with ``(seed, e)``; batch ``s`` takes the slice at
    ``s * batch_size`` of the concatenated epochs (without replacement within
    an epoch). Resuming at step ``s`` therefore reproduces the uninterrupted
    run's batches exactly, with no sampler state to save.

    Args:
        dataset: the dataset to draw from.
        batch_size: rows per batch.
        seed: the data-order seed.

    Examples:
        >>> class _Rows:  # any object with ``action_rows``
        ...     action_rows = torch.arange(10)
        >>> s = EpisodeSampler(_Rows(), batch_size=4, seed=0)
        >>> torch.equal(s.rows(3), EpisodeSampler(_Rows(), batch_size=4, seed=0).rows(3))
        True
    """

    def __init__(self, dataset: DemoDataset, batch_size: int, seed: int = 0):
        if batch_size < 1:
            raise ValueError(f"batch_size={batch_size} must be >= 1")
        self.dataset = dataset
        self.batch_size = batch_size
        self.seed = int(seed)
        self._cache: dict[int, torch.Tensor] = {}

    def _epoch(self, epoch: int) -> torch.Tensor:
        if epoch not in self._cache:
            if len(self._cache) > 2:
                self._cache.clear()
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
            rows = self.dataset.action_rows
            self._cache[epoch] = rows[torch.randperm(rows.numel(), generator=g)]
        return self._cache[epoch]

    def rows(self, step: int) -> torch.Tensor:
        """Row indices ``[batch_size]`` of batch ``step``."""
        n = int(self.dataset.action_rows.numel())
        if n == 0:
            raise ValueError("EpisodeSampler: the dataset has no transitions")
        start = step * self.batch_size
        out = []
        while len(out) < self.batch_size:
            epoch, offset = divmod(start + len(out), n)
            perm = self._epoch(epoch)
            out.extend(perm[offset : offset + self.batch_size - len(out)].tolist())
        return torch.tensor(out, dtype=torch.long)


def split_episodes(dataset: DemoDataset, held_out: float, seed: int = 0) -> tuple[list[int], list[int]]:
    """Split episode indices into (train, held-out), stratified by task, deterministically.

    Examples:
        >>> class _D:
        ...     all_episodes = [{"task": "a"}] * 10
        >>> train, held = split_episodes(_D(), 0.2)
        >>> len(train), len(held)
        (8, 2)
    """
    if not 0 <= held_out < 1:
        raise ValueError(f"held_out={held_out} must be in [0, 1)")
    by_task: dict[str, list[int]] = {}
    for i, e in enumerate(dataset.all_episodes):
        by_task.setdefault(e["task"], []).append(i)
    g = torch.Generator().manual_seed(seed)
    train: list[int] = []
    held: list[int] = []
    for task in sorted(by_task):
        idx = by_task[task]
        perm = torch.randperm(len(idx), generator=g).tolist()
        k = int(round(held_out * len(idx)))
        held += [idx[p] for p in perm[:k]]
        train += [idx[p] for p in perm[k:]]
    return sorted(train), sorted(held)
