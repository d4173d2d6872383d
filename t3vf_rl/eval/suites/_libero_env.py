"""The LIBERO env of :mod:`t3vf_rl.eval.suites.libero`: :class:`LiberoEnv` and its camera geometry."""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from t3vf_rl import keys
from t3vf_rl.envs._specs import done_spec
from t3vf_rl.envs.perturbations import apply_noise, axis_quat, quat_mul, random_sign
from t3vf_rl.envs.queue import EpisodeSchedule, QueueView
from t3vf_rl.eval.suites._libero_distractors import with_distractors
from t3vf_rl.eval.suites._libero_episode import (
    _NOISE_KINDS,
    ACTION_DIM,
    LIBERO_SUITES,
    MIN_IMAGE_SIZE,
    NUM_INIT_STATES,
    SETTLE_ACTION,
    STATE_DIM,
    WRIST_IMAGE_KEY,
    LiberoEpisode,
    _benchmark,
    _suite_name,
    rewrite_instruction,
)

logger = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------ geometry
def _quat2axisangle(quat_xyzw: np.ndarray) -> np.ndarray:
    """robosuite's ``quat2axisangle`` (the state the LIBERO datasets carry)."""
    w = float(np.clip(quat_xyzw[3], -1.0, 1.0))
    den = math.sqrt(max(1.0 - w * w, 0.0))
    if den < 1e-8:
        return np.zeros(3)
    return np.asarray(quat_xyzw[:3]) * 2.0 * math.acos(w) / den


# ------------------------------------------------------------------------------------------ the env
class LiberoEnv(EnvBase):
    """One LIBERO env (``batch_size=[]``) with the VLA keys; runs an episode list in order.

    Observations: ``keys.IMAGE_KEY`` uint8 ``[3, H, W]`` (agentview, upright,
    with the episode's sensor noise), optionally :data:`WRIST_IMAGE_KEY`,
    ``keys.STATE_KEY`` float32 ``[8]``, ``keys.INSTRUCTION_KEY`` (str),
    ``keys.SUCCESS_KEY`` bool ``[1]``, ``keys.EPISODE_ID_KEY`` int64 ``[1]``.
    Action float32 ``[7]`` in ``[-1, 1]`` (clipped; NaN raises). Reward 1.0
    on the success step, which terminates; the suite's horizon truncates.

    Episodes: with ``episodes`` the list is run in order (``episode_id`` = index;
    once exhausted the env holds still with id -1, like ``TabletopEnv``), or
    taken from a queue shared with other envs (:mod:`t3vf_rl.envs.queue`); otherwise clean episodes of ``task_id`` from random initial states (id -1).
    The LIBERO scene is built once per task (~10 s) and rebuilt when the next
    episode belongs to another task.

    Args:
        suite: a key of :data:`LIBERO_SUITES` (``"spatial"`` etc. also accepted).
        task_id: the task of free-running episodes.
        episodes: a list of :class:`LiberoEpisode` (any tasks of ``suite``).
        image_size: side of the square renders (LIBERO's default is 128; 224 for many VLAs).
        wrist_image: also render the wrist camera (about 2x the render cost).
        settle_steps: no-op steps after each reset.
        max_steps: horizon in policy steps (default: the suite's).
        seed: seed of the free-running initial-state draws.
        device: device of the output tensors.

    Examples:
        >>> env = LiberoEnv("libero_spatial", task_id=0, image_size=64)
        >>> env.rollout(3)["observation", "image"].shape
        torch.Size([3, 3, 64, 64])
    """

    batch_locked = True

    def __init__(
        self,
        suite: str = "libero_spatial",
        task_id: int = 0,
        *,
        episodes: Sequence[LiberoEpisode] | None = None,
        image_size: int = 128,
        wrist_image: bool = False,
        settle_steps: int = 10,
        max_steps: int | None = None,
        seed: int | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        self.suite = _suite_name(suite)
        if isinstance(image_size, bool) or not isinstance(image_size, int) or image_size < MIN_IMAGE_SIZE:
            raise ValueError(f"image_size={image_size!r} must be an integer >= {MIN_IMAGE_SIZE}")
        if settle_steps < 0:
            raise ValueError(f"settle_steps={settle_steps} must be >= 0")
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"max_steps={max_steps} must be >= 1")
        super().__init__(device=device, batch_size=torch.Size([]))
        self._bench = _benchmark(self.suite)
        if not 0 <= task_id < self._bench.n_tasks:
            raise ValueError(f"task_id={task_id} must lie in [0, {self._bench.n_tasks - 1}] for {self.suite}")
        self.task_id = task_id
        self.image_size = image_size
        self.wrist_image = wrist_image
        self.settle_steps = settle_steps
        self.max_steps = max_steps or LIBERO_SUITES[self.suite]
        self._schedule = EpisodeSchedule()
        self._held: TensorDict | None = None  # what an exhausted env returns at every step
        self._last: TensorDict | None = None  # the last output (what an env exhausted after an episode holds)
        self._current_id = -1
        self._sim: Any = None
        self._sim_task = -1
        self._init_states: np.ndarray | None = None
        self._nominal_camera: tuple[np.ndarray, np.ndarray] | None = None
        self._episode: LiberoEpisode | None = None
        self._noise_rng: np.random.Generator | None = None
        self._instruction = ""
        self._t = 0
        self._rng = np.random.default_rng(seed)
        if episodes is not None:
            self.set_episodes(episodes)
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        h = self.image_size
        dev = self.device
        obs = Composite(device=dev)
        obs[keys.IMAGE_KEY] = Bounded(0, 255, shape=(3, h, h), dtype=torch.uint8, device=dev)
        if self.wrist_image:
            obs[WRIST_IMAGE_KEY] = Bounded(0, 255, shape=(3, h, h), dtype=torch.uint8, device=dev)
        obs[keys.STATE_KEY] = Unbounded(shape=(STATE_DIM,), dtype=torch.float32, device=dev)
        obs[keys.INSTRUCTION_KEY] = NonTensor(shape=(), example_data="put the bowl on the plate", device=dev)
        obs[keys.SUCCESS_KEY] = Categorical(2, shape=(1,), dtype=torch.bool, device=dev)
        obs[keys.EPISODE_ID_KEY] = Unbounded(shape=(1,), dtype=torch.int64, device=dev)
        self.observation_spec = obs
        self.action_spec = Bounded(-1.0, 1.0, shape=(ACTION_DIM,), dtype=torch.float32, device=dev)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=dev)
        self.done_spec = done_spec(dev)

    # ------------------------------------------------------------------ episodes
    def set_episodes(self, episodes: Sequence[LiberoEpisode] | QueueView | None) -> None:
        """Run ``episodes`` (a list, or a queue shared with other envs) from the next reset on (``None``: free-running)."""
        if isinstance(episodes, QueueView):  # specs are checked as they are handed out
            self._schedule.set(episodes)
            return
        if episodes is not None:
            episodes = list(episodes)
            if not episodes:
                raise ValueError("episodes must not be empty")
            for i, e in enumerate(episodes):
                if not isinstance(e, LiberoEpisode):
                    raise TypeError(f"episodes[{i}] must be a LiberoEpisode, got {type(e).__name__}")
                if _suite_name(e.suite) != self.suite:
                    raise ValueError(f"episodes[{i}].suite={e.suite!r} differs from the env's suite {self.suite!r}")
                if not 0 <= e.task_id < self._bench.n_tasks:
                    raise ValueError(f"episodes[{i}].task_id={e.task_id} must lie in [0, {self._bench.n_tasks - 1}]")
        self._schedule.set(episodes)

    @property
    def episode(self) -> LiberoEpisode | None:
        """The running episode."""
        return self._episode

    def _next_spec(self) -> tuple[LiberoEpisode, int]:
        return self._schedule.next(self._free_episode, check=self._check_episode)

    def _free_episode(self) -> LiberoEpisode:
        """An episode of ``task_id`` from a random initial state."""
        return LiberoEpisode(self.suite, self.task_id, int(self._rng.integers(NUM_INIT_STATES)))

    def _check_episode(self, spec: object) -> None:
        if not isinstance(spec, LiberoEpisode) or _suite_name(spec.suite) != self.suite:
            raise TypeError(f"the episode queue handed out {spec!r}, expected a LiberoEpisode of {self.suite!r}")

    # ------------------------------------------------------------------ LIBERO
    def _build(self, task_id: int) -> None:
        from libero.libero import get_libero_path
        from libero.libero.envs import OffScreenRenderEnv

        if self._sim is not None:
            self._sim.close()
        task = self._bench.get_task(task_id)
        bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
        cams = ["agentview"] + (["robot0_eye_in_hand"] if self.wrist_image else [])
        # hard_reset=False: a reset keeps the compiled model (LIBERO's default rebuilds it, ~6 s each);
        # the fixed initial state then overwrites the whole simulator state anyway.
        self._sim = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=self.image_size,
                                       camera_widths=self.image_size, camera_names=cams, hard_reset=False)
        self._add_distractor_pool()
        self._sim_task = task_id
        self._task_language = task.language
        with contextlib.redirect_stdout(io.StringIO()):
            self._init_states = np.asarray(self._bench.get_task_init_states(task_id))
        self._sim.seed(0)
        self._sim.reset()  # the first reset builds the robosuite model; the camera exists only afterwards
        model = self._sim.sim.model
        cam = model.camera_name2id("agentview")
        self._cam_id = cam
        self._nominal_camera = (np.array(model.cam_pos[cam]), np.array(model.cam_quat[cam]))
        # imports mujoco: only with LIBERO
        from t3vf_rl.eval.suites._libero_mujoco import SceneEditor

        self._scene = SceneEditor(model._model, self._sim.sim.data._data, self._upload_texture)
        logger.info("LIBERO %s task %d built (%s)", self.suite, task_id, task.name)

    def _add_distractor_pool(self) -> None:
        """Recompile the scene with the layout dimension's distractor pool (:mod:`._libero_distractors`).

        Static bodies appended last: ``nq`` / ``nv`` and every existing index are unchanged, so the
        fixed initial states load as they are. The model's statistics (``stat``: the renderer's clip
        planes and shadow frustum scale with its extent) are put back to the scene's own, so a clean
        episode renders and steps as on the scene without the pool.
        """
        env = self._sim.env
        old = env.sim.model._model.stat
        stat = {f: np.array(getattr(old, f)) for f in ("center", "extent", "meaninertia", "meanmass", "meansize")}
        # robosuite's own reload from XML: a new MjSim, robots and references re-bound, render context rebuilt
        env.reset_from_xml_string(with_distractors(env.model.get_xml()))
        new = env.sim.model._model.stat
        for f, v in stat.items():
            if v.ndim:
                getattr(new, f)[:] = v
            else:
                setattr(new, f, float(v))

    def _interest(self) -> list[int]:
        """Bodies of the task's objects (LIBERO's ``obj_of_interest``): the layout keeps distractors off their path.

        A region of interest (``wooden_cabinet_1_middle_region``) stands for the object it belongs to."""
        ids = self._sim.env.obj_body_id
        out = []
        for name in getattr(self._sim.env, "obj_of_interest", ()):
            owner = name if name in ids else max((k for k in ids if name.startswith(f"{k}_")), key=len, default=None)
            if owner is not None and ids[owner] not in out:
                out.append(ids[owner])
        return out

    def _perturb_camera(self, ep: LiberoEpisode) -> None:
        sim = self._sim.sim
        pos0, quat0 = self._nominal_camera
        sim.model.cam_pos[self._cam_id] = pos0
        sim.model.cam_quat[self._cam_id] = quat0
        if ep.dimension != "camera":
            return
        sim.forward()
        rng, m = ep.rng("camera"), ep.magnitude()
        xpos = np.array(sim.data.cam_xpos[self._cam_id])
        forward = -np.array(sim.data.cam_xmat[self._cam_id]).reshape(3, 3)[:, 2]
        objects = [b for b in range(sim.model.nbody) if sim.model.body_parentid[b] == 0 and b > 0
                   and b not in self._scene.distractor_bodies]  # the parked pool is no part of the scene
        z = float(np.median(sim.data.xpos[objects, 2])) if objects else 0.9
        t = (z - xpos[2]) / forward[2] if abs(forward[2]) > 1e-6 else 1.0
        pivot = xpos + max(t, 0.1) * forward  # the point of the scene the camera looks at
        yaw = math.radians(12.0 * m) * random_sign(rng)
        roll = math.radians(2.0 * m) * random_sign(rng)
        rz = axis_quat(np.array([0.0, 0.0, 1.0]), yaw)
        c, s = math.cos(yaw), math.sin(yaw)
        offset = (np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ (xpos - pivot)) * (1.0 + 0.07 * m)
        # the camera is a child of the world body in LIBERO's arenas: model pose == world pose
        sim.model.cam_pos[self._cam_id] = pivot + offset
        quat = quat_mul(rz, quat0)
        sim.model.cam_quat[self._cam_id] = quat_mul(quat, axis_quat(np.array([0.0, 0.0, 1.0]), roll))

    def _upload_texture(self, tex: int) -> None:
        # robosuite creates its render context at the first render; until then the model's pixels are what it uploads
        ctx = getattr(self._sim.sim, "_render_context_offscreen", None)
        if ctx is not None:  # (its own upload_texture hands mujoco robosuite's model wrapper, which 3.x refuses)
            import mujoco

            ctx.gl_ctx.make_current()
            mujoco.mjr_uploadTexture(self._sim.sim.model._model, ctx.con, tex)

    def _perturb_scene(self, ep: LiberoEpisode) -> None:
        """Light and background (:mod:`._libero_mujoco`), on the model before the initial state is loaded."""
        self._scene.restore()
        if ep.dimension == "light":
            self._scene.light(ep.level, ep.magnitude(), ep.choice_rng("light"))
        elif ep.dimension == "background":
            self._scene.background(ep.level, ep.magnitude(), ep.choice_rng("background"))

    def _perturb_robot(self, ep: LiberoEpisode) -> None:
        if ep.dimension != "robot":
            return
        rng, m = ep.rng("robot"), ep.magnitude()
        robot = self._sim.robots[0]
        idx = robot._ref_joint_pos_indexes  # robosuite's own index of the arm joints in qpos
        direction = rng.normal(size=len(idx))
        direction /= np.linalg.norm(direction)
        sim = self._sim.sim
        sim.data.qpos[idx] = sim.data.qpos[idx] + 0.1 * m * direction
        sim.data.qvel[idx] = 0.0
        sim.forward()

    def _image(self, obs: dict, name: str, noisy: bool) -> torch.Tensor:
        img = np.ascontiguousarray(obs[name][::-1, ::-1])  # LIBERO renders upside down
        if noisy and self._noise_rng is not None:
            img = apply_noise(img, self._noise_kind, self._noise_severity, self._noise_rng)
        return torch.from_numpy(img).permute(2, 0, 1).contiguous()

    def _output(self, obs: dict, success: bool) -> TensorDict:
        state = np.concatenate([obs["robot0_eef_pos"], _quat2axisangle(obs["robot0_eef_quat"]),
                                obs["robot0_gripper_qpos"]]).astype(np.float32)
        data = {
            keys.IMAGE_KEY: self._image(obs, "agentview_image", True),
            keys.STATE_KEY: torch.from_numpy(state),
            keys.SUCCESS_KEY: torch.tensor([success]),
            keys.EPISODE_ID_KEY: torch.tensor([self._current_id], dtype=torch.int64),
        }
        if self.wrist_image:
            data[WRIST_IMAGE_KEY] = self._image(obs, "robot0_eye_in_hand_image", False)
        out = TensorDict(data, batch_size=[])
        out.set_non_tensor(keys.INSTRUCTION_KEY, self._instruction)
        return out if self.device == torch.device("cpu") else out.to(self.device)

    # ------------------------------------------------------------------ EnvBase
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        ep, self._current_id = self._next_spec()
        exhausted = self._current_id < 0 and self._schedule.scheduled
        if exhausted and self._last is not None:
            # nothing left to run: hold the last frame (a LIBERO reset settles, and may rebuild, for ~1-10 s)
            held = self._last.clone()
            false = torch.zeros(1, dtype=torch.bool)
            held.update({keys.EPISODE_ID_KEY: torch.tensor([-1]), keys.SUCCESS_KEY: false.clone(), "done": false,
                         "terminated": false.clone(), "truncated": false.clone()})
            held.exclude("reward", inplace=True)
            self._held = held
            return held.clone()
        if self._sim is None or ep.task_id != self._sim_task:
            self._build(ep.task_id)
        else:
            self._sim.reset()
        self._episode = ep
        self._perturb_camera(ep)
        self._perturb_scene(ep)
        if ep.init_state >= len(self._init_states):
            raise ValueError(f"init_state={ep.init_state}: task {ep.task_id} has {len(self._init_states)} states")
        # MjData holds more than the flattened state (solver warm start, actuator activations): clear it,
        # so the same initial state gives the same episode whatever ran before.
        self._sim.sim.reset()
        for robot in self._sim.robots:  # robosuite's gripper keeps its last command (only a hard reset clears it)
            robot.gripper.current_action = np.zeros_like(robot.gripper.current_action)
        obs = self._sim.set_init_state(self._init_states[ep.init_state])
        self._perturb_robot(ep)
        if ep.dimension == "layout":  # objects move within the workspace, each in its own level-free direction
            moved = self._scene.layout(ep.magnitude(), lambda name: ep.choice_rng(f"layout/{name}"))
            # then distractors, clear of the moved objects and off the task's path (level-free choices)
            placed = self._scene.distractors(ep.level, ep.choice_rng("layout/distractors"),
                                             lambda k: ep.choice_rng(f"layout/distractor{k}"),
                                             interest=self._interest(), gripper=obs["robot0_eef_pos"][:2],
                                             camera=self._cam_id)
            logger.info("LIBERO layout L%d: moved %s, distractors %s", ep.level, moved, placed)
        for _ in range(self.settle_steps):
            obs, _, _, _ = self._sim.step(SETTLE_ACTION)
        self._instruction = self._task_language
        if ep.dimension == "language":
            self._instruction = rewrite_instruction(self._task_language, ep.level, ep.rng("language"))
        self._noise_rng = None
        if ep.dimension == "noise":
            self._noise_rng = ep.rng("noise")
            self._noise_kind = _NOISE_KINDS[int(self._noise_rng.integers(len(_NOISE_KINDS)))]
            self._noise_severity = ep.magnitude()
        self._t = 0
        out = self._output(obs, False)
        false = torch.zeros(1, dtype=torch.bool)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        self._held = out.clone() if exhausted else None
        self._last = out
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._held is not None:  # nothing left to run (id -1): hold still, no physics, no render
            out = self._held.clone()
            out.set("reward", torch.zeros(1, dtype=torch.float32))
            return out
        action = tensordict.get(keys.ACTION_KEY).detach().cpu().double().numpy().reshape(ACTION_DIM)
        if np.isnan(action).any():
            raise ValueError(f"LiberoEnv: NaN in action {action.tolist()}")
        obs, _, done, _ = self._sim.step(np.clip(action, -1.0, 1.0))
        self._t += 1
        success = bool(done)  # LIBERO's done is its goal predicate
        truncated = self._t >= self.max_steps and not success
        out = self._output(obs, success)
        out.update({
            "reward": torch.tensor([float(success)], dtype=torch.float32),
            "done": torch.tensor([success or truncated]),
            "terminated": torch.tensor([success]),
            "truncated": torch.tensor([truncated]),
        })
        self._last = out
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        if self._sim is not None:
            self._sim.close()
            self._sim = None
        super().close(raise_if_closed=raise_if_closed)
