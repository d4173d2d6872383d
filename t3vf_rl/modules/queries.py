"""Learnable query tokens with one copy per adaptation slot.

The paper adapts only q (Sec. 3.2). To adapt S episodes at once (one per env
of a batched env), q carries a leading slot dimension ``[S, Q, D]``; sample i
reads slot ``slot[i]``. Slots never mix in the forward, so one batched update
of S slots is the same computation as S single-env updates.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["SlotQueries", "replicate_first_slot"]


def replicate_first_slot(param: torch.Tensor, num_slots: int) -> nn.Parameter:
    """A new ``[num_slots, ...]`` parameter, every slot a copy of slot 0 (the checkpoint's values)."""
    if num_slots < 1:
        raise ValueError(f"num_slots={num_slots} must be >= 1")
    base = param[:1].detach().clone()
    return nn.Parameter(base.expand(num_slots, *base.shape[1:]).clone())


class SlotQueries(nn.Module):
    """``num_queries`` learnable tokens of width ``dim``, replicated over slots.

    Args:
        num_queries: number of query tokens Q.
        dim: token width D.
        num_slots: number of adaptation slots S (1 for training).
        init_std: standard deviation of the initial values.

    Examples:
        >>> q = SlotQueries(4, 8, num_slots=1)
        >>> q.set_num_slots(3)
        >>> q(torch.tensor([0, 2])).shape
        torch.Size([2, 4, 8])
    """

    def __init__(self, num_queries: int, dim: int, num_slots: int = 1, init_std: float = 0.02):
        super().__init__()
        if num_queries < 1:
            raise ValueError(f"num_queries={num_queries} must be >= 1")
        if num_slots < 1:
            raise ValueError(f"num_slots={num_slots} must be >= 1")
        # every slot starts from the same values (the checkpoint's q)
        base = torch.randn(1, num_queries, dim) * init_std
        self.weight = nn.Parameter(base.expand(num_slots, num_queries, dim).clone())

    @property
    def num_slots(self) -> int:
        return self.weight.shape[0]

    def set_num_slots(self, num_slots: int) -> None:
        """Re-allocate ``num_slots`` slots, each a copy of slot 0 (the checkpoint's q)."""
        self.weight = replicate_first_slot(self.weight, num_slots)

    def forward(self, slot: torch.Tensor) -> torch.Tensor:
        slot = slot.reshape(-1).long()
        if slot.numel() and (int(slot.min()) < 0 or int(slot.max()) >= self.num_slots):
            raise IndexError(
                f"slot index out of range: got values in [{int(slot.min())}, {int(slot.max())}], "
                f"expected [0, {self.num_slots - 1}] (call set_num_slots first)"
            )
        return self.weight[slot]
