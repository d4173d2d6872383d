"""Which adaptation slot each env's queries live in."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite
from torchrl.envs.transforms import Transform

from t3vf_rl import keys as K
from t3vf_rl.transforms._utils import check_positive_int

__all__ = ["AdaptationSlot"]


class AdaptationSlot(Transform):
    """Write each env's adaptation slot: env i -> slot i (per-episode adaptation) or all -> 0 (shared).

    The backbone reads ``slot_key`` to pick that env's queries, and the pairing
    stores it with the inputs so every pair updates the slot it was predicted with.

    Args:
        num_envs: N, the number of envs of the batched env.
        shared: one slot shared by all envs instead of one per env.
        slot_key: where the slot index is written.

    Examples:
        >>> from torchrl.envs import SerialEnv, TransformedEnv
        >>> from torchrl.envs.custom import ToyVLAEnv
        >>> env = TransformedEnv(SerialEnv(2, ToyVLAEnv), AdaptationSlot(num_envs=2))
        >>> env.reset()["t3vf", "slot"].tolist()
        [0, 1]
    """

    def __init__(self, num_envs: int = 1, *, shared: bool = False, slot_key: NestedKey = K.SLOT_KEY):
        check_positive_int("num_envs", num_envs)
        super().__init__(in_keys=[], out_keys=[slot_key])
        self.num_envs = num_envs
        self.shared = shared
        self.slot_key = slot_key
        slots = torch.zeros(num_envs, dtype=torch.long) if shared else torch.arange(num_envs)
        self.register_buffer("slots", slots)

    @property
    def num_slots(self) -> int:
        return 1 if self.shared else self.num_envs

    def _write(self, td: TensorDictBase) -> TensorDictBase:
        if td.batch_size.numel() != self.num_envs:
            raise ValueError(
                f"AdaptationSlot: the env batch {tuple(td.batch_size)} does not hold num_envs={self.num_envs} envs"
            )
        td.set(self.slot_key, self.slots.reshape(td.batch_size))
        return td

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.slot_key] = Categorical(
            self.num_slots, shape=observation_spec.shape, dtype=torch.long, device=observation_spec.device
        )
        return observation_spec
