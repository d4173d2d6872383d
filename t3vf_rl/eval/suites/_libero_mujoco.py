"""The light, background and layout plans of :mod:`._libero_scene` written into a compiled MuJoCo scene.

:class:`SceneEditor` keeps the nominal values of one compiled scene (lights,
surface materials and textures, object positions) and, before each episode,
restores them and applies the episode's dimension. It needs only ``mujoco``
(no LIBERO): LIBERO's scene is a plain ``MjModel`` under robosuite's wrapper.
Geom, material and texture names are LIBERO's (``floor``, ``wall_*``,
``table_*``); a scene without one of them simply has that surface unchanged.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import mujoco
import numpy as np

from t3vf_rl.eval.suites._libero_scene import (
    LIGHT_FIELDS,
    SURFACES,
    background_plan,
    layout_shifts,
    light_plan,
)

__all__ = ["SceneEditor", "builtin_texture"]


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

    def _pixels(self, tex: int) -> np.ndarray:
        m = self.model
        n = int(m.tex_width[tex]) * int(m.tex_height[tex]) * int(m.tex_nchannel[tex])
        return m.tex_data[int(m.tex_adr[tex]):int(m.tex_adr[tex]) + n]

    def restore(self) -> None:
        """Back to the nominal lights, materials and textures (the object positions come from the initial state)."""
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
