"""The light, background and layout plans of :mod:`._libero_scene` written into a compiled MuJoCo scene.

:class:`SceneEditor` keeps the nominal values of one compiled scene (lights,
surface materials and textures, object positions, the hidden distractor pool of
:mod:`._libero_distractors`) and, before each episode, restores them and applies
the episode's dimension. It needs only ``mujoco`` (no LIBERO): LIBERO's scene is
a plain ``MjModel`` under robosuite's wrapper. Geom, material and texture names
are LIBERO's (``floor``, ``wall_*``, ``table_*``); a scene without one of them
simply has that surface unchanged, one compiled without the pool gets no distractors.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import mujoco
import numpy as np

from t3vf_rl.eval.suites._libero_distractors import (
    DISTRACTOR_POOL,
    choose_distractors,
    place_distractors,
    pool_names,
)
from t3vf_rl.eval.suites._libero_scene import (
    LIGHT_FIELDS,
    SURFACES,
    background_plan,
    layout_shifts,
    light_plan,
)

__all__ = ["HIDDEN_GROUP", "SceneEditor", "builtin_texture"]

#: Geom group of a parked distractor: robosuite's renderer shows groups 0-2 only (and 0 only with
#: ``render_collision_mesh``), and the support rays see groups 0-2.
HIDDEN_GROUP = 3
_RAY_GROUPS = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)


@functools.lru_cache(maxsize=32)
def builtin_texture(builtin: str, mark: str, rgb1: tuple, rgb2: tuple, width: int, height: int) -> np.ndarray:
    """``[height, width, 3]`` uint8 pixels from MuJoCo's built-in generator (a one-texture model, compiled).

    A checker is made at a quarter of the size and tiled, so a large texture
    shows 8x8 squares rather than MuJoCo's 2x2.

    Examples:
        >>> builtin_texture("checker", "none", (1, 0, 0), (0, 0, 1), 8, 8)[0, :4, 0].tolist()
        [255, 0, 255, 0]
    """
    reps = 4 if builtin == "checker" else 1
    w, h = max(2, -(-width // reps)), max(2, -(-height // reps))
    rgb = " ".join(f"{x:.3f}" for x in rgb1), " ".join(f"{x:.3f}" for x in rgb2)
    random = 0.05 if mark == "random" else 0.0
    xml = (f'<mujoco><asset><texture name="t" type="2d" builtin="{builtin}" mark="{mark}" rgb1="{rgb[0]}" '
           f'rgb2="{rgb[1]}" markrgb="0.9 0.9 0.9" random="{random}" width="{w}" height="{h}"/></asset></mujoco>')
    model = mujoco.MjModel.from_xml_string(xml)
    pixels = np.asarray(model.tex_data, dtype=np.uint8).reshape(h, w, int(model.tex_nchannel[0]))[..., :3]
    return np.ascontiguousarray(np.tile(pixels, (reps, reps, 1))[:height, :width])


def _name(model: mujoco.MjModel, kind: mujoco.mjtObj, i: int) -> str:
    return mujoco.mj_id2name(model, kind, i) or ""


def _texid(model: mujoco.MjModel, mat: int) -> int:
    tex = model.mat_texid[mat]  # MuJoCo >= 3.2: one texture per role, the colour (RGB) role is 1
    return int(tex[1] if np.ndim(tex) else tex)


class SceneEditor:
    """Restores one compiled scene to its nominal values and applies an episode's light / background / layout.

    Args:
        model: the scene's ``MjModel``.
        data: its ``MjData``.
        upload: called with a texture id after its pixels changed (the renderer's
            ``upload_texture``); ``None`` when nothing renders yet.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData,
                 upload: Callable[[int], None] | None = None) -> None:
        self.model, self.data, self.upload = model, data, upload
        self._lights = {f: np.array(getattr(model, f)) for f in LIGHT_FIELDS}
        self._headlight = np.array(model.vis.headlight.ambient)
        self._mat_rgba = np.array(model.mat_rgba)
        self.surfaces: dict[str, list[int]] = {s: [] for s in SURFACES}  # surface -> material ids
        for g in range(model.ngeom):
            name, mat = _name(model, mujoco.mjtObj.mjOBJ_GEOM, g), int(model.geom_matid[g])
            surface = ("floor" if name == "floor" else "wall" if "wall" in name
                       else "table" if "table" in name and "leg" not in name else None)
            if surface and mat >= 0 and mat not in self.surfaces[surface]:
                self.surfaces[surface].append(mat)
        self._tex: dict[int, np.ndarray] = {}  # nominal pixels of the textures we may overwrite
        for mats in self.surfaces.values():
            for t in (_texid(model, mat) for mat in mats):
                if t >= 0:
                    self._tex[t] = self._pixels(t).copy()
        self._changed: set[int] = set()
        self.objects = [(_name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.jnt_bodyid[j])),
                         int(model.jnt_qposadr[j]), int(model.jnt_bodyid[j]))
                        for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        # what the lights turn about: the objects' centre as built (fixed here: at a later reset ``data`` holds
        # whatever placement robosuite drew, which depends on the episodes before)
        self.centre = (np.array(data.xpos[[b for _, _, b in self.objects]]).mean(0) if self.objects
                       else np.zeros(3))
        # the distractor pool (with_distractors), by pool index: (body, geom, material); absent in a scene without
        self._pool: dict[int, tuple[int, int, int]] = {}
        kinds = (("body", mujoco.mjtObj.mjOBJ_BODY), ("geom", mujoco.mjtObj.mjOBJ_GEOM),
                 ("material", mujoco.mjtObj.mjOBJ_MATERIAL))
        for i, names in enumerate(zip(*(pool_names(kind) for kind, _ in kinds), strict=True)):
            ids = tuple(mujoco.mj_name2id(model, obj, name) for (_, obj), name in zip(kinds, names, strict=True))
            if min(ids) >= 0:
                self._pool[i] = ids
        self.distractor_bodies = frozenset(b for b, _, _ in self._pool.values())
        self._pool_nominal = {i: (np.array(model.body_pos[b]), np.array(model.body_quat[b]),
                                  int(model.geom_group[g]), int(model.geom_contype[g]),
                                  int(model.geom_conaffinity[g]), int(model.body_contype[b]),
                                  int(model.body_conaffinity[b]))
                              for i, (b, g, _) in self._pool.items()}
        self._park()

    def _pixels(self, tex: int) -> np.ndarray:
        m = self.model
        n = int(m.tex_width[tex]) * int(m.tex_height[tex]) * int(m.tex_nchannel[tex])
        return m.tex_data[int(m.tex_adr[tex]):int(m.tex_adr[tex]) + n]

    def _park(self) -> None:
        """Every pool distractor back under the floor, hidden and without collisions."""
        for i in self._pool:
            self._park_one(i)

    def _park_one(self, i: int) -> None:
        m = self.model
        b, g, _ = self._pool[i]
        pos, quat = self._pool_nominal[i][:2]
        m.body_pos[b], m.body_quat[b] = pos, quat
        m.geom_group[g] = HIDDEN_GROUP
        m.geom_contype[g] = m.geom_conaffinity[g] = 0
        m.body_contype[b] = m.body_conaffinity[b] = 0  # the broadphase filters bodies on these

    def _show(self, i: int, pose: tuple[float, float, float, float], rgba: Sequence[float]) -> None:
        m = self.model
        b, g, mat = self._pool[i]
        _, _, group, contype, conaffinity, bcontype, bconaffinity = self._pool_nominal[i]
        x, y, z, yaw = pose
        m.body_pos[b] = (x, y, z)
        m.body_quat[b] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        m.geom_group[g], m.geom_contype[g], m.geom_conaffinity[g] = group, contype, conaffinity
        m.body_contype[b], m.body_conaffinity[b] = bcontype, bconaffinity
        m.mat_rgba[mat] = rgba  # restore() puts the nominal colour back

    def restore(self) -> None:
        """Back to the nominal lights, materials, textures and parked distractors (the object positions come
        from the initial state)."""
        self._park()
        for f, v in self._lights.items():
            getattr(self.model, f)[:] = v
        self.model.vis.headlight.ambient[:] = self._headlight
        self.model.mat_rgba[:] = self._mat_rgba
        for t in sorted(self._changed):
            self._pixels(t)[:] = self._tex[t]
            if self.upload is not None:
                self.upload(t)
        self._changed.clear()

    def light(self, level: int, m: float, rng: np.random.Generator) -> None:
        """Apply :func:`light_plan` (about the objects' centre)."""
        nominal = {**self._lights, "headlight_ambient": self._headlight}
        plan = light_plan(nominal, level, m, rng, centre=self.centre)
        for f in LIGHT_FIELDS:
            getattr(self.model, f)[:] = plan[f].astype(getattr(self.model, f).dtype)
        self.model.vis.headlight.ambient[:] = plan["headlight_ambient"]

    def background(self, level: int, m: float, rng: np.random.Generator) -> None:
        """Apply :func:`background_plan`: tint the surfaces' materials or write a built-in texture into theirs."""
        for surface, change in background_plan(level, m, rng).items():
            for mat in self.surfaces[surface]:
                tex = _texid(self.model, mat)
                if change[0] == "tint" or tex < 0:
                    rgb, blend = (change[1], change[2]) if change[0] == "tint" else (change[3], 1.0)
                    nominal = self._mat_rgba[mat, :3]
                    self.model.mat_rgba[mat, :3] = (1 - blend) * nominal + blend * np.asarray(rgb)
                    continue
                w, h, c = (int(self.model.tex_width[tex]), int(self.model.tex_height[tex]),
                           int(self.model.tex_nchannel[tex]))
                pixels = self._pixels(tex).reshape(h, w, c)
                pixels[..., :3] = builtin_texture(*change[1:], w, h)
                self._changed.add(tex)
                if self.upload is not None:
                    self.upload(tex)

    def _root(self, geom: int) -> int:
        return int(self.model.body_rootid[self.model.geom_bodyid[geom]])

    def layout(self, m: float, rngs: Callable[[str], np.random.Generator]) -> list[str]:
        """Shift the objects that rest on the table (:func:`layout_shifts`); returns the names of those moved.

        Call after the initial state is loaded; ``rngs(name)`` is the object's own generator. The objects
        moved are the lowest layer (within 2 cm of the lowest body height): those on the table.
        An object's radius is the horizontal reach of its collision geoms' bounding spheres.
        """
        model, data = self.model, self.data
        mujoco.mj_forward(model, data)
        tables = {b for b in range(model.nbody) if "table" in _name(model, mujoco.mjtObj.mjOBJ_BODY, b)}
        # The objects on the table are the lowest layer (body heights within 2 cm of the lowest): what sits
        # on a plate, a box or in a drawer is higher, and stays. (Resting objects often touch the table
        # without a contact, so contacts do not tell.)
        z = np.array([data.xpos[b, 2] for _, _, b in self.objects])
        resting = {b for (_, _, b), zi in zip(self.objects, z, strict=True) if zi < z.min() + 0.02}
        movable = [i for i, (_, _, b) in enumerate(self.objects) if b in resting]
        if not movable:
            return []
        xy = np.array([data.qpos[adr:adr + 2] for _, adr, _ in self.objects])
        radii = np.full(len(self.objects), 0.03)
        for i, (_, _, body) in enumerate(self.objects):
            reach = [float(np.linalg.norm(data.geom_xpos[g, :2] - data.xpos[body, :2]) + model.geom_rbound[g])
                     for g in range(model.ngeom) if self._root(g) == body and model.geom_contype[g]]
            radii[i] = max(reach, default=0.03)
        lo, hi = xy.min(0) - 0.06, xy.max(0) + 0.06  # the workspace: the objects' box, widened by an L5 shift
        shifted = layout_shifts(xy[movable], radii[movable], m, [rngs(self.objects[i][0]) for i in movable], lo, hi)
        moved = []
        for i, cand in zip(movable, shifted, strict=True):
            name, adr, body = self.objects[i]
            data.qpos[adr:adr + 2] = cand
            mujoco.mj_forward(model, data)
            deep = any(d < -0.005 for a, b, d in ((self._root(c.geom[0]), self._root(c.geom[1]), c.dist)
                                                  for c in data.contact[:data.ncon])
                       if body in (a, b) and not tables & {a, b})
            if deep:  # into a fixture or a neighbour the radii missed: leave it where it was
                data.qpos[adr:adr + 2] = xy[i]
            elif not np.allclose(cand, xy[i]):
                moved.append(name)
        mujoco.mj_forward(model, data)
        return moved

    # ------------------------------------------------------------------ distractors
    def _is_support(self, geom: int) -> bool:
        """The floor and the table (what a distractor may stand on)."""
        name = _name(self.model, mujoco.mjtObj.mjOBJ_BODY, self._root(geom))
        return (self.model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_PLANE
                or _name(self.model, mujoco.mjtObj.mjOBJ_GEOM, geom) == "floor"
                or ("table" in name and "leg" not in _name(self.model, mujoco.mjtObj.mjOBJ_GEOM, geom)))

    def _footprints(self, z_lo: float, z_hi: float) -> tuple[np.ndarray, float]:
        """World-frame horizontal boxes ``(x, y, half x, half y)`` of every geom in ``[z_lo, z_hi]`` that is not
        the support or the pool (objects, fixtures, the robot, walls), and the top of all non-world geoms."""
        m, d = self.model, self.data
        rects, top = [], z_hi
        for g in range(m.ngeom):
            if self._is_support(g) or int(m.geom_bodyid[g]) in self.distractor_bodies:
                continue
            rot = d.geom_xmat[g].reshape(3, 3)
            centre = d.geom_xpos[g] + rot @ m.geom_aabb[g, :3]
            half = np.abs(rot) @ m.geom_aabb[g, 3:]
            if self._root(g) != 0:
                top = max(top, float(centre[2] + half[2]))
            if centre[2] - half[2] < z_hi and centre[2] + half[2] > z_lo:
                rects.append((centre[0], centre[1], half[0], half[1]))
        return np.array(rects, dtype=np.float64).reshape(-1, 4), top

    def _support_height(self, xy: np.ndarray, radius: float, z0: float, z_min: float) -> float | None:
        """Height of the floor or table under the whole disc (its centre and 8 points on its rim), if flat.

        Rays cast straight down from ``z0`` (above everything but the room): the first geom each hits must
        be the support, within 3 mm of the centre's height and above ``z_min``; anything in between (an
        object, a fixture, the arm above the spot) rejects it, and so does the table's edge."""
        hit = np.zeros(1, dtype=np.int32)
        down = np.array([0.0, 0.0, -1.0])
        heights = []
        for a in [None, *np.linspace(0.0, 2 * np.pi, 8, endpoint=False)]:
            p = xy if a is None else xy + radius * np.array([np.cos(a), np.sin(a)])
            dist = mujoco.mj_ray(self.model, self.data, np.array([p[0], p[1], z0]), down, _RAY_GROUPS, 1, -1, hit)
            if dist < 0 or not self._is_support(int(hit[0])):
                return None
            heights.append(z0 - dist)
        if heights[0] < z_min or max(abs(h - heights[0]) for h in heights) > 0.003:
            return None
        return heights[0]

    def _in_view(self, camera: int, point: np.ndarray, frac: float = 0.85) -> bool:
        """Whether ``point`` projects inside the central ``frac`` of the (square) frame of ``camera``."""
        d = self.data
        v = d.cam_xmat[camera].reshape(3, 3).T @ (point - d.cam_xpos[camera])  # camera frame: looks along -z
        if v[2] >= 0:
            return False
        half = frac * np.tan(np.radians(self.model.cam_fovy[camera]) / 2)
        return bool(abs(v[0]) < -v[2] * half and abs(v[1]) < -v[2] * half)

    def distractors(self, level: int, rng: np.random.Generator, rngs: Callable[[int], np.random.Generator], *,
                    interest: Sequence[int] = (), gripper: np.ndarray | None = None,
                    camera: int | None = None) -> list[str]:
        """Place the level's distractors (:func:`choose_distractors`, :func:`place_distractors`); returns their names.

        Call after the initial state is loaded and the objects moved. ``rng`` draws which pool objects and
        colours, ``rngs(k)`` the candidate poses of the k-th. The region is the free objects' box widened
        by 15 cm and, with ``camera``, the part of it in that camera's frame (the central 85 %); obstacles
        are the horizontal bounding boxes of every geom within 15 cm above the objects' lowest layer, 2 cm
        margin; ``interest`` (bodies: the task's objects) and ``gripper`` (xy) give the task's path, kept
        clear (6 cm between the objects, 4 cm from the gripper to each). One that then penetrates anything
        (the robot, a mesh its box missed) is parked again.
        """
        choice = choose_distractors(level, rng)
        if not choice or not self._pool or not self.objects:
            return []
        m, d = self.model, self.data
        mujoco.mj_forward(m, d)
        free = [b for _, _, b in self.objects]
        xy, z = np.array(d.xpos[free, :2]), float(d.xpos[free, 2].min())
        lo, hi = xy.min(0) - 0.15, xy.max(0) + 0.15
        rects, top = self._footprints(z - 0.05, z + 0.15)
        pts = [np.array(d.xpos[b, :2]) for b in interest]
        path = [(a, b, 0.06) for i, a in enumerate(pts) for b in pts[i + 1:]]
        if gripper is not None:
            path += [(np.asarray(gripper, dtype=np.float64)[:2], p, 0.04) for p in pts]

        def support(p: np.ndarray, radius: float) -> float | None:
            h = self._support_height(p, radius, top + 0.05, z - 0.1)
            if h is None or (camera is not None and not self._in_view(camera, np.array([p[0], p[1], h]))):
                return None
            return h

        shapes = [DISTRACTOR_POOL[i] for i, _ in choice]
        poses = place_distractors(shapes, [rngs(k) for k in range(len(choice))], lo, hi, rects, support, path=path)
        placed = []
        for (i, rgba), pose in zip(choice, poses, strict=True):
            if pose is None:
                continue
            self._show(i, pose, rgba)
            mujoco.mj_forward(m, d)
            g = self._pool[i][1]
            if any(c.dist < 0 for c in d.contact[:d.ncon] if g in (c.geom[0], c.geom[1])):
                self._park_one(i)
            else:
                placed.append(DISTRACTOR_POOL[i].name)
        mujoco.mj_forward(m, d)
        return placed
