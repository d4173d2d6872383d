""":func:`sample_episode`: an :class:`EpisodeSpec` resolved into its :class:`EpisodeConfig`
(the light, background and layout draws live here; camera, language and noise in their modules)."""

from __future__ import annotations

import math

import numpy as np

from t3vf_rl.envs.dynamics import sample_dynamics
from t3vf_rl.envs.perturbations._camera import camera_pose
from t3vf_rl.envs.perturbations._language import paraphrase
from t3vf_rl.envs.perturbations._noise import _NOISE_KINDS
from t3vf_rl.envs.perturbations._spec import (
    POOLS,
    EpisodeConfig,
    EpisodeSpec,
    _magnitude,
    _rng,
    _sign,
)
from t3vf_rl.envs.scene import (
    BACKGROUND_TEXTURES,
    BLOCK_HALF,
    BLOCK_NAMES,
    PLATE_RADIUS,
    SURFACES,
    ZONE_HALF,
)
from t3vf_rl.envs.tasks import GRIPPER_START, JITTER, NOMINAL_LAYOUT, TaskDef, get_task

# Workspace the objects live in (xy, metres) -- all of it is in view of the main camera.
_X_LIM, _Y_LIM = (-0.19, 0.19), (-0.12, 0.14)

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


def _shift_robot(grip: np.ndarray, r: np.random.Generator, m: float) -> tuple[np.ndarray, float]:
    """The robot dimension: the moved gripper start and the initial opening."""
    d = r.normal(size=3)
    d /= np.linalg.norm(d)
    grip = grip + 0.022 * m * d
    grip = np.clip(grip, [-0.2, -0.12, 0.05], [0.2, 0.13, 0.17])  # stays in view
    return grip, float(np.clip(1.0 - 0.09 * m, 0.0, 1.0))


def _shift_light(light: dict[str, np.ndarray], r: np.random.Generator, m: float, L: int, pool: str) -> None:
    """The light dimension, in place on ``light`` (draws from ``r`` in sample_episode's order)."""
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


def _shift_background(
    surfaces: dict[str, tuple[str, int, tuple[float, ...]]], r: np.random.Generator, m: float, L: int, pool: str
) -> None:
    """The background dimension, in place on ``surfaces``."""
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


def _draw_noise(r: np.random.Generator, m: float, pool: str) -> tuple[tuple[str, float], int]:
    """The noise dimension: ``((kind, severity), noise_seed)``."""
    kinds = _NOISE_KINDS[pool]
    kind = kinds[int(r.integers(len(kinds)))]
    if pool == "train" and kind == "motion_blur":
        kind = "motion_blur_train"
    return (kind, m), int(r.integers(2**31))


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
        grip, opening = _shift_robot(grip, *draws("robot"))
    if "language" in dims:
        r, _ = draws("language")
        instruction = paraphrase(task, L, pool, r)
    if "light" in dims:
        r, m = draws("light")
        _shift_light(light, r, m, L, pool)
    if "background" in dims:
        r, m = draws("background")
        _shift_background(surfaces, r, m, L, pool)
    if "noise" in dims:
        r, m = draws("noise")
        noise, noise_seed = _draw_noise(r, m, pool)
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
