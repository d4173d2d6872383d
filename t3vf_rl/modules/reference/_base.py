"""The Mantis-shaped backbones' common class: construction, the contract, the forward.

A backbone here is a sequence model over::

    [ instruction | state | gap | image tokens ]  [ image queries | action queries ]
    `------------------ prefix ----------------'  `----------- queries -----------'

The prefix never attends to the queries, so its per-layer keys/values are a
function of the inputs only: the act-time forward runs the prefix once, keeps
its K/V (detached) and runs the queries against them. The TTT update does the
same from the stored K/V (``cache_prefix=True``) or recomputes the prefix from
the raw inputs (``cache_prefix=False``); both run the very same query-stage
code, so they agree to float rounding.

:class:`ForesightVLABase` composes the parts, each in its own module:

* ``_config``: :class:`ForesightVLAConfig`, the loss keys, :data:`ADAPTABLE`;
* ``_masks``: the static attention pattern (:class:`AttentionMasks`);
* ``_inputs``: reading and validating a call's tensordict (:class:`InputReader`);
* ``_cache``: the flat prefix cache and the act-time shortcuts (:class:`PrefixCache`);
* ``_stages``: the prefix and query stages (:class:`QueryStages`);
* ``_losses``: ``image_loss``, ``action_loss``, ``training_loss`` (:class:`Losses`);
* ``_groups``: which loss moves which adapted group (:class:`AdaptedGroups`).

Subclasses provide the instruction embedding and the trunk (`_embed_instruction`,
`_trunk`, `_kv_shape`).

>>> from t3vf_rl.modules import ReferenceVF, ReferenceVFConfig
>>> isinstance(ReferenceVF(ReferenceVFConfig.tiny()), ForesightVLABase)
True
"""

from __future__ import annotations

import abc
import logging
from collections.abc import Sequence
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, interaction_type
from torch import nn

from t3vf_rl import keys as K
from t3vf_rl._finite import check_forward
from t3vf_rl.modules.contract import DEFAULT_GROUP, VFBackbone, default_in_keys
from t3vf_rl.modules.heads import FlowMatchingActionHead, ForesightImageHead
from t3vf_rl.modules.queries import SlotQueries
from t3vf_rl.modules.reference._cache import Prefix, PrefixCache
from t3vf_rl.modules.reference._config import (
    ADAPTABLE,
    CHUNK_MASK_KEY,
    FUTURE_IMAGE_KEY,
    TINY_SHARED,
    ForesightVLAConfig,
)
from t3vf_rl.modules.reference._groups import PREFIX_GROUPS, AdaptedGroups
from t3vf_rl.modules.reference._inputs import InputReader
from t3vf_rl.modules.reference._layers import (
    ImageTokenizer,
    SlotAffine,
    SlotChannelAffine,
    StateEncoder,
)
from t3vf_rl.modules.reference._losses import Losses
from t3vf_rl.modules.reference._masks import AttentionMasks
from t3vf_rl.modules.reference._stages import QueryStages

__all__ = [
    "ForesightVLAConfig",
    "ForesightVLABase",
    "FUTURE_IMAGE_KEY",
    "CHUNK_MASK_KEY",
    "ADAPTABLE",
    "PREFIX_GROUPS",
    "TINY_SHARED",
    "Prefix",
]

logger = logging.getLogger(__name__)


class ForesightVLABase(
    Losses, QueryStages, PrefixCache, InputReader, AttentionMasks, AdaptedGroups, VFBackbone
):

    reads_action_noise = True  # forward() samples from ACTION_NOISE_KEY when it is present

    """Common implementation of the VF backbone contract (see module docstring)."""

    config_class: ClassVar[type[ForesightVLAConfig]] = ForesightVLAConfig

    def __init__(self, config: ForesightVLAConfig):
        super().__init__()
        self.config = config
        c = config
        self.in_keys = default_in_keys()
        self.out_keys = [K.ACTION_SAMPLES_KEY]
        if c.cache_prefix:
            self.out_keys.append(K.PREFIX_CACHE_KEY)
        if c.write_foresight:
            self.out_keys.append(K.FORESIGHT_KEY)
        self.image_tokens = ImageTokenizer(
            c.dim,
            c.image_size,
            c.encoder_channels,
            c.patch_size,
            c.num_keypoints,
            c.keypoints_per_token,
        )
        self.state_encoder = StateEncoder(c.state_dim, c.dim)
        self.gap_token = nn.Parameter(torch.randn(1, 1, c.dim) * 0.02)
        self.image_queries = SlotQueries(c.num_image_queries, c.dim, c.num_slots, c.query_init_std)
        self.action_queries = SlotQueries(
            c.num_action_queries, c.dim, c.num_slots, c.query_init_std
        )
        self.query_norm = SlotAffine(c.dim, c.num_slots)
        self.encoder_norm = SlotChannelAffine(self.image_tokens.norm_channels, c.num_slots)
        self.image_head = ForesightImageHead(
            c.dim, c.image_size, c.context_size, c.decoder_channels
        )
        self.action_head = FlowMatchingActionHead(
            c.num_action_queries,
            c.dim,
            c.chunk_size,
            c.action_dim,
            c.action_hidden,
            c.action_depth,
            c.flow_steps,
            c.flow_repeats,
        )
        #: Optional generator for the action noise (None = torch's global RNG).
        self.generator: torch.Generator | None = None
        #: Act-time shortcuts (no autograd only; outputs bit-identical): the pooled instruction
        #: reused while the tokens and the pooler's weights are unchanged (the instruction is
        #: constant within an episode), the action head's Euler-time embeddings computed once,
        #: identity ``encoder_norm`` / ``query_lora`` adapters skipped. False: the plain path
        #: (``benchmarks/bench_modules.py`` times both).
        self.act_time_caches: bool = True
        #: Kernels of the act-time shortcuts (:data:`~t3vf_rl.modules.reference._cache.ACT_TIME_PATHS`;
        #: ``t3vf_rl.modules._kernels``): ``"fused"`` (default) oneDNN matmuls / convs on packed
        #: weights with the GELU and residual adds fused in, the image encoder channels-last
        #: (outputs within float rounding of ``"prev"``: <= 6e-6 on the shipped checkpoints);
        #: ``"prev"`` the act-time path as it was before them (``addmm`` on cached transposes,
        #: bit for bit), kept to time and check the fused one against (``forward_prev_ms`` of
        #: ``benchmarks/bench_modules.py``). Off the CPU or without oneDNN ``"fused"`` runs ``"prev"``.
        self.act_time_path: str = "fused"

    # ------------------------------------------------------------------ subclass hooks
    @abc.abstractmethod
    def _embed_instruction(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Byte tokens ``[B, L]`` -> (instruction embeddings ``[B, Ti, D]``, validity ``[B, Ti]`` or None)."""

    @abc.abstractmethod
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
        """Run ``x [B, T, D]`` at positions ``offset..offset+T`` after ``past`` K/V under ``mask``
        (bool ``[B|1, 1, T, Tpast + T]``); return (final-normed states, this chunk's per-layer K/V).
        ``prefix_only``: the states will not be read, only the K/V (a trunk may skip work).
        ``slot``: apply the per-slot ``query_lora`` adapters to rows ``lora_from:`` of ``x``
        (the query tokens); ``None`` = no adapters (the prefix)."""

    @abc.abstractmethod
    def _kv_shape(self) -> tuple[int, int, int]:
        """(num_layers, kv_heads, head_dim) of the trunk."""

    @property
    @abc.abstractmethod
    def num_instruction_tokens(self) -> int:
        """Ti, instruction positions in the prefix."""

    bidirectional_prefix: bool = False

    @abc.abstractmethod
    def _lora_shapes(self) -> list[tuple[int, int]]:
        """(in, out) of every query-stage projection that gets a ``"query_lora"`` adapter."""

    # ------------------------------------------------------------------ contract
    @property
    def num_slots(self) -> int:
        return self.image_queries.num_slots

    @property
    def num_samples(self) -> int:
        return self.config.num_samples

    @num_samples.setter
    def num_samples(self, value: int) -> None:
        if value < 1:
            raise ValueError(f"num_samples={value} must be >= 1")
        self.config.num_samples = int(value)

    def set_num_samples(self, num_samples: int) -> None:
        self.num_samples = num_samples

    @property
    def chunk_size(self) -> int:
        return self.config.chunk_size

    @property
    def action_dim(self) -> int:
        return self.config.action_dim

    @property
    def image_size(self) -> int:
        return self.config.image_size

    @property
    def state_dim(self) -> int:
        return self.config.state_dim

    @property
    def adaptable_groups(self) -> Sequence[str]:
        return ("image_queries", "action_queries", "query_norm", "encoder_norm", "query_lora")

    def adapted_parameters(self, group: str = DEFAULT_GROUP) -> dict[str, nn.Parameter]:
        """Parameters of ``group`` by their full names, each ``[num_slots, ...]``.

        * ``"image_queries"`` (default, as the paper): the learnable image queries q;
        * ``"action_queries"``: the image loss gives them zero gradient (they come
          after the image queries in causal order); kept for ablations;
        * ``"query_norm"``: per-slot affine on the final query states;
        * ``"encoder_norm"``: per-slot affine after each GroupNorm of the image
          encoder (a prefix group: its loss recomputes the prefix from raw inputs);
        * ``"query_lora"``: per-slot rank-``lora_rank`` adapters on the query
          stage's attention projections (the prefix and its cache stay exact).

        The last two start at the identity, so checkpoints written before they
        existed load unchanged (:meth:`optional_state_keys`).
        """
        self.check_group(group)
        module = getattr(self, group)
        return {f"{group}.{name}": p for name, p in module.named_parameters()}

    def set_num_slots(self, num_slots: int) -> None:
        """Re-allocate ``num_slots`` slots from slot 0; rebuild optimizers afterwards (new Parameters)."""
        for group in self.adaptable_groups:
            getattr(self, group).set_num_slots(num_slots)
        self.config.num_slots = int(num_slots)

    def optional_state_keys(self) -> set[str]:
        """State-dict keys a checkpoint may lack: identity-initialised adapter groups added later."""
        return {
            k for k in self.state_dict() if k.split(".")[0] in ("encoder_norm", "query_lora")
        }

    # ------------------------------------------------------------------ forward
    def _deterministic(self) -> bool:
        it = interaction_type()
        if it is None:
            return self.config.default_interaction == "deterministic"
        return it != InteractionType.RANDOM

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write K action samples (and the prefix cache / foresight when configured)."""
        who = f"{type(self).__name__}.forward"
        inp, lead = self._read_inputs(tensordict, who)
        c = self.config
        qi = c.num_image_queries
        # without foresight only the action queries' final states are read
        out_from = 0 if c.write_foresight else qi
        fast = self._fast_act(inp["image"], inp["state"], inp["tokens"], inp["slot"], out_from)
        if fast is None:
            prefix = self._prefix(inp["image"], inp["state"], inp["tokens"], inp["slot"])
            states = self._query_states(prefix, inp["slot"])[:, out_from:]
            packed = self._packed_kernels(states)
        else:
            prefix, states = fast
            packed = prefix.stacked is not None  # the fused act-time path ran (its check, not again)
        qi -= out_from  # states holds query rows out_from:
        deterministic = self._deterministic()
        noise = None if deterministic else tensordict.get(K.ACTION_NOISE_KEY, None)
        samples = self.action_head.sample(
            states[:, qi:],
            c.num_samples,
            deterministic=deterministic,
            generator=self.generator,
            noise=None if noise is None else noise.reshape(states.shape[0], c.num_samples, -1),
            cache_time=self._shortcuts(),
            packed=packed,
        )
        check_forward(tensordict, {K.IMAGE_KEY: inp["image"], K.STATE_KEY: inp["state"]},
                      {K.ACTION_SAMPLES_KEY: samples}, n=samples.shape[0], who=who)  # NaN/inf: refused
        tensordict.set(K.ACTION_SAMPLES_KEY, samples.reshape(*lead, *samples.shape[1:]))
        if c.cache_prefix:
            flat = self._pack(prefix)
            tensordict.set(K.PREFIX_CACHE_KEY, flat.reshape(*lead, flat.shape[-1]))
        if c.write_foresight:
            pred = self.image_head(states[:, :qi], prefix.context).clamp(0, 1)
            tensordict.set(K.FORESIGHT_KEY, pred.reshape(*lead, *pred.shape[1:]))
        return tensordict

    @torch.no_grad()
    def predict_foresight(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The predicted o_{t+n}, float ``[*B, 3, H, W]`` in [0, 1] (for visualisation)."""
        pred, lead = self._foresight(tensordict, None, None, False, f"{type(self).__name__}.predict_foresight")
        pred = pred.clamp(0, 1)
        return pred.reshape(*lead, *pred.shape[1:])

    @property
    def foresight_context_size(self) -> int:
        """Resolution of the low-res o_t the image head starts from (the blurred-o_t baseline of the diagnostics)."""
        return int(self.config.context_size)

    def parameter_groups(self, weight_decay: float = 0.01) -> list[dict[str, Any]]:
        """AdamW parameter groups: matrices decay; biases, norms, embeddings, queries, tokens do not."""
        decay, no_decay = [], []
        for name, p in self.named_parameters():
            if not p.requires_grad:
                continue
            is_token = any(
                s in name
                for s in ("queries", "query_norm", "pos", "gap_token", "kp_id", "embed_tokens")
            )
            (decay if p.ndim >= 2 and not is_token and "norm" not in name else no_decay).append(p)
        return [
            {"params": decay, "weight_decay": weight_decay},
            {"params": no_decay, "weight_decay": 0.0},
        ]

    def extra_repr(self) -> str:
        n = sum(p.numel() for p in self.parameters())
        return f"params={n / 1e6:.2f}M, slots={self.num_slots}, K={self.num_samples}"
