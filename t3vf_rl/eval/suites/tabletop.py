"""The MuJoCo tabletop suite of :mod:`t3vf_rl.envs` as an evaluation :class:`~t3vf_rl.eval.suites.Suite`."""

from __future__ import annotations

import functools
import operator
from collections.abc import Sequence

import torch

from t3vf_rl.eval.suites._base import EvalEpisode
from t3vf_rl.validation import ConfigError, did_you_mean

__all__ = ["TabletopSuite", "first_frames"]


def first_frames(specs: Sequence, *, image_size: int = 64) -> torch.Tensor:
    """The reset frame of each episode spec, uint8 ``[M, 3, H, W]`` (one simulator, rendered in order)."""
    import numpy as np

    from t3vf_rl.envs.tabletop import TabletopSim

    sim = TabletopSim(image_size=image_size, pool="train")  # a spec's own pool wins over this default
    try:
        frames = np.stack([sim.reset(e)["image"] for e in specs])
    finally:
        sim.close()
    return torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous()


@functools.lru_cache(maxsize=2)
def _familiarity_frames(image_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    from t3vf_rl.envs import get_episode_set

    reference = [e for e in get_episode_set("train-clean") if e.seed % 16 == 0]
    calibration = get_episode_set("validation") + get_episode_set("clean-validation-dynamics")
    return first_frames(reference, image_size=image_size), first_frames(calibration, image_size=image_size)


class TabletopSuite:
    """The MuJoCo tabletop suite of :mod:`t3vf_rl.envs` (imported lazily).

    Examples:
        >>> suite = TabletopSuite()
        >>> len(suite.episodes("eval"))
        1120
    """

    name = "tabletop"
    calibration_split = "validation-perturbed"
    shares_episodes = True
    #: metres of hand travel per unit action (``envs.experts.MAX_DELTA``; literal: no env import here),
    #: for the videos' command-vs-motion panel
    action_scale = 0.025

    @property
    def shapes(self):
        """State, action and image sides of the tabletop envs (:mod:`t3vf_rl.envs.shapes`), no env built."""
        from t3vf_rl.envs.shapes import SuiteShapes
        from t3vf_rl.envs.tabletop import ACTION_DIM, MAX_IMAGE_SIZE, STATE_DIM

        return SuiteShapes(state_dim=STATE_DIM, action_dim=ACTION_DIM, image_sizes=(8, MAX_IMAGE_SIZE),
                           fits="a tabletop checkpoint, e.g. --checkpoint tabletop-perturbed")

    def episodes(self, split: str) -> list[EvalEpisode]:
        from t3vf_rl.envs import EPISODE_SET_NAMES, get_episode_set

        if split not in EPISODE_SET_NAMES:
            raise ConfigError(
                f"--split: invalid value {split!r}{did_you_mean(split, EPISODE_SET_NAMES)} "
                f"(expected one of {list(EPISODE_SET_NAMES)})"
            )
        return [EvalEpisode(e.task, e.dimension, int(e.level), int(e.seed), i, e)
                for i, e in enumerate(get_episode_set(split))]

    def make_env(self, episodes: Sequence[EvalEpisode], *, image_size: int):
        from t3vf_rl.envs import QueueView, TabletopEnv

        if isinstance(episodes, QueueView):
            return TabletopEnv(image_size=image_size, episodes=episodes.map(operator.attrgetter("spec")))
        return TabletopEnv(image_size=image_size, episodes=[e.spec for e in episodes])

    def make_batched_env(self, env_episodes: Sequence[Sequence[EvalEpisode]], *, image_size: int):
        """One :class:`~t3vf_rl.envs.BatchedTabletopEnv` whose env ``i`` runs ``env_episodes[i]`` as :meth:`make_env` would.

        Optional part of a :class:`Suite` (``--env-backend batched``); an entry may be a shared
        :class:`~t3vf_rl.envs.queue.QueueView` (the same one for every env).
        """
        from t3vf_rl.envs import BatchedTabletopEnv, QueueView

        specs = [e.map(operator.attrgetter("spec")) if isinstance(e, QueueView) else [x.spec for x in e]
                 for e in env_episodes]
        return BatchedTabletopEnv(len(specs), image_size=image_size, env_episodes=specs)

    @property
    def dimensions(self) -> tuple[str, ...]:
        from t3vf_rl.envs import DIMENSIONS

        return tuple(DIMENSIONS)

    def split_for(self, split: str, dimensions: Sequence[str]) -> str:
        """``split``, or its dynamics counterpart when ``--dimensions`` asks for dynamics dims only.

        Optional part of a :class:`Suite` (see :func:`resolve_split`).

        Examples:
            >>> TabletopSuite().split_for("eval", ["bias"])
            'eval-dynamics'
        """
        from t3vf_rl.envs.dynamics_sets import dynamics_split_for

        try:
            return dynamics_split_for(split, dimensions)
        except ValueError as err:
            raise ConfigError(f"--dimensions: {err}") from None

    def familiarity_frames(self, *, image_size: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Clean first frames ``(reference, calibration)``, uint8 ``[M, 3, H, W]``, for ``--familiarity``.

        Optional part of a :class:`Suite`. The reference is the first frame of 504 ``train-clean`` episodes
        (every 16th seed), the calibration the first frames of ``validation`` and
        ``clean-validation-dynamics`` (320): never an eval episode. Rendered once per process and image size.
        """
        return _familiarity_frames(int(image_size))

    def expert_actions(self, env) -> torch.Tensor:
        """The scripted experts' actions ``[N, A]`` for the current state of every sub-env of ``env``.

        Optional part of a :class:`Suite` (the oracle ceiling of ``t3vf-rl diagnose`` needs it).
        """
        from t3vf_rl.envs import expert_actions

        return expert_actions(env)
