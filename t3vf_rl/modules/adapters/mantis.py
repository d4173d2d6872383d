"""A Mantis-class VF-VLA behind the backbone contract.

Mantis (zhijie-group/Mantis) runs a Qwen2.5-VL backbone over the prompt, the
images and its meta queries — extra rows of the token-embedding table — and
reads the foresight from a DiT head trained with a flow-matching loss on VAE
latents (``forward(target, ...)``) and actions from a DDIM head
(``sample_actions(caption, input_images, gap=4, ...)``, which draws its noise
internally and returns one normalised ``[chunk, 7]`` sample).

T3VF needs three changes to such a model, which :class:`MantisLike` names:

1. the backbone must accept ``inputs_embeds`` (Qwen2.5-VL does), so the
   adapter can substitute per-slot copies of the query rows
   (:class:`~t3vf_rl.modules.queries.EmbeddingRowQueries`);
2. the action sampler takes its initial noise as an argument
   (``noise [B, K, chunk, action_dim]``) and returns K samples from *one*
   backbone pass — the variance gate and per-episode seeding need both;
3. the foresight loss returns one value per pair (``[B]``), not a batch mean.

Everything else (prompt template, image preprocessing, un-normalising
actions, the VAE) stays inside the model's :meth:`MantisLike.prepare_inputs`,
``sample_actions`` and ``foresight_loss``.

Departures: the official T3VF code adapts the queries with AdamW over the
whole embedding table (other rows' gradients zeroed); here only the per-slot
copies are parameters (weight decay cannot move other rows, and the optimizer
state is Q x D per slot, not V x D).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, interaction_type
from tensordict.utils import NestedKey
from torch import nn

from t3vf_rl import keys as K
from t3vf_rl._finite import check_forward
from t3vf_rl.modules.contract import DEFAULT_GROUP, VFBackbone, check_input_keys
from t3vf_rl.modules.queries import EmbeddingRowQueries

__all__ = ["MantisLike", "MantisAdapter"]


@runtime_checkable
class MantisLike(Protocol):
    """What :class:`MantisAdapter` needs from the wrapped model.

    Attributes:
        chunk_size: actions per sampled chunk (Mantis: 4, = the foresight gap).
        action_dim: size of one action (LIBERO: 7).
        image_size: square side of the uint8 image it expects, or ``None``.
    """

    chunk_size: int
    action_dim: int
    image_size: int | None

    def get_input_embeddings(self) -> nn.Embedding:
        """The token-embedding table whose extra rows are the meta queries (HF convention)."""

    def prepare_inputs(self, tensordict: TensorDictBase) -> dict[str, Any]:
        """Model inputs of a flat batch ``[B]``: at least ``"input_ids" [B, L]`` (prompt with the query tokens)."""

    def sample_actions(self, inputs_embeds: torch.Tensor, inputs: dict[str, Any],
                       noise: torch.Tensor) -> torch.Tensor:
        """K action samples ``[B, K, chunk, A]`` from one backbone pass, starting from ``noise [B, K, chunk, A]``."""

    def foresight_loss(self, inputs_embeds: torch.Tensor, inputs: dict[str, Any],
                       target_image: torch.Tensor) -> torch.Tensor:
        """Per-pair foresight loss ``[B]`` against the attained uint8 ``[B, 3, H, W]`` (any form: flow matching...)."""


class MantisAdapter(VFBackbone):
    """Wrap a :class:`MantisLike` model as a :class:`~t3vf_rl.modules.contract.VFBackbone`.

    The adapted group ``"image_queries"`` is the per-slot copies of the query
    rows ``query_ids`` of the model's embedding table; everything else is frozen.

    Args:
        model: the wrapped model.
        query_ids: token ids of the adapted query rows (Mantis: its meta-query tokens).
        num_samples: K.
        num_slots: adaptation slots S.
        in_keys: what the model's ``prepare_inputs`` reads (the slot is added).

    Examples (a real model, on a GPU)::

        model = load_mantis(...)                     # patched as the module docstring says
        backbone = MantisAdapter(model, query_ids=model.meta_query_ids, num_samples=5)
        env = make_t3vf_env(SerialEnv(N, make_libero), backbone, num_envs=N)
        # then make_policy(backbone), a Collector and TTTTrainer(backbone, ...) as for any backbone
    """

    reads_action_noise = True

    def __init__(self, model: MantisLike, query_ids: Sequence[int] | torch.Tensor, *, num_samples: int = 5,
                 num_slots: int = 1, in_keys: Sequence[NestedKey] | None = None):
        super().__init__()
        missing = [m for m in ("get_input_embeddings", "prepare_inputs", "sample_actions", "foresight_loss",
                               "chunk_size", "action_dim") if not hasattr(model, m)]
        if missing:
            raise TypeError(f"model={type(model).__name__} lacks {missing}: see MantisLike")
        self.model = model
        self.queries = EmbeddingRowQueries(model.get_input_embeddings(), query_ids, num_slots)
        self._num_samples = 1
        self.set_num_samples(num_samples)
        keys = list(in_keys) if in_keys is not None else [K.IMAGE_KEY, K.STATE_KEY, K.INSTRUCTION_TOKENS_KEY]
        self.in_keys = list(dict.fromkeys([*keys, K.SLOT_KEY]))
        self.out_keys = [K.ACTION_SAMPLES_KEY]
        for p in self.model.parameters():
            p.requires_grad_(False)  # frozen: only the query copies adapt (they are not model parameters)

    # -- contract: shapes ------------------------------------------------------------------
    @property
    def num_samples(self) -> int:
        return self._num_samples

    def set_num_samples(self, num_samples: int) -> None:
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples={num_samples!r} must be an integer >= 1")
        self._num_samples = num_samples

    @property
    def chunk_size(self) -> int:
        return int(self.model.chunk_size)

    @property
    def action_dim(self) -> int:
        return int(self.model.action_dim)

    @property
    def image_size(self) -> int | None:
        return getattr(self.model, "image_size", None)

    @property
    def state_dim(self) -> int | None:
        return getattr(self.model, "state_dim", None)

    # -- contract: slots -----------------------------------------------------------------------
    @property
    def num_slots(self) -> int:
        return self.queries.num_slots

    @property
    def adaptable_groups(self) -> Sequence[str]:
        return (DEFAULT_GROUP,)

    def adapted_parameters(self, group: str = DEFAULT_GROUP) -> dict[str, nn.Parameter]:
        self.check_group(group)
        return {"queries.weight": self.queries.weight}

    def set_num_slots(self, num_slots: int) -> None:
        self.queries.set_num_slots(num_slots)

    # -- forward and loss ------------------------------------------------------------------------
    def _embed(self, td: TensorDictBase) -> tuple[torch.Tensor, dict[str, Any]]:
        inputs = self.model.prepare_inputs(td)
        if "input_ids" not in inputs:
            raise KeyError(f"{type(self.model).__name__}.prepare_inputs must return 'input_ids'")
        return self.queries(inputs["input_ids"], td.get(K.SLOT_KEY).reshape(-1)), inputs

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        check_input_keys(tensordict, self.in_keys, type(self).__name__)
        lead = tensordict.batch_size
        flat = tensordict.reshape(-1)
        b, k, c, a = flat.shape[0], self.num_samples, self.chunk_size, self.action_dim
        embeds, inputs = self._embed(flat)
        it = interaction_type()
        if it in (None, InteractionType.RANDOM):  # None: a plain call or the Collector's probe
            noise = flat.get(K.ACTION_NOISE_KEY, None)
            noise = torch.randn(b, k, c, a, device=embeds.device) if noise is None else noise.reshape(b, k, c, a)
        else:  # deterministic: every sample starts from zero noise (one deterministic chunk, K times)
            noise = torch.zeros(b, k, c, a, device=embeds.device)
        samples = self.model.sample_actions(embeds, inputs, noise.to(embeds.dtype))
        if samples.shape != (b, k, c, a):
            raise ValueError(f"{type(self.model).__name__}.sample_actions returned {tuple(samples.shape)}; "
                             f"expected [B, K, chunk, action_dim] = {[b, k, c, a]}")
        if it not in (None, InteractionType.RANDOM):
            # sample 0 K times, so the collapsed samples are equal bit for bit: K identical rows of one
            # batched matmul may differ in the last bit on some CPUs (e.g. under MKL's AVX2 kernels)
            samples = samples[:, :1].expand(-1, k, -1, -1).contiguous()
        check_forward(flat, {key: flat.get(key) for key in self.in_keys}, {K.ACTION_SAMPLES_KEY: samples}, n=b,
                      who=f"{type(self).__name__}.forward")  # NaN/inf input or output: refused (contract item 7)
        tensordict.set(K.ACTION_SAMPLES_KEY, samples.reshape(*lead, k, c, a))
        return tensordict

    def image_loss(self, inputs: TensorDictBase, target_image: torch.Tensor,
                   group: str | None = DEFAULT_GROUP) -> torch.Tensor:
        flat = inputs.reshape(-1)
        embeds, model_inputs = self._embed(flat)
        loss = self.model.foresight_loss(embeds, model_inputs, target_image.reshape(-1, *target_image.shape[-3:]))
        if loss.shape != (flat.shape[0],):
            raise ValueError(f"{type(self.model).__name__}.foresight_loss returned {tuple(loss.shape)}; "
                             f"expected one loss per pair [{flat.shape[0]}]")
        return loss
