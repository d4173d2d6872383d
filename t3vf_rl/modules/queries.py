"""Learnable query tokens with one copy per adaptation slot.

The paper adapts only q (Sec. 3.2). To adapt S episodes at once (one per env
of a batched env), q carries a leading slot dimension ``[S, Q, D]``; sample i
reads slot ``slot[i]``. Slots never mix in the forward, so one batched update
of S slots is the same computation as S single-env updates.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["SlotQueries", "EmbeddingRowQueries", "replicate_first_slot", "check_slot_range"]


def check_slot_range(slot: torch.Tensor, num_slots: int, who: str = "") -> None:
    """Refuse slot values outside ``[0, num_slots)``, without a host sync on CUDA.

    On the CPU the values are read and an out-of-range one raises
    ``IndexError`` naming the values and the range. On CUDA, reading them would
    stall the per-step path on a device-to-host copy (every forward of the TTT
    loop), so the check is queued on the device instead
    (``torch._assert_async``): a bad slot then fails the next synchronizing
    call with a device-side assert (the indexing that follows would fail there
    anyway, with a less clear message). Other devices read the values as on the CPU.

    Args:
        slot: integer slot indices (any shape).
        num_slots: S, the number of allocated slots.
        who: prefix of the error message (the module that checks).

    Examples:
        >>> check_slot_range(torch.tensor([0, 2]), 3)
        >>> check_slot_range(torch.tensor([0, 3]), 3)
        Traceback (most recent call last):
        ...
        IndexError: slot index out of range: got values in [0, 3], expected [0, 2] (call set_num_slots first)
    """
    if slot.numel() == 0:
        return
    if slot.device.type == "cuda":
        torch._assert_async(((slot >= 0) & (slot < num_slots)).all())
        return
    low, high = int(slot.min()), int(slot.max())
    if low < 0 or high >= num_slots:
        raise IndexError(
            f"{who}slot index out of range: got values in [{low}, {high}], "
            f"expected [0, {num_slots - 1}] (call set_num_slots first)"
        )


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
        check_slot_range(slot, self.num_slots)
        return self.weight[slot]


class EmbeddingRowQueries(nn.Module):
    """Queries that live as rows of a token-embedding table (Mantis' meta queries), one copy per slot.

    Mantis appends its meta queries to the vocabulary: the prompt carries their
    token ids and the model looks them up in the (shared) embedding table. Here
    the selected rows are copied into a ``[S, Q, D]`` parameter; :meth:`forward`
    embeds ``input_ids`` with the table and replaces every query token by its
    slot's copy, so only those copies are adapted — per slot, the table frozen
    and shared. (The official code instead puts the whole table in AdamW with
    the other rows' gradients zeroed: weight decay still moves every row, the
    episode reset restores only the query rows, and the optimizer state of the
    full table costs GBs.) Feed the result to the model as ``inputs_embeds``.

    Args:
        embedding: the model's token-embedding table (not modified; its rows are copied).
        row_ids: token ids of the Q query rows, in order.
        num_slots: number of adaptation slots S.

    Examples:
        >>> table = nn.Embedding(10, 4)
        >>> q = EmbeddingRowQueries(table, [8, 9], num_slots=2)
        >>> ids = torch.tensor([[1, 8, 9], [2, 8, 9]])
        >>> torch.equal(q(ids, torch.tensor([0, 1])), table(ids))  # untouched copies: the table's own rows
        True
        >>> with torch.no_grad():
        ...     q.weight[1] += 1.0  # adapt slot 1 only
        >>> out = q(ids, torch.tensor([0, 1]))
        >>> torch.equal(out[0], table(ids[0])), torch.equal(out[1, 1:], table(ids[1, 1:]) + 1)
        (True, True)
    """

    def __init__(self, embedding: nn.Embedding, row_ids: Sequence[int] | torch.Tensor, num_slots: int = 1):
        super().__init__()
        rows = torch.as_tensor(row_ids, dtype=torch.long).reshape(-1)
        vocab = embedding.num_embeddings
        if rows.numel() < 1:
            raise ValueError("row_ids must name at least one query row")
        if int(rows.min()) < 0 or int(rows.max()) >= vocab:
            raise ValueError(f"row_ids must lie in [0, {vocab - 1}] (the table's rows), got {rows.tolist()}")
        if rows.unique().numel() != rows.numel():
            raise ValueError(f"row_ids must be distinct, got {rows.tolist()}")
        if num_slots < 1:
            raise ValueError(f"num_slots={num_slots} must be >= 1")
        self.embedding = embedding
        self.register_buffer("row_ids", rows, persistent=False)
        position = torch.full((vocab,), -1, dtype=torch.long)
        position[rows] = torch.arange(rows.numel())
        self.register_buffer("_position", position, persistent=False)  # token id -> query index (or -1)
        base = embedding.weight.detach()[rows].clone()[None]
        self.weight = nn.Parameter(base.expand(num_slots, *base.shape[1:]).clone())

    @property
    def num_slots(self) -> int:
        return self.weight.shape[0]

    def set_num_slots(self, num_slots: int) -> None:
        """Re-allocate ``num_slots`` slots, each a copy of slot 0."""
        self.weight = replicate_first_slot(self.weight, num_slots)

    def forward(self, input_ids: torch.Tensor, slot: torch.Tensor) -> torch.Tensor:
        """Embeddings ``[B, L, D]`` of ``input_ids [B, L]``, query tokens taken from slot ``slot[b]``."""
        slot = slot.reshape(-1).long()
        if slot.numel() != input_ids.shape[0]:
            raise ValueError(f"slot has {slot.numel()} entries for a batch of {input_ids.shape[0]} prompts")
        check_slot_range(slot, self.num_slots)
        with torch.no_grad():
            base = self.embedding(input_ids)  # the frozen table: no gradient, no optimizer state
        index = self._position[input_ids]  # [B, L]
        q = self.weight[slot]  # [B, Q, D]
        picked = q.gather(1, index.clamp(min=0).unsqueeze(-1).expand(-1, -1, q.shape[-1]))
        return torch.where((index >= 0).unsqueeze(-1), picked.to(base.dtype), base)
