"""Which episodes run, and on which env: split resolution, selection, assignment, the noise seed."""

from __future__ import annotations

import dataclasses
import hashlib
import logging
from collections.abc import Sequence
from typing import Any

from t3vf_rl._selection import select_episodes  # the one selection (shared with envs), re-exported
from t3vf_rl.eval.suites import EvalEpisode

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
