"""Training *for* test-time training: the inner image-loss step is part of the training objective.

Plain behaviour cloning (paper Eq. 3) never asks what one test-time step on q
does to the actions, and on the tabletop suite it does nothing useful
(``docs/diagnose.md``). This objective, in the spirit of CAVIA (Zintgraf et al.
2019: adapt only a small context vector, meta-train the rest so that the
adaptation works) and MT3 / meta test-time training, trains the backbone so that
the T3VF update is a lever:

1. sample E demonstration episodes and, in each, an adaptation time ``tau``;
2. **inner loop** (per episode, batched over episodes as adaptation slots):
   ``q'_e = q - alpha * grad_q (1/B) sum_i L_img(o_{t_i} -> o_{t_i + n})`` on B pairs
   of the *early* segment ``t_i + n <= tau`` — exactly the update T3VF makes at
   test time with SGD (``--optimizer sgd --lr alpha``), ``inner_steps`` times;
3. **outer loss** on C *later* steps ``t >= tau`` of the same episode, with the
   adapted ``q'_e``: behaviour cloning ``L_act`` plus the foresight ``L_img``
   (so a step on the early pairs must also lower the later foresight error:
   the diagnostics' held-out gain), plus the plain Eq.-3 loss on a random batch
   at the unadapted q (so the base policy stays as good as plain training);
4. back-propagate through the inner step (second order, the default: q is
   small, so the Hessian-vector products are cheap) or treat the inner
   gradient as a constant (``first_order``); the step size ``alpha`` is learned
   with everything else (``learn_inner_lr``, Meta-SGD with one scalar).

Two optional terms make q a lever in the direction the actions need:

* the **oracle branch** (``oracle_weight``): the same inner step with the
  expert's action loss on the early steps (the demonstrations carry the
  labels) in place of L_img, then behaviour cloning on the later steps: what
  ``t3vf-rl diagnose`` calls the oracle ceiling, trained for;
* **gradient alignment** (``align_weight``): ``1 - cos(grad_q L_img, grad_q L_act)``
  on the early steps, per episode: test-time training on L_img can only help
  where its gradient on q points where the action loss's does (Sun et al. 2020);
  on the shipped BC checkpoint the two are nearly orthogonal (cos ~ 0.06).

Every episode's perturbation is drawn from the train pools, so the inner step
has something to infer; the prefix (encoder, instruction, state) is shared by
the inner and outer rows of a step and computed once per row.

Departures: the paper trains with Eq. 3 only and adapts q with Adam at test
time; here the inner rule is SGD with a learned step, and the test-time rule
that matches training is ``--optimizer sgd --lr <alpha>`` (written to the run's
``summary.json`` and the checkpoint metadata as ``"ttt"``). The episodes of a
meta-batch are expert demonstrations (with DART noise), not on-policy rollouts.

Cost per step (E=8, B=4, C=4, base batch 16): 3.3x a plain-BC step of batch 32
second order, 2.6x first order, 5.4x with the oracle branch and alignment
(``benchmarks/bench_meta.py``).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torch.nn.attention import SDPBackend, sdpa_kernel

from t3vf_rl import keys as K
from t3vf_rl.modules.reference import CHUNK_MASK_KEY, FUTURE_IMAGE_KEY
from t3vf_rl.modules.reference._base import ForesightVLABase
from t3vf_rl.train.config import (  # MetaConfig re-exported (torch-free there)
    META_GROUPS,
    MetaConfig,
)
from t3vf_rl.train.dataset import DemoDataset

__all__ = ["MetaConfig", "MetaSampler", "MetaObjective", "per_slot_parameters", "meta_batch", "heldout_adaptation"]

#: Key of an outer row's update count in a scheduled (``inner_updates`` > 1) meta-batch.
META_STAGE_KEY = "meta_stage"

#: Per-slot parameter groups of the reference backbones (leading slot dim); ``--meta-group``'s choices.
_SLOT_MODULES = META_GROUPS


class MetaSampler:
    """Meta-batches as a pure function of ``(seed, step)`` (so a resumed run sees the same data).

    For each of E episodes (uniform over episodes long enough): an adaptation
    time ``tau``, B early rows with ``t + n <= tau`` and C later rows ``t >= tau``.
    """

    def __init__(self, data: DemoDataset, config: MetaConfig, *, gap: int, seed: int = 0):
        self.data, self.config, self.gap, self.seed = data, config, gap, int(seed)
        lengths = {e: data.all_episodes[e]["length"] for e in data.episode_indices}
        self.episodes = [e for e, t in lengths.items() if t >= gap + 2]
        if not self.episodes:
            raise ValueError(f"no episode of {data.path} is longer than gap + 1 = {gap + 1} steps")
        # the schedule's first outer step is n + B: an episode must outlast it
        self.long_episodes = [e for e, t in lengths.items() if t > gap + config.inner_pairs]
        if config.inner_updates > 1 and not self.long_episodes:
            raise ValueError(f"no episode of {data.path} is longer than gap + inner_pairs = "
                             f"{gap + config.inner_pairs} steps")

    def rows(self, step: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(inner rows ``[E, U * B]``, outer rows ``[E, C]``) as indices into the dataset's steps.

        With ``inner_updates`` U > 1 the inner rows are update 1's B rows, then update 2's, ...
        (:meth:`stages` gives each outer row's update count)."""
        if self.config.inner_updates > 1:
            return self._schedule_rows(step)[:2]
        c = self.config
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + step)
        pick = torch.randint(len(self.episodes), (c.episodes,), generator=g)
        inner, outer = [], []
        for i in pick.tolist():
            meta = self.data.all_episodes[self.episodes[i]]
            start, length = meta["start"], meta["length"]
            # tau: first step that may use the adapted q; the inner pairs end at tau (t + n <= tau)
            tau = int(torch.randint(self.gap, length, (1,), generator=g))
            early = torch.randint(0, tau - self.gap + 1, (c.inner_pairs,), generator=g)
            late = torch.randint(tau, length, (c.outer_steps,), generator=g)
            inner.append(start + early)
            outer.append(start + late)
        return torch.stack(inner), torch.stack(outer)

    def stages(self, step: int) -> torch.Tensor:
        """``[E, C]``: how many inner updates precede each outer row of :meth:`rows` (``1..U``; 1 when U = 1)."""
        if self.config.inner_updates > 1:
            return self._schedule_rows(step)[2]
        return torch.ones(self.config.episodes, self.config.outer_steps, dtype=torch.long)

    def _schedule_rows(self, step: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The test-time schedule's rows: update u on steps ``(u-1) B .. u B - 1`` (pairs to ``t + n``), outer
        steps from ``n + B`` on, each with the updates completed before it (``min(U, (t - n) // B)``)."""
        c = self.config
        b, u = c.inner_pairs, c.inner_updates
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + step)
        pick = torch.randint(len(self.long_episodes), (c.episodes,), generator=g)
        inner, outer, stage = [], [], []
        for i in pick.tolist():
            meta = self.data.all_episodes[self.long_episodes[i]]
            start, length = meta["start"], meta["length"]
            # a pair needs t + n < length; an update past the episode's end is never used by an outer row
            early = torch.arange(u * b).clamp(max=length - 1 - self.gap)
            late = torch.randint(self.gap + b, length, (c.outer_steps,), generator=g)
            inner.append(start + early)
            outer.append(start + late)
            stage.append(((late - self.gap) // b).clamp(max=u))
        return torch.stack(inner), torch.stack(outer), torch.stack(stage)


def per_slot_parameters(model: nn.Module) -> dict[str, nn.Parameter]:
    """The model's per-slot parameters (leading slot dim), by full name."""
    return {
        n: p for n, p in model.named_parameters() if n.split(".")[0] in _SLOT_MODULES
    }


@contextlib.contextmanager
def _swap(model: nn.Module, tensors: dict[str, torch.Tensor]) -> Iterator[None]:
    """Use ``tensors`` in place of the named parameters (differentiable), restoring them on exit."""
    saved = []
    for name, t in tensors.items():
        mod_name, _, attr = name.rpartition(".")
        mod = model.get_submodule(mod_name)
        saved.append((mod, attr, mod._parameters[attr]))
        del mod._parameters[attr]
        setattr(mod, attr, t)
    try:
        yield
    finally:
        for mod, attr, p in saved:
            delattr(mod, attr)
            mod._parameters[attr] = p


class MetaObjective(nn.Module):
    """The loss of one meta-batch (see the module docstring); holds the learned step size.

    Args:
        model: a reference backbone with one slot (training).
        config: :class:`MetaConfig`.

    Examples:
        >>> from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig
        >>> obj = MetaObjective(ReferenceVF(ReferenceVFConfig.tiny()), MetaConfig(inner_lr=0.5))
        >>> round(obj.inner_lr, 3)
        0.5
    """

    def __init__(self, model: ForesightVLABase, config: MetaConfig):
        super().__init__()
        model.check_group(config.group)
        if model.num_slots != 1:
            raise ValueError(f"MetaObjective needs a single-slot model, got num_slots={model.num_slots}")
        if config.inner_rule not in ("sgd", "nsgd"):
            raise ValueError(f"inner_rule={config.inner_rule!r}; expected 'sgd' or 'nsgd'")
        if config.align_weight > 0 and config.first_order:
            raise ValueError("align_weight > 0 needs the second-order graph; set first_order=False")
        if config.inner_lr <= 0 or not math.isfinite(config.inner_lr):
            raise ValueError(f"inner_lr={config.inner_lr} must be a finite number > 0")
        for name in ("inner_steps", "episodes", "inner_pairs", "outer_steps"):
            if getattr(config, name) < 1:
                raise ValueError(f"{name}={getattr(config, name)} must be >= 1")
        self.model = model
        self.config = config
        self.log_inner_lr = nn.Parameter(
            torch.tensor(math.log(config.inner_lr)), requires_grad=config.learn_inner_lr
        )

    @property
    def inner_lr(self) -> float:
        return float(self.log_inner_lr.detach().exp())  # a number, not a graph node

    def adapted_names(self) -> list[str]:
        return list(self.model.adapted_parameters(self.config.group))

    def inner_update(
        self,
        pairs: TensorDictBase,
        target: torch.Tensor,
        num_slots: int,
        *,
        actions: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        with_grads: bool = False,
        start: dict[str, torch.Tensor] | None = None,
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor] | tuple[dict[str, torch.Tensor], torch.Tensor, list]:
        """Per-slot adapted tensors after ``inner_steps`` steps on ``pairs`` (slot = episode), from ``start``
        (another update's result) or the model's own q.

        Returns ``(tensors, inner loss before the first step [num_slots])`` (and the first step's
        raw per-slot gradients with ``with_grads``); every per-slot parameter is expanded to
        ``num_slots`` (differentiably), the adapted group moved by the inner steps. The inner loss is
        L_img against ``target``, or, given ``actions`` (``[P, chunk, A]``), the action loss (oracle).
        """
        c = self.config
        expanded = dict(start) if start is not None else {
            n: p.expand(num_slots, *p.shape[1:]) for n, p in per_slot_parameters(self.model).items()
        }
        names = self.adapted_names()
        alpha = self.log_inner_lr.exp()
        slot = pairs.get(K.SLOT_KEY)
        first = None
        first_grads: list = []
        for _ in range(c.inner_steps):
            with _swap(self.model, expanded):
                if actions is None:
                    losses = self.model.image_loss(pairs, target, group=None, use_cache=False)
                else:
                    losses = self.model.action_loss(pairs, actions, mask, group=None, use_cache=False)
            per_slot = torch.zeros(num_slots, dtype=losses.dtype).index_add(0, slot, losses)
            per_slot = per_slot / torch.bincount(slot, minlength=num_slots).clamp_min(1)
            if first is None:
                first = per_slot.detach()
            grads = torch.autograd.grad(
                per_slot.sum(), [expanded[n] for n in names], create_graph=not c.first_order
            )
            if c.first_order:
                grads = [g.detach() for g in grads]
            if not first_grads:
                first_grads = list(grads)
            if c.inner_rule == "nsgd":  # one RMS over the slot's whole group (all its tensors)
                sq = sum(g.pow(2).flatten(1).sum(1) for g in grads)
                count = sum(g[0].numel() for g in grads)
                rms = (sq / count + 1e-30).sqrt()  # ~scale-free: tiny gradients keep their direction
                grads = [g / rms.view(-1, *([1] * (g.ndim - 1))) for g in grads]
            for n, g in zip(names, grads, strict=True):
                expanded[n] = expanded[n] - alpha * g
        assert first is not None
        if with_grads:
            return expanded, first, first_grads
        return expanded, first

    def _scheduled_updates(
        self, inner: TensorDictBase, *, oracle: bool = False
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor, list]:
        """U sequential updates on ``inner`` ``[E, U * B]`` (update u on its own B rows, from update u-1's q):
        every per-slot tensor at slots ``e * U + u - 1`` (episode e after u updates), the first update's
        inner loss ``[E]`` and raw gradients."""
        c = self.config
        e, u = inner.shape[0], c.inner_updates
        slot = torch.arange(e).repeat_interleave(c.inner_pairs)
        current: dict[str, torch.Tensor] | None = None
        stages: list[dict[str, torch.Tensor]] = []
        first = grads = None
        for k in range(u):
            rows = inner[:, k * c.inner_pairs:(k + 1) * c.inner_pairs].reshape(-1)
            rows.set(K.SLOT_KEY, slot)
            pairs = rows.select(K.IMAGE_KEY, K.STATE_KEY, K.INSTRUCTION_TOKENS_KEY, K.SLOT_KEY)
            extra = {} if not oracle else {"actions": rows.get(K.ACTION_CHUNK_KEY),
                                           "mask": rows.get(CHUNK_MASK_KEY, None)}
            current, loss, g = self.inner_update(pairs, rows.get(FUTURE_IMAGE_KEY), e, with_grads=True,
                                                 start=current, **extra)
            if first is None:
                first, grads = loss, g
            stages.append(current)
        stacked = {n: torch.stack([st[n] for st in stages], 1).reshape(e * u, *stages[0][n].shape[1:])
                   for n in stages[0]}
        return stacked, first, grads

    def forward(
        self, inner: TensorDictBase, outer: TensorDictBase, base: TensorDictBase | None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``inner`` ``[E, B]`` / ``outer`` ``[E, C]`` demo batches (``DemoDataset.batch``), ``base`` ``[R]``."""
        # The fused CPU attention kernels have no double backward; the math kernel does.
        ctx = contextlib.nullcontext() if self.config.first_order else sdpa_kernel(SDPBackend.MATH)
        with ctx:
            return self._forward(inner, outer, base)

    def _forward(
        self, inner: TensorDictBase, outer: TensorDictBase, base: TensorDictBase | None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        c = self.config
        e = inner.shape[0]
        slots = torch.arange(e)
        oracle_branch = c.oracle_weight > 0 or c.align_weight > 0
        oracle = None
        if c.inner_updates == 1:
            inner = inner.reshape(-1)
            inner.set(K.SLOT_KEY, slots.repeat_interleave(inner.shape[0] // e))
            pairs = inner.select(K.IMAGE_KEY, K.STATE_KEY, K.INSTRUCTION_TOKENS_KEY, K.SLOT_KEY)
            adapted, inner_before, g_img = self.inner_update(
                pairs, inner.get(FUTURE_IMAGE_KEY), e, with_grads=True
            )
            if oracle_branch:
                oracle, _, g_act = self.inner_update(
                    pairs, inner.get(FUTURE_IMAGE_KEY), e, with_grads=True,
                    actions=inner.get(K.ACTION_CHUNK_KEY), mask=inner.get(CHUNK_MASK_KEY, None),
                )
            outer_slots = slots.repeat_interleave(outer.shape[1])
        else:
            adapted, inner_before, g_img = self._scheduled_updates(inner)
            if oracle_branch:
                oracle, _, g_act = self._scheduled_updates(inner, oracle=True)
            # the slot of (episode, stage): the q after that episode's first `stage` updates
            stage = outer.get(META_STAGE_KEY).reshape(-1)
            outer_slots = slots.repeat_interleave(outer.shape[1]) * c.inner_updates + stage - 1
            outer = outer.exclude(META_STAGE_KEY)
        outer = outer.reshape(-1)
        outer.set(K.SLOT_KEY, outer_slots)
        w_img = self.model.config.image_loss_weight
        with _swap(self.model, adapted):
            self.model.config.image_loss_weight = c.outer_image_weight
            try:
                outer_loss, outer_info = self.model.training_loss(outer)
            finally:
                self.model.config.image_loss_weight = w_img
        with torch.no_grad():  # the same later steps at the unadapted q: what the step bought
            _, unadapted = self.model.training_loss(outer.exclude(K.SLOT_KEY))
        loss = outer_loss
        extra: dict[str, torch.Tensor] = {}
        if oracle is not None and c.oracle_weight > 0:
            with _swap(self.model, oracle):
                oracle_act = self.model.action_loss(
                    outer.select(K.IMAGE_KEY, K.STATE_KEY, K.INSTRUCTION_TOKENS_KEY, K.SLOT_KEY),
                    outer.get(K.ACTION_CHUNK_KEY), outer.get(CHUNK_MASK_KEY, None), group=None, use_cache=False,
                ).mean()
            loss = loss + c.oracle_weight * oracle_act
            extra["loss_oracle_action"] = oracle_act
        if c.align_weight > 0:
            a = torch.cat([g.flatten(1) for g in g_img], 1)
            b = torch.cat([g.flatten(1) for g in g_act], 1)
            cos = torch.nn.functional.cosine_similarity(a, b, dim=1, eps=1e-30)
            loss = loss + c.align_weight * (1 - cos).mean()
            extra["grad_cosine"] = cos.mean()
        info = {
            **extra,
            "loss_outer_action_base": unadapted["loss_action"],
            "loss_outer_image_base": unadapted["loss_image"],
            "loss_inner_image": inner_before.mean(),
            "loss_outer_action": outer_info["loss_action"],
            "loss_outer_image": outer_info["loss_image"],
            "inner_lr": self.log_inner_lr.detach().exp(),
        }
        if base is not None and c.base_weight > 0:
            base_loss, base_info = self.model.training_loss(base)
            loss = loss + c.base_weight * base_loss
            info["loss_action"] = base_info["loss_action"]
            info["loss_image"] = base_info["loss_image"]
        else:
            info["loss_action"] = outer_info["loss_action"]
            info["loss_image"] = outer_info["loss_image"]
        info["loss"] = loss.detach()
        return loss, {k: v.detach() for k, v in info.items()}


def meta_batch(
    data: DemoDataset, sampler: MetaSampler, step: int, *, gap: int, chunk: int
) -> tuple[TensorDict, TensorDict]:
    """The ``[E, U * B]`` inner and ``[E, C]`` outer demo batches of meta-step ``step`` (U > 1: the outer
    batch holds each row's update count under :data:`META_STAGE_KEY`)."""
    inner_rows, outer_rows = sampler.rows(step)
    inner = data.batch(inner_rows.reshape(-1), gap=gap, chunk=chunk).reshape(*inner_rows.shape)
    outer = data.batch(outer_rows.reshape(-1), gap=gap, chunk=chunk).reshape(*outer_rows.shape)
    if sampler.config.inner_updates > 1:
        outer.set(META_STAGE_KEY, sampler.stages(step))
    return inner, outer


def heldout_adaptation(
    model: ForesightVLABase,
    data: DemoDataset,
    config: MetaConfig,
    *,
    inner_lr: float,
    gap: int,
    chunk: int,
    batches: int = 20,
    seed: int = 12345,
) -> dict[str, float]:
    """What one inner step buys on (held-out) demonstrations: later-step losses at q' vs q.

    Two inner steps from the same early steps: on L_img (what T3VF does) and on
    the expert's action loss (the oracle). Returns the later steps' mean
    flow-matching action loss and foresight loss with each adapted q and with the
    unadapted q (same rows, same noise draws), the gains ``1 - L(q') / L(q)``, and
    the mean cosine between the two inner gradients.
    """
    config = MetaConfig(**{**config.__dict__, "inner_updates": 1})  # one step: what this report measures
    obj = MetaObjective(model, MetaConfig(**{**config.__dict__, "inner_lr": inner_lr, "learn_inner_lr": False,
                                             "first_order": True, "align_weight": 0.0}))
    sampler = MetaSampler(data, config, gap=gap, seed=seed)
    keys = ("action_adapted", "action_oracle", "action_base", "image_adapted", "image_base", "grad_cosine")
    sums = dict.fromkeys(keys, 0.0)
    was_training = model.training
    model.eval()
    for step in range(batches):
        inner, outer = meta_batch(data, sampler, step, gap=gap, chunk=chunk)
        e = inner.shape[0]
        flat = inner.reshape(-1)
        flat.set(K.SLOT_KEY, torch.arange(e).repeat_interleave(inner.shape[1]))
        pairs = flat.select(K.IMAGE_KEY, K.STATE_KEY, K.INSTRUCTION_TOKENS_KEY, K.SLOT_KEY)
        tensors, _, g_img = obj.inner_update(pairs, flat.get(FUTURE_IMAGE_KEY), e, with_grads=True)
        oracle, _, g_act = obj.inner_update(
            pairs, flat.get(FUTURE_IMAGE_KEY), e, with_grads=True,
            actions=flat.get(K.ACTION_CHUNK_KEY), mask=flat.get(CHUNK_MASK_KEY, None),
        )
        cos = torch.nn.functional.cosine_similarity(
            torch.cat([g.flatten(1) for g in g_img], 1), torch.cat([g.flatten(1) for g in g_act], 1), dim=1
        )
        out = outer.reshape(-1)
        with torch.no_grad():
            torch.manual_seed(seed + step)
            _, base = model.training_loss(out.clone())
            out.set(K.SLOT_KEY, torch.arange(e).repeat_interleave(outer.shape[1]))
            torch.manual_seed(seed + step)
            with _swap(model, {k: v.detach() for k, v in tensors.items()}):
                _, adapted = model.training_loss(out.clone())
            torch.manual_seed(seed + step)
            with _swap(model, {k: v.detach() for k, v in oracle.items()}):
                _, orc = model.training_loss(out.clone())
        sums["action_adapted"] += float(adapted["loss_action"]) / batches
        sums["action_oracle"] += float(orc["loss_action"]) / batches
        sums["action_base"] += float(base["loss_action"]) / batches
        sums["image_adapted"] += float(adapted["loss_image"]) / batches
        sums["image_base"] += float(base["loss_image"]) / batches
        sums["grad_cosine"] += float(cos.mean()) / batches
    model.train(was_training)
    sums["heldout_gain"] = 1 - sums["image_adapted"] / max(sums["image_base"], 1e-12)
    sums["action_gain"] = 1 - sums["action_adapted"] / max(sums["action_base"], 1e-12)
    sums["oracle_action_gain"] = 1 - sums["action_oracle"] / max(sums["action_base"], 1e-12)
    return sums
