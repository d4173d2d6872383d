"""The CPU-sized Mantis-shaped reference VF-VLA: a small pre-LN transformer over the shared token layout."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from t3vf_rl.modules.reference._base import TINY_SHARED, ForesightVLABase, ForesightVLAConfig
from t3vf_rl.modules.reference._layers import InstructionPooler, SlotLoRA
from t3vf_rl.modules.tokenizer import ByteTokenizer

__all__ = ["ReferenceVFConfig", "ReferenceVF"]


@dataclass
class ReferenceVFConfig(ForesightVLAConfig):
    """Configuration of :class:`ReferenceVF` (fields of :class:`ForesightVLAConfig` plus the trunk).

    Attributes:
        depth: transformer blocks.
        num_heads: attention heads.
        mlp_ratio: MLP width / D.
        num_instruction_tokens: tokens the byte instruction is pooled into.
        bidirectional_prefix: prefix tokens attend to each other both ways (image tokens see
            all image tokens); False = strictly causal as a decoder-only VLM. Either way the
            prefix never sees the queries, so the cache is exact.
    """

    depth: int = 4
    num_heads: int = 4
    mlp_ratio: float = 4.0
    num_instruction_tokens: int = 4
    bidirectional_prefix: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.dim % self.num_heads:
            raise ValueError(f"dim={self.dim} must be divisible by num_heads={self.num_heads}")

    @classmethod
    def tiny(cls, **overrides: Any) -> ReferenceVFConfig:
        """A few-thousand-parameter config for tests (32x32 images)."""
        base: dict[str, Any] = dict(TINY_SHARED, depth=2, num_heads=2, num_instruction_tokens=2)
        base.update(overrides)
        return cls(**base)


class _Adapter:
    """The per-slot LoRA of one block, applied to rows ``start:`` of its input (the query tokens)."""

    def __init__(self, lora: SlotLoRA, layer: int, slot: torch.Tensor, start: int):
        self.lora, self.layer, self.slot, self.start = lora, layer, slot, start

    def __call__(self, j: int, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        delta = self.lora.delta(2 * self.layer + j, x[:, self.start :], self.slot)
        if self.start == 0:
            return y + delta
        return torch.cat([y[:, : self.start], y[:, self.start :] + delta], dim=1)


class _Block(nn.Module):
    """Pre-LN transformer block whose attention can extend cached keys/values."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(
        self,
        x: torch.Tensor,
        past: tuple[torch.Tensor, torch.Tensor] | None,
        mask: torch.Tensor,
        need_output: bool = True,
        adapter: _Adapter | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        b, t, d = x.shape
        h = self.norm1(x)
        qkv = self.qkv(h)
        if adapter is not None:
            qkv = adapter(0, h, qkv)
        q, k, v = qkv.view(b, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        if not need_output:  # last layer of the prefix: only its K/V are ever read
            return x, (k, v)
        kk = k if past is None else torch.cat([past[0], k], dim=2)
        vv = v if past is None else torch.cat([past[1], v], dim=2)
        a = F.scaled_dot_product_attention(q, kk, vv, attn_mask=mask).transpose(1, 2).reshape(b, t, d)
        out = self.proj(a)
        if adapter is not None:
            out = adapter(1, a, out)
        x = x + out
        x = x + self.mlp(self.norm2(x))
        return x, (k, v)


class ReferenceVF(ForesightVLABase):
    """Mantis-shaped reference VF-VLA (~1.8 M parameters at the defaults).

    Tokens ``[pooled byte instruction (4) | state | gap | 16 patch + 4 keypoint
    image tokens] [8 image queries | 4 action queries]`` go through a 4-block
    pre-LN transformer of width 128 (bidirectional inside the prefix, causal
    after it). The image head predicts o_{t+4} from the image-query states and
    an 8x8 context of o_t; the flow-matching action head decodes K chunks of 4
    actions from the action-query states in one batched call (5 Euler steps).
    With the foresight bottleneck (default) the action queries read the image
    queries, the instruction, state and gap tokens, never the image tokens.
    See :mod:`t3vf_rl.modules.reference._base` for the masks and the prefix cache.

    Args:
        config: the configuration (default :class:`ReferenceVFConfig`).
        **overrides: config fields to override.

    Examples:
        >>> from tensordict import TensorDict
        >>> from t3vf_rl import keys
        >>> model = ReferenceVF(ReferenceVFConfig.tiny())
        >>> td = TensorDict({
        ...     keys.IMAGE_KEY: torch.zeros(3, 3, 32, 32, dtype=torch.uint8),
        ...     keys.STATE_KEY: torch.zeros(3, 4),
        ...     keys.INSTRUCTION_TOKENS_KEY: ByteTokenizer(16)(["push the cube"] * 3),
        ...     keys.SLOT_KEY: torch.zeros(3, dtype=torch.long),
        ... }, batch_size=[3])
        >>> model(td)[keys.ACTION_SAMPLES_KEY].shape
        torch.Size([3, 5, 4, 4])
        >>> model.image_loss(td.select(*model.pair_input_keys), td[keys.IMAGE_KEY]).shape
        torch.Size([3])
    """

    config_class = ReferenceVFConfig

    def __init__(self, config: ReferenceVFConfig | None = None, **overrides: Any):
        config = config or ReferenceVFConfig()
        if overrides:
            config = ReferenceVFConfig(**{**config.to_dict(), **overrides})
        if not isinstance(config, ReferenceVFConfig):
            raise TypeError(f"config must be a ReferenceVFConfig, got {type(config).__name__}")
        super().__init__(config)
        self.bidirectional_prefix = config.bidirectional_prefix
        self.instruction = InstructionPooler(
            config.dim,
            config.max_instruction_length,
            config.num_instruction_tokens,
            ByteTokenizer.vocab_size,
        )
        self.blocks = nn.ModuleList(
            [_Block(config.dim, config.num_heads, config.mlp_ratio) for _ in range(config.depth)]
        )
        self.final_norm = nn.LayerNorm(config.dim)
        self._finish_init()

    @property
    def num_instruction_tokens(self) -> int:
        return self.config.num_instruction_tokens

    def _kv_shape(self) -> tuple[int, int, int]:
        c = self.config
        return c.depth, c.num_heads, c.dim // c.num_heads

    def _lora_shapes(self) -> list[tuple[int, int]]:
        d = self.config.dim
        return [(d, 3 * d), (d, d)] * self.config.depth  # per block: qkv, then the output projection

    def _embed_instruction(self, tokens: torch.Tensor) -> tuple[torch.Tensor, None]:
        return self.instruction(tokens), None

    def _instruction_modules(self) -> list[nn.Module]:
        return [self.instruction]

    def _trunk(
        self,
        x: torch.Tensor,
        past: list[tuple[torch.Tensor, torch.Tensor]] | None,
        mask: torch.Tensor,
        offset: int,
        prefix_only: bool = False,
        slot: torch.Tensor | None = None,
        lora_from: int = 0,
    ) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
        kv = []
        last = len(self.blocks) - 1
        slot = self._lora_slot(slot)  # None: identity adapters, skipped at act time
        for i, block in enumerate(self.blocks):
            layer_past = None if past is None else past[i]
            adapter = None if slot is None else _Adapter(self.query_lora, i, slot, lora_from)
            # The prefix's last-layer states are never read, only its K/V: skip that layer's rest.
            x, layer_kv = block(
                x, layer_past, mask, need_output=not (prefix_only and i == last), adapter=adapter
            )
            kv.append(layer_kv)
        return (x if prefix_only else self.final_norm(x)), kv
