"""TorchRL env over :class:`~t3vf_rl.envs.TabletopSim`, speaking the VLA keys."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from t3vf_rl import keys
from t3vf_rl.envs._specs import done_spec
from t3vf_rl.envs.perturbations import EpisodeSpec
from t3vf_rl.envs.queue import EpisodeSchedule, QueueView
from t3vf_rl.envs.tabletop import ACTION_DIM, STATE_DIM, TabletopSim
from t3vf_rl.envs.tasks import TASKS, get_task

__all__ = ["TabletopEnv", "checked_episodes", "free_spec", "tabletop_specs"]


def _as_tuple(key) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _check_spec(spec: object) -> None:
    if not isinstance(spec, EpisodeSpec):
        raise TypeError(f"the episode queue handed out a {type(spec).__name__}, expected an EpisodeSpec.")


def tabletop_specs(image_size: int, device: torch.device | str | None
                   ) -> tuple[Composite, Bounded, Unbounded, Composite]:
    """Observation, action, reward and done specs of one tabletop env (``batch_size=[]``).

    The batched env expands them to ``[N]`` (:class:`~t3vf_rl.envs.BatchedTabletopEnv`).
    """
    h = w = int(image_size)
    obs = Composite(device=device)
    obs[_as_tuple(keys.IMAGE_KEY)] = Bounded(0, 255, shape=(3, h, w), dtype=torch.uint8, device=device)
    obs[_as_tuple(keys.STATE_KEY)] = Unbounded(shape=(STATE_DIM,), dtype=torch.float32, device=device)
    obs[_as_tuple(keys.INSTRUCTION_KEY)] = NonTensor(
        shape=(), example_data=next(iter(TASKS.values())).instruction, device=device
    )
    obs[_as_tuple(keys.SUCCESS_KEY)] = Categorical(2, shape=(1,), dtype=torch.bool, device=device)
    obs[_as_tuple(keys.EPISODE_ID_KEY)] = Unbounded(shape=(1,), dtype=torch.int64, device=device)
    action = Bounded(-1.0, 1.0, shape=(ACTION_DIM,), dtype=torch.float32, device=device)
    return obs, action, Unbounded(shape=(1,), dtype=torch.float32, device=device), done_spec(device)


def free_spec(task: str | None, rng: np.random.Generator) -> EpisodeSpec:
    """A clean episode of ``task`` (a random task when None) with a seed drawn from ``rng``."""
    task = task if task is not None else list(TASKS)[int(rng.integers(len(TASKS)))]
    return EpisodeSpec(task, "clean", 0, int(rng.integers(2**31)))


def checked_episodes(episodes: Sequence[EpisodeSpec] | QueueView | str | None
                     ) -> list[EpisodeSpec] | QueueView | None:
    """What an env's :class:`~t3vf_rl.envs.queue.EpisodeSchedule` takes: a vetted list, a queue or ``None``.

    A set name becomes its list; a queue's specs are checked as they are handed out.
    """
    if isinstance(episodes, QueueView) or episodes is None:
        return episodes
    if isinstance(episodes, str):
        from t3vf_rl.envs.benchmark_sets import get_episode_set

        episodes = get_episode_set(episodes)
    episodes = list(episodes)
    for i, e in enumerate(episodes):
        if not isinstance(e, EpisodeSpec):
            raise TypeError(f"episodes[{i}] must be an EpisodeSpec, got {type(e).__name__}.")
    if not episodes:
        raise ValueError("episodes must not be empty.")
    return episodes


class TabletopEnv(EnvBase):
    """One MuJoCo tabletop env (``batch_size=[]``) with VLA observation keys.

    Observations: ``keys.IMAGE_KEY`` uint8 ``[3, H, W]`` (main camera, with the
    episode's sensor noise), ``keys.STATE_KEY`` float32 ``[4]`` (hand xyz in
    metres, gripper opening in [0, 1]), ``keys.INSTRUCTION_KEY`` (str,
    ``NonTensor``), ``keys.SUCCESS_KEY`` bool ``[1]`` and
    ``keys.EPISODE_ID_KEY`` int64 ``[1]``. Action ``keys.ACTION_KEY`` float32
    ``[4]`` in ``[-1, 1]`` (out-of-range values are clipped, NaN raises).
    Reward is 1.0 on the success step, which terminates the episode; the task
    horizon truncates it.

    Episode selection at each reset:

    * ``episodes`` given (or set later with :meth:`set_episodes`): the next
      :class:`EpisodeSpec` of the list; ``episode_id`` is its index. The list
      is not cycled: once exhausted, resets replay the *last* spec with
      ``episode_id = -1`` (so finished envs of a batch are easy to mask out).
    * ``episodes`` a :class:`~t3vf_rl.envs.queue.QueueView` shared with other
      envs: the next spec of the shared queue (``episode_id`` = its index in the
      queue), so envs that finish early take more episodes; once the queue is
      empty, resets replay its last spec with ``episode_id = -1``.

    An env with a list or queue that has nothing left to run (``episode_id =
    -1``) **holds still**: its steps return the reset observation again, with
    no physics and no render (an idle env of a batch waiting for the others
    costs ~0.1 ms a step instead of ~2 ms), and never end.
    * otherwise clean episodes of ``task`` (a random task per reset when
      ``task`` is ``None``) with seeds drawn from the env's generator
      (``seed``; ``None`` draws fresh entropy), ``episode_id = -1``.

    Args:
        task: a key of :data:`~t3vf_rl.envs.TASKS`, or ``None``.
        image_size: side of the square image (default 64).
        pool: variation pool (``"train"``/``"eval"``) for specs with ``pool=None``.
        episodes: a list of :class:`EpisodeSpec`, the name of a set (see
            :func:`~t3vf_rl.envs.get_episode_set`), or a shared queue of specs.
        seed: seed of the free-running episode generator.
        device: device of the output tensors.

    Examples:
        >>> from t3vf_rl.envs import TabletopEnv, ScriptedExpert
        >>> env = TabletopEnv("put_red_on_plate", seed=0)
        >>> td = env.rollout(80, ScriptedExpert(env))
        >>> td["observation", "image"].shape[-3:], bool(td[-1]["next", "success"])
        (torch.Size([3, 64, 64]), True)
    """

    batch_locked = True

    def __init__(
        self,
        task: str | None = None,
        *,
        image_size: int = 64,
        pool: str = "eval",
        episodes: Sequence[EpisodeSpec] | str | None = None,
        seed: int | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        if task is not None:
            get_task(task)
        super().__init__(device=device, batch_size=torch.Size([]))
        self.task = task
        self.sim = TabletopSim(image_size=image_size, pool=pool)
        self.image_size = int(image_size)
        self._schedule = EpisodeSchedule()
        self._current_id = -1
        self._held: TensorDict | None = None  # the observation an exhausted env returns at every step
        if episodes is not None:
            self.set_episodes(episodes)
        self._make_specs()
        self._rng = np.random.default_rng(seed)

    def _make_specs(self) -> None:
        (self.observation_spec, self.action_spec, self.reward_spec,
         self.done_spec) = tabletop_specs(self.image_size, self.device)

    # ------------------------------------------------------------------ episodes
    def set_episodes(self, episodes: Sequence[EpisodeSpec] | QueueView | str | None) -> None:
        """Run ``episodes`` from the next reset on (``None`` returns to free-running)."""
        self._schedule.set(checked_episodes(episodes))

    @property
    def episode_spec(self) -> EpisodeSpec | None:
        """The spec of the running episode."""
        return None if self.sim.config is None else self.sim.config.spec

    def _next_spec(self) -> tuple[EpisodeSpec, int]:
        return self._schedule.next(self._free_spec, check=_check_spec)

    def _free_spec(self) -> EpisodeSpec:
        """A clean episode of ``task`` (a random task when None) with a random seed."""
        return free_spec(self.task, self._rng)

    # ------------------------------------------------------------------ EnvBase
    def _output(self, obs: dict) -> TensorDict:
        image = torch.from_numpy(obs["image"]).permute(2, 0, 1).contiguous()
        out = TensorDict(
            {
                keys.IMAGE_KEY: image,
                keys.STATE_KEY: torch.from_numpy(obs["state"]),
                keys.SUCCESS_KEY: torch.tensor([self.sim.success]),
                keys.EPISODE_ID_KEY: torch.tensor([self._current_id], dtype=torch.int64),
            },
            batch_size=[],
        )
        out.set_non_tensor(keys.INSTRUCTION_KEY, obs["instruction"])
        return out if self.device == torch.device("cpu") else out.to(self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        spec, self._current_id = self._next_spec()
        out = self._output(self.sim.reset(spec))
        false = torch.zeros(1, dtype=torch.bool)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        exhausted = self._current_id < 0 and self._schedule.scheduled
        self._held = out.clone() if exhausted else None
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._held is not None:  # nothing left to run: hold still until the batch is done
            out = self._held.clone()
            out.set("reward", torch.zeros(1, dtype=torch.float32))
            return out
        action = tensordict.get(keys.ACTION_KEY)
        obs, reward, terminated, truncated = self.sim.step(action.detach().cpu().numpy())
        out = self._output(obs)
        out.update(
            {
                "reward": torch.tensor([reward], dtype=torch.float32),
                "done": torch.tensor([terminated or truncated]),
                "terminated": torch.tensor([terminated]),
                "truncated": torch.tensor([truncated]),
            }
        )
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.sim.close()
        super().close(raise_if_closed=raise_if_closed)
