"""The query optimizer: Adam / AdamW / SGD over per-slot query parameters, one state per slot."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from t3vf_rl.transforms._utils import check_positive_int
from t3vf_rl.ttt.config import OPTIMIZERS, OptimizerName

__all__ = ["SlotQueryOptimizer", "OPTIMIZERS"]


class SlotQueryOptimizer:
    """Optimise parameters shaped ``[S, ...]`` slot by slot: updating some slots leaves the others bit-identical.

    ``torch.optim`` keeps one step count per tensor, so S episodes adapted in
    one ``[S, Q, D]`` tensor would share Adam's bias correction. Here every
    slot has its own moments and step count, and :meth:`step` writes only the
    rows of the slots it is given. :meth:`reset` restores the checkpoint's
    values of those slots exactly (captured at construction) and clears their
    optimizer state: the paper's per-episode reset.

    Departure from the official code: there, AdamW runs over the whole
    token-embedding matrix with non-query rows' gradients zeroed, so the
    default weight decay still shrinks every row and the reset restores only
    the queries. Here only the adapted tensors are optimised, and AdamW's
    weight decay defaults to 0.

    Args:
        params: name -> parameter, each with leading slot dim S (``backbone.adapted_parameters()``).
        optimizer: ``"adam"`` (default), ``"adamw"``, ``"sgd"`` or ``"nsgd"`` (normalised SGD:
            ``q - lr * g / rms(g)``, one RMS per slot over all of the group's tensors, so every step
            moves the slot by ``lr`` per coordinate on average, as Adam's first step does; the inner
            step of ``t3vf-rl train --objective ttt-meta``).
        lr: learning rate alpha.
        betas: Adam(W) moment decays.
        eps: Adam(W) epsilon.
        weight_decay: L2 (Adam, SGD) or decoupled (AdamW) weight decay. Defaults to 0.
        momentum: SGD momentum.

    Examples:
        >>> q = nn.Parameter(torch.zeros(3, 2))
        >>> opt = SlotQueryOptimizer({"q": q}, optimizer="sgd", lr=0.5)
        >>> q.grad = torch.ones(3, 2)
        >>> opt.step(torch.tensor([1]))
        >>> q.data.tolist()
        [[0.0, 0.0], [-0.5, -0.5], [0.0, 0.0]]
        >>> opt.reset(torch.tensor([1])); q.data.abs().sum().item()
        0.0
    """

    def __init__(
        self,
        params: Mapping[str, nn.Parameter],
        *,
        optimizer: OptimizerName = "adam",
        lr: float = 1e-2,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        weight_decay: float = 0.0,
        momentum: float = 0.0,
    ):
        if optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer={optimizer!r} is not supported; expected one of {list(OPTIMIZERS)}")
        if not params:
            raise ValueError("params is empty: nothing to adapt")
        if not lr > 0:
            raise ValueError(f"lr={lr!r} must be > 0")
        if weight_decay < 0:
            raise ValueError(f"weight_decay={weight_decay!r} must be >= 0")
        if not (0 <= betas[0] < 1 and 0 <= betas[1] < 1):
            raise ValueError(f"betas={betas!r} must be in [0, 1)")
        slots = {p.shape[0] for p in params.values()}
        if len(slots) != 1:
            raise ValueError(f"params disagree on the slot dimension: {sorted(slots)}")
        self.num_slots = check_positive_int("num_slots", slots.pop())
        self.params = dict(params)
        self.kind = optimizer
        self.lr = float(lr)
        self.betas = betas
        self.eps = eps
        self.weight_decay = weight_decay
        self.momentum = momentum
        self.initial = {k: p.detach().clone() for k, p in self.params.items()}
        self.exp_avg = {k: torch.zeros_like(p) for k, p in self.params.items()}
        adam = optimizer in ("adam", "adamw")
        self.exp_avg_sq = {k: torch.zeros_like(p) for k, p in self.params.items()} if adam else {}
        self.steps = torch.zeros(self.num_slots, dtype=torch.long)

    def zero_grad(self) -> None:
        for p in self.params.values():
            p.grad = None

    def _slots(self, slots: torch.Tensor | None) -> torch.Tensor:
        if slots is None:
            return torch.arange(self.num_slots)
        slots = torch.as_tensor(slots)
        if slots.dtype == torch.bool:
            slots = slots.nonzero().squeeze(-1)
        slots = slots.reshape(-1).long()
        if slots.numel() and (int(slots.min()) < 0 or int(slots.max()) >= self.num_slots):
            raise IndexError(f"slots {slots.tolist()} outside [0, {self.num_slots - 1}]")
        if slots.unique().numel() != slots.numel():
            raise ValueError(f"slots {slots.tolist()} has duplicates")
        return slots

    @torch.no_grad()
    def step(self, slots: torch.Tensor | None = None) -> None:
        """One update of the given slots (index or bool mask; all when ``None``) from ``param.grad``."""
        slots = self._slots(slots)
        if slots.numel() == 0:
            return
        self.steps[slots] += 1
        step = self.steps[slots].to(torch.float64)
        rms = None
        if self.kind == "nsgd":
            sq = sum(
                p.grad[slots.to(p.device)].pow(2).flatten(1).sum(1).cpu()
                for p in self.params.values() if p.grad is not None
            )
            count = sum(p[0].numel() for p in self.params.values() if p.grad is not None)
            rms = (torch.as_tensor(sq) / max(count, 1) + 1e-30).sqrt()
        for name, p in self.params.items():
            if p.grad is None:
                continue
            idx = slots.to(p.device)
            grad = p.grad[idx]
            value = p.data[idx]
            shape = (-1,) + (1,) * (p.dim() - 1)
            if self.kind == "nsgd":
                if self.weight_decay:
                    grad = grad + self.weight_decay * value
                p.data[idx] = value - self.lr * grad / rms.to(p.device, p.dtype).reshape(shape)
                continue
            if self.kind == "sgd":
                if self.weight_decay:
                    grad = grad + self.weight_decay * value
                if self.momentum:
                    buf = self.exp_avg[name][idx] * self.momentum + grad
                    # torch.optim.SGD starts the momentum buffer at the first gradient.
                    first = (self.steps[slots] == 1).to(p.device).reshape(shape)
                    buf = torch.where(first, grad, buf)
                    self.exp_avg[name][idx] = buf
                    grad = buf
                p.data[idx] = value - self.lr * grad
                continue
            beta1, beta2 = self.betas
            if self.kind == "adamw":
                value = value * (1 - self.lr * self.weight_decay)
            elif self.weight_decay:
                grad = grad + self.weight_decay * value
            m = self.exp_avg[name][idx].mul(beta1).add(grad, alpha=1 - beta1)
            v = self.exp_avg_sq[name][idx].mul(beta2).addcmul(grad, grad, value=1 - beta2)
            self.exp_avg[name][idx] = m
            self.exp_avg_sq[name][idx] = v
            bc1 = (1 - beta1**step).to(p.dtype).to(p.device).reshape(shape)
            bc2 = (1 - beta2**step).to(p.dtype).to(p.device).reshape(shape)
            denom = (v.sqrt() / bc2.sqrt()).add(self.eps)
            p.data[idx] = value - (self.lr / bc1) * m / denom

    @torch.no_grad()
    def reset(self, slots: torch.Tensor | None = None) -> None:
        """Restore the checkpoint's values of ``slots`` (all when ``None``) and clear their state."""
        self.shrink(slots, 0.0)

    @torch.no_grad()
    def shrink(self, slots: torch.Tensor | None, carry: float) -> None:
        """Pull ``slots`` toward the checkpoint's values, ``q <- q0 + carry (q - q0)``, and clear their state.

        ``carry = 0`` is :meth:`reset`; ``carry = 1`` keeps q (only the moments are cleared).

        Examples:
            >>> q = nn.Parameter(torch.zeros(2, 1))
            >>> opt = SlotQueryOptimizer({"q": q}, optimizer="sgd", lr=1.0)
            >>> q.grad = -torch.ones(2, 1); opt.step()
            >>> opt.shrink(torch.tensor([0]), 0.25)
            >>> q.data.reshape(-1).tolist(), opt.steps.tolist()
            ([0.25, 1.0], [0, 1])
        """
        slots = self._slots(slots)
        if slots.numel() == 0:
            return
        for name, p in self.params.items():
            idx = slots.to(p.device)
            q0 = self.initial[name][idx]
            # carry 0 copies q0 exactly (0 * (q - q0) would turn a non-finite q into NaN, not q0)
            p.data[idx] = q0 if carry == 0 else q0 + carry * (p.data[idx] - q0)
            self.exp_avg[name][idx] = 0
            if name in self.exp_avg_sq:
                self.exp_avg_sq[name][idx] = 0
        self.steps[slots] = 0

    @torch.no_grad()
    def drift(self, slots: torch.Tensor | None = None) -> torch.Tensor:
        """RMS per coordinate of ``q - q0`` of ``slots`` (all when ``None``) over all the group's tensors.

        ``[len(slots)]`` float64, on the parameters' device (no host sync).

        Examples:
            >>> q = nn.Parameter(torch.zeros(2, 4))
            >>> opt = SlotQueryOptimizer({"q": q}, optimizer="sgd", lr=1.0)
            >>> q.grad = torch.tensor([[-1.0] * 4, [0.0] * 4]); opt.step()
            >>> opt.drift().tolist()
            [1.0, 0.0]
        """
        slots = self._slots(slots)
        sq = sum((p.data[slots.to(p.device)] - self.initial[k][slots.to(p.device)]).double().pow(2).flatten(1).sum(1)
                 for k, p in self.params.items())
        return (sq / sum(p[0].numel() for p in self.params.values())).sqrt()

    @torch.no_grad()
    def project(self, slots: torch.Tensor | None, radius: float) -> torch.Tensor:
        """Pull the ``slots`` whose :meth:`drift` exceeds ``radius`` radially back onto it; returns their mask.

        The moments are kept (only q moves), so a following Adam step continues from its state. A slot
        inside the ball keeps q bit for bit, and nothing here waits on the device (no host sync).

        Examples:
            >>> q = nn.Parameter(torch.zeros(2, 2))
            >>> opt = SlotQueryOptimizer({"q": q}, optimizer="sgd", lr=1.0)
            >>> q.grad = torch.tensor([[-3.0, -4.0], [0.0, -0.5]]); opt.step()
            >>> opt.project(None, 1.0).tolist(), [round(v, 3) for v in q.data[0].tolist()]
            ([True, False], [0.849, 1.131])
        """
        slots = self._slots(slots)
        if slots.numel() == 0:
            return torch.zeros(0, dtype=torch.bool)
        rms = self.drift(slots)
        over = rms > radius
        scale = radius / rms.clamp(min=radius)  # 1 inside the ball (where q is kept as it is anyway)
        for name, p in self.params.items():
            idx = slots.to(p.device)
            q, q0 = p.data[idx], self.initial[name][idx]
            shape = (-1,) + (1,) * (p.dim() - 1)
            pulled = q0 + (q - q0) * scale.to(p.dtype).reshape(shape)
            p.data[idx] = torch.where(over.reshape(shape), pulled, q)
        return over

    @torch.no_grad()
    def snapshot(self, slots: torch.Tensor | None = None) -> dict:
        """Copies of the rows of ``slots`` (all when ``None``): parameters, moments and step counts.

        :meth:`restore` puts them back, making a multi-step update all-or-nothing.

        Examples:
            >>> q = nn.Parameter(torch.zeros(2, 1))
            >>> opt = SlotQueryOptimizer({"q": q}, lr=0.5)
            >>> snap = opt.snapshot(torch.tensor([0, 1]))
            >>> q.grad = torch.ones(2, 1); opt.step()
            >>> opt.restore(snap, torch.tensor([1]))
            >>> q.data.reshape(-1).tolist(), opt.steps.tolist()
            ([-0.5, 0.0], [1, 0])
        """
        slots = self._slots(slots)
        rows = {k: slots.to(p.device) for k, p in self.params.items()}
        return {
            "slots": slots.clone(),
            "params": {k: p.data[rows[k]].clone() for k, p in self.params.items()},
            "exp_avg": {k: v[rows[k]].clone() for k, v in self.exp_avg.items()},
            "exp_avg_sq": {k: v[rows[k]].clone() for k, v in self.exp_avg_sq.items()},
            "steps": self.steps[slots].clone(),
        }

    @torch.no_grad()
    def restore(self, snapshot: dict, slots: torch.Tensor | None = None) -> None:
        """Put back the :meth:`snapshot` rows of ``slots`` (a subset of the snapshot's; all when ``None``)."""
        taken = snapshot["slots"]
        keep = torch.ones_like(taken, dtype=torch.bool) if slots is None else torch.isin(taken, self._slots(slots))
        if not keep.any():
            return
        which = taken[keep]
        for name, p in self.params.items():
            idx, sel = which.to(p.device), keep.to(p.device)
            p.data[idx] = snapshot["params"][name][sel]
            self.exp_avg[name][idx] = snapshot["exp_avg"][name][sel]
            if name in self.exp_avg_sq:
                self.exp_avg_sq[name][idx] = snapshot["exp_avg_sq"][name][sel]
        self.steps[which] = snapshot["steps"][keep]

    def state_dict(self) -> dict:
        return {
            "steps": self.steps.clone(),
            "exp_avg": {k: v.clone() for k, v in self.exp_avg.items()},
            "exp_avg_sq": {k: v.clone() for k, v in self.exp_avg_sq.items()},
        }

    def load_state_dict(self, state: dict) -> None:
        self.steps.copy_(state["steps"])
        for k, v in state["exp_avg"].items():
            self.exp_avg[k].copy_(v)
        for k, v in state["exp_avg_sq"].items():
            self.exp_avg_sq[k].copy_(v)
