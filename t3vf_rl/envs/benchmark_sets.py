"""Named, fixed episode sets: the benchmark definition.

A set is a plain list of :class:`EpisodeSpec`; building it involves no
randomness, so two runs of the same set evaluate exactly the same episodes
(the episode seed fixes everything else, see :mod:`~t3vf_rl.envs.perturbations`).

Seeds are disjoint between uses:

============================ ============ =============================================
set                          seeds        content
============================ ============ =============================================
``eval``                     0-19         7 dims x 8 tasks x 5 levels x 4 seeds = 1120
                                          (160 per dimension), eval pool; level L uses
                                          seeds 4(L-1)..4(L-1)+3
``eval-<dim>``               0-19         the ``<dim>`` slice of ``eval``
``clean``                    0-19         8 tasks x 20 seeds = 160: the clean episode
                                          of every (task, seed) of ``eval`` (paired)
``validation``               50000-50019  8 tasks x 20 clean seeds = 160
``validation-perturbed``     50000-50039  7 dims x 8 tasks x 5 levels x 1 seed, *train*
                                          pool (model selection never sees eval pools)
``validation-<dim>``         50000-50039  the ``<dim>`` slice of ``validation-perturbed``
``train-clean``              100000-      8 tasks x 1000 seeds = 8000 clean episodes
``train-perturbed``          200000-      7 dims x 8 tasks x 5 levels x 25 seeds, train pool
``train-<dim>``              200000-      the ``<dim>`` slice of ``train-perturbed``
``*-dynamics``, ``*-<dyn>``  20000-20019, the dynamics family (gain, bias, rotation): see
                             60000-60019, :mod:`~t3vf_rl.envs.dynamics_sets`
                             300000-
============================ ============ =============================================

Examples:
    >>> from t3vf_rl.envs import get_episode_set, select_episodes
    >>> eval_set = get_episode_set("eval")
    >>> len(select_episodes(eval_set, dimensions="camera"))
    160
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence

from t3vf_rl._selection import select_episodes  # the one selection (torch-free), re-exported here
from t3vf_rl.envs.dynamics_sets import dynamics_set_builders
from t3vf_rl.envs.perturbations import DIMENSIONS, LEVELS, EpisodeSpec
from t3vf_rl.envs.tasks import TASKS

__all__ = ["get_episode_set", "select_episodes", "EPISODE_SET_NAMES"]

_EVAL_SEEDS_PER_LEVEL = 4
_CLEAN_SEEDS = 20
_VAL_BASE, _TRAIN_CLEAN_BASE, _TRAIN_PERT_BASE = 50_000, 100_000, 200_000
_TRAIN_CLEAN_SEEDS, _TRAIN_PERT_SEEDS = 1000, 25


def _perturbed(
    dims: Sequence[str], seeds_per_level: int, base: int, pool: str | None
) -> list[EpisodeSpec]:
    return [
        EpisodeSpec(task, dim, level, base + seeds_per_level * (level - 1) + s, pool)
        for dim in dims
        for task in TASKS
        for level in LEVELS
        for s in range(seeds_per_level)
    ]


def _clean(n_seeds: int, base: int) -> list[EpisodeSpec]:
    return [EpisodeSpec(task, "clean", 0, base + s) for task in TASKS for s in range(n_seeds)]


def _builders() -> dict[str, callable]:
    b = {
        "eval": lambda: _perturbed(DIMENSIONS, _EVAL_SEEDS_PER_LEVEL, 0, "eval"),
        "clean": lambda: _clean(_CLEAN_SEEDS, 0),
        "validation": lambda: _clean(_CLEAN_SEEDS, _VAL_BASE),
        "validation-perturbed": lambda: _perturbed(DIMENSIONS, 1, _VAL_BASE, "train"),
        "train-clean": lambda: _clean(_TRAIN_CLEAN_SEEDS, _TRAIN_CLEAN_BASE),
        "train-perturbed": lambda: _perturbed(
            DIMENSIONS, _TRAIN_PERT_SEEDS, _TRAIN_PERT_BASE, "train"
        ),
    }
    for d in DIMENSIONS:
        b[f"eval-{d}"] = lambda d=d: _perturbed((d,), _EVAL_SEEDS_PER_LEVEL, 0, "eval")
        b[f"validation-{d}"] = lambda d=d: _perturbed((d,), 1, _VAL_BASE, "train")
        b[f"train-{d}"] = lambda d=d: _perturbed((d,), _TRAIN_PERT_SEEDS, _TRAIN_PERT_BASE, "train")
    b.update(dynamics_set_builders())
    return b


_BUILDERS = _builders()
#: Every valid set name.
EPISODE_SET_NAMES: tuple[str, ...] = tuple(_BUILDERS)


def get_episode_set(name: str) -> list[EpisodeSpec]:
    """The named fixed episode list (a fresh list each call).

    Raises:
        ValueError: for an unknown name, with did-you-mean suggestions.
    """
    try:
        builder = _BUILDERS[name]
    except (KeyError, TypeError):
        close = difflib.get_close_matches(str(name), EPISODE_SET_NAMES, n=3)
        hint = f" Did you mean {close}?" if close else ""
        raise ValueError(
            f"Unknown episode set {name!r}.{hint} Expected one of {list(EPISODE_SET_NAMES)}."
        ) from None
    return builder()
