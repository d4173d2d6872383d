"""Fast stand-ins for the tabletop suite and the reference model (used by the eval tests and the CLI smoke test).

``--suite tests.eval.fakes:FakeSuite --checkpoint tests.eval.fakes:tiny_backbone``
runs the whole evaluation CLI in a second.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import NonTensorData, TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from mocks import TinyBackbone  # noqa: E402

from t3vf_rl import keys as K  # noqa: E402
from t3vf_rl.envs.queue import QueueView  # noqa: E402
from t3vf_rl.eval.runner import EvalEpisode  # noqa: E402

IMG = 8
DIMS = ("camera", "robot", "light")


class FakeListEnv(EnvBase):
    """A point mass that must reach a seed-dependent goal; runs its episode list in order.

    Like ``TabletopEnv``: ``EPISODE_ID_KEY`` is the index in the list (or in the
    shared :class:`~t3vf_rl.envs.queue.QueueView`), and past the end the last
    episode is replayed with id -1. Episodes last at most
    ``6 + seed % 5`` steps and succeed (terminating) when the mass is within 0.3
    of the goal, so success depends on the policy's actions and noise.
    """

    def __init__(self, episodes: Sequence[EvalEpisode] | QueueView, image_size: int = IMG):
        super().__init__(batch_size=[])
        self.queue = episodes if isinstance(episodes, QueueView) else None
        self.episodes = [] if self.queue is not None else list(episodes)
        self.next_id = 0
        self.current = -1
        self.size = image_size
        self.observation_spec = Composite(
            observation=Composite(image=Unbounded((3, image_size, image_size), dtype=torch.uint8),
                                  state=Unbounded((2,), dtype=torch.float32)),
            language_instruction=NonTensor(shape=(), example_data="reach"),
            t3vf=Composite(episode_id=Unbounded((1,), dtype=torch.long)),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(2,))
        self.reward_spec = Unbounded((1,))
        self.full_done_spec = Composite(
            done=Categorical(2, (1,), dtype=torch.bool), terminated=Categorical(2, (1,), dtype=torch.bool),
            truncated=Categorical(2, (1,), dtype=torch.bool), success=Categorical(2, (1,), dtype=torch.bool),
        )

    def _obs(self) -> TensorDict:
        img = torch.zeros(3, self.size, self.size, dtype=torch.uint8)
        x = int((self.pos[0].clamp(-1, 1) + 1) / 2 * (self.size - 1))
        y = int((self.pos[1].clamp(-1, 1) + 1) / 2 * (self.size - 1))
        img[0, y, x] = 255
        img[1] = 40 * (self.ep.seed % 5)  # "perturbation": a seed-dependent tint
        return TensorDict({
            K.IMAGE_KEY: img, K.STATE_KEY: self.pos.clone(),
            K.INSTRUCTION_KEY: NonTensorData(f"reach {self.ep.task}"),
            K.EPISODE_ID_KEY: torch.tensor([self.current]),
        }, batch_size=[])

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDict:
        if self.queue is not None:
            self.ep, self.current = self.queue.next_episode()
        elif self.next_id < len(self.episodes):
            self.current, self.ep = self.next_id, self.episodes[self.next_id]
            self.next_id += 1
        else:
            self.current, self.ep = -1, self.episodes[-1]
        g = torch.Generator().manual_seed(self.ep.seed * 7919 + self.ep.level)
        self.pos = torch.zeros(2)
        angle = torch.rand(1, generator=g) * 6.2832
        self.goal = 0.5 * torch.cat([angle.cos(), angle.sin()])
        self.t = 0
        self.horizon = 8 + self.ep.seed % 5
        out = self._obs()
        for key in ("done", "terminated", "truncated", "success"):
            out.set(key, torch.zeros(1, dtype=torch.bool))
        return out

    #: env steps taken by every FakeListEnv so far (idle replays included): what a run paid for
    steps_taken = 0

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        FakeListEnv.steps_taken += 1
        self.t += 1
        self.pos = self.pos + 0.3 * tensordict.get(K.ACTION_KEY).clamp(-1, 1)
        success = bool((self.pos - self.goal).norm() < 0.4)
        end = success or self.t >= self.horizon
        out = self._obs()
        out.set("reward", torch.tensor([float(success)]))
        out.set("done", torch.tensor([end]))
        out.set("terminated", torch.tensor([success]))
        out.set("truncated", torch.tensor([end and not success]))
        out.set("success", torch.tensor([success]))
        return out

    def _set_seed(self, seed: int | None) -> None:
        pass


class FakeSuite:
    """3 dims x 2 tasks x 2 levels x 3 seeds (36 episodes per split), fake envs."""

    name = "fake"
    calibration_split = "validation"
    dimensions = DIMS
    shares_episodes = True

    def episodes(self, split: str) -> list[EvalEpisode]:
        base = {"eval": 0, "validation": 1000}[split]
        eps = [(t, d, lv, base + 3 * lv + s) for d in DIMS for t in ("reach_a", "reach_b")
               for lv in (1, 2) for s in range(3)]
        return [EvalEpisode(t, d, lv, s, i) for i, (t, d, lv, s) in enumerate(eps)]

    def make_env(self, episodes: Sequence[EvalEpisode], *, image_size: int) -> FakeListEnv:
        return FakeListEnv(episodes, image_size=IMG)


#: The tiny backbone reads ``ACTION_NOISE_KEY`` natively (kept as a name for the eval tests).
SeededTinyBackbone = TinyBackbone


def tiny_backbone() -> SeededTinyBackbone:
    """The ``--checkpoint`` factory of the tests."""
    return SeededTinyBackbone(num_slots=1, num_samples=5, seed=0)


def tiny_backbone_b() -> SeededTinyBackbone:
    """A second "checkpoint" (other init) for the reproduce test's two settings."""
    return SeededTinyBackbone(num_slots=1, num_samples=5, seed=1)
