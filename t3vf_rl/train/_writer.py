"""The dataset writer of :mod:`t3vf_rl.train.collect`: episodes -> ``steps/`` memmap + ``episodes.jsonl`` + ``meta.json``.

Everything is written under ``<output>.tmp-<uuid>`` (same filesystem) and
renamed to ``output`` at the end, so an interrupted run leaves only that temp
directory, never a partial ``output`` (the on-disk layout: :mod:`t3vf_rl.train.collect`).

Examples:
    >>> import tempfile
    >>> tmp = tempfile.TemporaryDirectory()
    >>> ep = TensorDict({"action": torch.zeros(3, 4), "success": torch.tensor([False, True, True])}, [3])
    >>> meta = write_dataset(f"{tmp.name}/d", [(EpisodeInfo("count"), "count", ep)], capacity=8,
    ...                      tasks=["count"], dimensions=["none"])
    >>> meta["num_episodes"], meta["num_rows"], meta["num_transitions"]
    (1, 3, 2)
    >>> tmp.cleanup()
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["FORMAT_VERSION", "STEP_FIELDS", "EpisodeInfo", "write_dataset"]

logger = logging.getLogger(__name__)

#: Bumped whenever the on-disk layout changes.
FORMAT_VERSION: int = 1

#: Per-row fields of ``steps/`` (besides image/state/tokens/action under their VLA keys).
STEP_FIELDS: tuple[str, ...] = (
    "episode",  # int64: index of the episode in episodes.jsonl
    "step",  # int64: t within the episode (0..T)
    "has_action",  # bool: False on the final frame of an episode
    "success",  # bool: the env reported success after this row's action
    "task",  # int64: index into meta["tasks"]
    "dimension",  # int64: index into meta["dimensions"] (0 = clean)
    "level",  # int64: perturbation level (0 = clean)
)


@dataclass
class EpisodeInfo:
    """Metadata of one episode to collect (what ``episodes.jsonl`` records).

    Attributes:
        task: task name.
        dimension: perturbation dimension (``"none"`` for clean).
        level: perturbation level (0 for clean).
        seed: episode seed.
        extra: free-form JSON-able metadata.
    """

    task: str
    dimension: str = "none"
    level: int = 0
    seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


class _Rows:
    """The episodes kept so far: a memmap laid out like the first episode, sized for ``capacity`` rows."""

    def __init__(self, path: Path, capacity: int, tasks: Sequence[str], dimensions: Sequence[str]):
        self.path, self.capacity = path, capacity
        self.task_index = {t: i for i, t in enumerate(tasks)}
        self.dim_index = {d: i for i, d in enumerate(dimensions)}
        self.buffer: TensorDictBase | None = None
        self.cursor = self.kept = self.dropped = 0
        self.lines: list[dict[str, Any]] = []

    def add(self, info: EpisodeInfo, text: str, ep: TensorDict, keep_failures: bool) -> None:
        ok = bool(ep["success"].any())
        if not ok and not keep_failures:
            self.dropped += 1
            return
        t = ep.batch_size[0]
        ep = ep.clone()
        ep["episode"] = torch.full((t,), self.kept, dtype=torch.long)
        ep["task"] = torch.full((t,), self.task_index[info.task], dtype=torch.long)
        ep["dimension"] = torch.full((t,), self.dim_index[info.dimension], dtype=torch.long)
        ep["level"] = torch.full((t,), int(info.level), dtype=torch.long)
        if self.buffer is None:
            # memmap files sized for `capacity` rows (sparse on disk), written in place, trimmed at the end
            self.buffer = ep[0].expand(self.capacity).memmap_like(self.path)
        if self.cursor + t > self.capacity:
            raise ValueError(f"capacity={self.capacity} rows is too small (episode {self.kept} ends at "
                             f"{self.cursor + t})")
        self.buffer[self.cursor : self.cursor + t] = ep
        self.lines.append({"episode": self.kept, "start": self.cursor, "length": t - 1, "success": ok,
                           "task": info.task, "dimension": info.dimension, "level": int(info.level),
                           "seed": int(info.seed), "instruction": text, **info.extra})
        self.cursor += t
        self.kept += 1

    def write_steps(self, steps: Path) -> None:
        """The kept rows as ``steps/`` (trimmed to the rows written); the sized buffer is deleted."""
        if self.buffer is None:
            raise RuntimeError("write_dataset: no episode was kept (every expert episode failed?)")
        self.buffer[: self.cursor].memmap(steps, copy_existing=True)
        self.buffer = None  # releases the memmap before its files go
        shutil.rmtree(self.path)


def _replace(tmp: Path, output: Path) -> None:
    """Rename the finished ``tmp`` to ``output``; an old ``output`` is moved aside first, deleted last."""
    old = None
    if output.exists():  # moved aside, not deleted in place: a failed delete never leaves half a dataset
        old = output.parent / f".{output.name}.old-{uuid.uuid4().hex[:8]}"
        os.replace(output, old)
    try:
        os.replace(tmp, output)
    except BaseException:
        if old is not None:
            os.replace(old, output)  # the previous dataset back in place
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def write_dataset(
    output: str | os.PathLike,
    episodes: Iterable[tuple[EpisodeInfo, str, TensorDict]],
    *,
    capacity: int,
    tasks: Sequence[str],
    dimensions: Sequence[str],
    config: dict[str, Any] | None = None,
    keep_failures: bool = False,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Stream ``(info, instruction, episode)`` triples into a dataset at ``output``, atomically.

    Everything is written under ``<output>.tmp-<uuid>`` (same filesystem) and
    renamed to ``output`` at the end; an interrupted run leaves only that temp
    directory, never a partial ``output``.

    Args:
        output: final dataset directory (must not exist unless ``overwrite``).
        episodes: episodes as yielded by :func:`~t3vf_rl.train.collect.rollout_episodes`, with their info.
        capacity: upper bound on the total rows (pre-allocated, sparse on disk).
        tasks: task vocabulary (row ``task`` is an index into it).
        dimensions: dimension vocabulary; ``dimensions[0]`` should be ``"none"``.
        config: JSON-able collection config, stored in ``meta.json``.
        keep_failures: also keep episodes without success (default: drop them).
        overwrite: replace an existing ``output``.

    Returns:
        the ``meta.json`` content.
    """
    output = Path(output)
    if output.exists() and not overwrite:
        raise FileExistsError(f"output={str(output)!r} exists; pass overwrite=True (--overwrite) to replace it")
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = output.parent / f".{output.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    rows = _Rows(tmp / "buffer", capacity, tasks, dimensions)
    start_time = time.time()
    try:
        for info, text, ep in episodes:
            rows.add(info, text, ep, keep_failures)
        rows.write_steps(tmp / "steps")
        meta = {
            "format_version": FORMAT_VERSION,
            "num_episodes": rows.kept,
            "num_dropped": rows.dropped,
            "num_rows": rows.cursor,
            "num_transitions": rows.cursor - rows.kept,
            "tasks": list(tasks),
            "dimensions": list(dimensions),
            "fields": STEP_FIELDS,
            "wall_time_s": round(time.time() - start_time, 1),
            "config": config or {},
        }
        with open(tmp / "episodes.jsonl", "w") as f:
            for line in rows.lines:
                f.write(json.dumps(line) + "\n")
        with open(tmp / "meta.json", "w") as f:
            json.dump(meta, f, indent=2)
        _replace(tmp, output)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    logger.info("wrote %d episodes (%d rows, %d dropped) to %s", rows.kept, rows.cursor, rows.dropped, output)
    return meta
