"""Which episodes run, and on which env: split resolution, selection, assignment, the noise seed."""

from __future__ import annotations

import dataclasses
import hashlib
import logging
from collections.abc import Sequence
from typing import Any

from t3vf_rl.eval.suites import EvalEpisode
from t3vf_rl.validation import ConfigError, did_you_mean

__all__ = ["resolve_split", "select_episodes", "assign_episodes", "policy_seed"]

logger = logging.getLogger(__name__)


def resolve_split(config: Any, suite: Any) -> Any:
    """``config`` with ``split`` replaced by the suite's set holding ``config.dimensions`` (if it has one).

    A suite may offer ``split_for(split, dimensions)`` (the tabletop suite maps
    ``eval`` to ``eval-dynamics`` for ``--dimensions gain``); the run's config
    then records the split that actually ran.

    Examples:
        >>> from t3vf_rl.eval.config import EvalConfig
        >>> from t3vf_rl.eval.suites import TabletopSuite
        >>> resolve_split(EvalConfig(dimensions=("bias",)), TabletopSuite()).split
        'eval-dynamics'
    """
    pick = getattr(suite, "split_for", None)
    split = config.split if pick is None else pick(config.split, tuple(config.dimensions))
    if split == config.split:
        return config
    logger.info("--dimensions %s: running split %r instead of %r", list(config.dimensions), split, config.split)
    return dataclasses.replace(config, split=split)


def select_episodes(
    episodes: Sequence[EvalEpisode],
    *,
    dimensions: Sequence[str] = (),
    levels: Sequence[int] = (),
    tasks: Sequence[str] = (),
    per_dimension: int = 0,
) -> list[EvalEpisode]:
    """Filter, then keep ``per_dimension`` episodes of each dimension balanced over (task, level).

    Within a dimension the groups (task, level) are visited round-robin along
    diagonals (task i with level i, i+1, ...), so a small subset covers as many
    tasks *and* levels as it can. ``per_dimension = 0`` keeps everything. The result is grouped by
    dimension (in order of appearance) and is deterministic.

    Examples:
        >>> eps = [EvalEpisode(t, "light", lv, s, 0) for t in "abc" for lv in (1, 2, 3) for s in range(3)]
        >>> [(e.task, e.level) for e in select_episodes(eps, per_dimension=4)]
        [('a', 1), ('b', 2), ('c', 3), ('a', 2)]
    """
    known = {
        "dimension": sorted({e.dimension for e in episodes}),
        "level": sorted({e.level for e in episodes}),
        "task": sorted({e.task for e in episodes}),
    }
    for arg, values, name in (("--dimensions", dimensions, "dimension"), ("--tasks", tasks, "task")):
        for v in values:
            if v not in known[name]:
                raise ConfigError(f"{arg}: invalid value {v!r}{did_you_mean(v, known[name])} "
                                  f"(this split has {known[name]})")
    for lv in levels:
        if lv not in known["level"]:
            raise ConfigError(f"--levels: invalid value {lv!r} (this split has levels {known['level']})")
    kept = [e for e in episodes if (not dimensions or e.dimension in dimensions)
            and (not levels or e.level in levels) and (not tasks or e.task in tasks)]
    by_dim: dict[str, dict[tuple[str, int], list[EvalEpisode]]] = {}
    for e in kept:
        by_dim.setdefault(e.dimension, {}).setdefault((e.task, e.level), []).append(e)
    out: list[EvalEpisode] = []
    for groups in by_dim.values():
        tasks_seen = list(dict.fromkeys(t for t, _ in groups))
        levels_seen = list(dict.fromkeys(lv for _, lv in groups))
        # visit (task, level) along diagonals: the first picks differ in task *and* level
        diagonal = {g: ((levels_seen.index(g[1]) - tasks_seen.index(g[0])) % len(levels_seen),
                        tasks_seen.index(g[0])) for g in groups}
        queues = [list(groups[g]) for g in sorted(groups, key=diagonal.__getitem__)]
        total = sum(len(q) for q in queues)
        want = total if per_dimension == 0 else min(per_dimension, total)
        taken = 0
        while taken < want:
            for q in queues:
                if q and taken < want:
                    out.append(q.pop(0))
                    taken += 1
    return out


def assign_episodes(episodes: Sequence[EvalEpisode], num_envs: int) -> list[list[EvalEpisode]]:
    """Episode j -> env ``j % num_envs`` (order kept): the same assignment for every method.

    Examples:
        >>> eps = [EvalEpisode("t", "d", 1, s, s) for s in range(5)]
        >>> [[e.seed for e in lst] for lst in assign_episodes(eps, 2)]
        [[0, 2, 4], [1, 3]]
    """
    return [list(episodes[i::num_envs]) for i in range(num_envs)]


def policy_seed(episode: EvalEpisode, run_seed: int) -> int:
    """The seed of an episode's action noise: a hash of its key and the run seed (63 bits).

    Examples:
        >>> ep = EvalEpisode("lift_red", "camera", 3, 7, 0)
        >>> policy_seed(ep, 0) == policy_seed(ep, 0) != policy_seed(ep, 1)
        True
    """
    digest = hashlib.blake2b(f"{episode.key}|{run_seed}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)
