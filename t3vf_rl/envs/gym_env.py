"""Gymnasium interface: one registered id per task, ``t3vf_rl/<GymName>-v0``."""

from __future__ import annotations

import string
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from t3vf_rl.envs.perturbations import EpisodeSpec
from t3vf_rl.envs.tabletop import ACTION_DIM, STATE_DIM, TabletopSim
from t3vf_rl.envs.tasks import TASKS, get_task

__all__ = ["TabletopGymEnv", "register_envs"]

# hand xyz (metres, a margin around the workspace box) and opening in [0, 1]
_STATE_LOW = np.array([-1.0, -1.0, -1.0, 0.0], np.float32)
_STATE_HIGH = np.array([1.0, 1.0, 1.0, 1.0], np.float32)


class TabletopGymEnv(gym.Env):
    """Gymnasium env for one tabletop task.

    Observation: ``Dict(image=Box(uint8, [H, W, 3]), state=Box(float32, [4]),
    instruction=Text)``. Action: ``Box(-1, 1, [4])`` (clipped, NaN raises).
    ``info`` holds ``"success"`` and the running ``"episode"`` spec.

    ``reset(seed=s)`` runs a clean episode by default; pass
    ``options={"dimension": "camera", "level": 3}`` for a perturbed one, or
    ``options={"episode": EpisodeSpec(...)}`` for a specific episode.

    Examples:
        >>> import gymnasium as gym
        >>> import t3vf_rl.envs  # registers the ids
        >>> env = gym.make("t3vf_rl/LiftRed-v0", render_mode="rgb_array")
        >>> obs, info = env.reset(seed=0)
        >>> obs["image"].shape, env.render().shape
        ((64, 64, 3), (64, 64, 3))
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self, task: str, *, render_mode: str | None = None, image_size: int = 64, pool: str = "eval"
    ) -> None:
        self.task = get_task(task)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}.")
        self.render_mode = render_mode
        self.sim = TabletopSim(image_size=image_size, pool=pool)
        self.observation_space = spaces.Dict(
            image=spaces.Box(0, 255, (image_size, image_size, 3), np.uint8),
            state=spaces.Box(_STATE_LOW, _STATE_HIGH, (STATE_DIM,), np.float32),
            instruction=spaces.Text(max_length=512, charset=string.printable),
        )
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

    def _info(self) -> dict[str, Any]:
        return {"success": self.sim.success, "episode": self.sim.config.spec}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        spec = options.pop("episode", None)
        if spec is None:
            ep_seed = int(self.np_random.integers(2**31))
            spec = EpisodeSpec(
                self.task.name,
                options.pop("dimension", "clean"),
                int(options.pop("level", 0)),
                ep_seed,
            )
        elif not isinstance(spec, EpisodeSpec):
            raise TypeError(
                f"options['episode'] must be an EpisodeSpec, got {type(spec).__name__}."
            )
        if options:
            raise ValueError(
                f"Unknown reset options {sorted(options)}; expected episode/dimension/level."
            )
        obs = self.sim.reset(spec)
        return dict(obs), self._info()

    def step(self, action):
        obs, reward, terminated, truncated = self.sim.step(action)
        return dict(obs), reward, terminated, truncated, self._info()

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            return self.sim.image.copy()
        return None

    def close(self) -> None:
        self.sim.close()


def register_envs() -> None:
    """Register ``t3vf_rl/<GymName>-v0`` for every task (idempotent)."""
    for name, task in TASKS.items():
        if task.gym_id not in gym.registry:
            gym.register(id=task.gym_id, entry_point=TabletopGymEnv, kwargs={"task": name})
