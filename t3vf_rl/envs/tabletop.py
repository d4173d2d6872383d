"""The simulator core shared by the TorchRL and gymnasium envs.

:class:`TabletopSim` owns one compiled model per *structure* (number/shape of
layout distractors), each with its ``MjData`` and one reused
:class:`~t3vf_rl.envs.render.SharedContextRenderer`. Resetting into an episode edits model fields in place
(camera pose, lights, materials, plate/zone poses) and restores them from a
saved copy at the next reset, so switching camera/light/background/noise/
language/robot-init between episodes never rebuilds the model or renderer;
only a layout episode with a new distractor structure compiles (and caches) a
new model. Control runs at 10 Hz: each step interpolates the mocap target over
20 physics substeps of 5 ms.

State vector (float32, 4): hand position xyz (metres, world frame) and the
gripper opening in ``[0, 1]`` (0 closed, 1 fully open).

Action (float32, 4) in ``[-1, 1]``: ``a[:3] * 0.025`` m displacement of the
mocap target (clipped to the workspace box), ``a[3]`` the absolute gripper
command (-1 fully open, +1 fully closed). Out-of-range actions are clipped to
``[-1, 1]``; NaN/inf raise ``ValueError``. An episode with a dynamics dimension
(``bias``, ``rotation``, ``latency``; :mod:`~t3vf_rl.envs.dynamics`) maps the clipped
xyz command through its :class:`~t3vf_rl.envs.dynamics.DynamicsShift` first.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Sequence

import mujoco  # its GL backend is chosen where the GL context is made (envs.render), not at import
import numpy as np

from t3vf_rl.envs.dynamics import DelayLine, delay_line
from t3vf_rl.envs.perturbations import (
    EpisodeConfig,
    EpisodeSpec,
    apply_noise,
    sample_episode,
)
from t3vf_rl.envs.render import RendererCache, SharedContextRenderer, ensure_gl_backend
from t3vf_rl.envs.scene import (
    BLOCK_HALF,
    BLOCK_NAMES,
    DISTRACTOR_SHAPES,
    FINGER_MAX,
    PLATE_HALF_HEIGHT,
    SURFACES,
    SceneHandles,
    build_scene,
)
from t3vf_rl.envs.tasks import SceneState, TaskDef, get_task

__all__ = ["TabletopSim", "STATE_DIM", "ACTION_DIM", "MAX_DELTA", "WORKSPACE_LOW", "WORKSPACE_HIGH"]

logger = logging.getLogger(__name__)

STATE_DIM: int = 4
ACTION_DIM: int = 4
#: Metres of mocap travel per unit action (``a[:3] * MAX_DELTA``; also the experts' gain scale).
MAX_DELTA: float = 0.025
#: Bounds of the mocap target (hand position), metres. z >= 0.03 keeps the fingertips off the table.
WORKSPACE_LOW = np.array([-0.26, -0.2, 0.03])
WORKSPACE_HIGH = np.array([0.26, 0.22, 0.26])
SUBSTEPS: int = 20
_INTERP_CHUNKS: int = 4  # mocap waypoints per control step (SUBSTEPS / chunks physics steps each)
_MAX_LAG: float = 0.05  # the mocap target never runs further than this ahead of the hand
_MAX_CACHED_STRUCTURES: int = 12  # 5 layout structures per pool + clean


class _Structure:
    """One compiled model with its data, renderer and the default values runtime edits restore."""

    _FIELDS = (
        "cam_pos",
        "cam_quat",
        "cam_fovy",
        "light_active",
        "light_diffuse",
        "light_specular",
        "light_dir",
        "mat_rgba",
        "geom_matid",
        "geom_rgba",
        "body_pos",
    )

    def __init__(self, shapes: tuple, image_size: int, renderers: RendererCache | None = None) -> None:
        self.shapes = shapes
        self.model, self.h = build_scene(shapes, image_size=image_size)
        self.data = mujoco.MjData(self.model)
        # with a cache shared by several sims the renderer is looked up at each use (the cache may
        # have closed and remade it meanwhile); else this structure owns one
        self._cache = renderers
        self._own = None if renderers is not None else SharedContextRenderer(self.model, image_size, image_size)
        self.defaults = {f: getattr(self.model, f).copy() for f in self._FIELDS}
        self.headlight_ambient = self.model.vis.headlight.ambient.copy()

    @property
    def renderer(self) -> SharedContextRenderer:
        return self._own if self._cache is None else self._cache.get(self.shapes, self.model)

    def restore(self) -> None:
        for f, v in self.defaults.items():
            getattr(self.model, f)[...] = v
        self.model.vis.headlight.ambient[:] = self.headlight_ambient

    def close(self) -> None:
        if self._own is not None:  # a shared cache's renderers are closed by its owner
            self._own.close()


#: Largest image side: the offscreen GL buffer is allocated at this size (larger ones fail inside MuJoCo).
MAX_IMAGE_SIZE = 1024


class TabletopSim:
    """MuJoCo tabletop simulator: scene, tasks, perturbations, rendering.

    Args:
        image_size: side of the square RGB observation (default 64).
        pool: variation pool (``"train"`` or ``"eval"``) of episodes whose spec has ``pool=None``.
        renderers: a :class:`~t3vf_rl.envs.render.RendererCache` shared with other sims of the same
            image size (one renderer per scene structure for all of them); ``None``: this sim
            makes its own renderer per structure.

    Examples:
        >>> sim = TabletopSim()
        >>> obs = sim.reset(EpisodeSpec("lift_red", "light", 3, seed=0))
        >>> obs["image"].shape, obs["state"].shape
        ((64, 64, 3), (4,))
        >>> from t3vf_rl.envs.experts import expert_command
        >>> obs, reward, terminated, truncated = sim.step(expert_command(sim))
    """

    renders: int = 0

    def __init__(self, image_size: int = 64, pool: str = "eval", renderers: RendererCache | None = None) -> None:
        if not isinstance(image_size, (int, np.integer)) or not 8 <= image_size <= MAX_IMAGE_SIZE:
            raise ValueError(f"image_size must be an int in 8..{MAX_IMAGE_SIZE}, got {image_size!r}.")
        if pool not in ("train", "eval"):
            raise ValueError(f"pool must be 'train' or 'eval', got {pool!r}.")
        if renderers is not None and (renderers.height, renderers.width) != (image_size, image_size):
            raise ValueError(f"renderers make {renderers.height}x{renderers.width} images, "
                             f"this sim {image_size}x{image_size}.")
        ensure_gl_backend()
        self.image_size = int(image_size)
        self._renderers = renderers
        self.pool = pool
        self._structures: OrderedDict[tuple, _Structure] = OrderedDict()
        self.builds = 0  # number of compiled models so far (renderers too, unless a shared cache makes them)
        self._s: _Structure = self._structure(())
        self.config: EpisodeConfig | None = None
        self.task: TaskDef | None = None
        self.steps = 0
        self._noise_rng = np.random.default_rng(0)
        self._delay: DelayLine | None = None
        self._mocap = np.zeros(3)
        self._success = False
        self._image: np.ndarray | None = None

    # ------------------------------------------------------------------ structures
    def _structure(self, shapes: tuple) -> _Structure:
        s = self._structures.get(shapes)
        if s is None:
            s = _Structure(shapes, self.image_size, self._renderers)
            self.builds += 1
            logger.debug("compiled scene structure %s (build #%d)", shapes, self.builds)
            self._structures[shapes] = s
            if len(self._structures) > _MAX_CACHED_STRUCTURES:
                _, old = self._structures.popitem(last=False)
                old.close()
        self._structures.move_to_end(shapes)
        return s

    @property
    def model(self) -> mujoco.MjModel:
        return self._s.model

    @property
    def data(self) -> mujoco.MjData:
        return self._s.data

    @property
    def renderer(self) -> SharedContextRenderer:
        return self._s.renderer

    # ------------------------------------------------------------------ episode
    def reset(
        self, spec: EpisodeSpec | None = None, *, task: str | None = None, seed: int = 0
    ) -> dict[str, np.ndarray | str]:
        """Start the episode ``spec`` (or the clean episode ``task``/``seed``)."""
        if spec is None:
            if task is None:
                raise ValueError("reset needs an EpisodeSpec or a task name.")
            spec = EpisodeSpec(task, "clean", 0, int(seed))
        cfg = sample_episode(spec, self.pool)
        self.config = cfg
        self.task = get_task(spec.task)
        self._s = self._structure(cfg.structure)
        m, d, h = self.model, self.data, self._s.h
        self._s.restore()
        mujoco.mj_resetData(m, d)

        # camera
        m.cam_pos[h.camera] = cfg.camera.pos
        m.cam_quat[h.camera] = cfg.camera.quat
        m.cam_fovy[h.camera] = cfg.camera.fovy
        # lights
        li = list(h.lights)
        m.light_active[li] = cfg.light_active
        m.light_diffuse[li] = cfg.light_diffuse
        m.light_specular[li] = cfg.light_specular
        m.light_dir[li] = cfg.light_dir / np.linalg.norm(cfg.light_dir, axis=1, keepdims=True)
        m.vis.headlight.ambient[:] = cfg.headlight_ambient
        # background
        for surf in SURFACES:
            mode, idx, rgba = cfg.surfaces[surf]
            geom = h.surface_geom[surf]
            if mode == "texture":
                m.geom_matid[geom] = h.pool_materials[cfg.pool][idx]
            elif mode == "tint":
                mat = h.clean_material[surf]
                blend = rgba[3]
                m.mat_rgba[mat, :3] = (1 - blend) * m.mat_rgba[mat, :3] + blend * np.asarray(
                    rgba[:3]
                )
        # static items
        m.body_pos[h.plate_body] = (*cfg.positions["plate"], PLATE_HALF_HEIGHT)
        m.body_pos[h.zone_body, :2] = cfg.positions["zone"]
        # free bodies
        for name in BLOCK_NAMES:
            a = h.block_qpos[name]
            d.qpos[a : a + 7] = (*cfg.positions[name], BLOCK_HALF, 1, 0, 0, 0)
        shapes = DISTRACTOR_SHAPES[cfg.pool]
        for (slot, rgba, xy), body_q, geom in zip(
            cfg.distractors, h.distractor_qpos, h.distractor_geom, strict=True
        ):
            shape = shapes[slot % len(shapes)]
            z = (
                shape[1][2]
                if shape[0] in ("box", "ellipsoid")
                else (shape[1][1] if shape[0] == "cylinder" else shape[1][0])
            )
            d.qpos[body_q : body_q + 7] = (*xy, z + 0.001, 1, 0, 0, 0)
            m.geom_rgba[geom] = rgba
        hq = h.hand_qpos
        d.qpos[hq : hq + 7] = (*cfg.grip_start, 1, 0, 0, 0)
        self._mocap = cfg.grip_start.copy()
        d.mocap_pos[h.mocap_id] = self._mocap
        finger = cfg.opening * FINGER_MAX
        for qa, act in zip(h.finger_qpos, h.finger_act, strict=True):
            d.qpos[qa] = finger
            d.ctrl[act] = finger
        mujoco.mj_forward(m, d)
        self.steps = 0
        self._noise_rng = np.random.default_rng(cfg.noise_seed)
        self._delay = delay_line(cfg.dynamics)
        self._success = self.task.success(self.scene_state())
        return self._observe()

    def step(self, action: np.ndarray | Sequence[float]) -> tuple[dict, float, bool, bool]:
        """Advance one 10 Hz control step.

        Returns:
            ``(obs, reward, terminated, truncated)``: reward 1.0 on success
            (which terminates), truncated at the task horizon.
        """
        if self.config is None:
            raise RuntimeError("call reset() before step().")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (ACTION_DIM,):
            raise ValueError(
                f"action must have {ACTION_DIM} elements, got shape {np.shape(action)}."
            )
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {a.tolist()}.")
        a = np.clip(a, -1.0, 1.0)  # documented clipping of out-of-bounds actions
        if self.config.dynamics is not None:  # the episode's actuation shift (envs.dynamics)
            a = self.config.dynamics.apply(a)
            if self._delay is not None:
                a[:3] = self._delay.push(a[:3])
        m, d, h = self.model, self.data, self._s.h
        hand = d.xpos[h.hand_body]
        start = self._mocap
        target = np.clip(start + a[:3] * MAX_DELTA, WORKSPACE_LOW, WORKSPACE_HIGH)
        # keep the target near the hand so a blocked hand cannot wind up a large weld force
        off = target - hand
        n = np.linalg.norm(off)
        if n > _MAX_LAG:
            target = hand + off * (_MAX_LAG / n)
        finger = (1.0 - a[3]) * 0.5 * FINGER_MAX
        d.ctrl[list(h.finger_act)] = finger
        per = SUBSTEPS // _INTERP_CHUNKS
        for k in range(1, _INTERP_CHUNKS + 1):
            d.mocap_pos[h.mocap_id] = start + (target - start) * (k / _INTERP_CHUNKS)
            mujoco.mj_step(m, d, per)
        self._mocap = target
        self.steps += 1
        self._success = self.task.success(self.scene_state())
        terminated = self._success
        truncated = (not terminated) and self.steps >= self.task.horizon
        return self._observe(), float(terminated), terminated, truncated

    # ------------------------------------------------------------------ observations
    @property
    def success(self) -> bool:
        return self._success

    @property
    def instruction(self) -> str:
        return self.config.instruction

    def state(self) -> np.ndarray:
        """The 4-D float32 proprioceptive state (hand xyz, opening in [0, 1])."""
        d, h = self.data, self._s.h
        q = 0.5 * (d.qpos[h.finger_qpos[0]] + d.qpos[h.finger_qpos[1]])
        return np.array(
            [*d.xpos[h.hand_body], min(max(q / FINGER_MAX, 0.0), 1.0)], dtype=np.float32
        )

    def scene_state(self) -> SceneState:
        """True positions of everything the predicates and experts read."""
        d, m, h = self.data, self.model, self._s.h
        return SceneState(
            blocks={n: d.xpos[h.block_body[n]].copy() for n in BLOCK_NAMES},
            plate=m.body_pos[h.plate_body, :2].copy(),
            zone=m.body_pos[h.zone_body, :2].copy(),
            grip=d.xpos[h.hand_body].copy(),
            finger=float(0.5 * (d.qpos[h.finger_qpos[0]] + d.qpos[h.finger_qpos[1]])),
        )

    def render_clean(self) -> np.ndarray:
        """The ``[H, W, 3]`` uint8 frame of the main camera, before sensor noise."""
        r = self.renderer
        r.update_scene(self.data, camera=self._s.h.camera, model=self.model)  # a shared renderer draws this model
        TabletopSim.renders += 1
        return r.render()  # releases the GL context: the env may step in another thread next

    def _observe(self) -> dict[str, np.ndarray | str]:
        img = self.render_clean()
        if self.config.noise is not None:
            kind, severity = self.config.noise
            img = apply_noise(img, kind, severity, self._noise_rng)
        self._image = img
        return {"image": img, "state": self.state(), "instruction": self.config.instruction}

    @property
    def image(self) -> np.ndarray:
        """The last observed (noisy, if the episode has sensor noise) frame."""
        return self._image

    def close(self) -> None:
        for s in self._structures.values():
            s.close()
        self._structures.clear()

    @property
    def handles(self) -> SceneHandles:
        return self._s.h
