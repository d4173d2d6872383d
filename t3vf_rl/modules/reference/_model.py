"""The CPU-sized Mantis-shaped reference VF-VLA: a small pre-LN transformer over the shared token layout."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from t3vf_rl.modules._kernels import (
    ONEDNN_LINEAR,
    ONEDNN_LINEAR_ADD,
    cached_plan,
    packed_linear,
    packed_weight,
)
from t3vf_rl.modules.heads import low_res_context
from t3vf_rl.modules.reference._base import ForesightVLABase
from t3vf_rl.modules.reference._cache import Prefix, StackedKV
from t3vf_rl.modules.reference._config import TINY_SHARED, ForesightVLAConfig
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


def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """Attention ``[B, H, T, hd] x [B, H, S, hd]`` under an additive ``bias [T, S]`` (0 / -inf) -> ``[B, T, H*hd]``.

    Why: for these few-token sequences two batched matmuls and a softmax beat the
    fused CPU kernel (same result to float rounding).
    """
    b, heads, t, hd = q.shape
    s = k.shape[2]
    scores = torch.baddbmm(
        bias, q.reshape(b * heads, t, hd), k.reshape(b * heads, s, hd).transpose(1, 2), alpha=hd**-0.5
    )
    out = torch.bmm(scores.softmax(-1), v.reshape(b * heads, s, hd))
    return out.view(b, heads, t, hd).transpose(1, 2).reshape(b, t, heads * hd)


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

    def fast_forward(
        self,
        x: torch.Tensor,
        bias: torch.Tensor,
        rows_from: int = 0,
        adapter: _Adapter | None = None,
        packed: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The act-time :meth:`forward` of a whole sequence (no past) under an additive mask ``bias``.

        Returns the states and the K/V as one ``[2, B, H, T, hd]`` tensor (``k, v = kv``).
        Only rows ``rows_from:`` get attention, projection and MLP (their states are
        returned); every row gets its K/V. Why: in the last layer only the K/V of the
        prefix and the states of the action queries are ever read. ``packed`` (the
        ``"fused"`` act-time path): oneDNN matmuls on packed weights, the MLP's GELU and
        both residual adds fused into them (:func:`~t3vf_rl.modules._kernels.packed_linear`);
        ``False``: ``addmm`` on cached transposes (the ``"prev"`` path, bit for bit).
        """
        if packed and adapter is None:
            return self._fused_forward(x, bias, rows_from)
        b, t, d = x.shape
        hd = d // self.heads
        h = F.layer_norm(x, (d,), self.norm1.weight, self.norm1.bias, self.norm1.eps)
        if rows_from == 0:
            qkv = packed_linear(h, self.qkv, packed=packed)
            if adapter is not None:
                qkv = adapter(0, h, qkv)
            # why: one copy to head-major [3, B, H, T, hd] (not one per q / k / v in _attend)
            qkv = qkv.view(b, t, 3, self.heads, hd).permute(2, 0, 3, 1, 4).contiguous()
            q, k, v = qkv
            kv = qkv[1:]
        else:  # why: queries only for the rows that attend; keys/values for all
            kv = packed_linear(h, self.qkv, slice(d, None), packed=packed)
            q = packed_linear(h[:, rows_from:], self.qkv, slice(0, d), packed=packed)
            if adapter is not None:  # the adapted rows start:, a superset of the rows that attend
                start = adapter.start
                assert rows_from >= start, (rows_from, start)
                delta = adapter.lora.delta(2 * adapter.layer, h[:, start:], adapter.slot)
                kv = torch.cat([kv[:, :start], kv[:, start:] + delta[..., d:]], dim=1)
                q = q + delta[:, rows_from - start :, :d]
            kv = kv.view(b, t, 2, self.heads, hd).permute(2, 0, 3, 1, 4).contiguous()
            k, v = kv
            q = q.view(b, t - rows_from, self.heads, hd).transpose(1, 2)
            x = x[:, rows_from:]
        a = _attend(q, k, v, bias[rows_from:])
        if adapter is None:  # x + proj(a), the residual add fused into the matmul when packed
            x = packed_linear(a, self.proj, add=x, packed=packed)
        else:
            out = packed_linear(a, self.proj, packed=packed)
            out = _Adapter(adapter.lora, adapter.layer, adapter.slot, max(adapter.start - rows_from, 0))(1, a, out)
            x = x + out
        fc1, fc2 = self.mlp[0], self.mlp[2]
        m = F.layer_norm(x, (d,), self.norm2.weight, self.norm2.bias, self.norm2.eps)
        x = packed_linear(packed_linear(m, fc1, act="gelu", packed=packed), fc2, add=x, packed=packed)
        return x, kv


    def _fused_plan(self) -> tuple:
        """The weights :meth:`_fused_forward` reads, resolved once per weights (packed; the
        fused QKV layer also as its query and key/value halves for the last layer)."""

        def make() -> tuple:
            d = self.qkv.in_features
            n1, n2 = self.norm1, self.norm2
            return ((n1.normalized_shape, n1.weight, n1.bias, n1.eps), packed_weight(self.qkv),
                    packed_weight(self.qkv, slice(0, d)), packed_weight(self.qkv, slice(d, None)),
                    packed_weight(self.proj), (n2.normalized_shape, n2.weight, n2.bias, n2.eps),
                    packed_weight(self.mlp[0]), packed_weight(self.mlp[2]))

        return cached_plan(self, "fused", make)

    def _fused_forward(
        self, x: torch.Tensor, bias: torch.Tensor, rows_from: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`fast_forward` with ``packed`` and no adapter: every matmul on oneDNN's packed
        weights (resolved once per weights, :meth:`_fused_plan`), the GELU and both residual
        adds fused in (same result to float rounding)."""
        b, t, d = x.shape
        hd = d // self.heads
        norm1, (w_qkv, b_qkv), (w_q, b_q), (w_kv, b_kv), (w_p, b_p), norm2, (w1, b1), (w2, b2) = (
            self._fused_plan()
        )
        lin, add = ONEDNN_LINEAR, ONEDNN_LINEAR_ADD
        h = F.layer_norm(x, *norm1)
        if rows_from == 0:  # one copy to head-major [3, B, H, T, hd]
            qkv = lin(h, w_qkv, b_qkv, "none", [], "").view(b, t, 3, self.heads, hd)
            qkv = qkv.permute(2, 0, 3, 1, 4).contiguous()
            q, k, v = qkv
            kv = qkv[1:]
        else:  # queries only for the rows that attend; keys/values for all
            kv = lin(h, w_kv, b_kv, "none", [], "").view(b, t, 2, self.heads, hd)
            kv = kv.permute(2, 0, 3, 1, 4).contiguous()
            k, v = kv
            q = lin(h[:, rows_from:], w_q, b_q, "none", [], "").view(b, t - rows_from, self.heads, hd)
            q = q.transpose(1, 2)
            x = x[:, rows_from:]
        x = add(_attend(q, k, v, bias[rows_from:]), x, w_p, b_p, "add")
        x = add(lin(F.layer_norm(x, *norm2), w1, b1, "gelu", [], "none"), x, w2, b2, "add")
        return x, kv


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
    See :mod:`t3vf_rl.modules.reference._masks` for the masks and :mod:`~t3vf_rl.modules.reference._cache` for the prefix cache.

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

    def _fast_act(
        self,
        image: torch.Tensor,
        state: torch.Tensor,
        tokens: torch.Tensor,
        slot: torch.Tensor,
        out_from: int,
    ) -> tuple[Prefix, torch.Tensor] | None:
        """Act-time prefix and query states in ONE pass over ``[prefix | queries]`` (no autograd).

        Why: the prefix never attends to the queries, so running both under the full
        mask gives the same prefix K/V and query states (the joint reference
        :meth:`_joint_query_states`) with half the kernel launches of the two-stage
        path; in the last layer only the query rows ``out_from:`` get attention and
        MLP (the prefix only needs its K/V there).
        """
        if not self._shortcuts():
            return None
        c = self.config
        b, tp = image.shape[0], self.prefix_length
        packed = self._packed_kernels(state)
        inst, _ = self._instruction(tokens)
        image_float = image.float() if packed else None  # for the encoder and the context
        if packed:  # the slot range is checked by _read_inputs: the tables are indexed directly
            enc_identity, lora_identity = self._identity_adapters()
            norm = None if enc_identity else self.encoder_norm
            lora = None if lora_identity else slot
            queries = [self.image_queries.weight[slot], self.action_queries.weight[slot]]
        else:
            norm = self._encoder_norm()
            queries = [self.image_queries(slot), self.action_queries(slot)]
        x = torch.cat(
            [
                inst,
                self.state_encoder(state, fast=True),
                self.gap_token.expand(b, -1, -1),
                self.image_tokens(image, norm, slot, fast=True, packed=packed, image_float=image_float),
                *queries,
            ],
            dim=1,
        )
        bias = self._mask_bias(x)
        if not packed:
            lora = self._lora_slot(slot)
        kv, stacked = [], []
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            adapter = None if lora is None else _Adapter(self.query_lora, i, lora, tp)
            rows_from = tp + out_from if i == last else 0
            x, layer_kv = block.fast_forward(x, bias, rows_from=rows_from, adapter=adapter, packed=packed)
            if packed:  # the prefix K/V as one [2, B, H, Tp, hd] view per layer (one copy each in _pack)
                layer_kv = layer_kv[:, :, :, :tp]
                stacked.append(layer_kv)
                kv.append((layer_kv[0], layer_kv[1]))
            else:
                k, v = layer_kv
                kv.append((k[:, :, :tp], v[:, :, :tp]))
        if packed:  # the context straight into its part of the cache buffer, from the shared float image
            flat = image_float.new_empty(b, self.cache_size)
            g = c.context_size
            context = flat[:, self.cache_size - 3 * g * g :].view(b, 3, g, g)
            pooled = low_res_context(image_float, g)
            if image.dtype == torch.uint8:
                torch.div(pooled, 255.0, out=context)
            else:
                context.copy_(pooled)
            prefix = Prefix(kv, None, context, StackedKV(flat, stacked))
        elif image.dtype == torch.uint8:  # why: average the 0..255 values, scale only the small context
            prefix = Prefix(kv, None, low_res_context(image.float(), c.context_size) / 255.0)
        else:
            prefix = Prefix(kv, None, low_res_context(image.float(), c.context_size))
        if packed:  # the per-slot affine of the final norm as one addcmul
            n, qn = self.final_norm, self.query_norm
            h = F.layer_norm(x, n.normalized_shape, n.weight, n.bias, n.eps)
            return prefix, torch.addcmul(qn.bias[slot], h, qn.weight[slot])
        return prefix, self.query_norm(self.final_norm(x), slot)

    def _mask_bias(self, like: torch.Tensor) -> torch.Tensor:
        """The full attention pattern as an additive float mask (0 / -inf), cached per dtype and device."""
        cached = self.__dict__.get("_bias_cache")
        if cached is None or cached.dtype != like.dtype or cached.device != like.device:
            cached = torch.zeros(self._allowed.shape, dtype=like.dtype, device=like.device)
            cached.masked_fill_(~self._allowed, float("-inf"))
            self.__dict__["_bias_cache"] = cached
        return cached
