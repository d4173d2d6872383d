"""What the evaluator needs from an environment suite: :class:`EvalEpisode` and the :class:`Suite` protocol."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

__all__ = ["EvalEpisode", "Suite"]


@dataclass(frozen=True)
class EvalEpisode:
    """One episode of an evaluation: where it comes from and how it is named.

    Attributes:
        task, dimension, level, seed: the episode's identity (the env's spec).
        index: position in the split (stable order).
        spec: the suite's own spec object handed to the env.

    Examples:
        >>> EvalEpisode("lift_red", "camera", 3, 7, 0).key
        'lift_red/camera/3/7'
    """

    task: str
    dimension: str
    level: int
    seed: int
    index: int
    spec: Any = field(default=None, compare=False, repr=False)

    @property
    def key(self) -> str:
        """Unique name of the episode in a split (the resume key, with the method)."""
        return f"{self.task}/{self.dimension}/{self.level}/{self.seed}"

    def info(self) -> dict[str, Any]:
        return {"key": self.key, "task": self.task, "dimension": self.dimension, "level": self.level,
                "seed": self.seed, "index": self.index}


class Suite(Protocol):
    """What the runner needs from an environment suite."""

    name: str
    #: split used to calibrate the fixed threshold of ``ttt-fixed`` (never the reported split).
    calibration_split: str

    def episodes(self, split: str) -> list[EvalEpisode]:
        """The fixed, ordered episodes of ``split``."""

    def make_env(self, episodes: Sequence[EvalEpisode], *, image_size: int):
        """One (unbatched) env that runs ``episodes`` in order, reporting ``EPISODE_ID_KEY`` = index in the list.

        A suite whose ``shares_episodes`` is True also accepts a
        :class:`~t3vf_rl.envs.queue.QueueView` of :class:`EvalEpisode` (shared by
        the envs of one run, ``EPISODE_ID_KEY`` = the index in the queue); the
        runner then hands episodes to whichever env resets next. Optional: a
        suite without the attribute gets fixed lists.

        Optional too: ``make_batched_env(env_episodes, *, image_size)``, one env
        of batch size ``len(env_episodes)`` whose env ``i`` runs
        ``env_episodes[i]`` (a list, or the run's shared queue view) as
        ``make_env`` would; ``--env-backend batched`` needs it.

        Optional as well: ``familiarity_frames(*, image_size)``, clean first frames ``(reference,
        calibration)`` (uint8 ``[M, 3, H, W]``, no eval episode among them) for ``--familiarity``
        (:class:`~t3vf_rl.transforms.FamiliarityGate`).
        """
