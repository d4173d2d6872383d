"""The prefix cache of the Mantis-shaped backbones and the act-time shortcuts.

The prefix never attends to the queries, so its per-layer keys/values are a
function of the inputs only: the act-time forward runs the prefix once, writes
its K/V (detached, with the key validity and the low-res context) flat at
``PREFIX_CACHE_KEY`` (:meth:`PrefixCache._pack`), and the TTT update reads it
back (:meth:`PrefixCache._unpack`). The act-time shortcuts (no autograd only,
outputs bit-identical) live here too.

A mixin of :class:`~t3vf_rl.modules.reference.ForesightVLABase` (moved out of
``_base.py`` unchanged).

>>> from t3vf_rl.modules import ReferenceVF, ReferenceVFConfig
>>> m = ReferenceVF(ReferenceVFConfig.tiny())
>>> m.pair_input_specs()[K.PREFIX_CACHE_KEY].shape == (m.cache_size,)
True
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import TensorSpec, Unbounded

from t3vf_rl import keys as K
from t3vf_rl.modules._kernels import onednn_usable
from t3vf_rl.modules.reference._layers import SlotChannelAffine

__all__ = ["Prefix", "PrefixCache", "StackedKV", "ACT_TIME_PATHS"]

#: Values of ``act_time_path``: the act-time kernels (see ``ForesightVLABase.__init__``).
ACT_TIME_PATHS = ("fused", "prev")


class StackedKV(NamedTuple):
    """The fused act-time path's cache in the making: the flat buffer (its context part
    already written) and each layer's prefix K/V as one ``[2, B, H, Tp, hd]`` view."""

    flat: torch.Tensor  # [B, cache_size]
    kv: list[torch.Tensor]


class Prefix(NamedTuple):
    """What the query stage needs from the prefix: per-layer K/V, key validity and the head's context."""

    kv: list[tuple[torch.Tensor, torch.Tensor]]
    valid: torch.Tensor | None  # [B, Tp] bool, None = all valid
    context: torch.Tensor  # [B, 3, g, g] in [0, 1]
    stacked: StackedKV | None = None  # the fused act-time path's (same values), else None


class PrefixCache:
    """The flat prefix cache (size, specs, pack/unpack) and the act-time shortcuts."""

    @property
    def pair_input_keys(self) -> list[NestedKey]:
        """Keys of step t the pairing stores for :meth:`image_loss`.

        With ``cache_prefix`` the detached prefix cache (which holds the K/V, the
        key validity and the low-res context) and the slot; otherwise the raw
        inputs. The raw image is added when ``change_weight > 0`` (the weights
        need the full-resolution o_t; the head still sees only the context).
        Set :attr:`store_raw_inputs` (or build with ``cache_prefix=False``) to
        adapt a prefix group (:data:`PREFIX_GROUPS`), whose loss needs the raw inputs.
        """
        if self.config.cache_prefix:
            keys = [K.PREFIX_CACHE_KEY, K.SLOT_KEY]
            if self.store_raw_inputs:
                keys = [K.IMAGE_KEY, K.STATE_KEY, K.INSTRUCTION_TOKENS_KEY] + keys
            elif self.config.change_weight > 0:
                keys.insert(0, K.IMAGE_KEY)
            return keys
        return list(self.in_keys)

    def pair_input_specs(self) -> dict[NestedKey, TensorSpec]:
        """Unbatched spec of the policy-written prefix cache (the env has no spec for it)."""
        if not self.config.cache_prefix:
            return {}
        return {K.PREFIX_CACHE_KEY: Unbounded((self.cache_size,), dtype=torch.float32)}

    @property
    def cache_size(self) -> int:
        """Length of the flat prefix cache written at ``PREFIX_CACHE_KEY``."""
        layers, heads, hd = self._kv_shape()
        g = self.config.context_size
        return 2 * layers * heads * self.prefix_length * hd + self.prefix_length + 3 * g * g

    # ------------------------------------------------------------------ act-time shortcuts
    def _shortcuts(self) -> bool:
        """The act-time shortcuts apply: enabled, and no autograd graph is being recorded."""
        return self.act_time_caches and not torch.is_grad_enabled()

    def _packed_kernels(self, like: torch.Tensor) -> bool:
        """The shortcuts run oneDNN's packed kernels: ``act_time_path == "fused"`` and
        :func:`~t3vf_rl.modules._kernels.onednn_usable` for ``like`` (an input) and the weights."""
        if self.act_time_path not in ACT_TIME_PATHS:
            raise ValueError(f"act_time_path={self.act_time_path!r}; expected one of {ACT_TIME_PATHS}")
        if self.act_time_path != "fused" or not self._shortcuts():
            return False
        return onednn_usable(like) and onednn_usable(self.gap_token)

    def _instruction_modules(self) -> list[nn.Module]:
        """Modules whose parameters the instruction embedding reads (its cache key); default: all."""
        return [self]

    def _instruction(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """:meth:`_embed_instruction`, reused while ``tokens`` and the embedding's weights are unchanged.

        One entry (the last batch): a batch whose instruction tokens all equal
        the previous call's (every step of the same episodes) skips the pooling.
        Keyed by parameter versions, which every optimizer step and
        ``load_state_dict`` bump (the instruction pooler is never adapted).
        On the CPU only: elsewhere the comparison would cost a host sync per forward.
        """
        if not self._shortcuts() or tokens.device.type != "cpu":
            # on an accelerator the token comparison (torch.equal) is a host sync in every forward,
            # dearer than pooling the few instruction tokens again: no reuse there (same values)
            return self._embed_instruction(tokens)
        key = tuple((id(p), p.data_ptr(), p._version)
                    for m in self._instruction_modules() for p in m.parameters())
        cached = self.__dict__.get("_instruction_cache")
        if (cached is not None and cached[0] == key and cached[1].shape == tokens.shape
                and cached[1].device == tokens.device and torch.equal(cached[1], tokens)):
            return cached[2]
        out = self._embed_instruction(tokens)
        self.__dict__["_instruction_cache"] = (key, tokens.clone(), out)
        return out

    def _encoder_norm(self) -> SlotChannelAffine | None:
        """The ``encoder_norm`` adapter, or None when it is the identity and may be skipped."""
        if self._shortcuts() and self.encoder_norm.is_identity():
            return None
        return self.encoder_norm

    def _identity_adapters(self) -> tuple[bool, bool]:
        """(``encoder_norm``, ``query_lora``) are exactly the identity: the answers of their
        ``is_identity()``, from one ``cat`` and two reductions (the ``"fused"`` path).

        Why: ``is_identity`` costs ~30 small ops per forward (one compare, reduction and
        host read per tensor); here the weights minus 1 and the biases / ``B`` matrices
        are read in one buffer (``w - 1 == 0`` exactly when ``w == 1``; a NaN is nonzero).
        """
        # getattr, not ``_parameters``: a meta-training swap (``train.meta._swap``) puts per-slot
        # tensors in place of the parameters as plain attributes
        en, lo = self.encoder_norm, self.query_lora
        n_layers, n_targets = en.num_layers, lo.num_targets
        ws = [getattr(en, f"weight{i}") for i in range(n_layers)]
        rest = [getattr(en, f"bias{i}") for i in range(n_layers)] + [getattr(lo, f"b{j}") for j in range(n_targets)]
        if any(t.device.type != "cpu" for t in ws + rest):
            return False, False  # as is_identity: no device sync off the CPU
        flat = torch.cat([t.reshape(-1) for t in ws + rest])
        n_w = sum(w.numel() for w in ws)
        n_enc = n_w + sum(t.numel() for t in rest[:n_layers])
        flat[:n_w].sub_(1.0)
        return not bool(flat[:n_enc].any()), not bool(flat[n_enc:].any())

    def _lora_slot(self, slot: torch.Tensor | None) -> torch.Tensor | None:
        """``slot`` for the ``query_lora`` adapters, or None when they add nothing and may be skipped."""
        if slot is not None and self._shortcuts() and self.query_lora.is_identity():
            return None
        return slot

    def _fast_act(
        self,
        image: torch.Tensor,
        state: torch.Tensor,
        tokens: torch.Tensor,
        slot: torch.Tensor,
        out_from: int,
    ) -> tuple[Prefix, torch.Tensor] | None:
        """Optional act-time path: (prefix, final states of the query rows ``out_from:``), or None.

        A backbone may compute both faster when :meth:`_shortcuts` apply; the result must
        equal :meth:`_prefix` + :meth:`_query_states` to float rounding. None (default):
        the forward uses the two-stage path.
        """
        return None

    # ------------------------------------------------------------------ pack / unpack
    def _pack(self, prefix: Prefix) -> torch.Tensor:
        if prefix.stacked is not None and prefix.valid is None and not torch.is_grad_enabled():
            return self._pack_stacked(prefix.stacked)
        b = prefix.context.shape[0]
        valid = (
            prefix.valid
            if prefix.valid is not None
            else prefix.context.new_ones(b, self.prefix_length)
        )
        parts = [t for kv in prefix.kv for t in kv] + [valid.to(prefix.context.dtype), prefix.context]
        if not self._shortcuts():
            return torch.cat([t.reshape(b, -1) for t in parts], dim=1).detach()
        # why: the K/V are strided views; copy each once into its slice (reshape + cat copies twice)
        out = prefix.context.new_empty(b, sum(t[0].numel() for t in parts))
        i = 0
        for t in parts:
            n = t[0].numel()
            out[:, i : i + n].view(t.shape).copy_(t)
            i += n
        return out

    def _pack_stacked(self, stacked: StackedKV) -> torch.Tensor:
        """:meth:`_pack` into ``stacked.flat`` (the same flat layout, the same values).

        Why: one ``stack`` writes every layer's K and V into the cache (its ``out`` a view
        of it) instead of a slice-view-copy per tensor (~3x fewer calls); the context is
        already in place (written there by the fused forward).
        """
        out, tp = stacked.flat, self.prefix_length
        layers, heads, hd = self._kv_shape()
        n = 2 * layers * heads * tp * hd
        dest = out[:, :n].view(out.shape[0], layers, 2, heads, tp, hd)
        torch.stack([t.transpose(0, 1) for t in stacked.kv], dim=1, out=dest)
        out[:, n : n + tp].fill_(1.0)  # every key valid
        return out

    def _unpack(self, flat: torch.Tensor) -> Prefix:
        layers, heads, hd = self._kv_shape()
        b, tp, g = flat.shape[0], self.prefix_length, self.config.context_size
        n_kv = heads * tp * hd
        sizes = [n_kv] * (2 * layers) + [tp, 3 * g * g]
        parts = flat.split(sizes, dim=1)
        kv = [
            (parts[2 * i].reshape(b, heads, tp, hd), parts[2 * i + 1].reshape(b, heads, tp, hd))
            for i in range(layers)
        ]
        return Prefix(kv, parts[-2] > 0.5, parts[-1].reshape(b, 3, g, g))
