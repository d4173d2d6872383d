"""Deliberately broken backbones for ``check_backbone``: one fault each, and a contract-0.1 backbone.

``BrokenBackbone(faults={"slot_ignored"})`` is :class:`contract_backbone.ContractBackbone`
(16x16 images) with the named faults switched on; :data:`FAULTS` lists them with
the member whose failure line must name them. Each module-level name of
:data:`FAULTS` is a zero-argument factory for ``t3vf-rl check-backbone broken_backbone:<fault>``.
"""

from __future__ import annotations

import functools
from types import SimpleNamespace

import torch
from contract_backbone import LOW, ContractBackbone
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, interaction_type
from torch import nn
from torchrl.data import Unbounded

from t3vf_rl import keys as K
from t3vf_rl.modules.contract import DEFAULT_GROUP, VFBackbone

#: fault -> (the member its failure line starts with, a fragment of that line)
FAULTS: dict[str, tuple[str, str]] = {
    "no_action_dim": ("action_dim", "raised NotImplementedError"),
    "noise_shape": ("action_noise_shape", "expected (num_samples, chunk_size * action_dim)"),
    "flat_samples": ("forward", "wrote samples of shape (6, 5, 8)"),
    "identical_samples": ("forward", "identical under RANDOM"),
    "spread_deterministic": ("forward", "differ under DETERMINISTIC"),
    "set_k_ignored": ("set_num_samples(6)", "the forward still draws 5 samples"),
    "rng_not_noise": ("reads_action_noise", "change with torch's RNG"),
    "random_new_slots": ("set_num_slots", "differs from slot 0"),
    "unregistered": ("adapted_parameters('image_queries')['q']", "is not among the backbone's parameters()"),
    "slot_ignored": ("slots", "the loss of slot-1 pairs gives gradient to slot 0"),
    "batch_stats": ("forward", "a batch gives other actions than its rows one at a time"),
    "loss_scalar": ("image_loss(group='image_queries')", "returned () for 6 pairs"),
    "loss_detached": ("image_loss(group='image_queries')", "is not differentiable"),
    "loss_nan": ("image_loss(group='image_queries')", "is not finite"),
    "no_spec": ("pair_input_specs", "has no spec for ('t3vf', 'prefix_cache')"),
    "bad_cache": ("pair_input_keys", "the stored pair inputs give another loss than the raw inputs"),
    "stale_actions": ("adapted_parameters('image_queries')", "left the actions of slot-1 rows unchanged"),
    "hidden_state": ("update", "changed ['drift']"),
}


class BrokenBackbone(ContractBackbone):
    """The contract backbone with ``faults`` switched on (see :data:`FAULTS`)."""

    def __init__(self, faults: frozenset[str] | set[str] = frozenset(), **kwargs):
        super().__init__(image_size=16, **kwargs)
        unknown = set(faults) - set(FAULTS)
        assert not unknown, unknown
        self.faults = frozenset(faults)
        if "rng_not_noise" not in self.faults and "identical_samples" in self.faults:
            self.reads_action_noise = False  # the samples ignore any noise: keep the noise check out of it
        self.register_buffer("drift", torch.zeros(()))
        self._memo: dict[bytes, torch.Tensor] = {}
        self._cached = bool(self.faults & {"no_spec", "bad_cache"})

    # -- members -------------------------------------------------------------------------------
    @property
    def action_dim(self) -> int:
        if "no_action_dim" in self.faults:
            return VFBackbone.action_dim.fget(self)  # the 0.2 default: nothing to derive it from
        return self._adim

    @property
    def action_noise_shape(self) -> tuple[int, int]:
        if "noise_shape" in self.faults:
            return (self.num_samples, self.chunk_size)
        return super().action_noise_shape

    def set_num_samples(self, num_samples: int) -> None:
        if "set_k_ignored" in self.faults:
            self._claimed = int(num_samples)  # reports the new K, draws the old one
            return
        super().set_num_samples(num_samples)

    @property
    def num_samples(self) -> int:
        return getattr(self, "_claimed", self._how_many)

    def adapted_parameters(self, group: str = DEFAULT_GROUP) -> dict[str, nn.Parameter]:
        self.check_group(group)
        if "unregistered" in self.faults:
            return {"q": nn.Parameter(self.q.detach().clone())}
        return {"q": self.q}

    def set_num_slots(self, num_slots: int) -> None:
        if "random_new_slots" in self.faults:
            fresh = torch.randn(num_slots - 1, *self.q.shape[1:]) * 0.3
            self.q = nn.Parameter(torch.cat([self.q[:1].detach(), fresh]))
            return
        super().set_num_slots(num_slots)

    @property
    def pair_input_keys(self) -> list:
        if self._cached:
            return [K.PREFIX_CACHE_KEY, K.SLOT_KEY]
        return super().pair_input_keys

    def pair_input_specs(self) -> dict:
        if "bad_cache" in self.faults:
            return {K.PREFIX_CACHE_KEY: Unbounded((self.q.shape[-1],), dtype=torch.float32)}
        return {}

    # -- model ---------------------------------------------------------------------------------
    def _context(self, td: TensorDictBase) -> torch.Tensor:
        image = td.get(K.IMAGE_KEY)
        image = image.reshape(-1, *image.shape[-3:]).float() / 255.0
        low = nn.functional.adaptive_avg_pool2d(image, LOW).flatten(1)
        state = td.get(K.STATE_KEY).reshape(image.shape[0], -1).float()
        text = self.text(td.get(K.INSTRUCTION_TOKENS_KEY).reshape(image.shape[0], -1)).mean(1)
        context = self.vision(low) + self.proprio(state) + text
        if "batch_stats" in self.faults:
            context = context - context.mean(0, keepdim=True)  # normalises over the batch: rows mix
        return context

    def _states(self, td: TensorDictBase, context: torch.Tensor | None = None):
        if context is None:
            context = self._context(td)
        slot = td.get(K.SLOT_KEY).reshape(-1).long()
        if "slot_ignored" in self.faults:
            slot = torch.zeros_like(slot)
        q = self.mix(self.q[slot] + self.drift + context[:, None])
        return q.flatten(1), context

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        lead = tensordict.get(K.IMAGE_KEY).shape[:-3]
        h, context = self._states(tensordict)
        mean = torch.tanh(self.act(torch.cat([h, context], -1)))
        if "stale_actions" in self.faults:  # memoised on the inputs only: in-place updates never show
            key = tensordict.get(K.IMAGE_KEY).cpu().numpy().tobytes()
            mean = self._memo.setdefault(key, mean.detach())
        it = interaction_type()
        random = it in (None, InteractionType.RANDOM) or "spread_deterministic" in self.faults
        k = self._how_many
        if random and "identical_samples" not in self.faults:
            noise = tensordict.get(K.ACTION_NOISE_KEY, None)
            if noise is None or "rng_not_noise" in self.faults:
                noise = torch.randn(mean.shape[0], k, mean.shape[-1])
            samples = mean[:, None] + self.spread.exp() * noise.reshape(mean.shape[0], k, -1)
        else:
            samples = mean[:, None].expand(-1, k, -1)
        samples = samples.clamp(-1, 1)
        if "flat_samples" in self.faults:
            samples = samples.reshape(*lead, k, self._chunk * self._adim)
        else:
            samples = samples.reshape(*lead, k, self._chunk, self._adim)
        tensordict.set(K.ACTION_SAMPLES_KEY, samples)
        tensordict.set(K.FORESIGHT_KEY, torch.sigmoid(self.decode(h)).reshape(*lead, 3, LOW, LOW))
        if self._cached:
            scale = 2.0 if "bad_cache" in self.faults else 1.0  # bad_cache: not what the loss recomputes
            tensordict.set(K.PREFIX_CACHE_KEY, (scale * context).detach().reshape(*lead, -1))
        return tensordict

    def image_loss(self, inputs: TensorDictBase, target_image: torch.Tensor,
                   group: str | None = DEFAULT_GROUP) -> torch.Tensor:
        context = inputs.get(K.PREFIX_CACHE_KEY) if K.PREFIX_CACHE_KEY in inputs.keys(True) else None
        h, _ = self._states(inputs, context)
        pred = torch.sigmoid(self.decode(h)).reshape(-1, 3, LOW, LOW)
        target = nn.functional.adaptive_avg_pool2d(target_image.float() / 255.0, LOW)
        loss = (pred - target).pow(2).flatten(1).mean(1)
        if "hidden_state" in self.faults:
            with torch.no_grad():
                self.drift += 0.01  # state outside the adapted group, moved by every loss call
        if "loss_scalar" in self.faults:
            return loss.mean()
        if "loss_detached" in self.faults:
            return loss.detach()
        if "loss_nan" in self.faults:
            return loss * float("nan")
        return loss


class Contract01Backbone(ContractBackbone):
    """The contract backbone as written against contract 0.1: shapes in a ``config``, a settable ``num_samples``.

    The 0.2 members come from :class:`VFBackbone`'s defaults (the class attributes below
    put them back in place of the ones :class:`ContractBackbone` defines).
    """

    chunk_size = VFBackbone.chunk_size
    action_dim = VFBackbone.action_dim
    set_num_samples = VFBackbone.set_num_samples

    def __init__(self):
        super().__init__(image_size=16)
        self.config = SimpleNamespace(chunk_size=self._chunk, action_dim=self._adim)

    @property
    def num_samples(self) -> int:
        return self._how_many

    @num_samples.setter
    def num_samples(self, value: int) -> None:  # how 0.1's evaluator changed K
        self._how_many = int(value)


def healthy() -> BrokenBackbone:
    """No fault: passes ``check_backbone``."""
    return BrokenBackbone()


globals().update({fault: functools.partial(BrokenBackbone, faults={fault}) for fault in FAULTS})
