"""Per-episode records: their fields and the resumable append-only JSONL (:class:`RecordStore`)."""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

__all__ = ["RECORD_FIELDS", "RecordStore", "episode_record", "append_records"]

logger = logging.getLogger(__name__)

#: Fields of every per-episode record (one JSON object per line of ``episodes.jsonl``).
RECORD_FIELDS: tuple[str, ...] = (
    "method", "key", "task", "dimension", "level", "seed", "success", "steps", "wall_time",
    "updates", "skipped_updates", "accept_rate", "ttt_loss", "update_time", "env", "index",
)

# ------------------------------------------------------------------------------------------ records
class RecordStore:
    """Append-only JSONL of episode records, keyed by ``(method, key)``; survives being killed.

    Each record is one line, flushed and fsync'ed before :meth:`append`
    returns. On load, a torn last line (the process died mid-write) is
    dropped, and a key seen twice keeps its first record: nothing is lost or
    counted twice.

    Examples:
        >>> import tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "episodes.jsonl")
        >>> store = RecordStore(path)
        >>> store.append({"method": "base", "key": "a", "success": True})
        >>> RecordStore(path).done()
        {('base', 'a')}
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.records: dict[tuple[str, str], dict[str, Any]] = {}
        if self.path.exists():
            self._load()

    def _load(self) -> None:
        raw = self.path.read_bytes()
        lines = raw.split(b"\n")
        good_bytes = 0
        for i, line in enumerate(lines):
            if not line.strip():
                good_bytes += len(line) + (1 if i < len(lines) - 1 else 0)
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                if i == len(lines) - 1:  # torn final write: drop it
                    logger.warning("%s: dropping a torn last line (%d bytes)", self.path, len(line))
                    break
                raise ValueError(f"{self.path}:{i + 1}: not a JSON record") from None
            if i == len(lines) - 1:  # complete JSON but no newline: keep, and terminate the line
                good_bytes += len(line)
                self.records.setdefault((rec["method"], rec["key"]), rec)
                with self.path.open("ab") as f:
                    f.write(b"\n")
                good_bytes += 1
                break
            good_bytes += len(line) + 1
            self.records.setdefault((rec["method"], rec["key"]), rec)
        if good_bytes < len(raw):
            with self.path.open("r+b") as f:
                f.truncate(good_bytes)

    def done(self) -> set[tuple[str, str]]:
        return set(self.records)

    def append(self, record: dict[str, Any]) -> None:
        key = (record["method"], record["key"])
        if key in self.records:
            logger.warning("record %s already stored; not appended twice", key)
            return
        self.records[key] = record
        with self.path.open("a") as f:
            f.write(json.dumps(record, allow_nan=True) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def __len__(self) -> int:
        return len(self.records)

    def all(self) -> list[dict[str, Any]]:
        return list(self.records.values())


def _clean(value: Any) -> Any:
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def episode_record(method: str, episode: Any, stats: dict[str, Any]) -> dict[str, Any]:
    """The record of one finished episode: the method, the episode's identity, its stats (NaN -> ``None``).

    Examples:
        >>> from t3vf_rl.eval.suites import EvalEpisode
        >>> rec = episode_record("base", EvalEpisode("t", "d", 1, 2, 0), {"success": 1, "ttt_loss": float("nan")})
        >>> rec["key"], rec["success"], rec["ttt_loss"]
        ('t/d/1/2', True, None)
    """
    record = {"method": method, **episode.info(),
              **{k: _clean(v) for k, v in stats.items() if k != "episode_id"}}
    record["success"] = bool(record["success"])
    return record


def append_records(
    store: RecordStore,
    items: Iterable[tuple[dict[str, Any], Any]],
    *,
    on_record: Callable[[dict[str, Any]], None] | None = None,
    on_video: Callable[[dict[str, Any], Any], None] | None = None,
    stop_after: int | None = None,
) -> int:
    """Append each new ``(record, frames)`` of ``items`` to ``store``; returns how many were new.

    A record already stored (re-sent after a worker restart) is skipped and not
    counted. ``on_record`` gets every new record, ``on_video`` each new one with
    frames; ``stop_after`` stops after that many new records (``None``: all).

    Examples:
        >>> import tempfile, os
        >>> store = RecordStore(os.path.join(tempfile.mkdtemp(), "episodes.jsonl"))
        >>> recs = [({"method": "base", "key": k}, None) for k in "aab"]
        >>> append_records(store, recs), len(store)
        (2, 2)
    """
    new = 0
    for record, frames in items:
        if (record["method"], record["key"]) in store.records:
            continue
        store.append(record)
        new += 1
        if on_record is not None:
            on_record(record)
        if frames is not None and on_video is not None:
            on_video(record, frames)
        if stop_after is not None and new >= stop_after:
            break
    return new
