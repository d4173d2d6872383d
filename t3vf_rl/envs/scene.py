"""PyMJCF composition of the tabletop scene shared by every task.

The scene is one family: a table, a wall and a floor, three coloured blocks
(red, green, blue), a plate, a yellow target zone, a floating parallel-jaw
gripper driven by a mocap body (as Meta-World drives its hand), three lights
and one main camera. Everything a perturbation changes *without* touching the
model structure (camera pose, lights, materials, object poses) is left to
runtime edits of ``mujoco.MjModel`` fields; only the layout dimension adds
bodies (distractors), so :func:`build_scene` takes the distractor shapes and is
the only place a new model is made.

Units are metres; the table top is the plane ``z = 0``; the camera looks from
``-y`` (front) towards ``+y`` (the wall).
"""

from __future__ import annotations

import copy
import functools
import os
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco

from t3vf_rl.envs import render as _render  # noqa: F401 - sets MUJOCO_GL before dm_control starts its display
from t3vf_rl.envs._gl import gl_context_error

try:  # dm_control starts its EGL display when imported (MUJOCO_GL=egl): the first place a missing EGL shows
    from dm_control import mjcf
except Exception as err:  # noqa: BLE001 - re-raised: as it is when dm_control itself is missing
    if isinstance(err, ModuleNotFoundError) and (err.name or "").startswith("dm_control"):
        raise
    raise gl_context_error(err, os.environ.get("MUJOCO_GL", "egl")) from err

__all__ = [
    "BLOCK_HALF",
    "BLOCK_NAMES",
    "BLOCK_RGBA",
    "FINGER_MAX",
    "PLATE_RADIUS",
    "PLATE_TOP",
    "ZONE_HALF",
    "SURFACES",
    "BACKGROUND_TEXTURES",
    "DISTRACTOR_SHAPES",
    "SceneHandles",
    "build_scene",
]

#: Half edge of every block (5 cm cubes: ~9 px wide at 64x64 from the main camera).
BLOCK_HALF: float = 0.025
#: Block names, also their colours in instructions.
BLOCK_NAMES: tuple[str, ...] = ("red", "green", "blue")
BLOCK_RGBA: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.12, 0.10, 1.0),
    "green": (0.15, 0.70, 0.20, 1.0),
    "blue": (0.12, 0.25, 0.85, 1.0),
}
PLATE_RADIUS: float = 0.065
PLATE_HALF_HEIGHT: float = 0.006
#: Height of the plate's upper face (a block resting on it has its centre at PLATE_TOP + BLOCK_HALF).
PLATE_TOP: float = 2 * PLATE_HALF_HEIGHT
#: Half edge of the square target zone (a visual-only patch on the table).
ZONE_HALF: float = 0.055
#: Travel of each finger's slide joint (0: closed, FINGER_MAX: fully open).
FINGER_MAX: float = 0.045
FINGER_HALF: tuple[float, float, float] = (0.006, 0.014, 0.028)
#: Surfaces whose material the background dimension swaps.
SURFACES: tuple[str, ...] = ("table", "wall", "floor")

# Background textures, by pool. Each is (builtin, mark, rgb1, rgb2); the
# train and eval pools share no texture, so evaluation meets unseen surfaces.
BACKGROUND_TEXTURES: dict[str, tuple[tuple[str, str, tuple, tuple], ...]] = {
    "train": (
        ("checker", "none", (0.55, 0.35, 0.20), (0.35, 0.22, 0.12)),
        ("gradient", "none", (0.75, 0.75, 0.85), (0.30, 0.30, 0.40)),
        ("checker", "edge", (0.20, 0.45, 0.45), (0.10, 0.30, 0.30)),
        ("flat", "random", (0.60, 0.55, 0.45), (0.20, 0.20, 0.20)),
        ("checker", "none", (0.80, 0.80, 0.75), (0.55, 0.55, 0.50)),
        ("gradient", "none", (0.50, 0.25, 0.35), (0.20, 0.10, 0.15)),
    ),
    "eval": (
        ("checker", "cross", (0.30, 0.30, 0.30), (0.60, 0.60, 0.60)),
        ("gradient", "none", (0.90, 0.70, 0.40), (0.40, 0.25, 0.10)),
        ("flat", "random", (0.25, 0.35, 0.55), (0.85, 0.85, 0.85)),
        ("checker", "none", (0.45, 0.60, 0.30), (0.25, 0.35, 0.15)),
        ("checker", "edge", (0.65, 0.45, 0.60), (0.35, 0.20, 0.30)),
        ("gradient", "none", (0.15, 0.15, 0.20), (0.55, 0.55, 0.65)),
    ),
}

# Distractor shapes, by pool: slot i of a layout episode uses shapes[i % len].
# (type, size, euler) -- flat/low shapes so they rest stably and never block the gripper.
DISTRACTOR_SHAPES: dict[str, tuple[tuple[str, tuple[float, ...], tuple[float, ...]], ...]] = {
    "train": (
        ("box", (0.018, 0.018, 0.018), (0.0, 0.0, 0.0)),
        ("cylinder", (0.02, 0.018), (0.0, 0.0, 0.0)),
    ),
    "eval": (
        ("ellipsoid", (0.026, 0.018, 0.016), (0.0, 0.0, 0.0)),
        ("capsule", (0.013, 0.02), (1.5708, 0.0, 0.0)),
    ),
}

_CLEAN_SURFACE_RGBA: dict[str, tuple[float, float, float, float]] = {
    "table": (0.62, 0.50, 0.38, 1.0),
    "wall": (0.78, 0.80, 0.82, 1.0),
    "floor": (0.35, 0.35, 0.38, 1.0),
}


@dataclass(frozen=True)
class SceneHandles:
    """Ids into a compiled model, resolved once per build (no name look-ups per step)."""

    block_body: dict[str, int]
    block_qpos: dict[str, int]  # address of each block's free-joint qpos
    block_qvel: dict[str, int]
    plate_body: int
    zone_body: int
    hand_body: int
    hand_qpos: int
    hand_qvel: int
    mocap_id: int
    finger_qpos: tuple[int, int]
    finger_qvel: tuple[int, int]
    finger_act: tuple[int, int]
    camera: int
    lights: tuple[int, int, int]
    surface_geom: dict[str, int]
    clean_material: dict[str, int]
    pool_materials: dict[str, tuple[int, ...]]
    distractor_body: tuple[int, ...]
    distractor_geom: tuple[int, ...]
    distractor_qpos: tuple[int, ...]
    distractor_qvel: tuple[int, ...]


def _add_block(root: mjcf.RootElement, name: str, rgba: Sequence[float]) -> None:
    body = root.worldbody.add("body", name=name, pos=(0, 0, BLOCK_HALF))
    body.add("freejoint", name=f"{name}_joint")
    body.add(
        "geom",
        name=f"{name}_geom",
        type="box",
        size=(BLOCK_HALF,) * 3,
        rgba=rgba,
        mass=0.05,
        friction=(1.2, 0.01, 0.001),
    )


def _add_settings_and_assets(root: mjcf.RootElement, image_size: int) -> None:
    """Physics and render options, the skybox, and every surface material and pool texture."""
    root.option.timestep = 0.005
    root.option.integrator = "implicitfast"
    root.option.noslip_iterations = 0
    # Fast-render settings (FACTS §5): no multisampling, small offscreen buffer.
    root.visual.quality.offsamples = 0
    root.visual.quality.shadowsize = 0
    size = max(int(image_size), 64)
    getattr(root.visual, "global").offwidth = size
    getattr(root.visual, "global").offheight = size
    root.visual.headlight.ambient = (0.35, 0.35, 0.35)
    root.visual.headlight.diffuse = (0.25, 0.25, 0.25)
    root.visual.headlight.specular = (0.0, 0.0, 0.0)

    # A plain skybox so extreme camera orbits never see black void.
    root.asset.add(
        "texture",
        name="sky",
        type="skybox",
        builtin="gradient",
        rgb1=(0.62, 0.64, 0.68),
        rgb2=(0.45, 0.46, 0.50),
        width=32,
        height=32,
    )
    # Materials: one clean flat material per surface, plus every pool texture.
    for surface, rgba in _CLEAN_SURFACE_RGBA.items():
        root.asset.add("material", name=f"clean_{surface}", rgba=rgba, reflectance=0.0)
    for pool, textures in BACKGROUND_TEXTURES.items():
        for i, (builtin, mark, rgb1, rgb2) in enumerate(textures):
            tex = root.asset.add(
                "texture",
                name=f"{pool}_tex{i}",
                type="2d",
                builtin=builtin,
                mark=mark,
                rgb1=rgb1,
                rgb2=rgb2,
                markrgb=(0.9, 0.9, 0.9),
                random=0.05 if mark == "random" else 0.0,
                width=64,
                height=64,
            )
            root.asset.add(
                "material",
                name=f"{pool}_mat{i}",
                texture=tex,
                texrepeat=(3, 3),
                reflectance=0.0,
            )


def _add_room(root: mjcf.RootElement) -> None:
    """Floor, table, wall, the three lights and the main camera."""
    world = root.worldbody
    world.add(
        "geom",
        name="floor",
        type="plane",
        size=(2, 2, 0.1),
        pos=(0, 0, -0.6),
        material="clean_floor",
        contype=0,
        conaffinity=0,
    )
    world.add(
        "geom",
        name="table",
        type="box",
        size=(0.42, 0.34, 0.02),
        pos=(0, 0.04, -0.02),
        material="clean_table",
        friction=(0.8, 0.01, 0.001),
    )
    world.add(
        "geom",
        name="wall",
        type="box",
        size=(1.5, 0.02, 1.0),
        pos=(0, 0.5, 0.2),
        material="clean_wall",
        contype=0,
        conaffinity=0,
    )
    # Lights: a key light (always on) and two fill lights the light dimension may switch on.
    world.add(
        "light",
        name="key",
        directional=True,
        pos=(0.2, -0.3, 1.0),
        dir=(-0.2, 0.3, -1.0),
        diffuse=(0.6, 0.6, 0.6),
        specular=(0.05, 0.05, 0.05),
        castshadow=False,
    )
    world.add(
        "light",
        name="fill_left",
        directional=True,
        pos=(-0.6, -0.2, 0.6),
        dir=(0.6, 0.2, -0.6),
        diffuse=(0.4, 0.4, 0.4),
        specular=(0, 0, 0),
        castshadow=False,
        active=False,
    )
    world.add(
        "light",
        name="fill_right",
        directional=True,
        pos=(0.6, -0.2, 0.6),
        dir=(-0.6, 0.2, -0.6),
        diffuse=(0.4, 0.4, 0.4),
        specular=(0, 0, 0),
        castshadow=False,
        active=False,
    )
    world.add("camera", name="main", pos=(0, -0.5, 0.6), fovy=45.0)


def _add_objects(root: mjcf.RootElement) -> None:
    """The three blocks, the plate and the target zone."""
    world = root.worldbody
    for name in BLOCK_NAMES:
        _add_block(root, name, BLOCK_RGBA[name])
    plate = world.add("body", name="plate", pos=(0, 0.1, PLATE_HALF_HEIGHT))
    plate.add(
        "geom",
        name="plate_geom",
        type="cylinder",
        size=(PLATE_RADIUS, PLATE_HALF_HEIGHT),
        rgba=(0.93, 0.93, 0.90, 1.0),
        friction=(1.0, 0.01, 0.001),
    )
    zone = world.add("body", name="zone", pos=(0.1, 0.1, 0.0005))
    zone.add(
        "geom",
        name="zone_geom",
        type="box",
        size=(ZONE_HALF, ZONE_HALF, 0.0005),
        rgba=(0.95, 0.80, 0.10, 1.0),
        contype=0,
        conaffinity=0,
    )


def _add_gripper(root: mjcf.RootElement) -> None:
    """The mocap-welded parallel-jaw gripper, its finger actuators and contact exclusions."""
    world = root.worldbody
    # Gripper: a mocap target welded to a free, gravity-compensated hand (the
    # weld gives the contact solver real hand velocities, unlike a teleported
    # mocap geom); two fingers on slide joints closing along world x.
    world.add("body", name="mocap", mocap=True, pos=(0, -0.1, 0.15))
    hand = world.add("body", name="hand", pos=(0, -0.1, 0.15), gravcomp=1)
    hand.add("freejoint", name="hand_joint")
    hand.add(
        "geom",
        name="palm",
        type="box",
        size=(0.05, 0.016, 0.01),
        pos=(0, 0, 0.03),
        rgba=(0.25, 0.25, 0.28, 1.0),
        mass=0.4,
    )
    hand.add(
        "geom",
        name="wrist",
        type="cylinder",
        size=(0.012, 0.03),
        pos=(0, 0, 0.07),
        rgba=(0.4, 0.4, 0.42, 1.0),
        mass=0.05,
        contype=0,
        conaffinity=0,
    )
    for side, sign in (("left", -1.0), ("right", 1.0)):
        finger = hand.add(
            "body", name=f"finger_{side}", pos=(sign * FINGER_HALF[0], 0, 0), gravcomp=1
        )
        finger.add(
            "joint",
            name=f"finger_{side}_joint",
            type="slide",
            axis=(sign, 0, 0),
            range=(0, FINGER_MAX),
            damping=2.0,
            armature=0.01,
        )
        finger.add(
            "geom",
            name=f"finger_{side}_geom",
            type="box",
            size=FINGER_HALF,
            rgba=(0.55, 0.55, 0.58, 1.0),
            mass=0.03,
            friction=(2.0, 0.02, 0.002),
            condim=4,
        )
        root.actuator.add(
            "position",
            name=f"finger_{side}_act",
            joint=f"finger_{side}_joint",
            kp=300.0,
            ctrlrange=(0, FINGER_MAX),
            forcerange=(-6, 6),
        )
    root.equality.add("weld", name="hand_weld", body1="mocap", body2="hand", solref=(0.01, 1.0))
    root.contact.add("exclude", body1="hand", body2="finger_left")
    root.contact.add("exclude", body1="hand", body2="finger_right")
    root.contact.add("exclude", body1="finger_left", body2="finger_right")


def _add_distractors(
    root: mjcf.RootElement, distractors: Sequence[tuple[str, tuple[float, ...], tuple[float, ...]]]
) -> None:
    """The layout dimension's distractor bodies, parked off-table."""
    world = root.worldbody
    for i, (gtype, gsize, euler) in enumerate(distractors):
        body = world.add("body", name=f"distractor{i}", pos=(0.0, 2.0 + 0.2 * i, 0.05))
        body.add("freejoint", name=f"distractor{i}_joint")
        body.add(
            "geom",
            name=f"distractor{i}_geom",
            type=gtype,
            size=gsize,
            euler=euler,
            rgba=(0.5, 0.5, 0.5, 1.0),
            mass=0.05,
            friction=(1.0, 0.01, 0.001),
        )


def build_scene(
    distractors: Sequence[tuple[str, tuple[float, ...], tuple[float, ...]]] = (),
    *,
    image_size: int = 64,
) -> tuple[mujoco.MjModel, SceneHandles]:
    """Compose the scene with PyMJCF and compile it.

    Args:
        distractors: ``(geom type, size, euler)`` of each distractor body to add
            (see :data:`DISTRACTOR_SHAPES`); parked off-table until a layout
            episode places them.
        image_size: the offscreen buffer is sized to fit this render size.

    Returns:
        The compiled ``mujoco.MjModel`` and the resolved :class:`SceneHandles`.

    Every call returns a model of its own (a sim edits its fields per episode): the compiled model of a
    structure is kept (the last :data:`_COMPILED_STRUCTURES`) and copied, ~0.2-0.4 ms against ~15 ms to
    compose and compile it again, so N sims of one structure (a batched env, each method's envs)
    compile it once.

    Examples:
        >>> model, handles = build_scene()
        >>> model.nmocap, len(handles.block_body)
        (1, 3)
        >>> again, _ = build_scene()
        >>> again is model, bool((again.geom_rgba == model.geom_rgba).all())
        (False, True)
    """
    model, handles = _compiled(_key(distractors), int(image_size))
    return copy.copy(model), handles  # MjModel's copy is a deep copy (mj_copyModel)


#: Compiled scene structures kept by :func:`build_scene` (each ~0.5 MB; the layout dimension has a few).
_COMPILED_STRUCTURES = 32


def _key(distractors: Sequence[tuple[str, tuple[float, ...], tuple[float, ...]]]) -> tuple:
    """``distractors`` as a hashable key (lists from JSON become tuples)."""
    return tuple((str(g), tuple(float(x) for x in size), tuple(float(x) for x in euler))
                 for g, size, euler in distractors)


@functools.lru_cache(maxsize=_COMPILED_STRUCTURES)
def _compiled(distractors: tuple, image_size: int) -> tuple[mujoco.MjModel, SceneHandles]:
    root = mjcf.RootElement(model="t3vf_tabletop")
    _add_settings_and_assets(root, image_size)
    _add_room(root)
    _add_objects(root)
    _add_gripper(root)
    _add_distractors(root, distractors)
    model = mujoco.MjModel.from_xml_string(root.to_xml_string(), assets=root.get_assets())
    return model, _resolve(model, len(distractors))


def _resolve(model: mujoco.MjModel, n_distractors: int) -> SceneHandles:
    def bid(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)

    def jnt(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)

    def gid(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)

    def mat(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name)

    # PyMJCF prefixes nothing for the root model, so names resolve directly.
    blocks = {n: bid(n) for n in BLOCK_NAMES}
    fj = (jnt("finger_left_joint"), jnt("finger_right_joint"))
    dj = [jnt(f"distractor{i}_joint") for i in range(n_distractors)]
    return SceneHandles(
        block_body=blocks,
        block_qpos={n: int(model.jnt_qposadr[jnt(f"{n}_joint")]) for n in BLOCK_NAMES},
        block_qvel={n: int(model.jnt_dofadr[jnt(f"{n}_joint")]) for n in BLOCK_NAMES},
        plate_body=bid("plate"),
        zone_body=bid("zone"),
        hand_body=bid("hand"),
        hand_qpos=int(model.jnt_qposadr[jnt("hand_joint")]),
        hand_qvel=int(model.jnt_dofadr[jnt("hand_joint")]),
        mocap_id=int(model.body_mocapid[bid("mocap")]),
        finger_qpos=tuple(int(model.jnt_qposadr[j]) for j in fj),
        finger_qvel=tuple(int(model.jnt_dofadr[j]) for j in fj),
        finger_act=(
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, "finger_left_act"),
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, "finger_right_act"),
        ),
        camera=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "main"),
        lights=tuple(
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_LIGHT, n)
            for n in ("key", "fill_left", "fill_right")
        ),
        surface_geom={s: gid(s) for s in SURFACES},
        clean_material={s: mat(f"clean_{s}") for s in SURFACES},
        pool_materials={
            pool: tuple(mat(f"{pool}_mat{i}") for i in range(len(tex)))
            for pool, tex in BACKGROUND_TEXTURES.items()
        },
        distractor_body=tuple(bid(f"distractor{i}") for i in range(n_distractors)),
        distractor_geom=tuple(gid(f"distractor{i}_geom") for i in range(n_distractors)),
        distractor_qpos=tuple(int(model.jnt_qposadr[j]) for j in dj),
        distractor_qvel=tuple(int(model.jnt_dofadr[j]) for j in dj),
    )
