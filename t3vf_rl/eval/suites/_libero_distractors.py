"""Distractor objects of the LIBERO layout dimension: the pool, its MJCF, the choices and the placement rule.

LIBERO-Plus adds distractor objects (meshes from its hub assets) to the scene
for its layout dimension. Ours are MuJoCo primitives (boxes, cylinders, a
sphere; plain colours or MuJoCo's built-in ``checker`` / ``gradient``
textures), so no asset file is needed. Where we depart from LIBERO-Plus:

* our distractors are **static** bodies (no joint): they collide with the
  robot and the task's objects but cannot be pushed. A body without a joint
  adds nothing to ``qpos`` / ``qvel``, so LIBERO's 50 fixed initial states (flattened
  ``[time, qpos, qvel]`` of the original model) load unchanged, and the task's
  success predicate sees the same objects;
* the whole pool is compiled into the scene once per task (:func:`with_distractors`,
  hidden and without collisions until an episode places one), so clean and
  perturbed episodes run on the same model; LIBERO-Plus ships one scene file per variant;
* level ``L`` places :data:`DISTRACTORS_PER_LEVEL` ``[L]`` of them (L1 none, L5 three),
  kept off the task's path (LIBERO's ``obj_of_interest`` and the gripper), because an
  immovable obstacle on it could make the task unsolvable.

The choices (which pool objects, colours, candidate poses) come from generators that
ignore the level, so a higher level keeps the distractors of a lower one and adds more.
Everything here is pure (numpy and the standard library); :mod:`._libero_mujoco`
finds the obstacles and the table in the compiled scene.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "DISTRACTOR_COLOURS",
    "DISTRACTOR_POOL",
    "DISTRACTOR_PREFIX",
    "DISTRACTORS_PER_LEVEL",
    "DistractorShape",
    "choose_distractors",
    "place_distractors",
    "pool_names",
    "with_distractors",
]

#: Names of the pool's bodies, geoms, materials and textures start with this (no LIBERO name does).
DISTRACTOR_PREFIX = "t3vf_distractor"
#: Distractors placed at layout level L (index L; index 0 is clean). L1 stays the move-only level; L5's three
#: add about half again to a LIBERO scene's 4-7 objects and fixtures (more often find no room with the
#: margins below; the tabletop suite, on an empty table, places L).
DISTRACTORS_PER_LEVEL: tuple[int, ...] = (0, 0, 1, 2, 2, 3)
#: Distractor colours (RGBA); a textured distractor's texture is tinted by its colour.
DISTRACTOR_COLOURS: tuple[tuple[float, float, float, float], ...] = (
    (0.90, 0.15, 0.12, 1.0), (0.15, 0.65, 0.25, 1.0), (0.15, 0.30, 0.90, 1.0), (0.95, 0.80, 0.10, 1.0),
    (0.95, 0.50, 0.10, 1.0), (0.60, 0.20, 0.70, 1.0), (0.10, 0.75, 0.80, 1.0), (0.92, 0.92, 0.92, 1.0),
)
_HIDDEN_POS = (0.0, 0.0, -1.0)  # where the pool is compiled: under the floor (hidden and collision-free anyway)


@dataclass(frozen=True)
class DistractorShape:
    """One pool object: a MuJoCo primitive standing upright on the table.

    Attributes:
        name: short name (the body is ``f"{DISTRACTOR_PREFIX}_{name}"``).
        geom: MuJoCo geom type: ``"box"``, ``"cylinder"`` or ``"sphere"``.
        size: MuJoCo's ``size`` (half extents; radius and half height; radius).
        texture: a built-in cube texture (``"checker"``, ``"gradient"``) or ``None`` (plain colour).
    """

    name: str
    geom: str
    size: tuple[float, ...]
    texture: str | None = None

    @property
    def radius(self) -> float:
        """Horizontal reach about the centre, whatever the yaw."""
        return math.hypot(self.size[0], self.size[1]) if self.geom == "box" else self.size[0]

    @property
    def half_height(self) -> float:
        return {"box": self.size[-1], "cylinder": self.size[-1]}.get(self.geom, self.size[0])


#: The pool: 2-9 cm tall, at most 4.5 cm in radius (LIBERO's bowls are ~5.5 cm).
DISTRACTOR_POOL: tuple[DistractorShape, ...] = (
    DistractorShape("cube", "box", (0.025, 0.025, 0.025)),
    DistractorShape("bar", "box", (0.045, 0.018, 0.018)),
    DistractorShape("can", "cylinder", (0.022, 0.045)),
    DistractorShape("puck", "cylinder", (0.035, 0.012)),
    DistractorShape("ball", "sphere", (0.025,)),
    DistractorShape("checker_block", "box", (0.03, 0.03, 0.02), "checker"),
    DistractorShape("striped_can", "cylinder", (0.028, 0.03), "gradient"),
)


def pool_names(kind: str) -> list[str]:
    """The MJCF names of one kind (``body``, ``geom``, ``material``) for every pool object, in pool order."""
    suffix = {"body": "", "geom": "_geom", "material": "_mat"}[kind]
    return [f"{DISTRACTOR_PREFIX}_{s.name}{suffix}" for s in DISTRACTOR_POOL]


def with_distractors(xml: str) -> str:
    """The scene's MJCF with the whole pool appended: static bodies under the floor, hidden, no collisions.

    Appended last (bodies to ``worldbody``, materials and textures to ``asset``), so every
    existing element keeps its index; no joint is added, so ``nq`` / ``nv`` are unchanged.
    The geoms are compiled with collisions on (group 1, robosuite's visual group) so the
    compiler builds their collision data; :class:`._libero_mujoco.SceneEditor` hides them
    until an episode places them.

    Examples:
        >>> out = with_distractors("<mujoco><worldbody/></mujoco>")
        >>> out.count("<body"), out.count("<joint"), out.count("<texture")
        (7, 0, 2)
    """
    root = ET.fromstring(xml)
    asset = root.find("asset")
    if asset is None:
        asset = ET.SubElement(root, "asset")
    world = root.find("worldbody")
    if world is None:
        world = ET.SubElement(root, "worldbody")
    bodies, geoms, mats = pool_names("body"), pool_names("geom"), pool_names("material")
    for shape, body, geom, mat in zip(DISTRACTOR_POOL, bodies, geoms, mats, strict=True):
        attrs = {"name": mat, "rgba": "0.5 0.5 0.5 1", "specular": "0.2"}
        if shape.texture is not None:
            tex = f"{body}_tex"
            ET.SubElement(asset, "texture", name=tex, type="cube", builtin=shape.texture, width="64",
                          height="64", rgb1="1 1 1", rgb2="0.35 0.35 0.35")
            attrs["texture"] = tex
        ET.SubElement(asset, "material", attrs)
        b = ET.SubElement(world, "body", name=body, pos=" ".join(map(str, _HIDDEN_POS)))
        ET.SubElement(b, "geom", name=geom, type=shape.geom, size=" ".join(f"{x:g}" for x in shape.size),
                      material=mat, group="1", contype="1", conaffinity="1")
    return ET.tostring(root, encoding="unicode")


def choose_distractors(level: int, rng: np.random.Generator) -> list[tuple[int, tuple[float, ...]]]:
    """``(pool index, rgba)`` of the level's distractors: the first ones of a level-free draw.

    Examples:
        >>> [len(choose_distractors(lv, np.random.default_rng(0))) for lv in range(1, 6)]
        [0, 1, 2, 2, 3]
        >>> choose_distractors(5, np.random.default_rng(0))[:2] == choose_distractors(3, np.random.default_rng(0))
        True
    """
    order = rng.permutation(len(DISTRACTOR_POOL))  # drawn at every level: the same objects, more of them
    colours = rng.integers(len(DISTRACTOR_COLOURS), size=len(DISTRACTOR_POOL))
    return [(int(order[i]), DISTRACTOR_COLOURS[int(colours[i])]) for i in range(DISTRACTORS_PER_LEVEL[level])]


def _rect_distance(xy: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Distances from ``xy`` to axis-aligned rectangles, rows ``(x, y, half width, half depth)`` (0 inside)."""
    gap = np.maximum(np.abs(xy - rects[:, :2]) - rects[:, 2:], 0.0)
    return np.hypot(gap[:, 0], gap[:, 1])


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip((p - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def place_distractors(
    shapes: Sequence[DistractorShape],
    rngs: Sequence[np.random.Generator],
    lo: np.ndarray,
    hi: np.ndarray,
    obstacles: np.ndarray,
    support: Callable[[np.ndarray, float], float | None],
    *,
    path: Sequence[tuple[np.ndarray, np.ndarray, float]] = (),
    margin: float = 0.02,
    tries: int = 200,
) -> list[tuple[float, float, float, float] | None]:
    """Poses ``(x, y, z, yaw)`` of the shapes' centres, or ``None`` for one that found no free spot.

    Each shape draws up to ``tries`` candidates from its own generator: centre uniform in
    ``[lo, hi]``, yaw uniform. A candidate is kept when its footprint circle (:attr:`DistractorShape.radius`)
    clears by ``margin`` every obstacle (``obstacles`` rows ``(x, y, half width, half depth)``: the
    horizontal bounding boxes of what stands in the way) and the square about every distractor
    placed before it, its edge keeps ``clearance`` from every segment ``(a, b, clearance)`` of
    ``path``, and ``support(xy, radius + margin)`` gives the height of a flat surface under all
    of it (else ``None``); the centre is then that height plus the shape's half height.

    Examples:
        >>> flat = lambda xy, r: 0.9
        >>> lo, hi = np.array([-0.2, -0.2]), np.array([0.2, 0.2])
        >>> poses = place_distractors(DISTRACTOR_POOL[:2], [np.random.default_rng(i) for i in range(2)], lo, hi,
        ...                           np.array([[0.0, 0.0, 0.1, 0.1]]), flat)
        >>> [round(p[2], 3) for p in poses]
        [0.925, 0.918]
    """
    rects = np.asarray(obstacles, dtype=np.float64).reshape(-1, 4)
    out: list[tuple[float, float, float, float] | None] = []
    for shape, rng in zip(shapes, rngs, strict=True):
        pose = None
        r = shape.radius
        for _ in range(tries):
            xy = rng.uniform(lo, hi)
            yaw = float(rng.uniform(0.0, 2 * math.pi))  # drawn for every shape: the streams stay aligned
            if len(rects) and _rect_distance(xy, rects).min() < r + margin:
                continue
            if any(_segment_distance(xy, np.asarray(a), np.asarray(b)) < r + c for a, b, c in path):
                continue
            z = support(xy, r + margin)
            if z is None:
                continue
            pose = (float(xy[0]), float(xy[1]), float(z) + shape.half_height, yaw)
            rects = np.vstack([rects, [pose[0], pose[1], r, r]])
            break
        out.append(pose)
    return out
