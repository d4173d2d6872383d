"""The static attention pattern of the Mantis-shaped backbones (True = may attend).

Token groups, in sequence order: instruction, state, gap, image tokens (the
prefix), then image queries and action queries.

* prefix rows: the prefix only (bidirectional or causal, per backbone);
  instruction/state/gap never read the image tokens, so under the foresight
  bottleneck no image information reaches the action queries through them;
* image-query rows: the whole prefix and earlier queries (causal);
* action-query rows: the prefix and all image queries, but **not** the image
  tokens when ``foresight_bottleneck`` is on.

A mixin of :class:`~t3vf_rl.modules.reference.ForesightVLABase` (moved out of
``_base.py`` unchanged).

>>> from t3vf_rl.modules import ReferenceVF, ReferenceVFConfig
>>> m = ReferenceVF(ReferenceVFConfig.tiny())
>>> n = m.prefix_length
>>> bool(m._allowed[n:, :n].any()), bool(m._allowed[:n, n:].any())  # queries read the prefix, not back
(True, False)
"""

from __future__ import annotations

import torch

from t3vf_rl.modules.reference._layers import SlotLoRA

__all__ = ["AttentionMasks", "INSTR", "STATE", "GAP", "IMG", "IQ", "AQ"]

# Token groups (for the attention masks).
INSTR, STATE, GAP, IMG, IQ, AQ = range(6)
_PREFIX_GROUPS = (INSTR, STATE, GAP, IMG)


class AttentionMasks:
    """Builds the static pattern ``_allowed`` (and ``query_lora``) and masks invalid prefix keys."""

    def _finish_init(self) -> None:
        """Build the static attention pattern (call at the end of the subclass ``__init__``)."""
        c = self.config
        self.query_lora = SlotLoRA(self._lora_shapes(), c.lora_rank, c.num_slots)
        groups = (
            [INSTR] * self.num_instruction_tokens
            + [STATE, GAP]
            + [IMG] * self.image_tokens.num_tokens
            + [IQ] * c.num_image_queries
            + [AQ] * c.num_action_queries
        )
        g = torch.tensor(groups)
        n = len(groups)
        i = torch.arange(n)
        causal = i[None, :] <= i[:, None]
        gi, gj = g[:, None], g[None, :]
        pi = gi <= IMG
        pj = gj <= IMG
        if self.bidirectional_prefix:
            pp = ~((gi != IMG) & (gj == IMG))
        else:
            pp = causal
        allowed = torch.where(pi & pj, pp, torch.zeros_like(causal))
        qp = torch.ones_like(causal)
        if c.foresight_bottleneck:
            qp = ~((gi == AQ) & (gj == IMG))
        allowed = torch.where(~pi & pj, qp, allowed)
        allowed = torch.where(~pi & ~pj, causal, allowed)
        self.register_buffer("_allowed", allowed, persistent=False)
        self.prefix_length = self.num_instruction_tokens + 2 + self.image_tokens.num_tokens

    @staticmethod
    def _with_valid(mask: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Mask out invalid prefix keys but keep the diagonal (a fully masked row would give NaNs)."""
        eye = torch.eye(mask.shape[-1], dtype=torch.bool, device=mask.device)
        return (mask & valid[:, None, None, :]) | eye
