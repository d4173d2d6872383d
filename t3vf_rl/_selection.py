"""The one episode selection: filter by dimension, level and task, optionally balanced per dimension.

Torch-free and suite-agnostic (it reads ``task``, ``dimension`` and ``level``
attributes), so the envs' benchmark sets (:mod:`t3vf_rl.envs.benchmark_sets`)
and the evaluator (:mod:`t3vf_rl.eval.selection`) share it without importing
each other; both re-export it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

from t3vf_rl.validation import ConfigError, did_you_mean

__all__ = ["select_episodes"]

#: An episode of any suite (``task``, ``dimension`` and ``level`` attributes).
E = TypeVar("E")


def select_episodes(
    episodes: Sequence[E],
    *,
    dimensions: str | Sequence[str] = (),
    levels: int | Sequence[int] = (),
    tasks: str | Sequence[str] = (),
    per_dimension: int | None = None,
) -> list[E]:
    """Filter ``episodes``; with ``per_dimension``, keep that many of each dimension balanced over (task, level).

    The one episode selection of the package: any episodes with ``task``,
    ``dimension`` and ``level`` (the tabletop :class:`EpisodeSpec`, the
    evaluator's ``EvalEpisode`` of any suite). A value the episodes do not hold
    is refused (:class:`~t3vf_rl.validation.ConfigError` naming the option, with
    a suggestion). ``dimensions``, ``levels`` and ``tasks`` take one value or several.

    ``per_dimension=None`` keeps every match in order. An int keeps that many
    of each dimension (0: all of them), visiting the groups (task, level) of a
    dimension round-robin along diagonals (task i with level i, i+1, ...), so a
    small subset covers as many tasks *and* levels as it can; the result is then
    grouped by dimension (in order of appearance) and is deterministic.

    Examples:
        >>> from collections import namedtuple
        >>> Ep = namedtuple("Ep", "task dimension level seed")
        >>> eps = [Ep(t, "light", lv, s) for t in "abc" for lv in (1, 2, 3) for s in range(3)]
        >>> [(e.task, e.level) for e in select_episodes(eps, per_dimension=4)]
        [('a', 1), ('b', 2), ('c', 3), ('a', 2)]
        >>> [e.seed for e in select_episodes(eps, tasks="b", levels=[2, 3])]  # per_dimension=None: order kept
        [0, 1, 2, 0, 1, 2]
        >>> select_episodes(eps, dimensions="lihgt")
        Traceback (most recent call last):
        ...
        t3vf_rl.validation.ConfigError: --dimensions: invalid value 'lihgt'; did you mean 'light'? (this split has ['light'])
    """
    dims, lvls, tsks = _as_tuple(dimensions), _as_tuple(levels), _as_tuple(tasks)
    _check_selection(episodes, dims, lvls, tsks)
    kept = [e for e in episodes if (not dims or e.dimension in dims)
            and (not lvls or e.level in lvls) and (not tsks or e.task in tsks)]
    return kept if per_dimension is None else _balanced(kept, per_dimension)


def _as_tuple(value: object) -> tuple:
    return (value,) if isinstance(value, (str, int)) else tuple(value)


def _check_selection(episodes: Sequence[E], dims: tuple, levels: tuple, tasks: tuple) -> None:
    known = {
        "dimension": sorted({e.dimension for e in episodes}),
        "level": sorted({e.level for e in episodes}),
        "task": sorted({e.task for e in episodes}),
    }
    for arg, values, name in (("--dimensions", dims, "dimension"), ("--tasks", tasks, "task")):
        for v in values:
            if v not in known[name]:
                raise ConfigError(f"{arg}: invalid value {v!r}{did_you_mean(v, known[name])} "
                                  f"(this split has {known[name]})")
    for lv in levels:
        if lv not in known["level"]:
            raise ConfigError(f"--levels: invalid value {lv!r} (this split has levels {known['level']})")


def _balanced(kept: list[E], per_dimension: int) -> list[E]:
    by_dim: dict[str, dict[tuple[str, int], list[E]]] = {}
    for e in kept:
        by_dim.setdefault(e.dimension, {}).setdefault((e.task, e.level), []).append(e)
    out: list[E] = []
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
