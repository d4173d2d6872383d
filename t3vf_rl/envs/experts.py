"""Scripted experts that read the true simulator state.

Each expert is a *stateless* waypoint controller: the action is a function of
the current :class:`~t3vf_rl.envs.tasks.SceneState` only (grasped or not is read
from the fingers and the block pose), so it recovers from slips and needs no
per-env memory -- which makes it trivially batchable over a ``SerialEnv``.

:class:`ScriptedExpert` is the TorchRL policy: it finds the simulator of every
sub-env of a :class:`~t3vf_rl.envs.TabletopEnv`, a ``SerialEnv`` of them or a
``TransformedEnv`` around either, and writes ``[*B, 4]`` actions. Sub-envs in
other processes (``ParallelEnv``) are out of reach and raise a clear error.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from t3vf_rl import keys
from t3vf_rl.envs.dynamics import DelayLine, DynamicsShift
from t3vf_rl.envs.scene import BLOCK_HALF, PLATE_TOP
from t3vf_rl.envs.tabletop import MAX_DELTA, TabletopSim
from t3vf_rl.envs.tasks import SceneState, TaskDef

__all__ = ["expert_action", "expert_command", "shift_aware_expert_action", "expert_actions", "find_sims", "ScriptedExpert", "MAX_DELTA"]

HOVER_Z: float = 0.12
GRASP_Z: float = 0.031  # hand height that centres the fingers on a resting block
PUSH_Z: float = 0.031
_OPEN, _CLOSE = -1.0, 1.0


def _move(grip: np.ndarray, target: np.ndarray, gripper: float) -> np.ndarray:
    delta = np.clip((target - grip) / MAX_DELTA, -1.0, 1.0)
    return np.array([*delta, gripper], dtype=np.float32)


def _held(s: SceneState, obj: str) -> bool:
    o = s.blocks[obj]
    return bool(
        s.finger < BLOCK_HALF + 0.004
        and s.finger > BLOCK_HALF - 0.012
        and np.linalg.norm(o[:2] - s.grip[:2]) < 0.02
        and abs(o[2] - s.grip[2]) < 0.03
    )


def _pick_place(s: SceneState, obj: str, goal_xy: np.ndarray | None, goal_z: float) -> np.ndarray:
    p, o = s.grip, s.blocks[obj]
    if _held(s, obj):
        if goal_xy is None:  # lift
            return _move(p, np.array([o[0], o[1], 0.16]), _CLOSE)
        dxy = goal_xy - o[:2]
        if np.linalg.norm(dxy) > 0.01:
            # lift first, then carry at hover height
            xy = p[:2] + dxy if p[2] > 0.08 else p[:2]
            return _move(p, np.array([xy[0], xy[1], HOVER_Z]), _CLOSE)
        if o[2] - goal_z > 0.004:
            return _move(
                p, np.array([p[0] + dxy[0], p[1] + dxy[1], p[2] - (o[2] - goal_z)]), _CLOSE
            )
        return _move(p, p, _OPEN)
    dxy = o[:2] - p[:2]
    dist = float(np.linalg.norm(dxy))
    if dist > 0.012:
        # rise before travelling so the fingers never sweep other objects
        xy = o[:2] if (p[2] > 0.07 or dist < 0.03) else p[:2]
        z = HOVER_Z if dist > 0.03 else max(p[2], 0.07)
        return _move(p, np.array([xy[0], xy[1], z]), _OPEN)
    grasp_z = o[2] + (GRASP_Z - BLOCK_HALF)
    if s.finger < BLOCK_HALF + 0.012 and p[2] > grasp_z + 0.015:
        return _move(p, np.array([o[0], o[1], p[2]]), _OPEN)  # open before descending
    if p[2] - grasp_z > 0.008:
        return _move(p, np.array([o[0], o[1], grasp_z]), _OPEN)
    return _move(p, np.array([o[0], o[1], grasp_z]), _CLOSE)


def _push_frame(s: SceneState, obj: str, goal_xy: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """The push direction ``u`` (block to goal), the hand's offset along it and across it."""
    o = s.blocks[obj]
    d = goal_xy - o[:2]
    u = d / max(float(np.linalg.norm(d)), 1e-6)
    rel = s.grip[:2] - o[:2]
    along = float(rel @ u)
    return u, along, rel - along * u


def _in_push_contact(s: SceneState, obj: str, goal_xy: np.ndarray) -> bool:
    """Whether the hand is behind the block, on the line to the goal and low: pushing it."""
    _, along, lateral = _push_frame(s, obj, goal_xy)
    return bool(along < -(BLOCK_HALF + 0.008) and np.linalg.norm(lateral) < 0.012 and s.grip[2] < PUSH_Z + 0.02)


def _push(s: SceneState, obj: str, goal_xy: np.ndarray) -> np.ndarray:
    p, o = s.grip, s.blocks[obj]
    u, along, lateral = _push_frame(s, obj, goal_xy)
    standoff = BLOCK_HALF + 0.024
    behind = o[:2] - u * standoff
    rel = p[:2] - o[:2]
    if _in_push_contact(s, obj, goal_xy):
        # in contact position: push along u, steering back onto the line through the block
        xy = p[:2] + u * MAX_DELTA - lateral
        return _move(p, np.array([xy[0], xy[1], PUSH_Z]), _CLOSE)
    if np.linalg.norm(p[:2] - behind) > 0.01:
        low = p[2] < 0.07
        near = np.linalg.norm(rel) < 0.09
        if low and near and along > -(BLOCK_HALF + 0.008):
            return _move(p, np.array([p[0], p[1], 0.09]), _CLOSE)  # clear the block first
        return _move(p, np.array([behind[0], behind[1], 0.09 if not low else p[2]]), _CLOSE)
    return _move(p, np.array([behind[0], behind[1], PUSH_Z]), _CLOSE)


def expert_action(task: TaskDef, state: SceneState) -> np.ndarray:
    """The expert's 4-D action in ``[-1, 1]`` for ``task`` in ``state``.

    Examples:
        >>> from t3vf_rl.envs import TASKS, TabletopSim
        >>> sim = TabletopSim()
        >>> _ = sim.reset(task="lift_red", seed=0)
        >>> expert_action(TASKS["lift_red"], sim.scene_state()).shape
        (4,)
    """
    if task.kind == "lift":
        return _pick_place(state, task.obj, None, 0.0)
    if task.kind == "place_plate":
        return _pick_place(state, task.obj, state.plate, PLATE_TOP + BLOCK_HALF)
    if task.kind == "place_zone":
        return _pick_place(state, task.obj, state.zone, BLOCK_HALF)
    if task.kind == "stack":
        base = state.blocks[task.target]
        return _pick_place(state, task.obj, base[:2], base[2] + 2 * BLOCK_HALF)
    if task.kind == "push":
        return _push(state, task.obj, state.zone)
    raise ValueError(f"No expert for task kind {task.kind!r}.")


def expert_command(sim: TabletopSim) -> np.ndarray:
    """The command the scripted expert sends in ``sim``'s current state.

    :func:`expert_action` on the sim's task and true state; under a dynamics
    shift, the *compensated* command (what the robot must send so that, after
    the shift, it moves as the expert intends): demonstrations record it and
    the oracle labels of ``diagnose`` use it. (It was ``TabletopSim.expert_action()``:
    the sim knows no controller, the controller reads the sim.)

    Examples:
        >>> from t3vf_rl.envs import EpisodeSpec, TabletopSim
        >>> sim = TabletopSim()
        >>> _ = sim.reset(EpisodeSpec("lift_red", "bias", 5, seed=0))
        >>> intended = expert_action(sim.task, sim.scene_state())
        >>> bool((expert_command(sim) == sim.config.dynamics.compensate(intended)).all())  # no delay line
        True
    """
    if sim.config is None or sim.config.dynamics is None:
        return expert_action(sim.task, sim.scene_state())
    return shift_aware_expert_action(sim.task, sim.scene_state(), sim.config.dynamics, sim._delay)


def shift_aware_expert_action(task, state, shift: DynamicsShift, line: DelayLine | None) -> np.ndarray:
    """The scripted expert's command under ``shift``: what to send so the arm moves as the expert intends.

    The motion part is planned from where the hand *will* be once the
    commands still in ``line`` have acted (a Smith predictor: the stateless
    waypoint expert on the looked-ahead state), then inverted through the
    affine map (:meth:`DynamicsShift.compensate`); the gripper part is the
    expert's on the true state (the gripper is never delayed).

    Args:
        task: the :class:`~t3vf_rl.envs.tasks.TaskDef`.
        state: the true :class:`~t3vf_rl.envs.tasks.SceneState`.
        shift: the episode's shift.
        line: the env's delay line (``None`` without latency).
    """
    a = expert_action(task, state)
    if line is not None:
        a[:3] = expert_action(task, _looked_ahead(task, state, line.pending() * MAX_DELTA))[:3]
    return shift.compensate(a)


def _looked_ahead(task, state, offset: np.ndarray):
    """``state`` once the hand has moved by ``offset``, carrying the block it holds or pushes."""
    blocks = dict(state.blocks)
    obj = task.obj
    if _held(state, obj):
        blocks[obj] = blocks[obj] + offset
    elif task.kind == "push" and _in_push_contact(state, obj, state.zone):
        blocks[obj] = blocks[obj] + np.array([offset[0], offset[1], 0.0])
    return dataclasses.replace(state, grip=state.grip + offset, blocks=blocks)


def find_sims(env) -> list[TabletopSim]:
    """The :class:`~t3vf_rl.envs.TabletopSim` of every sub-env of ``env``, in batch order.

    Accepts a ``TabletopEnv``, a ``BatchedTabletopEnv``, a ``SerialEnv`` of
    either, and ``TransformedEnv`` wrappers around them. ``ParallelEnv`` workers live in other processes.
    """
    # lazily, as torchrl itself: the experts also serve the gym env
    from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv

    from t3vf_rl.envs.batched_env import BatchedTabletopEnv

    while isinstance(env, TransformedEnv):
        env = env.base_env
    if isinstance(env, BatchedTabletopEnv):
        return list(env.sims)
    sim = getattr(env, "sim", None)
    if sim is not None and not isinstance(env, SerialEnv):
        return [sim]
    if isinstance(env, ParallelEnv):
        raise TypeError(
            "ScriptedExpert reads the simulator state in-process; a ParallelEnv's "
            "sub-envs live in worker processes. Use SerialEnv for demo collection."
        )
    if isinstance(env, SerialEnv):
        if getattr(env, "_envs", None) is None or env.is_closed:
            env.start()
        sims: list = []
        for sub in env._envs:
            sims.extend(find_sims(sub))
        return sims
    raise TypeError(f"env must be a TabletopEnv, a BatchedTabletopEnv or a SerialEnv of them, "
                    f"got {type(env).__name__}.")


def expert_actions(env) -> torch.Tensor:
    """Expert actions of every sub-env of ``env`` as a float32 ``[N, 4]`` tensor."""
    sims = find_sims(env)
    return torch.from_numpy(np.stack([expert_command(s) for s in sims]))


class ScriptedExpert(TensorDictModuleBase):
    """TorchRL policy that asks each sub-env's simulator for the expert action.

    It ignores the observation (the expert reads the true sim state), so it
    must be bound to the env it acts in. Optional Gaussian action noise
    (``noise_std``, clipped back to ``[-1, 1]``) diversifies demonstrations.

    Args:
        env: a ``TabletopEnv``, ``BatchedTabletopEnv``, ``SerialEnv`` of them, or a ``TransformedEnv``
            around any of these.
        noise_std: standard deviation of the added action noise.
        seed: seed of the noise generator.
        action_key: where to write the action.

    Examples:
        >>> from torchrl.envs import SerialEnv
        >>> from t3vf_rl.envs import TabletopEnv, ScriptedExpert
        >>> env = SerialEnv(2, lambda: TabletopEnv("lift_red"))
        >>> policy = ScriptedExpert(env)
        >>> td = env.rollout(50, policy, break_when_any_done=False)
        >>> bool(td["next", "success"].any())
        True
    """

    def __init__(
        self, env, *, noise_std: float = 0.0, seed: int = 0, action_key=keys.ACTION_KEY
    ) -> None:
        super().__init__()
        self.env = [env]  # a list so the env is not registered as a submodule
        self.noise_std = float(noise_std)
        self._rng = np.random.default_rng(seed)
        self.in_keys = []
        self.out_keys = [action_key]
        self.action_key = action_key

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        sims = find_sims(self.env[0])
        action = np.stack([expert_command(s) for s in sims])
        if self.noise_std > 0:
            action = np.clip(action + self._rng.normal(0, self.noise_std, action.shape), -1, 1)
        action = torch.as_tensor(action, dtype=torch.float32).reshape(*tensordict.batch_size, 4)
        tensordict.set(self.action_key, action.to(tensordict.device or "cpu"))
        return tensordict
