"""Reading and validating the inputs of the Mantis-shaped backbones.

A mixin of :class:`~t3vf_rl.modules.reference.ForesightVLABase` (moved out of
``_base.py`` unchanged): every forward and loss reads its tensordict through
:meth:`InputReader._read_inputs`, which checks keys, shapes and dtypes with a
one-line error and flattens the batch to ``[B]``.

>>> from t3vf_rl.modules import ReferenceVF, ReferenceVFConfig
>>> m = ReferenceVF(ReferenceVFConfig.tiny())
>>> from tensordict import TensorDict
>>> from t3vf_rl import keys as K
>>> td = TensorDict({K.IMAGE_KEY: torch.zeros(2, 3, 32, 32, dtype=torch.uint8), K.STATE_KEY: torch.zeros(2, 4),
...                  K.INSTRUCTION_TOKENS_KEY: torch.ones(2, 16, dtype=torch.long),
...                  K.SLOT_KEY: torch.zeros(2, dtype=torch.long)}, [2])
>>> inp, lead = m._read_inputs(td, "example")
>>> tuple(lead), tuple(inp["image"].shape)
((2,), (2, 3, 32, 32))
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from t3vf_rl import keys as K
from t3vf_rl.modules.contract import check_input_keys
from t3vf_rl.modules.queries import check_slot_range

__all__ = ["InputReader"]


class InputReader:
    """``_get`` and ``_read_inputs``: the validated, flattened inputs of a call."""

    def _get(self, td: TensorDictBase, key: NestedKey, who: str) -> torch.Tensor:
        check_input_keys(td, [key], who)
        return td.get(key)

    def _read_inputs(
        self, td: TensorDictBase, who: str, need_raw: bool = True, need_slot: bool = True
    ) -> tuple[dict[str, torch.Tensor], torch.Size]:
        """Validate and flatten the inputs to a batch ``[B]``; return them and the leading shape."""
        c = self.config
        out: dict[str, torch.Tensor] = {}
        lead: torch.Size | None = None
        src: NestedKey | None = None

        def lead_of(key: NestedKey, t: torch.Tensor, trailing: int) -> None:
            nonlocal lead, src
            shape = t.shape[: t.ndim - trailing]
            if lead is None:
                lead, src = shape, key
            elif shape != lead:
                raise ValueError(
                    f"{who}: key {key!r} has batch shape {tuple(shape)} but {src!r} has {tuple(lead)}"
                )

        if need_raw:
            img = self._get(td, K.IMAGE_KEY, who)
            if img.ndim < 3 or tuple(img.shape[-3:]) != (3, c.image_size, c.image_size):
                raise ValueError(
                    f"{who}: key {K.IMAGE_KEY!r} must be [*B, 3, {c.image_size}, {c.image_size}], got {tuple(img.shape)}"
                )
            if img.dtype != torch.uint8 and not img.is_floating_point():
                raise TypeError(
                    f"{who}: key {K.IMAGE_KEY!r} must be uint8 or float in [0, 1], got {img.dtype}"
                )
            lead_of(K.IMAGE_KEY, img, 3)
            state = self._get(td, K.STATE_KEY, who)
            if state.ndim < 1 or state.shape[-1] != c.state_dim or not state.is_floating_point():
                raise ValueError(
                    f"{who}: key {K.STATE_KEY!r} must be float [*B, {c.state_dim}], got {state.dtype} {tuple(state.shape)}"
                )
            lead_of(K.STATE_KEY, state, 1)
            tok = self._get(td, K.INSTRUCTION_TOKENS_KEY, who)
            if tok.ndim < 1 or tok.is_floating_point() or tok.dtype == torch.bool:
                raise TypeError(
                    f"{who}: key {K.INSTRUCTION_TOKENS_KEY!r} must be int64 [*B, L], got {tok.dtype} {tuple(tok.shape)}"
                )
            if not 1 <= tok.shape[-1] <= c.max_instruction_length:
                raise ValueError(
                    f"{who}: key {K.INSTRUCTION_TOKENS_KEY!r} has length {tok.shape[-1]}; expected 1..{c.max_instruction_length}"
                )
            lead_of(K.INSTRUCTION_TOKENS_KEY, tok, 1)
            out["image"] = img.reshape(-1, *img.shape[-3:])
            out["state"] = state.reshape(-1, c.state_dim).float()
            out["tokens"] = tok.reshape(-1, tok.shape[-1]).long()
        else:
            cache = self._get(td, K.PREFIX_CACHE_KEY, who)
            if (
                cache.ndim < 1
                or cache.shape[-1] != self.cache_size
                or not cache.is_floating_point()
            ):
                raise ValueError(
                    f"{who}: key {K.PREFIX_CACHE_KEY!r} must be float [*B, {self.cache_size}], got "
                    f"{cache.dtype} {tuple(cache.shape)} (was it written by this model and config?)"
                )
            lead_of(K.PREFIX_CACHE_KEY, cache, 1)
            out["cache"] = cache.reshape(-1, cache.shape[-1])
        if need_slot:
            slot = self._get(td, K.SLOT_KEY, who)
            if slot.is_floating_point() or slot.dtype == torch.bool:
                raise TypeError(f"{who}: key {K.SLOT_KEY!r} must be int64 [*B], got {slot.dtype}")
            lead_of(K.SLOT_KEY, slot, 0)
            out["slot"] = slot.reshape(-1).long()
            check_slot_range(out["slot"], self.num_slots, who=f"{who}: ")  # no host sync on CUDA
        assert lead is not None
        return out, lead
