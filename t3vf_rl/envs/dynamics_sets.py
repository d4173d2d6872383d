"""The named episode sets of the dynamics family (:mod:`~t3vf_rl.envs.dynamics`).

A second benchmark beside the visual one, with seeds disjoint from every
visual set (see the table in :mod:`~t3vf_rl.envs.benchmark_sets`):

=============================== ============= ==========================================
set                             seeds         content
=============================== ============= ==========================================
``eval-dynamics``               20000-20019   4 dims x 8 tasks x 5 levels x 4 seeds = 640
                                              (160 per dimension), eval pool; level L
                                              uses seeds 20000+4(L-1)..+3
``eval-<dyn>``                  20000-20019   the ``<dyn>`` slice of ``eval-dynamics``
``clean-dynamics``              20000-20019   8 tasks x 20 seeds = 160: the clean episode of
                                              every (task, seed) of ``eval-dynamics`` (paired;
                                              a shifted episode starts pixel-identical to it)
``validation-dynamics``         60000-60019   like ``eval-dynamics``, *train* pool (model
                                              selection never sees eval magnitudes)
``validation-<dyn>``            60000-60019   the ``<dyn>`` slice of ``validation-dynamics``
``clean-validation-dynamics``   60000-60019   the clean pair of ``validation-dynamics``
``train-dynamics``              300000-300124 4 dims x 8 tasks x 5 levels x 25 seeds, train pool
``train-<dyn>``                 300000-300124 the ``<dyn>`` slice of ``train-dynamics``
=============================== ============= ==========================================

Validation has 4 seeds per (task, level), not the visual family's 1, so that a
per-dimension paired comparison on it (160 episodes) can reach p < 0.05.

Examples:
    >>> from t3vf_rl.envs import get_episode_set
    >>> len(get_episode_set("eval-dynamics")), len(get_episode_set("validation-latency"))
    (640, 160)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from t3vf_rl.envs.dynamics import DYNAMICS_DIMENSIONS
from t3vf_rl.envs.perturbations import LEVELS, EpisodeSpec
from t3vf_rl.envs.tasks import TASKS

__all__ = [
    "dynamics_set_builders",
    "dynamics_split_for",
    "DYNAMICS_SPLIT_OF",
    "DYNAMICS_EVAL_BASE",
    "DYNAMICS_VAL_BASE",
    "DYNAMICS_TRAIN_BASE",
]

DYNAMICS_EVAL_BASE, DYNAMICS_VAL_BASE, DYNAMICS_TRAIN_BASE = 20_000, 60_000, 300_000
_SEEDS_PER_LEVEL, _TRAIN_SEEDS_PER_LEVEL = 4, 25
#: The visual family's perturbed sets -> their dynamics counterparts (same role, same pool).
DYNAMICS_SPLIT_OF: dict[str, str] = {
    "eval": "eval-dynamics",
    "validation-perturbed": "validation-dynamics",
    "train-perturbed": "train-dynamics",
}


def _shifted(dims: Sequence[str], per_level: int, base: int, pool: str) -> list[EpisodeSpec]:
    return [
        EpisodeSpec(task, dim, level, base + per_level * (level - 1) + s, pool)
        for dim in dims
        for task in TASKS
        for level in LEVELS
        for s in range(per_level)
    ]


def _clean(base: int) -> list[EpisodeSpec]:
    n = _SEEDS_PER_LEVEL * len(LEVELS)
    return [EpisodeSpec(task, "clean", 0, base + s) for task in TASKS for s in range(n)]


def dynamics_set_builders() -> dict[str, Callable[[], list[EpisodeSpec]]]:
    """Set name -> builder of the dynamics sets (merged into the suite's named sets)."""
    dyn = DYNAMICS_DIMENSIONS
    b: dict[str, Callable[[], list[EpisodeSpec]]] = {
        "eval-dynamics": lambda: _shifted(dyn, _SEEDS_PER_LEVEL, DYNAMICS_EVAL_BASE, "eval"),
        "clean-dynamics": lambda: _clean(DYNAMICS_EVAL_BASE),
        "validation-dynamics": lambda: _shifted(dyn, _SEEDS_PER_LEVEL, DYNAMICS_VAL_BASE, "train"),
        "clean-validation-dynamics": lambda: _clean(DYNAMICS_VAL_BASE),
        "train-dynamics": lambda: _shifted(dyn, _TRAIN_SEEDS_PER_LEVEL, DYNAMICS_TRAIN_BASE, "train"),
    }
    for d in dyn:
        b[f"eval-{d}"] = lambda d=d: _shifted((d,), _SEEDS_PER_LEVEL, DYNAMICS_EVAL_BASE, "eval")
        b[f"validation-{d}"] = lambda d=d: _shifted((d,), _SEEDS_PER_LEVEL, DYNAMICS_VAL_BASE, "train")
        b[f"train-{d}"] = lambda d=d: _shifted(
            (d,), _TRAIN_SEEDS_PER_LEVEL, DYNAMICS_TRAIN_BASE, "train"
        )
    return b


def dynamics_split_for(split: str, dimensions: Sequence[str]) -> str:
    """The set to run for ``dimensions``: ``split``, or its dynamics counterpart when only dynamics dims are asked.

    So ``t3vf-rl eval --dimensions latency`` (split ``eval``) runs ``eval-dynamics``'s
    latency episodes, and ``diagnose --dimensions bias`` (split
    ``validation-perturbed``) runs ``validation-dynamics``'s.

    Raises:
        ValueError: when visual and dynamics dimensions are asked of a split that
            has a counterpart (they live in different sets: run them separately).

    Examples:
        >>> dynamics_split_for("eval", ["latency", "rotation"]), dynamics_split_for("eval", ["camera"])
        ('eval-dynamics', 'eval')
    """
    dyn = [d for d in dimensions if d in DYNAMICS_DIMENSIONS]
    if split not in DYNAMICS_SPLIT_OF or not dyn:
        return split
    visual = [d for d in dimensions if d not in DYNAMICS_DIMENSIONS]
    if visual:
        raise ValueError(
            f"visual dimensions {visual} and dynamics dimensions {dyn} live in different sets "
            f"({split!r} and {DYNAMICS_SPLIT_OF[split]!r}); run them separately"
        )
    return DYNAMICS_SPLIT_OF[split]
