"""A second VF backbone on Hugging Face ``transformers``: a decoder-only Qwen2 / Llama trunk.

The trunk is a randomly initialised ``Qwen2Model`` or ``LlamaModel`` built
locally from a config (no download). Its input embeddings receive, in this
order: the byte tokens of the instruction through the LM's own embedding
table (vocabulary 258 = :class:`~t3vf_rl.modules.tokenizer.ByteTokenizer`),
the projected state token, a gap token, projected image patch/keypoint tokens
(the same CoordConv encoder as the reference model), then the learnable image
queries and action queries. Attention is causal with RoPE positions; the
foresight bottleneck and the instruction padding enter as a custom 4-D
additive mask. Heads, losses, slots and the prefix cache are shared with
:class:`~t3vf_rl.modules.reference.ReferenceVF` (the cache is the LM's own
per-layer K/V, fed back through a ``DynamicCache``).

Needs the optional ``hf`` extra (``pip install 't3vf-rl[hf]'``); written
against transformers 5.x.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from t3vf_rl.modules.reference._base import ForesightVLABase
from t3vf_rl.modules.reference._config import TINY_SHARED, ForesightVLAConfig
from t3vf_rl.tokenizer import ByteTokenizer

__all__ = ["HFVFConfig", "HFVFBackbone"]


def _import_transformers() -> Any:
    try:
        import transformers
    except ImportError as err:  # pragma: no cover - exercised only without the extra
        raise ImportError(
            "HFVFBackbone needs Hugging Face transformers: install the optional extra with "
            "`pip install 't3vf-rl[hf]'` (or `pip install transformers`)"
        ) from err
    return transformers


@dataclass
class HFVFConfig(ForesightVLAConfig):
    """Configuration of :class:`HFVFBackbone` (fields of :class:`ForesightVLAConfig` plus the LM).

    Attributes:
        arch: ``"qwen2"`` or ``"llama"``.
        num_layers: decoder layers.
        num_heads: attention heads (``dim`` must be divisible by it).
        num_kv_heads: key/value heads (grouped-query attention).
        intermediate_size: MLP width.
        rope_theta: RoPE base.
        attn_implementation: ``"sdpa"`` or ``"eager"``.
    """

    arch: str = "qwen2"
    num_layers: int = 4
    num_heads: int = 4
    num_kv_heads: int = 2
    intermediate_size: int = 512
    rope_theta: float = 10000.0
    attn_implementation: str = "sdpa"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.arch not in ("qwen2", "llama"):
            raise ValueError(f"arch={self.arch!r}; expected 'qwen2' or 'llama'")
        if self.dim % self.num_heads or self.num_heads % self.num_kv_heads:
            raise ValueError(
                f"dim={self.dim}, num_heads={self.num_heads}, num_kv_heads={self.num_kv_heads}: "
                "dim must be divisible by num_heads and num_heads by num_kv_heads"
            )

    @classmethod
    def tiny(cls, **overrides: Any) -> HFVFConfig:
        """A tiny config for tests (32x32 images, 2 layers of width 32)."""
        base: dict[str, Any] = dict(
            TINY_SHARED, num_layers=2, num_heads=2, num_kv_heads=1, intermediate_size=64
        )
        base.update(overrides)
        return cls(**base)


class HFVFBackbone(ForesightVLABase):
    """VF backbone whose trunk is a tiny, locally built Qwen2/Llama decoder.

    Args:
        config: the configuration (default :class:`HFVFConfig`).
        **overrides: config fields to override.

    Examples:
        >>> from tensordict import TensorDict
        >>> from t3vf_rl import keys
        >>> model = HFVFBackbone(HFVFConfig.tiny())
        >>> td = TensorDict({
        ...     keys.IMAGE_KEY: torch.zeros(2, 3, 32, 32, dtype=torch.uint8),
        ...     keys.STATE_KEY: torch.zeros(2, 4),
        ...     keys.INSTRUCTION_TOKENS_KEY: ByteTokenizer(16)(["open the drawer"] * 2),
        ...     keys.SLOT_KEY: torch.zeros(2, dtype=torch.long),
        ... }, batch_size=[2])
        >>> model(td)[keys.ACTION_SAMPLES_KEY].shape
        torch.Size([2, 5, 4, 4])
    """

    config_class = HFVFConfig
    bidirectional_prefix = False  # a decoder-only LM: causal everywhere

    def __init__(self, config: HFVFConfig | None = None, **overrides: Any):
        transformers = _import_transformers()
        config = config or HFVFConfig()
        if overrides:
            config = HFVFConfig(**{**config.to_dict(), **overrides})
        if not isinstance(config, HFVFConfig):
            raise TypeError(f"config must be an HFVFConfig, got {type(config).__name__}")
        super().__init__(config)
        c = config
        cfg_cls, model_cls = (
            (transformers.Qwen2Config, transformers.Qwen2Model)
            if c.arch == "qwen2"
            else (transformers.LlamaConfig, transformers.LlamaModel)
        )
        n_pos = c.max_instruction_length + 2 + self.image_tokens.num_tokens
        n_pos += c.num_image_queries + c.num_action_queries
        hf_config = cfg_cls(
            vocab_size=ByteTokenizer.vocab_size,
            hidden_size=c.dim,
            intermediate_size=c.intermediate_size,
            num_hidden_layers=c.num_layers,
            num_attention_heads=c.num_heads,
            num_key_value_heads=c.num_kv_heads,
            max_position_embeddings=max(n_pos, 128),
            rope_theta=c.rope_theta,
            tie_word_embeddings=False,
            pad_token_id=ByteTokenizer.PAD,
        )
        hf_config._attn_implementation = c.attn_implementation
        self.lm = model_cls(hf_config)
        # transformers 5 renamed ``past_key_values`` to ``cache``.
        params = inspect.signature(self.lm.forward).parameters
        self._cache_kwarg = "cache" if "cache" in params else "past_key_values"
        self._cache_cls = transformers.DynamicCache
        self._finish_init()

    @property
    def num_instruction_tokens(self) -> int:
        return self.config.max_instruction_length

    def _kv_shape(self) -> tuple[int, int, int]:
        c = self.config
        return c.num_layers, c.num_kv_heads, c.dim // c.num_heads

    def _lora_shapes(self) -> list[tuple[int, int]]:
        c = self.config
        hd = c.dim // c.num_heads
        return [(c.dim, c.dim), (c.dim, c.num_kv_heads * hd)] * c.num_layers  # q_proj, v_proj per layer

    def _lora_hooks(self, slot: torch.Tensor, start: int) -> list[Any]:
        """Forward hooks adding the per-slot ``query_lora`` to q_proj / v_proj for rows ``start:``."""
        handles = []
        for i, layer in enumerate(self.lm.layers):
            for j, proj in enumerate((layer.self_attn.q_proj, layer.self_attn.v_proj)):

                def hook(module: Any, args: tuple, out: torch.Tensor, t: int = 2 * i + j) -> torch.Tensor:
                    delta = self.query_lora.delta(t, args[0][:, start:], slot)
                    if start == 0:
                        return out + delta
                    return torch.cat([out[:, :start], out[:, start:] + delta], dim=1)

                handles.append(proj.register_forward_hook(hook))
        return handles

    def _embed_instruction(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pad = self.config.max_instruction_length - tokens.shape[1]
        if pad:
            tokens = F.pad(tokens, (0, pad), value=ByteTokenizer.PAD)
        return self.lm.embed_tokens(tokens), tokens != ByteTokenizer.PAD

    @staticmethod
    def _layer_kv(cache: Any, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        if hasattr(cache, "layers"):
            return cache.layers[i].keys, cache.layers[i].values
        return cache.key_cache[i], cache.value_cache[i]  # transformers 4.x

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
        b, t, _ = x.shape
        cache = self._cache_cls()
        if past is not None:
            for i, (k, v) in enumerate(past):
                cache.update(k, v, i)
        # A custom 4-D mask is used as given; additive form works for sdpa and eager alike.
        mask = mask.expand(b, 1, t, mask.shape[-1])
        additive = torch.zeros(mask.shape, dtype=x.dtype, device=x.device)
        additive = additive.masked_fill(~mask, torch.finfo(x.dtype).min)
        positions = torch.arange(offset, offset + t, device=x.device).expand(b, -1)
        handles = [] if slot is None else self._lora_hooks(slot, lora_from)
        try:
            out = self.lm(
                inputs_embeds=x,
                attention_mask=additive,
                position_ids=positions,
                use_cache=True,
                **{self._cache_kwarg: cache},
            )
        finally:
            for handle in handles:
                handle.remove()
        kv = []
        for i in range(self.config.num_layers):
            k, v = self._layer_kv(cache, i)
            kv.append((k[:, :, -t:], v[:, :, -t:]))
        return out.last_hidden_state, kv
