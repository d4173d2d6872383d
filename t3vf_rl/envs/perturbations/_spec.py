"""The names of an episode: :class:`EpisodeSpec`, :class:`EpisodeConfig`, the dimension
vocabulary, and the seeded draws every perturbation module shares (see the package docstring)."""

from __future__ import annotations

import difflib
import zlib
from dataclasses import dataclass, field

import numpy as np

from t3vf_rl.envs.dynamics import DYNAMICS_DIMENSIONS, DynamicsShift
from t3vf_rl.envs.perturbations._camera import CameraPose
from t3vf_rl.envs.scene import DISTRACTOR_SHAPES
from t3vf_rl.envs.tasks import get_task

#: The seven LIBERO-Plus dimensions, plus ``"clean"`` (level 0).
DIMENSIONS: tuple[str, ...] = (
    "camera",
    "robot",
    "language",
    "light",
    "background",
    "noise",
    "layout",
)
#: Every dimension an :class:`EpisodeSpec` accepts: the visual ones, then the dynamics
#: shifts of :mod:`~t3vf_rl.envs.dynamics` (a second family with its own sets and table).
ALL_DIMENSIONS: tuple[str, ...] = (*DIMENSIONS, *DYNAMICS_DIMENSIONS)
LEVELS: tuple[int, ...] = (1, 2, 3, 4, 5)
POOLS: tuple[str, ...] = ("train", "eval")


def _crc(s: str) -> int:
    return zlib.crc32(s.encode())


def validate_dimension(dimension: str) -> tuple[str, ...]:
    """Split ``"camera+light"`` into its dimensions, checking each name."""
    if not isinstance(dimension, str):
        raise TypeError(f"dimension must be a str, got {type(dimension).__name__}.")
    if dimension == "clean":
        return ()
    parts = tuple(dimension.split("+"))
    for p in parts:
        if p not in ALL_DIMENSIONS:
            close = difflib.get_close_matches(p, (*ALL_DIMENSIONS, "clean"), n=3)
            hint = f" Did you mean {close}?" if close else ""
            raise ValueError(
                f"Unknown dimension {p!r} in dimension={dimension!r}.{hint} "
                f"Expected 'clean', one of {list(ALL_DIMENSIONS)}, or a '+'-joined combination."
            )
    return parts


@dataclass(frozen=True)
class EpisodeSpec:
    """Names one episode: task x perturbation dimension x level x seed.

    Attributes:
        task: a key of :data:`~t3vf_rl.envs.TASKS`.
        dimension: ``"clean"``, one of :data:`ALL_DIMENSIONS`, or ``"+"``-joined
            dimensions (composed at the same level).
        level: 0 for ``"clean"``, else 1-5.
        seed: the episode seed (object jitter and perturbation draws).
        pool: ``"train"`` or ``"eval"`` variation pool; ``None`` uses the env's ``pool``.

    Examples:
        >>> EpisodeSpec("lift_red", "camera", 3, 0)
        EpisodeSpec(task='lift_red', dimension='camera', level=3, seed=0, pool=None)
    """

    task: str
    dimension: str = "clean"
    level: int = 0
    seed: int = 0
    pool: str | None = None

    def __post_init__(self) -> None:
        get_task(self.task)
        dims = validate_dimension(self.dimension)
        if isinstance(self.level, bool) or not isinstance(self.level, (int, np.integer)):
            raise TypeError(f"level must be an int, got {self.level!r}.")
        if not dims and self.level != 0:
            raise ValueError(f"level must be 0 for dimension='clean', got level={self.level}.")
        if dims and self.level not in LEVELS:
            raise ValueError(
                f"level must be in 1-5 for dimension={self.dimension!r}, got level={self.level}."
            )
        if self.pool is not None and self.pool not in POOLS:
            raise ValueError(f"pool must be one of {POOLS} or None, got {self.pool!r}.")

    @property
    def dimensions(self) -> tuple[str, ...]:
        return validate_dimension(self.dimension)


@dataclass
class EpisodeConfig:
    """Everything the simulator sets at reset (see :func:`sample_episode`)."""

    spec: EpisodeSpec
    pool: str
    instruction: str
    positions: dict[str, np.ndarray]  # xy of blocks, plate, zone
    grip_start: np.ndarray
    opening: float  # initial opening in [0, 1]
    camera: CameraPose
    light_active: np.ndarray  # [3] bool
    light_diffuse: np.ndarray  # [3, 3]
    light_specular: np.ndarray  # [3, 3]
    light_dir: np.ndarray  # [3, 3]
    headlight_ambient: np.ndarray  # [3]
    surfaces: dict[str, tuple[str, int, tuple[float, ...]]]  # surface -> (mode, material idx, rgba)
    noise: tuple[str, float] | None  # (kind, severity)
    noise_seed: int = 0
    distractors: list[tuple[int, tuple[float, ...], np.ndarray]] = field(default_factory=list)
    dynamics: DynamicsShift | None = None  # actuation shift (see envs.dynamics); None: clean dynamics

    @property
    def structure(self) -> tuple:
        """The model structure this episode needs (distractor shapes): the renderer cache key."""
        shapes = DISTRACTOR_SHAPES[self.pool]
        return tuple(shapes[i % len(shapes)] for i in range(len(self.distractors)))


def _magnitude(level: int, pool: str, rng: np.random.Generator) -> float:
    lo = level - 0.25 if pool == "eval" else level - 0.75
    return float(rng.uniform(lo, lo + 0.5))


def _sign(rng: np.random.Generator) -> float:
    return 1.0 if rng.random() < 0.5 else -1.0


def random_sign(rng: np.random.Generator) -> float:
    """+1 or -1 with equal odds, one ``rng.random()`` draw (the perturbations' and LIBERO's sign).

    Examples:
        >>> random_sign(np.random.default_rng(0)) in (1.0, -1.0)
        True
    """
    return _sign(rng)


def _rng(spec: EpisodeSpec, *parts: object) -> np.random.Generator:
    return np.random.default_rng([int(spec.seed) & 0xFFFFFFFF, *(_crc(str(p)) for p in parts)])

