"""N tabletop simulations in one TorchRL env (``batch_size=[N]``): :class:`BatchedTabletopEnv`."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from torchrl._utils import seed_generator
from torchrl.envs import EnvBase

from t3vf_rl import keys
from t3vf_rl.envs.perturbations import EpisodeSpec
from t3vf_rl.envs.queue import EpisodeSchedule, QueueView
from t3vf_rl.envs.render import RendererCache
from t3vf_rl.envs.tabletop import STATE_DIM, TabletopSim
from t3vf_rl.envs.tasks import get_task
from t3vf_rl.envs.torchrl_env import _check_spec, checked_episodes, free_spec, tabletop_specs

__all__ = ["BatchedTabletopEnv"]

Episodes = Sequence[EpisodeSpec] | QueueView | str | None


class BatchedTabletopEnv(EnvBase):
    """``num_envs`` tabletop simulations stepped as one env (``batch_size=[num_envs]``).

    The same keys, specs (with a leading ``[N]``), episode rules and results as
    ``SerialEnv(N, TabletopEnv)`` (see :class:`~t3vf_rl.envs.TabletopEnv`: the
    episode queue or list of each env, ``episode_id = -1`` past the end, an
    exhausted env holding still), without a sub-env per simulation: one reset or
    step makes the MuJoCo calls of each simulation (``mj_step``, the render),
    writes them into one numpy array per key and converts each array to a tensor
    once. ``"_reset"`` resets only the masked envs; the others keep their state.

    What the N simulations share: the process-wide GL context (as every
    renderer does) and **one renderer per scene structure** (a
    :class:`~t3vf_rl.envs.render.RendererCache`: its ``MjrContext`` with the
    textures, meshes and offscreen buffer, and its ``MjvScene``). A context
    holds what compiling the scene fixed, so it draws every simulation's model
    of that structure; with clean episodes (or any episodes but layout ones) the
    N envs render through one renderer. Layout episodes with distractors
    compile other structures and each structure gets its one shared renderer.
    What is not shared: each simulation's ``MjModel`` (episodes edit the
    camera, lights and materials in the model's fields, so one model per
    simulation) and ``MjData`` (its physics state).

    Args:
        num_envs: N.
        task: a key of :data:`~t3vf_rl.envs.TASKS` for free-running episodes, or ``None`` (random).
        image_size: side of the square image (default 64).
        pool: variation pool for specs with ``pool=None``.
        episodes: what every env runs (a list, a set name or a queue shared by all envs), as
            :class:`~t3vf_rl.envs.TabletopEnv` takes it.
        env_episodes: one such value per env instead (e.g. ``[eps[0::2], eps[1::2]]``).
        seed: seed of the free-running episode generators; env ``i`` gets the seed
            ``SerialEnv.set_seed`` would give its ``i``-th sub-env.
        device: device of the output tensors.

    Examples:
        >>> from t3vf_rl.envs import BatchedTabletopEnv, ScriptedExpert, get_episode_set
        >>> eps = get_episode_set("eval")[:4]
        >>> env = BatchedTabletopEnv(2, env_episodes=[eps[0::2], eps[1::2]])
        >>> td = env.rollout(3, ScriptedExpert(env))
        >>> td["next", "observation", "image"].shape, td["next", "t3vf", "episode_id"][0].tolist()
        (torch.Size([2, 3, 3, 64, 64]), [[0], [0], [0]])
        >>> len(env.renderers), env.close()
        (1, None)
    """

    batch_locked = True

    def __init__(
        self,
        num_envs: int,
        task: str | None = None,
        *,
        image_size: int = 64,
        pool: str = "eval",
        episodes: Episodes = None,
        env_episodes: Sequence[Episodes] | None = None,
        seed: int | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}.")
        if task is not None:
            get_task(task)
        if episodes is not None and env_episodes is not None:
            raise ValueError("give episodes (all envs) or env_episodes (one per env), not both.")
        n = int(num_envs)
        super().__init__(device=device, batch_size=torch.Size([n]))
        self.task = task
        self.image_size = int(image_size)
        self.renderers = RendererCache(self.image_size, self.image_size)
        self.sims = [TabletopSim(image_size=image_size, pool=pool, renderers=self.renderers) for _ in range(n)]
        self._schedules = [EpisodeSchedule() for _ in range(n)]
        # the per-env state of the last output, one array per key: a step or reset fills the rows
        # of the envs it ran and converts each array once
        h = w = self.image_size
        self._image = np.zeros((n, h, w, 3), dtype=np.uint8)
        self._state = np.zeros((n, STATE_DIM), dtype=np.float32)
        self._success = np.zeros(n, dtype=bool)
        self._terminated = np.zeros(n, dtype=bool)
        self._truncated = np.zeros(n, dtype=bool)
        self._ids = np.full(n, -1, dtype=np.int64)
        self._held = np.zeros(n, dtype=bool)  # nothing left to run: steps return the reset observation
        self._instructions = [""] * n
        if env_episodes is not None:
            if len(env_episodes) != n:
                raise ValueError(f"env_episodes has {len(env_episodes)} entries for {n} envs.")
            for i, e in enumerate(env_episodes):
                self.set_episodes(e, env=i)
        elif episodes is not None:
            self.set_episodes(episodes)
        obs, action, reward, done = tabletop_specs(self.image_size, self.device)
        self.observation_spec = obs.expand(n)
        self.action_spec = action.expand(n, *action.shape)
        self.reward_spec = reward.expand(n, *reward.shape)
        self.done_spec = done.expand(n)
        self._rngs: list[np.random.Generator] = []
        self._seed_rngs(seed)

    @property
    def num_envs(self) -> int:
        return self.batch_size[0]

    # ------------------------------------------------------------------ episodes
    def set_episodes(self, episodes: Episodes, env: int | None = None) -> None:
        """Run ``episodes`` from the next reset of env ``env`` on (``None``: every env; a queue is then shared)."""
        checked = checked_episodes(episodes)
        for i in range(self.num_envs) if env is None else [int(env)]:
            self._schedules[i].set(checked)

    @property
    def episode_specs(self) -> list[EpisodeSpec | None]:
        """The spec of each env's running episode."""
        return [None if s.config is None else s.config.spec for s in self.sims]

    # ------------------------------------------------------------------ EnvBase
    def _output(self) -> TensorDict:
        out = TensorDict(
            {
                keys.IMAGE_KEY: torch.from_numpy(self._image).permute(0, 3, 1, 2).contiguous(),  # copies
                keys.STATE_KEY: torch.from_numpy(self._state.copy()),
                keys.SUCCESS_KEY: torch.from_numpy(self._success.copy()).unsqueeze(-1),
                keys.EPISODE_ID_KEY: torch.from_numpy(self._ids.copy()).unsqueeze(-1),
                "terminated": torch.from_numpy(self._terminated.copy()).unsqueeze(-1),
                "truncated": torch.from_numpy(self._truncated.copy()).unsqueeze(-1),
                "done": torch.from_numpy(self._terminated | self._truncated).unsqueeze(-1),
            },
            batch_size=self.batch_size,
            device=self.device,  # moves the tensors if it is not the CPU
        )
        # with its device: a stack without one cannot be merged with the env's own (partial resets)
        out.set(keys.INSTRUCTION_KEY, NonTensorStack.from_list(list(self._instructions)).to(self.device))
        return out

    def _observe(self, i: int, obs: dict) -> None:
        self._image[i] = obs["image"]
        self._state[i] = obs["state"]
        self._success[i] = self.sims[i].success
        self._instructions[i] = obs["instruction"]

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        envs = (range(self.num_envs) if mask is None
                else np.flatnonzero(mask.reshape(self.num_envs, -1).any(-1).cpu().numpy()))
        for i in envs:  # the per-simulation work: its episode, its MuJoCo reset and render
            schedule = self._schedules[i]
            spec, self._ids[i] = schedule.next(lambda i=i: free_spec(self.task, self._rngs[i]), check=_check_spec)
            self._observe(i, self.sims[i].reset(spec))
            self._held[i] = self._ids[i] < 0 and schedule.scheduled  # nothing left to run: hold still
        envs = np.asarray(envs, dtype=np.int64)
        self._terminated[envs] = self._truncated[envs] = False
        return self._output()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get(keys.ACTION_KEY).detach().cpu().numpy()
        reward = np.zeros(self.num_envs, dtype=np.float32)
        # held envs return their reset observation again: no physics, no render, never done
        for i in np.flatnonzero(~self._held):
            obs, reward[i], self._terminated[i], self._truncated[i] = self.sims[i].step(actions[i])
            self._observe(i, obs)
        out = self._output()
        out.set("reward", torch.from_numpy(reward).unsqueeze(-1))
        return out

    def _seed_rngs(self, seed: int | None, static_seed: bool = False) -> int | None:
        self._rngs = []
        for _ in range(self.num_envs):  # the seed chain of SerialEnv.set_seed over its sub-envs
            self._rngs.append(np.random.default_rng(seed))
            if seed is not None and not static_seed:
                seed = seed_generator(seed)
        return seed

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        return self._seed_rngs(seed, static_seed)

    def _set_seed(self, seed: int | None) -> None:
        self._seed_rngs(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        for s in self.sims:
            s.close()
        self.renderers.close()
        super().close(raise_if_closed=raise_if_closed)
