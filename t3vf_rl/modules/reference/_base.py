"""Shared machinery of the Mantis-shaped backbones: inputs, masks, prefix cache, heads, losses.

A backbone here is a sequence model over::

    [ instruction | state | gap | image tokens ]  [ image queries | action queries ]
    `------------------ prefix ----------------'  `----------- queries -----------'

The prefix never attends to the queries, so its per-layer keys/values are a
function of the inputs only: the act-time forward runs the prefix once, keeps
its K/V (detached) and runs the queries against them. The TTT update does the
same from the stored K/V (``cache_prefix=True``) or recomputes the prefix from
the raw inputs (``cache_prefix=False``); both run the very same query-stage
code, so they agree to float rounding.

Masks (True = may attend):

* prefix rows: the prefix only (bidirectional or causal, per backbone);
  instruction/state/gap never read the image tokens, so under the foresight
  bottleneck no image information reaches the action queries through them;
* image-query rows: the whole prefix and earlier queries (causal);
* action-query rows: the prefix and all image queries, but **not** the image
  tokens when ``foresight_bottleneck`` is on: the action pathway goes through
  what test-time training adapts.

Subclasses provide the instruction embedding and the trunk (`_embed_instruction`,
`_trunk`, `_kv_shape`).
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, interaction_type
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import TensorSpec, Unbounded

from t3vf_rl import keys as K
from t3vf_rl._finite import check_forward
from t3vf_rl.modules.contract import DEFAULT_GROUP, VFBackbone, check_input_keys, default_in_keys
from t3vf_rl.modules.heads import FlowMatchingActionHead, ForesightImageHead, low_res_context
from t3vf_rl.modules.queries import SlotQueries
from t3vf_rl.modules.reference._groups import PREFIX_GROUPS, AdaptedGroups
from t3vf_rl.modules.reference._layers import (
    ImageTokenizer,
    SlotAffine,
    SlotChannelAffine,
    SlotLoRA,
    StateEncoder,
)

__all__ = [
    "ForesightVLAConfig",
    "ForesightVLABase",
    "FUTURE_IMAGE_KEY",
    "CHUNK_MASK_KEY",
    "ADAPTABLE",
    "PREFIX_GROUPS",
]

logger = logging.getLogger(__name__)

#: Behaviour-cloning target: the demonstration frame o_{t+n} (uint8 ``[B, 3, H, W]``).
FUTURE_IMAGE_KEY: NestedKey = (K.T3VF_KEY, "future_image")
#: Optional validity of each step of the target chunk (``[B, chunk]`` bool), e.g. past an episode's end.
CHUNK_MASK_KEY: NestedKey = (K.T3VF_KEY, "chunk_mask")

#: ``image_loss(group=ADAPTABLE)``: differentiable in every adaptable group, constant elsewhere.
ADAPTABLE = "adaptable"

# Token groups (for the attention masks).
INSTR, STATE, GAP, IMG, IQ, AQ = range(6)
_PREFIX_GROUPS = (INSTR, STATE, GAP, IMG)


@dataclass
class ForesightVLAConfig:
    """Fields shared by the Mantis-shaped backbones.

    Attributes:
        image_size: side of the square uint8 input image.
        state_dim: proprioceptive state size (gripper xyz + opening).
        action_dim: action size.
        chunk_size: actions per predicted chunk.
        foresight_gap: n, the frames between o_t and the predicted o_{t+n} (metadata for data/pairing).
        max_instruction_length: L, byte tokens per instruction.
        dim: token width D.
        num_image_queries: image queries (adapted by TTT), placed before the action queries.
        num_action_queries: action queries (condition the action head).
        num_slots: adaptation slots S (1 for training; :meth:`set_num_slots` at test time).
        num_samples: K, action samples per forward.
        foresight_bottleneck: action queries cannot read the raw image tokens.
        cache_prefix: write the detached prefix K/V at act time and use it in :meth:`image_loss`.
        write_foresight: also write the predicted o_{t+n} (float in [0, 1]) at ``FORESIGHT_KEY``.
        default_interaction: sampling when no interaction type is set: "random" (default, so the
            gate sees real variance outside a collector) or "deterministic".
        query_init_std: initial scale of the query tokens.
        encoder_channels: channels of the space-to-depth projection and the two 3x3 convs.
        patch_size: patch size on the ``image_size / 4`` feature map.
        num_keypoints: spatial soft-argmax keypoints (0 disables the keypoint tokens).
        keypoints_per_token: keypoints embedded into one token.
        context_size: resolution of the current-frame context given to the image head.
        decoder_channels: image-head channels at the context grid, then after each x2 stage.
        change_weight: alpha of the change-weighted image loss ``w = 1 + alpha * |o_{t+n} - o_t| / mean``
            (0 = plain MSE; > 0 adds the raw image to :attr:`pair_input_keys`).
        action_hidden: width of the flow-matching velocity network.
        action_depth: residual blocks of the velocity network.
        flow_steps: Euler steps when sampling actions.
        flow_repeats: (noise, time) draws per example in the flow-matching loss.
        image_loss_weight: weight of L_img in :meth:`training_loss`.
        action_loss_weight: lambda, weight of L_act in :meth:`training_loss`.
        lora_rank: rank r of the per-slot ``"query_lora"`` adapters on the query stage.
    """

    image_size: int = 64
    state_dim: int = 4
    action_dim: int = 4
    chunk_size: int = 4
    foresight_gap: int = 4
    max_instruction_length: int = 64
    dim: int = 128
    num_image_queries: int = 8
    num_action_queries: int = 4
    num_slots: int = 1
    num_samples: int = 5
    foresight_bottleneck: bool = True
    cache_prefix: bool = True
    write_foresight: bool = False
    default_interaction: str = "random"
    query_init_std: float = 0.5
    encoder_channels: tuple[int, int, int] = (64, 64, 64)
    patch_size: int = 4
    num_keypoints: int = 16
    keypoints_per_token: int = 4
    context_size: int = 8
    decoder_channels: tuple[int, ...] = (64, 32)
    change_weight: float = 0.0
    action_hidden: int = 256
    action_depth: int = 2
    flow_steps: int = 5
    flow_repeats: int = 4
    image_loss_weight: float = 1.0
    action_loss_weight: float = 1.0
    lora_rank: int = 4

    def __post_init__(self) -> None:
        for name in ("encoder_channels", "decoder_channels"):
            setattr(self, name, tuple(getattr(self, name)))
        if self.default_interaction not in ("random", "deterministic"):
            raise ValueError(
                f"default_interaction={self.default_interaction!r}; expected 'random' or 'deterministic'"
            )
        for name in (
            "num_samples",
            "num_slots",
            "num_image_queries",
            "num_action_queries",
            "chunk_size",
            "lora_rank",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ForesightVLAConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(
                f"{cls.__name__}: unknown config fields {unknown}; expected a subset of {sorted(names)}"
            )
        return cls(**data)


#: Fields shared by the tiny test configs of every backbone (32x32 images, width 32).
TINY_SHARED: dict[str, Any] = dict(
    image_size=32,
    dim=32,
    num_image_queries=2,
    num_action_queries=2,
    encoder_channels=(8, 16, 16),
    num_keypoints=4,
    keypoints_per_token=2,
    context_size=8,
    decoder_channels=(16, 8),
    action_hidden=32,
    action_depth=1,
    flow_steps=3,
    flow_repeats=2,
    max_instruction_length=16,
)


class Prefix(NamedTuple):
    """What the query stage needs from the prefix: per-layer K/V, key validity and the head's context."""

    kv: list[tuple[torch.Tensor, torch.Tensor]]
    valid: torch.Tensor | None  # [B, Tp] bool, None = all valid
    context: torch.Tensor  # [B, 3, g, g] in [0, 1]


class ForesightVLABase(AdaptedGroups, VFBackbone):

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

    # ------------------------------------------------------------------ inputs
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
            if out["slot"].numel() and (
                int(out["slot"].min()) < 0 or int(out["slot"].max()) >= self.num_slots
            ):
                raise IndexError(
                    f"{who}: slot index out of range: got values in [{int(out['slot'].min())}, "
                    f"{int(out['slot'].max())}], expected [0, {self.num_slots - 1}] (call set_num_slots first)"
                )
        assert lead is not None
        return out, lead

    # ------------------------------------------------------------------ act-time shortcuts
    def _shortcuts(self) -> bool:
        """The act-time shortcuts apply: enabled, and no autograd graph is being recorded."""
        return self.act_time_caches and not torch.is_grad_enabled()

    def _instruction_modules(self) -> list[nn.Module]:
        """Modules whose parameters the instruction embedding reads (its cache key); default: all."""
        return [self]

    def _instruction(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """:meth:`_embed_instruction`, reused while ``tokens`` and the embedding's weights are unchanged.

        One entry (the last batch): a batch whose instruction tokens all equal
        the previous call's (every step of the same episodes) skips the pooling.
        Keyed by parameter versions, which every optimizer step and
        ``load_state_dict`` bump (the instruction pooler is never adapted).
        """
        if not self._shortcuts():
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

    # ------------------------------------------------------------------ model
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

    @staticmethod
    def _with_valid(mask: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Mask out invalid prefix keys but keep the diagonal (a fully masked row would give NaNs)."""
        eye = torch.eye(mask.shape[-1], dtype=torch.bool, device=mask.device)
        return (mask & valid[:, None, None, :]) | eye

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

    def _pack(self, prefix: Prefix) -> torch.Tensor:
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
        else:
            prefix, states = fast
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
        inp, lead = self._read_inputs(tensordict, f"{type(self).__name__}.predict_foresight")
        prefix = self._prefix(inp["image"], inp["state"], inp["tokens"], inp["slot"])
        states = self._query_states(prefix, inp["slot"], with_actions=False)
        pred = self.image_head(states, prefix.context).clamp(0, 1)
        return pred.reshape(*lead, *pred.shape[1:])

    # ------------------------------------------------------------------ losses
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
        if group not in (None, ADAPTABLE):
            self.check_group(group)
        has_cache = K.PREFIX_CACHE_KEY in inputs.keys(include_nested=True)
        cached = self.config.cache_prefix and has_cache if use_cache is None else use_cache
        if use_cache is None and group in PREFIX_GROUPS:
            cached = False  # the detached cache is constant in a prefix group
        if cached and group in PREFIX_GROUPS:
            raise ValueError(f"{who}: group={group!r} adapts the prefix; it cannot use the prefix cache")
        with self._grad_only(group):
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
            current = None
            if self.config.change_weight > 0:
                current = self._get(inputs, K.IMAGE_KEY, who).reshape(
                    -1, 3, *target_image.shape[-2:]
                )
            tgt = target_image.reshape(-1, *target_image.shape[-3:])
            if (
                tgt.shape[0] != prefix.context.shape[0]
                or tgt.shape[-2:] != (self.config.image_size,) * 2
            ):
                raise ValueError(
                    f"{who}: target_image has shape {tuple(target_image.shape)}; expected "
                    f"[{', '.join(map(str, lead))}, 3, {self.config.image_size}, {self.config.image_size}]"
                )
            states = self._query_states(prefix, inp["slot"], with_actions=False)
            pred = self.image_head(states, prefix.context)
            loss = self._pixel_loss(pred, tgt, current)
            if group is not None and torch.is_grad_enabled() and not loss.requires_grad:
                # e.g. "action_queries": causally after the image queries, so the image loss
                # does not depend on them; return an explicit zero gradient, not an error.
                loss = loss + sum(p.sum() for p in self._group_params(group).values()) * 0.0
            return loss.reshape(lead)

    @property
    def foresight_context_size(self) -> int:
        """Resolution of the low-res o_t the image head starts from (the blurred-o_t baseline of the diagnostics)."""
        return int(self.config.context_size)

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
