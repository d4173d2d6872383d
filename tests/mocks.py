"""Shared mocks of the test-suite: a counting VLA env and a tiny backbone satisfying the contract."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import NonTensorData, TensorDict, TensorDictBase
from tensordict.nn import InteractionType, interaction_type
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from t3vf_rl import keys as K
from t3vf_rl.modules.contract import DEFAULT_GROUP, VFBackbone, check_input_keys
from t3vf_rl.modules.queries import SlotQueries

IMG = 8  # image side of the mocks


class CountingVLAEnv(EnvBase):
    """An env whose image encodes (episode, step): pixel value = ``(10 * episode + t) % 256``.

    ``lengths`` gives the episode lengths in order (cycled), so envs of a
    SerialEnv can end at staggered times. Reports ``success`` on the last step
    of even episodes and its ``episode_id``.
    """

    def __init__(self, lengths: Sequence[int] = (7,), offset: int = 0):
        super().__init__(batch_size=[])
        self.lengths = list(lengths)
        self.offset = offset
        self.episode = -1
        self.t = 0
        self.observation_spec = Composite(
            observation=Composite(
                image=Unbounded((3, IMG, IMG), dtype=torch.uint8),
                state=Unbounded((2,), dtype=torch.float32),
            ),
            language_instruction=NonTensor(shape=(), example_data="count the steps"),
            t3vf=Composite(episode_id=Unbounded((1,), dtype=torch.long)),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(2,))
        self.reward_spec = Unbounded((1,))
        self.full_done_spec = Composite(
            done=Categorical(2, (1,), dtype=torch.bool),
            terminated=Categorical(2, (1,), dtype=torch.bool),
            truncated=Categorical(2, (1,), dtype=torch.bool),
            success=Categorical(2, (1,), dtype=torch.bool),
        )

    def _obs(self) -> TensorDict:
        value = (10 * (self.episode + self.offset) + self.t) % 256
        return TensorDict(
            {
                ("observation", "image"): torch.full((3, IMG, IMG), value, dtype=torch.uint8),
                ("observation", "state"): torch.tensor([float(self.t), float(self.episode)]),
                "language_instruction": NonTensorData(f"count episode {self.episode}"),
                ("t3vf", "episode_id"): torch.tensor([self.episode]),
            },
            batch_size=[],
        )

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDict:
        self.episode += 1
        self.t = 0
        out = self._obs()
        for key in ("done", "terminated", "truncated", "success"):
            out.set(key, torch.zeros(1, dtype=torch.bool))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        self.t += 1
        length = self.lengths[self.episode % len(self.lengths)]
        end = self.t >= length
        out = self._obs()
        out.set("reward", torch.zeros(1))
        out.set("done", torch.tensor([end]))
        out.set("terminated", torch.tensor([end]))
        out.set("truncated", torch.zeros(1, dtype=torch.bool))
        out.set("success", torch.tensor([end and self.episode % 2 == 0]))
        return out

    def _set_seed(self, seed: int | None) -> None:
        pass


class TinyBackbone(VFBackbone):
    """The smallest backbone satisfying the contract, in Mantis' causal order.

    Tokens: [image, state, image queries q (adapted), action query]. One causal
    attention layer; the image head reads the image-query states and predicts a
    4x4 low-resolution o_{t+n}; the action head is Gaussian with a learnt std,
    K samples from one pass (from ``ACTION_NOISE_KEY`` when present).
    """

    reads_action_noise = True

    def __init__(self, num_slots: int = 1, num_samples: int = 5, dim: int = 16, chunk: int = 2, action_dim: int = 2,
                 state_dim: int = 2, num_queries: int = 2, seed: int = 0):
        super().__init__()
        gen_state = torch.random.get_rng_state()
        torch.manual_seed(seed)
        self.in_keys = [K.IMAGE_KEY, K.STATE_KEY, K.SLOT_KEY]
        self.out_keys = [K.ACTION_SAMPLES_KEY, K.FORESIGHT_KEY]
        self._k = num_samples
        self.chunk, self._action_dim = chunk, action_dim
        self.image_proj = nn.Linear(3 * 4 * 4, dim)
        self.state_proj = nn.Linear(state_dim, dim)
        self.image_queries = SlotQueries(num_queries, dim, num_slots, init_std=0.5)
        self.action_query = nn.Parameter(torch.randn(1, dim) * 0.5)
        self.attn = nn.MultiheadAttention(dim, 2, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.Tanh())
        self.image_head = nn.Linear(num_queries * dim, 3 * 4 * 4)
        self.action_head = nn.Linear(dim, chunk * action_dim)
        self.log_std = nn.Parameter(torch.full((chunk * action_dim,), -1.0))
        torch.random.set_rng_state(gen_state)

    # -- contract -----------------------------------------------------------------------------
    @property
    def num_slots(self) -> int:
        return self.image_queries.num_slots

    @property
    def num_samples(self) -> int:
        return self._k

    def set_num_samples(self, num_samples: int) -> None:
        if num_samples < 2:
            raise ValueError(f"num_samples={num_samples} must be >= 2")
        self._k = int(num_samples)

    @property
    def chunk_size(self) -> int:
        return self.chunk

    @property
    def action_dim(self) -> int:
        return self._action_dim

    @property
    def adaptable_groups(self) -> list[str]:
        return [DEFAULT_GROUP, "image_head"]

    def adapted_parameters(self, group: str = DEFAULT_GROUP) -> dict[str, nn.Parameter]:
        self.check_group(group)
        if group == DEFAULT_GROUP:
            return {"image_queries.weight": self.image_queries.weight}
        raise ValueError(f"group={group!r} has no per-slot parameters in TinyBackbone")

    def set_num_slots(self, num_slots: int) -> None:
        self.image_queries.set_num_slots(num_slots)

    # -- model ----------------------------------------------------------------------------------
    def _hidden(self, image: torch.Tensor, state: torch.Tensor, slot: torch.Tensor) -> torch.Tensor:
        x = nn.functional.adaptive_avg_pool2d(image.float() / 255.0, 4).flatten(1)
        q = self.image_queries(slot)
        nq = q.shape[1]
        tokens = torch.cat(
            [self.image_proj(x)[:, None], self.state_proj(state)[:, None], q,
             self.action_query.expand(x.shape[0], 1, -1)], dim=1)
        n = tokens.shape[1]
        causal = torch.triu(torch.ones(n, n, dtype=torch.bool), 1)
        h, _ = self.attn(tokens, tokens, tokens, attn_mask=causal, need_weights=False)
        h = self.mlp(h + tokens)
        return h, nq

    def _foresight(self, h: torch.Tensor, nq: int) -> torch.Tensor:
        return self.image_head(h[:, 2:2 + nq].flatten(1)).reshape(-1, 3, 4, 4)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        check_input_keys(tensordict, self.in_keys, type(self).__name__)
        batch = tensordict.batch_size
        image = tensordict.get(K.IMAGE_KEY).reshape(-1, 3, *tensordict.get(K.IMAGE_KEY).shape[-2:])
        state = tensordict.get(K.STATE_KEY).reshape(image.shape[0], -1)
        slot = tensordict.get(K.SLOT_KEY).reshape(-1)
        h, nq = self._hidden(image, state, slot)
        mean = torch.tanh(self.action_head(h[:, -1]))
        noise = tensordict.get(K.ACTION_NOISE_KEY, None)  # per-episode seeded noise, when given
        if noise is None:
            noise = torch.randn(mean.shape[0], self._k, mean.shape[-1])
        noise = noise.reshape(mean.shape[0], self._k, mean.shape[-1])
        if interaction_type() in (InteractionType.DETERMINISTIC, InteractionType.MODE, InteractionType.MEAN):
            noise = torch.zeros_like(noise)
        samples = mean[:, None] + self.log_std.exp() * noise
        samples = samples.reshape(*batch, self._k, self.chunk, self.action_dim)
        tensordict.set(K.ACTION_SAMPLES_KEY, samples)
        tensordict.set(K.FORESIGHT_KEY, self._foresight(h, nq).reshape(*batch, 3, 4, 4))
        return tensordict

    def image_loss(self, inputs: TensorDictBase, target_image: torch.Tensor, group: str | None = DEFAULT_GROUP) -> torch.Tensor:
        check_input_keys(inputs, self.in_keys, f"{type(self).__name__}.image_loss")
        image = inputs.get(K.IMAGE_KEY)
        h, nq = self._hidden(image, inputs.get(K.STATE_KEY), inputs.get(K.SLOT_KEY))
        pred = self._foresight(h, nq)
        target = nn.functional.adaptive_avg_pool2d(target_image.float() / 255.0, 4)
        return (pred - target).pow(2).flatten(1).mean(1)

    @staticmethod
    def random_pairs(num: int, slots: Sequence[int], seed: int = 0) -> TensorDict:
        g = torch.Generator().manual_seed(seed)
        inputs = TensorDict(
            {
                K.IMAGE_KEY: torch.randint(0, 256, (num, 3, IMG, IMG), dtype=torch.uint8, generator=g),
                K.STATE_KEY: torch.randn(num, 2, generator=g),
                K.SLOT_KEY: torch.tensor(list(slots), dtype=torch.long),
            },
            batch_size=[num],
        )
        return TensorDict(
            {
                "inputs": inputs,
                "target_image": torch.randint(0, 256, (num, 3, IMG, IMG), dtype=torch.uint8, generator=g),
                "valid": torch.ones(num, dtype=torch.bool),
            },
            batch_size=[num],
        )
