"""The losses of the Mantis-shaped backbones: L_img (TTT and training), L_act, and Eq. 3.

``image_loss`` and ``action_loss`` are per-pair and differentiable in one
parameter group (the others are constants for the call); ``training_loss`` is
the behaviour-cloning loss ``w_img L_img + lambda L_act`` (paper Eq. 3).

A mixin of :class:`~t3vf_rl.modules.reference.ForesightVLABase` (moved out of
``_base.py`` unchanged).

>>> from t3vf_rl.modules import ReferenceVF, ReferenceVFConfig
>>> m = ReferenceVF(ReferenceVFConfig.tiny())
>>> err = m._pixel_loss(torch.zeros(2, 3, 32, 32), torch.zeros(2, 3, 32, 32, dtype=torch.uint8), None)
>>> err.tolist()
[0.0, 0.0]
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from t3vf_rl import keys as K
from t3vf_rl.modules.reference._config import ADAPTABLE, CHUNK_MASK_KEY, FUTURE_IMAGE_KEY
from t3vf_rl.modules.reference._groups import PREFIX_GROUPS

__all__ = ["Losses"]


class Losses:
    """``image_loss``, ``action_loss``, ``training_loss`` and their helpers."""

    def _pixel_loss(
        self, pred: torch.Tensor, target: torch.Tensor, current: torch.Tensor | None
    ) -> torch.Tensor:
        tgt = target.float() / 255.0 if target.dtype == torch.uint8 else target.float()
        err = (pred - tgt).pow(2)
        alpha = self.config.change_weight
        if alpha > 0 and current is not None:
            cur = current.float() / 255.0 if current.dtype == torch.uint8 else current.float()
            d = (tgt - cur).abs().mean(1, keepdim=True)
            w = 1 + alpha * d / (d.mean(dim=(2, 3), keepdim=True) + 1e-3)
            err = err * w
        return err.flatten(1).mean(1)

    def _group_params(self, group: str) -> dict[str, nn.Parameter]:
        if group == ADAPTABLE:
            return {
                n: p for g in self.adaptable_groups for n, p in self.adapted_parameters(g).items()
            }
        return self.adapted_parameters(group)

    @contextlib.contextmanager
    def _grad_only(self, group: str | None) -> Iterator[None]:
        """Treat every parameter outside ``group`` as a constant (restored on exit)."""
        if group is None:
            yield
            return
        keep = {id(p) for p in self._group_params(group).values()}
        frozen = [p for p in self.parameters() if p.requires_grad and id(p) not in keep]
        for p in frozen:
            p.requires_grad_(False)
        try:
            yield
        finally:
            for p in frozen:
                p.requires_grad_(True)

    def image_loss(
        self,
        inputs: TensorDictBase,
        target_image: torch.Tensor,
        group: str | None = ADAPTABLE,
        use_cache: bool | None = None,
    ) -> torch.Tensor:
        """Per-pair foresight loss ``[P]`` (the training L_img) of stored step-t inputs against o_{t+n}.

        Only the query stage (image queries) and the image head run when the
        inputs hold a prefix cache; otherwise the prefix is recomputed from the
        raw inputs. Both give the same value and gradient.

        Args:
            inputs: tensordict ``[P]`` with :attr:`pair_input_keys` (or the raw ``in_keys``).
            target_image: attained o_{t+n}, uint8 ``[P, 3, H, W]``.
            group: which parameters the loss is differentiable in; all others are
                used as constants for this call (their ``requires_grad`` is switched
                off and restored), which also skips their weight-gradient work.
                A group name (e.g. ``"image_queries"``); ``"adaptable"`` (default)
                = every adaptable group, so whichever group a trainer adapts gets
                its gradient and the frozen backbone gets none; ``None`` = every
                parameter.
            use_cache: force (True) or forbid (False) the cached path; ``None`` uses the
                cache when ``cache_prefix`` is on and the key is present.
        """
        who = f"{type(self).__name__}.image_loss"
        with self._grad_only(group if group in (None, ADAPTABLE) else self._checked(group)):
            pred, lead = self._foresight(inputs, target_image, group, use_cache, who)
            current = None
            if self.config.change_weight > 0:
                current = self._get(inputs, K.IMAGE_KEY, who).reshape(-1, 3, *target_image.shape[-2:])
            loss = self._pixel_loss(pred, target_image.reshape(-1, *target_image.shape[-3:]), current)
            if group is not None and torch.is_grad_enabled() and not loss.requires_grad:
                # e.g. "action_queries": causally after the image queries, so the image loss
                # does not depend on them; return an explicit zero gradient, not an error.
                loss = loss + sum(p.sum() for p in self._group_params(group).values()) * 0.0
            return loss.reshape(lead)

    def predict_image(
        self, inputs: TensorDictBase, group: str | None = ADAPTABLE, use_cache: bool | None = None
    ) -> torch.Tensor:
        """The foresight itself: the predicted o_{t+n}, float ``[P, 3, H, W]`` in about [0, 1].

        What :meth:`image_loss` scores, from the stored pair inputs (prefix cache or raw), for
        diagnostics (``docs/adaptation.md`` section 11 measured the error on the pixels that did not
        move with it); not part of the backbone contract. ``group`` and ``use_cache`` as in
        :meth:`image_loss`.
        """
        who = f"{type(self).__name__}.predict_image"
        with self._grad_only(group if group in (None, ADAPTABLE) else self._checked(group)):
            pred, lead = self._foresight(inputs, None, group, use_cache, who)
            return pred.reshape(*lead, *pred.shape[1:])

    def _checked(self, group: str) -> str:
        self.check_group(group)
        return group

    def _foresight(
        self,
        inputs: TensorDictBase,
        target_image: torch.Tensor | None,
        group: str | None,
        use_cache: bool | None,
        who: str,
    ) -> tuple[torch.Tensor, torch.Size]:
        """The image head's prediction ``[P, 3, H, W]`` and the inputs' leading shape (target: shape-checked)."""
        has_cache = K.PREFIX_CACHE_KEY in inputs.keys(include_nested=True)
        cached = self.config.cache_prefix and has_cache if use_cache is None else use_cache
        if use_cache is None and group in PREFIX_GROUPS:
            cached = False  # the detached cache is constant in a prefix group
        if cached and group in PREFIX_GROUPS:
            raise ValueError(f"{who}: group={group!r} adapts the prefix; it cannot use the prefix cache")
        if not cached and K.IMAGE_KEY not in inputs.keys(include_nested=True):
            raise KeyError(
                f"{who}: group={group!r} needs the raw inputs of each pair (image, state, "
                "tokens) but only the prefix cache was stored; call backbone.prepare_group(group) "
                "before building the env (or use cache_prefix=False)"
            )
        inp, lead = self._read_inputs(inputs, who, need_raw=not cached)
        if cached:
            prefix = self._unpack(inp["cache"])
        else:
            prefix = self._prefix(inp["image"], inp["state"], inp["tokens"], inp["slot"])
        if target_image is not None and (
            target_image.reshape(-1, *target_image.shape[-3:]).shape[0] != prefix.context.shape[0]
            or target_image.shape[-2:] != (self.config.image_size,) * 2
        ):
            raise ValueError(
                f"{who}: target_image has shape {tuple(target_image.shape)}; expected "
                f"[{', '.join(map(str, lead))}, 3, {self.config.image_size}, {self.config.image_size}]"
            )
        states = self._query_states(prefix, inp["slot"], with_actions=False)
        return self.image_head(states, prefix.context), lead

    def action_loss(
        self,
        inputs: TensorDictBase,
        actions: torch.Tensor,
        mask: torch.Tensor | None = None,
        group: str | None = ADAPTABLE,
        use_cache: bool | None = None,
    ) -> torch.Tensor:
        """Per-example flow-matching action loss ``[P]`` (the training L_act) of step-t inputs against labels.

        An optional part of the backbone contract, used by ``t3vf-rl diagnose`` for the oracle
        ceiling: test-time training with the expert's action labels in place of L_img. The loss
        draws its own (noise, time) samples from torch's global RNG, as in training.

        Args:
            inputs: tensordict ``[P]`` with :attr:`pair_input_keys` (or the raw ``in_keys``).
            actions: label chunks ``[P, chunk, action_dim]`` in [-1, 1].
            mask: optional validity of each chunk step ``[P, chunk]`` (e.g. only step 0 labelled).
            group: as in :meth:`image_loss`.
            use_cache: as in :meth:`image_loss`.
        """
        who = f"{type(self).__name__}.action_loss"
        c = self.config
        if group not in (None, ADAPTABLE):
            self.check_group(group)
        has_cache = K.PREFIX_CACHE_KEY in inputs.keys(include_nested=True)
        cached = c.cache_prefix and has_cache if use_cache is None else use_cache
        if use_cache is None and group in PREFIX_GROUPS:
            cached = False  # as in image_loss: the detached cache is constant in a prefix group
        with self._grad_only(group):
            inp, lead = self._read_inputs(inputs, who, need_raw=not cached)
            if cached:
                prefix = self._unpack(inp["cache"])
            else:
                prefix = self._prefix(inp["image"], inp["state"], inp["tokens"], inp["slot"])
            b = prefix.context.shape[0]
            if actions.numel() != b * c.chunk_size * c.action_dim:
                raise ValueError(
                    f"{who}: actions have shape {tuple(actions.shape)}; expected [{b}, {c.chunk_size}, {c.action_dim}]"
                )
            states = self._query_states(prefix, inp["slot"])
            acts = actions.reshape(b, c.chunk_size, c.action_dim).float()
            m = mask.reshape(b, c.chunk_size) if mask is not None else None
            loss = self.action_head.loss(states[:, c.num_image_queries :], acts, m)
            return loss.reshape(lead)

    def training_loss(
        self,
        batch: TensorDictBase,
        *,
        action_key: NestedKey = K.ACTION_CHUNK_KEY,
        target_image_key: NestedKey = FUTURE_IMAGE_KEY,
        mask_key: NestedKey = CHUNK_MASK_KEY,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Behaviour-cloning loss ``w_img L_img + lambda L_act`` (paper Eq. 3) on a demo batch.

        Args:
            batch: tensordict ``[B]`` with the forward inputs (the slot is optional,
                default 0), the expert chunk at ``action_key`` ``[B, chunk, A]`` and
                o_{t+n} at ``target_image_key`` (uint8 ``[B, 3, H, W]``; may be
                omitted when ``image_loss_weight == 0``); optional ``mask_key``
                ``[B, chunk]`` marks valid chunk steps.

        Returns:
            ``(loss, info)`` where info holds detached ``loss``, ``loss_image`` and ``loss_action``.
        """
        who = f"{type(self).__name__}.training_loss"
        c = self.config
        has_slot = K.SLOT_KEY in batch.keys(include_nested=True)
        inp, lead = self._read_inputs(batch, who, need_slot=has_slot)
        b = inp["image"].shape[0]
        slot = (
            inp["slot"]
            if has_slot
            else torch.zeros(b, dtype=torch.long, device=inp["image"].device)
        )
        actions = self._get(batch, action_key, who)
        if tuple(actions.shape[-2:]) != (c.chunk_size, c.action_dim):
            raise ValueError(
                f"{who}: key {action_key!r} must be [*B, {c.chunk_size}, {c.action_dim}], got {tuple(actions.shape)}"
            )
        actions = actions.reshape(b, c.chunk_size, c.action_dim).float()
        mask = batch.get(mask_key, None)
        mask = mask.reshape(b, c.chunk_size) if mask is not None else None
        prefix = self._prefix(inp["image"], inp["state"], inp["tokens"], slot)
        states = self._query_states(prefix, slot)
        qi = c.num_image_queries
        loss_act = self.action_head.loss(states[:, qi:], actions, mask).mean()
        if c.image_loss_weight > 0:
            target = self._get(batch, target_image_key, who).reshape(
                b, 3, c.image_size, c.image_size
            )
            pred = self.image_head(states[:, :qi], prefix.context)
            loss_img = self._pixel_loss(pred, target, inp["image"]).mean()
        else:
            loss_img = loss_act.new_zeros(())
        loss = c.image_loss_weight * loss_img + c.action_loss_weight * loss_act
        info = {
            "loss": loss.detach(),
            "loss_image": loss_img.detach(),
            "loss_action": loss_act.detach(),
        }
        return loss, info
