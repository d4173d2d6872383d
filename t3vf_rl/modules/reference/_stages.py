"""The two stages of the Mantis-shaped backbones: the prefix, then the queries against its K/V.

``_prefix`` runs ``[instruction | state | gap | image tokens]`` and keeps the
per-layer K/V; ``_query_states`` runs the image (and action) queries against
them. ``_joint_query_states`` runs both in one pass under the full mask: the
reference the two-stage path must match to float rounding.

A mixin of :class:`~t3vf_rl.modules.reference.ForesightVLABase` (moved out of
``_base.py`` unchanged).

>>> from t3vf_rl.modules import ReferenceVF, ReferenceVFConfig
>>> m = ReferenceVF(ReferenceVFConfig.tiny())
>>> p = m._prefix(torch.zeros(2, 3, 32, 32, dtype=torch.uint8), torch.zeros(2, 4), torch.ones(2, 16, dtype=torch.long))
>>> tuple(m._query_states(p, torch.zeros(2, dtype=torch.long)).shape) == (2, 4, 32)
True
"""

from __future__ import annotations

import torch

from t3vf_rl.modules.heads import low_res_context
from t3vf_rl.modules.reference._cache import Prefix

__all__ = ["QueryStages"]


class QueryStages:
    """``_prefix``, ``_query_states`` and ``_joint_query_states``."""

    def _prefix(
        self,
        image: torch.Tensor,
        state: torch.Tensor,
        tokens: torch.Tensor,
        slot: torch.Tensor | None = None,
    ) -> Prefix:
        b = image.shape[0]
        if slot is None:  # slot 0 (training, or a single-slot model)
            slot = torch.zeros(b, dtype=torch.long, device=image.device)
        inst, inst_valid = self._instruction(tokens)
        x = torch.cat(
            [
                inst,
                self.state_encoder(state),
                self.gap_token.expand(b, -1, -1),
                self.image_tokens(image, self._encoder_norm(), slot),
            ],
            dim=1,
        )
        tp = self.prefix_length
        valid = None
        mask = self._allowed[:tp, :tp][None, None]
        if inst_valid is not None:
            valid = torch.cat([inst_valid, inst_valid.new_ones(b, tp - inst_valid.shape[1])], dim=1)
            mask = self._with_valid(mask, valid)
        _, kv = self._trunk(x, None, mask, 0, prefix_only=True)
        img = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
        return Prefix(kv, valid, low_res_context(img, self.config.context_size))

    def _query_states(
        self, prefix: Prefix, slot: torch.Tensor, with_actions: bool = True
    ) -> torch.Tensor:
        """Final (per-slot normed) states of the image queries [and the action queries]."""
        q = self.image_queries(slot)
        if with_actions:
            q = torch.cat([q, self.action_queries(slot)], dim=1)
        tp = self.prefix_length
        nq = q.shape[1]
        mask = self._allowed[tp : tp + nq, : tp + nq][None, None]
        if prefix.valid is not None:
            valid = torch.cat([prefix.valid, prefix.valid.new_ones(q.shape[0], nq)], dim=1)
            mask = mask & valid[:, None, None, :]
        h, _ = self._trunk(q, prefix.kv, mask, tp, slot=slot)
        return self.query_norm(h, slot)

    def _joint_query_states(self, inp: dict[str, torch.Tensor]) -> torch.Tensor:
        """Prefix and queries in ONE pass under the full mask (the reference the two-stage path must match)."""
        image, slot = inp["image"], inp["slot"]
        b = image.shape[0]
        inst, inst_valid = self._embed_instruction(inp["tokens"])
        x = torch.cat(
            [
                inst,
                self.state_encoder(inp["state"]),
                self.gap_token.expand(b, -1, -1),
                self.image_tokens(image, self.encoder_norm, slot),
                self.image_queries(slot),
                self.action_queries(slot),
            ],
            dim=1,
        )
        mask = self._allowed[None, None]
        if inst_valid is not None:
            valid = torch.cat(
                [inst_valid, inst_valid.new_ones(b, x.shape[1] - inst_valid.shape[1])], 1
            )
            mask = self._with_valid(mask, valid)
        h, _ = self._trunk(x, None, mask, 0, slot=slot, lora_from=self.prefix_length)
        return self.query_norm(h[:, self.prefix_length :], slot)
