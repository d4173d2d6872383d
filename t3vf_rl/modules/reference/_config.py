"""The configuration shared by the Mantis-shaped backbones, and the keys and names of their losses.

:class:`ForesightVLAConfig` holds the fields every backbone of
:class:`~t3vf_rl.modules.reference.ForesightVLABase` reads; :data:`TINY_SHARED`
the fields of the tiny test configs. Moved out of ``_base.py`` unchanged.

>>> ForesightVLAConfig(dim=32, num_slots=2).num_slots
2
>>> ForesightVLAConfig.from_dict(ForesightVLAConfig().to_dict()) == ForesightVLAConfig()
True
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from tensordict.utils import NestedKey

from t3vf_rl import keys as K

__all__ = ["ForesightVLAConfig", "TINY_SHARED", "FUTURE_IMAGE_KEY", "CHUNK_MASK_KEY", "ADAPTABLE"]

#: Behaviour-cloning target: the demonstration frame o_{t+n} (uint8 ``[B, 3, H, W]``).
FUTURE_IMAGE_KEY: NestedKey = (K.T3VF_KEY, "future_image")
#: Optional validity of each step of the target chunk (``[B, chunk]`` bool), e.g. past an episode's end.
CHUNK_MASK_KEY: NestedKey = (K.T3VF_KEY, "chunk_mask")

#: ``image_loss(group=ADAPTABLE)``: differentiable in every adaptable group, constant elsewhere.
ADAPTABLE = "adaptable"


@dataclass
class ForesightVLAConfig:
    """Fields shared by the Mantis-shaped backbones.

    Attributes:
        image_size: side of the square uint8 input image.
        state_dim: proprioceptive state size (gripper xyz + opening).
        action_dim: action size.
        chunk_size: actions per predicted chunk.
        foresight_gap: n, the frames between o_t and the predicted o_{t+n} (metadata for data/pairing).
        max_instruction_length: L, byte tokens per instruction.
        dim: token width D.
        num_image_queries: image queries (adapted by TTT), placed before the action queries.
        num_action_queries: action queries (condition the action head).
        num_slots: adaptation slots S (1 for training; :meth:`set_num_slots` at test time).
        num_samples: K, action samples per forward.
        foresight_bottleneck: action queries cannot read the raw image tokens.
        cache_prefix: write the detached prefix K/V at act time and use it in :meth:`image_loss`.
        write_foresight: also write the predicted o_{t+n} (float in [0, 1]) at ``FORESIGHT_KEY``.
        default_interaction: sampling when no interaction type is set: "random" (default, so the
            gate sees real variance outside a collector) or "deterministic".
        query_init_std: initial scale of the query tokens.
        encoder_channels: channels of the space-to-depth projection and the two 3x3 convs.
        patch_size: patch size on the ``image_size / 4`` feature map.
        num_keypoints: spatial soft-argmax keypoints (0 disables the keypoint tokens).
        keypoints_per_token: keypoints embedded into one token.
        context_size: resolution of the current-frame context given to the image head.
        decoder_channels: image-head channels at the context grid, then after each x2 stage.
        change_weight: alpha of the change-weighted image loss ``w = 1 + alpha * |o_{t+n} - o_t| / mean``
            (0 = plain MSE; > 0 adds the raw image to :attr:`pair_input_keys`).
        action_hidden: width of the flow-matching velocity network.
        action_depth: residual blocks of the velocity network.
        flow_steps: Euler steps when sampling actions.
        flow_repeats: (noise, time) draws per example in the flow-matching loss.
        image_loss_weight: weight of L_img in :meth:`training_loss`.
        action_loss_weight: lambda, weight of L_act in :meth:`training_loss`.
        lora_rank: rank r of the per-slot ``"query_lora"`` adapters on the query stage.
    """

    image_size: int = 64
    state_dim: int = 4
    action_dim: int = 4
    chunk_size: int = 4
    foresight_gap: int = 4
    max_instruction_length: int = 64
    dim: int = 128
    num_image_queries: int = 8
    num_action_queries: int = 4
    num_slots: int = 1
    num_samples: int = 5
    foresight_bottleneck: bool = True
    cache_prefix: bool = True
    write_foresight: bool = False
    default_interaction: str = "random"
    query_init_std: float = 0.5
    encoder_channels: tuple[int, int, int] = (64, 64, 64)
    patch_size: int = 4
    num_keypoints: int = 16
    keypoints_per_token: int = 4
    context_size: int = 8
    decoder_channels: tuple[int, ...] = (64, 32)
    change_weight: float = 0.0
    action_hidden: int = 256
    action_depth: int = 2
    flow_steps: int = 5
    flow_repeats: int = 4
    image_loss_weight: float = 1.0
    action_loss_weight: float = 1.0
    lora_rank: int = 4

    def __post_init__(self) -> None:
        for name in ("encoder_channels", "decoder_channels"):
            setattr(self, name, tuple(getattr(self, name)))
        if self.default_interaction not in ("random", "deterministic"):
            raise ValueError(
                f"default_interaction={self.default_interaction!r}; expected 'random' or 'deterministic'"
            )
        for name in (
            "num_samples",
            "num_slots",
            "num_image_queries",
            "num_action_queries",
            "chunk_size",
            "lora_rank",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ForesightVLAConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(
                f"{cls.__name__}: unknown config fields {unknown}; expected a subset of {sorted(names)}"
            )
        return cls(**data)


#: Fields shared by the tiny test configs of every backbone (32x32 images, width 32).
TINY_SHARED: dict[str, Any] = dict(
    image_size=32,
    dim=32,
    num_image_queries=2,
    num_action_queries=2,
    encoder_channels=(8, 16, 16),
    num_keypoints=4,
    keypoints_per_token=2,
    context_size=8,
    decoder_channels=(16, 8),
    action_hidden=32,
    action_depth=1,
    flow_steps=3,
    flow_repeats=2,
    max_instruction_length=16,
)
