"""A backbone written only against the documented contract (``t3vf_rl.modules.contract``), outside the package.

It imports nothing from t3vf_rl but the contract base and the key constants,
and it differs from the package's models wherever the contract allows:

* its queries are a plain ``[S, Q, D]`` parameter (no ``SlotQueries``);
* ``pair_input_keys`` leaves ``SLOT_KEY`` out (``pairing_keys`` must add it);
* the image loss is a per-pair MSE on an 8x8 foresight (any form is allowed);
* it has no ``config`` attribute and keeps K under a name the runner cannot guess.

``t3vf-rl eval --checkpoint contract_backbone:make_backbone`` (from ``tests/``) runs it.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, interaction_type
from torch import nn

from t3vf_rl import keys as K
from t3vf_rl.modules.contract import DEFAULT_GROUP, VFBackbone

LOW = 8  # side of the foresight


class ContractBackbone(VFBackbone):
    """Image + state + instruction tokens + queries -> K Gaussian action samples and an 8x8 foresight."""

    reads_action_noise = True

    def __init__(self, *, image_size: int = 64, state_dim: int = 4, action_dim: int = 4, chunk: int = 2,
                 samples: int = 5, queries: int = 2, width: int = 32, vocab: int = 258, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.in_keys = [K.IMAGE_KEY, K.STATE_KEY, K.INSTRUCTION_TOKENS_KEY, K.SLOT_KEY]
        self.out_keys = [K.ACTION_SAMPLES_KEY, K.FORESIGHT_KEY]
        self._side, self._chunk, self._adim, self._how_many = image_size, chunk, action_dim, samples
        self.text = nn.Embedding(vocab, width)
        self.vision = nn.Linear(3 * LOW * LOW, width)
        self.proprio = nn.Linear(state_dim, width)
        self.q = nn.Parameter(torch.randn(1, queries, width, generator=g) * 0.3)
        self.mix = nn.Sequential(nn.Linear(width, width), nn.Tanh())
        self.decode = nn.Linear(queries * width, 3 * LOW * LOW)
        self.act = nn.Linear(queries * width + width, chunk * action_dim)
        self.spread = nn.Parameter(torch.full((chunk * action_dim,), -1.5))

    # -- contract: shapes -------------------------------------------------------------------
    @property
    def image_size(self) -> int:
        return self._side

    @property
    def chunk_size(self) -> int:
        return self._chunk

    @property
    def action_dim(self) -> int:
        return self._adim

    @property
    def num_samples(self) -> int:
        return self._how_many

    def set_num_samples(self, num_samples: int) -> None:
        if num_samples < 2:
            raise ValueError(f"num_samples={num_samples} must be >= 2 (the variance needs two samples)")
        self._how_many = int(num_samples)

    # -- contract: slots ----------------------------------------------------------------------
    @property
    def num_slots(self) -> int:
        return self.q.shape[0]

    @property
    def adaptable_groups(self) -> list[str]:
        return [DEFAULT_GROUP]

    def adapted_parameters(self, group: str = DEFAULT_GROUP) -> dict[str, nn.Parameter]:
        self.check_group(group)
        return {"q": self.q}

    def set_num_slots(self, num_slots: int) -> None:
        self.q = nn.Parameter(self.q[:1].detach().expand(num_slots, -1, -1).clone())

    @property
    def pair_input_keys(self) -> list:
        return [K.IMAGE_KEY, K.STATE_KEY, K.INSTRUCTION_TOKENS_KEY]  # SLOT_KEY left out on purpose

    # -- model -------------------------------------------------------------------------------
    def _states(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        image = td.get(K.IMAGE_KEY)
        lead = image.shape[:-3]
        image = image.reshape(-1, *image.shape[-3:]).float() / 255.0
        low = nn.functional.adaptive_avg_pool2d(image, LOW).flatten(1)
        state = td.get(K.STATE_KEY).reshape(image.shape[0], -1).float()
        text = self.text(td.get(K.INSTRUCTION_TOKENS_KEY).reshape(image.shape[0], -1)).mean(1)
        slot = td.get(K.SLOT_KEY).reshape(-1).long()
        context = self.vision(low) + self.proprio(state) + text
        q = self.mix(self.q[slot] + context[:, None])  # [B, Q, D]: queries read the prefix
        return q.flatten(1), context, lead

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        h, context, lead = self._states(tensordict)
        foresight = torch.sigmoid(self.decode(h)).reshape(-1, 3, LOW, LOW)
        mean = torch.tanh(self.act(torch.cat([h, context], -1)))  # action reads the queries (causal order)
        it = interaction_type()
        if it in (None, InteractionType.RANDOM):  # None: a plain call or the Collector's probe
            noise = tensordict.get(K.ACTION_NOISE_KEY, None)
            if noise is None:
                noise = torch.randn(mean.shape[0], self._how_many, mean.shape[-1])
            noise = noise.reshape(mean.shape[0], self._how_many, -1)
            samples = mean[:, None] + self.spread.exp() * noise
        else:
            samples = mean[:, None].expand(-1, self._how_many, -1)
        tensordict.set(K.ACTION_SAMPLES_KEY,
                       samples.clamp(-1, 1).reshape(*lead, self._how_many, self._chunk, self._adim))
        tensordict.set(K.FORESIGHT_KEY, foresight.reshape(*lead, 3, LOW, LOW))
        return tensordict

    def image_loss(self, inputs: TensorDictBase, target_image: torch.Tensor,
                   group: str | None = DEFAULT_GROUP) -> torch.Tensor:
        h, _, _ = self._states(inputs)
        pred = torch.sigmoid(self.decode(h)).reshape(-1, 3, LOW, LOW)
        target = nn.functional.adaptive_avg_pool2d(target_image.float() / 255.0, LOW)
        return (pred - target).pow(2).flatten(1).mean(1)


def make_backbone() -> ContractBackbone:
    """The ``--checkpoint module:function`` factory (tabletop: 64x64 image, 4-D state and action)."""
    return ContractBackbone()
