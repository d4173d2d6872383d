"""LIBERO-Plus-style perturbations: seven dimensions x five levels, train/eval pools.

An episode is named by an :class:`EpisodeSpec` ``(task, dimension, level, seed)``.
:func:`sample_episode` turns it into an :class:`EpisodeConfig`: everything the
simulator needs to set up that episode. Determinism and pairing:

* the *base* scene (object jitter) depends only on ``(task, seed)``, so a
  perturbed episode and the clean episode of the same seed differ only in what
  the perturbation changes;
* each dimension draws from its own generator seeded by
  ``(seed, dimension, level, pool)`` (CRC32 of the strings, not Python's salted
  ``hash``), so results are identical across runs and processes and
  composing dimensions (``"camera+light"``) gives each the same draw it has alone.

Magnitudes. A level ``L`` draws a continuous magnitude ``m``: in the eval pool
``m ~ U(L - 0.25, L + 0.25)``, in the train pool ``m ~ U(L - 0.75, L - 0.25)``.
The intervals interleave, so train and eval magnitudes never coincide, and
``m`` grows with ``L`` in both. Categorical choices (textures, colours,
paraphrase vocabulary, noise kinds, distractor shapes) come from disjoint
train/eval lists. Per dimension (``m`` ~ level):

========== ==================================================================
camera     orbit yaw +-12 deg*m, elevation +-2.5 deg*m, distance x(1+0.07 m),
           roll +-2 deg*m (L5: ~60 deg yaw, 1.35x distance, 10 deg roll)
robot      start offset 2.2 cm*m in a random 3-D direction, opening 1-0.09 m
language   L1 verb synonym; L2 + noun synonyms; L3 + colour/target synonyms and
           reordering; L4 indirect goal-state phrasing in a verbose request;
           L5 + a distractor clause
light      key-light intensity x(1 +- 0.13 m), colour tint 0.15 m, direction
           tilt 9 deg*m, specular 0.06 m, ambient x(1 +- 0.1 m); extra lights
           on at L>=3 (one) and L=5 (two)
background wall changes at L>=1, floor at L>=2, table at L>=3; a changed
           surface is tinted towards a pool colour (blend 0.2 m for wall and
           floor, 0.06 m for the table) below its texture level (wall 2,
           floor 4, table 5) and textured from the pool at or above it
noise      one kind per episode, redrawn every step; severity m: Gaussian noise
           sigma 6 m, Gaussian blur sigma 0.45 m px, motion blur 1+1.2 m px,
           fog 0.13 m, zoom blur 4 m % (eval); speckle, box blur, motion blur
           at other angles, haze (train)
layout     L distractor objects, and every object/target region shifted by
           1.2 cm*m in its own direction (L5: 5 distractors, ~6 cm shifts)
========== ==================================================================
"""

from __future__ import annotations

import difflib
import math
import zlib
from dataclasses import dataclass, field

import numpy as np

from t3vf_rl.envs.dynamics import DYNAMICS_DIMENSIONS, DynamicsShift, sample_dynamics
from t3vf_rl.envs.scene import (
    BACKGROUND_TEXTURES,
    BLOCK_HALF,
    BLOCK_NAMES,
    DISTRACTOR_SHAPES,
    PLATE_RADIUS,
    SURFACES,
    ZONE_HALF,
)
from t3vf_rl.envs.tasks import GRIPPER_START, JITTER, NOMINAL_LAYOUT, TaskDef, get_task

__all__ = [
    "DIMENSIONS",
    "DYNAMICS_DIMENSIONS",
    "ALL_DIMENSIONS",
    "LEVELS",
    "POOLS",
    "EpisodeSpec",
    "EpisodeConfig",
    "CameraPose",
    "sample_episode",
    "camera_pose",
    "apply_noise",
    "paraphrase",
    "validate_dimension",
]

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

# Workspace the objects live in (xy, metres) -- all of it is in view of the main camera.
_X_LIM, _Y_LIM = (-0.19, 0.19), (-0.12, 0.14)
_CAM_LOOKAT = np.array([0.0, 0.05, 0.0])
_CAM_DIST, _CAM_ELEV, _CAM_FOVY = 0.62, 50.0, 42.0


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
class CameraPose:
    pos: np.ndarray
    quat: np.ndarray
    fovy: float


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


def _lookat_quat(pos: np.ndarray, target: np.ndarray, roll_deg: float) -> np.ndarray:
    fwd = target - pos
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right = right / np.linalg.norm(right)
    up = np.cross(right, fwd)
    r = math.radians(roll_deg)
    right, up = math.cos(r) * right + math.sin(r) * up, -math.sin(r) * right + math.cos(r) * up
    mat = np.stack([right, up, -fwd], axis=1)  # MuJoCo cameras look along their -z
    return _mat2quat(mat)


def _mat2quat(m: np.ndarray) -> np.ndarray:
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def camera_pose(
    yaw_deg: float = 0.0,
    elev_delta_deg: float = 0.0,
    dist_scale: float = 1.0,
    roll_deg: float = 0.0,
) -> CameraPose:
    """Main-camera pose orbiting the table centre (yaw 0 = front view).

    Examples:
        >>> camera_pose().pos.round(2).tolist()
        [0.0, -0.35, 0.47]
    """
    yaw, elev = math.radians(yaw_deg), math.radians(_CAM_ELEV + elev_delta_deg)
    d = _CAM_DIST * dist_scale
    offset = np.array(
        [math.sin(yaw) * math.cos(elev), -math.cos(yaw) * math.cos(elev), math.sin(elev)]
    )
    pos = _CAM_LOOKAT + d * offset
    return CameraPose(pos=pos, quat=_lookat_quat(pos, _CAM_LOOKAT, roll_deg), fovy=_CAM_FOVY)


# ----------------------------------------------------------------------------- language
_VOCAB: dict[str, dict[str, tuple[str, ...]]] = {
    "train": {
        "put": ("place", "move"),
        "stack": ("pile",),
        "push": ("shove", "nudge"),
        "pick up": ("lift", "grab"),
        "block": ("cube", "brick"),
        "plate": ("dish",),
        "yellow zone": ("yellow area", "golden patch"),
        "red": ("scarlet",),
        "green": ("lime",),
        "blue": ("navy",),
    },
    "eval": {
        "put": ("set", "transfer"),
        "stack": ("stack",),
        "push": ("slide", "drive"),
        "pick up": ("raise", "hoist"),
        "block": ("box", "square piece"),
        "plate": ("saucer",),
        "yellow zone": ("yellow square", "amber region"),
        "red": ("crimson",),
        "green": ("emerald",),
        "blue": ("azure",),
    },
}
# Level >= 4 describes the goal state indirectly ("... should end up ..."), wrapped in a
# verbose request; the wrappers differ between pools.
_VERBOSE: dict[str, tuple[str, ...]] = {
    "train": (
        "please make sure that {core}, thanks",
        "your job: {core}",
        "i would like it if {core}",
    ),
    "eval": (
        "could you see to it that {core}?",
        "the goal here is that {core}",
        "when you are done, {core}",
    ),
}
_DISTRACT: dict[str, tuple[str, ...]] = {
    "train": ("the table is a bit messy.", "no need to hurry.", "the lights are on."),
    "eval": (
        "there are other things on the table; ignore them.",
        "take your time.",
        "the room is quiet today.",
    ),
}


def _phrase_parts(task: TaskDef) -> tuple[str, str, str | None]:
    verb = {
        "place_plate": "put",
        "place_zone": "put",
        "stack": "stack",
        "push": "push",
        "lift": "pick up",
    }[task.kind]
    target = {
        "place_plate": "plate",
        "place_zone": "yellow zone",
        "push": "yellow zone",
        "stack": f"{task.target} block",
        "lift": None,
    }[task.kind]
    return verb, f"{task.obj} block", target


def paraphrase(task: TaskDef, level: int, pool: str, rng: np.random.Generator) -> str:
    """A rewording of ``task``'s instruction that keeps its goal (level 1-5).

    Examples:
        >>> import numpy as np
        >>> from t3vf_rl.envs import TASKS
        >>> paraphrase(TASKS["lift_red"], 2, "eval", np.random.default_rng(0))
        'hoist the red square piece'
    """
    vocab = _VOCAB[pool]

    def syn(word: str) -> str:
        options = vocab[word]
        return options[int(rng.integers(len(options)))]

    verb, obj, target = _phrase_parts(task)
    colour = obj.split()[0]
    verb_w = syn(verb)
    noun = syn("block") if level >= 2 else "block"
    col = syn(colour) if level >= 3 else colour
    obj_w = f"{col} {noun}"
    tgt_w = target
    if target is not None and level >= 3:
        if target.endswith("block"):
            tcol = target.split()[0]
            tgt_w = f"{syn(tcol)} {noun}"
        else:
            tgt_w = syn(target)
    elif target is not None and target.endswith("block") and level >= 2:
        tgt_w = f"{target.split()[0]} {noun}"
    prep = {
        "place_plate": "on",
        "place_zone": "in",
        "stack": "on top of",
        "push": "into",
        "lift": "",
    }[task.kind]
    if task.kind == "lift":
        core = f"{verb_w} the {obj_w}"
        if level >= 3:
            core = f"the {obj_w}: {verb_w} it off the table"
    else:
        core = f"{verb_w} the {obj_w} {prep} the {tgt_w}"
        if level >= 3:  # reorder: target first
            core = f"{prep} the {tgt_w}, {verb_w} the {obj_w}"
    if level >= 4:
        if task.kind == "lift":
            goal = f"the {obj_w} ends up held above the table"
        else:
            end = "on top of" if task.kind == "stack" else prep if prep != "into" else "inside"
            goal = f"the {obj_w} ends up {end} the {tgt_w}"
        if task.kind == "push":
            goal += f" (just {verb_w} it there)"
        tmpl = _VERBOSE[pool][int(rng.integers(len(_VERBOSE[pool])))]
        core = tmpl.format(core=goal)
    if level >= 5:
        clause = _DISTRACT[pool][int(rng.integers(len(_DISTRACT[pool])))]
        core = f"{clause} {core}"
    return core


# ----------------------------------------------------------------------------- noise
_NOISE_KINDS: dict[str, tuple[str, ...]] = {
    "train": ("speckle", "box_blur", "motion_blur", "haze"),
    "eval": ("gaussian_noise", "gaussian_blur", "motion_blur", "fog", "zoom_blur"),
}


def _shift_mean(img: np.ndarray, offsets: list[tuple[int, int]]) -> np.ndarray:
    r = max(max(abs(dy), abs(dx)) for dy, dx in offsets)
    if r == 0:
        return img
    h, w = img.shape[:2]
    pad = np.pad(img, ((r, r), (r, r), (0, 0)), mode="edge")
    out = np.zeros_like(img)
    for dy, dx in offsets:
        out += pad[r + dy : r + dy + h, r + dx : r + dx + w]
    return out / len(offsets)


def _sep_blur(img: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    r = len(kernel) // 2
    h, w = img.shape[:2]
    pad = np.pad(img, ((r, r), (0, 0), (0, 0)), mode="edge")
    tmp = sum(k * pad[i : i + h] for i, k in enumerate(kernel))
    pad = np.pad(tmp, ((0, 0), (r, r), (0, 0)), mode="edge")
    return sum(k * pad[:, i : i + w] for i, k in enumerate(kernel))


def apply_noise(
    image: np.ndarray, kind: str, severity: float, rng: np.random.Generator
) -> np.ndarray:
    """Corrupt an ``[H, W, 3]`` uint8 frame; random parts are redrawn from ``rng`` each call.

    Examples:
        >>> import numpy as np
        >>> img = np.full((8, 8, 3), 128, np.uint8)
        >>> apply_noise(img, "gaussian_noise", 3.0, np.random.default_rng(0)).shape
        (8, 8, 3)
    """
    x = image.astype(np.float32)
    s = float(severity)
    h, w = x.shape[:2]
    if kind == "gaussian_noise":
        x = x + rng.normal(0.0, 6.0 * s, x.shape).astype(np.float32)
    elif kind == "speckle":
        x = x * (1.0 + rng.normal(0.0, 0.05 * s, (h, w, 1)).astype(np.float32))
    elif kind in ("gaussian_blur", "box_blur"):
        sigma = 0.45 * s * float(rng.uniform(0.9, 1.1))
        if kind == "gaussian_blur":
            r = max(1, math.ceil(2.5 * sigma))
            k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
        else:
            r = max(1, round(1.2 * sigma))
            k = np.ones(2 * r + 1)
        x = _sep_blur(x, (k / k.sum()).astype(np.float32))
    elif kind == "motion_blur":
        length = 1.0 + 1.2 * s
        lo = 90.0 if rng.random() < 0.5 else 270.0  # eval angles; train uses the other quadrants
        angle = math.radians(rng.uniform(lo, lo + 90.0))
        n = max(2, round(length) + 1)
        offs = sorted(
            {
                (round(t * math.sin(angle)), round(t * math.cos(angle)))
                for t in np.linspace(0.0, length, n)
            }
        )
        x = _shift_mean(x, offs)
    elif kind == "motion_blur_train":
        length = 1.0 + 1.2 * s
        lo = 0.0 if rng.random() < 0.5 else 180.0
        angle = math.radians(rng.uniform(lo, lo + 90.0))
        n = max(2, round(length) + 1)
        offs = sorted(
            {
                (round(t * math.sin(angle)), round(t * math.cos(angle)))
                for t in np.linspace(0.0, length, n)
            }
        )
        x = _shift_mean(x, offs)
    elif kind == "fog":
        depth = np.linspace(1.0, 0.4, h, dtype=np.float32)[:, None, None]  # far rows at the top
        t = np.clip(0.13 * s * depth * float(rng.uniform(0.9, 1.1)), 0.0, 0.9)
        x = x * (1 - t) + t * np.array([200.0, 205.0, 215.0], np.float32)
    elif kind == "haze":
        t = min(0.9, 0.11 * s * float(rng.uniform(0.9, 1.1)))
        x = x * (1 - t) + t * np.array([235.0, 225.0, 205.0], np.float32)
    elif kind == "zoom_blur":
        zmax = 0.04 * s * float(rng.uniform(0.9, 1.1))
        ys, xs = np.arange(h) - (h - 1) / 2, np.arange(w) - (w - 1) / 2
        acc = x.copy()
        zooms = np.linspace(0.0, zmax, 5)[1:]
        for z in zooms:
            yi = np.clip(np.round(ys / (1 + z) + (h - 1) / 2), 0, h - 1).astype(np.intp)
            xi = np.clip(np.round(xs / (1 + z) + (w - 1) / 2), 0, w - 1).astype(np.intp)
            acc += x[yi][:, xi]
        x = acc / (len(zooms) + 1)
    else:
        raise ValueError(f"Unknown noise kind {kind!r}.")
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- sampling
_LIGHT_TINTS = {
    "train": ((1.0, 0.8, 0.55), (0.7, 1.0, 0.7)),
    "eval": ((0.6, 0.75, 1.0), (1.0, 0.6, 0.9)),
}
_DISTRACTOR_RGBA = {
    "train": (
        (0.95, 0.55, 0.10, 1),
        (0.55, 0.20, 0.65, 1),
        (0.95, 0.55, 0.75, 1),
        (0.45, 0.30, 0.15, 1),
    ),
    "eval": (
        (0.10, 0.80, 0.85, 1),
        (0.95, 0.95, 0.95, 1),
        (0.10, 0.10, 0.10, 1),
        (0.85, 0.10, 0.60, 1),
    ),
}
_CLEAN_LIGHT = {
    "active": np.array([True, False, False]),
    "diffuse": np.array([[0.6] * 3, [0.4] * 3, [0.4] * 3]),
    "specular": np.array([[0.05] * 3, [0.0] * 3, [0.0] * 3]),
    "dir": np.array([[-0.2, 0.3, -1.0], [0.6, 0.2, -0.6], [-0.6, 0.2, -0.6]]),
    "ambient": np.array([0.35] * 3),
}


def _rng(spec: EpisodeSpec, *parts: object) -> np.random.Generator:
    return np.random.default_rng([int(spec.seed) & 0xFFFFFFFF, *(_crc(str(p)) for p in parts)])


def _base_positions(spec: EpisodeSpec) -> dict[str, np.ndarray]:
    rng = _rng(spec, "base", spec.task)
    return {k: np.asarray(v) + rng.uniform(-JITTER, JITTER, 2) for k, v in NOMINAL_LAYOUT.items()}


def _radius(name: str) -> float:
    return {"plate": PLATE_RADIUS, "zone": ZONE_HALF * 1.42}.get(name, BLOCK_HALF * 1.42)


def _clear(a: str, axy: np.ndarray, b: str, bxy: np.ndarray) -> bool:
    """Whether items ``a`` and ``b`` may start at these positions (no overlap, no block on a target)."""
    if "zone" in (a, b) and (a in BLOCK_NAMES or b in BLOCK_NAMES):
        # a block must start clearly outside the zone (or a push task is solved at reset)
        return bool(np.abs(axy - bxy).max() > ZONE_HALF + BLOCK_HALF + 0.01)
    return bool(np.linalg.norm(axy - bxy) > _radius(a) + _radius(b) + 0.01)


def _overlaps(name: str, xy: np.ndarray, pos: dict[str, np.ndarray]) -> bool:
    return any(not _clear(name, xy, o, oxy) for o, oxy in pos.items() if o != name)


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = np.clip((p - a) @ ab / max(ab @ ab, 1e-9), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * ab)))


def _layout(
    spec: EpisodeSpec,
    task: TaskDef,
    pool: str,
    m: float,
    pos: dict[str, np.ndarray],
    grip: np.ndarray,
) -> list[tuple[int, tuple[float, ...], np.ndarray]]:
    # One generator per item, independent of the level: a higher level shifts the same
    # items in the same directions, further, and adds distractors to the same ones.
    shift = 0.012 * m
    lo, hi = np.array([_X_LIM[0], _Y_LIM[0]]), np.array([_X_LIM[1], _Y_LIM[1]])
    for name in ("plate", "zone", *BLOCK_NAMES):
        rng = _rng(spec, "layout", name, pool)
        for _ in range(24):
            a = rng.uniform(0, 2 * math.pi)
            cand = np.clip(pos[name] + shift * np.array([math.cos(a), math.sin(a)]), lo, hi)
            if not _overlaps(name, cand, pos):
                pos[name] = cand
                break
    # Distractors, kept off the task's path so the scene stays solvable.
    goal = pos[task.target] if task.target in pos else pos[task.obj]
    start = pos[task.obj]
    palette = _DISTRACTOR_RGBA[pool]
    out: list[tuple[int, tuple[float, ...], np.ndarray]] = []
    taken = dict(pos)
    rng = _rng(spec, "layout", "distractors", pool)
    for i in range(spec.level):
        rgba = palette[int(rng.integers(len(palette)))]
        for _ in range(60):
            cand = rng.uniform([-0.25, -0.16], [0.25, 0.19])
            if (
                all(np.linalg.norm(cand - q) > _radius(k) + 0.055 for k, q in taken.items())
                and _seg_dist(cand, start, goal) > 0.075
                and _seg_dist(cand, grip[:2], start) > 0.05
            ):
                taken[f"d{i}"] = cand
                out.append((len(out), rgba, cand))
                break
    return out


def sample_episode(spec: EpisodeSpec, pool: str = "eval") -> EpisodeConfig:
    """Resolve an :class:`EpisodeSpec` into the concrete settings of its episode.

    Args:
        spec: the episode.
        pool: variation pool used when ``spec.pool`` is ``None``.

    Examples:
        >>> cfg = sample_episode(EpisodeSpec("lift_red", "language", 1, seed=3))
        >>> cfg.instruction != "pick up the red block"
        True
    """
    if pool not in POOLS:
        raise ValueError(f"pool must be one of {POOLS}, got {pool!r}.")
    pool = spec.pool or pool
    task = get_task(spec.task)
    dims = spec.dimensions
    L = spec.level
    pos = _base_positions(spec)
    grip = np.array(GRIPPER_START, dtype=np.float64)
    opening = 1.0
    cam = camera_pose()
    light = {k: v.copy() for k, v in _CLEAN_LIGHT.items()}
    surfaces: dict[str, tuple[str, int, tuple[float, ...]]] = {
        s: ("clean", -1, ()) for s in SURFACES
    }
    instruction = task.instruction
    noise = None
    noise_seed = 0
    distractors: list = []

    def draws(dim: str) -> tuple[np.random.Generator, float]:
        # choices (signs, directions, textures, kinds) do not depend on the level, only the
        # magnitude does: the same seed at a higher level is the same change, only larger
        choice = _rng(spec, dim, pool)
        return choice, _magnitude(L, pool, _rng(spec, dim, "magnitude", L, pool))

    if "camera" in dims:
        r, m = draws("camera")
        cam = camera_pose(
            _sign(r) * 12.0 * m, _sign(r) * 2.5 * m, 1.0 + 0.07 * m, _sign(r) * 2.0 * m
        )
    if "robot" in dims:
        r, m = draws("robot")
        d = r.normal(size=3)
        d /= np.linalg.norm(d)
        grip = grip + 0.022 * m * d
        grip = np.clip(grip, [-0.2, -0.12, 0.05], [0.2, 0.13, 0.17])  # stays in view
        opening = float(np.clip(1.0 - 0.09 * m, 0.0, 1.0))
    if "language" in dims:
        r, _ = draws("language")
        instruction = paraphrase(task, L, pool, r)
    if "light" in dims:
        r, m = draws("light")
        tint = np.asarray(_LIGHT_TINTS[pool][int(r.integers(2))])
        scale = max(0.3, 1.0 + _sign(r) * 0.13 * m)
        col = (1 - 0.15 * m) * np.ones(3) + 0.15 * m * tint
        light["diffuse"][0] = np.clip(light["diffuse"][0] * scale * col, 0, 1.5)
        ax = r.normal(size=3)
        ax[2] = 0
        ax /= np.linalg.norm(ax)
        light["dir"][0] = _rotate(light["dir"][0], ax, math.radians(9.0 * m))
        light["specular"][0] = np.full(3, 0.06 * m)
        light["ambient"] = np.clip(light["ambient"] * (1.0 + _sign(r) * 0.1 * m), 0.05, 0.8)
        order = (1, 2) if pool == "train" else (2, 1)
        if L >= 3:
            light["active"][order[0]] = True
            light["diffuse"][order[0]] = 0.08 * m * col
        if L >= 5:
            light["active"][order[1]] = True
            light["diffuse"][order[1]] = 0.06 * m * col
    if "background" in dims:
        r, m = draws("background")
        textures = BACKGROUND_TEXTURES[pool]
        # (surface, changed from level, textured from level, tint blend per unit magnitude)
        plan = (("wall", 1, 2, 0.2), ("floor", 2, 4, 0.2), ("table", 3, 5, 0.06))
        for surf, change_at, tex_at, blend in plan:
            idx = int(r.integers(len(textures)))
            if L >= tex_at:
                surfaces[surf] = ("texture", idx, (1.0, 1.0, 1.0, 1.0))
            elif L >= change_at:
                rgb = np.asarray(textures[idx][2])
                surfaces[surf] = ("tint", idx, (*np.clip(rgb, 0, 1), blend * m))
    if "noise" in dims:
        r, m = draws("noise")
        kinds = _NOISE_KINDS[pool]
        kind = kinds[int(r.integers(len(kinds)))]
        if pool == "train" and kind == "motion_blur":
            kind = "motion_blur_train"
        noise = (kind, m)
        noise_seed = int(r.integers(2**31))
    if "layout" in dims:
        _, m = draws("layout")
        distractors = _layout(spec, task, pool, m, pos, grip)

    return EpisodeConfig(
        spec=spec,
        pool=pool,
        instruction=instruction,
        positions=pos,
        grip_start=grip,
        opening=opening,
        camera=cam,
        light_active=light["active"],
        light_diffuse=light["diffuse"],
        light_specular=light["specular"],
        light_dir=light["dir"],
        headlight_ambient=light["ambient"],
        surfaces=surfaces,
        noise=noise,
        noise_seed=noise_seed,
        distractors=distractors,
        dynamics=sample_dynamics(spec.seed, dims, L, pool),
    )


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    # Rodrigues' rotation formula
    c, s = math.cos(angle), math.sin(angle)
    return v * c + np.cross(axis, v) * s + axis * (axis @ v) * (1 - c)
