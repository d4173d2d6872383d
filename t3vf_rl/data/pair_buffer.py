"""The predicted-attained pair set B of Eq. 4, per adaptation slot, on a TorchRL replay buffer."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from t3vf_rl import keys as K
from t3vf_rl.data._index import RowStore
from t3vf_rl.transforms._utils import check_positive_int

__all__ = ["PairBuffer"]


class PairBuffer:
    """Valid pairs grouped by adaptation slot; a slot holding B pairs releases exactly those B.

    Algorithm 1 accumulates accepted pairs into B and updates once ``|B| = B``,
    then empties B. With S slots (one per env), each slot is its own B. Pairs
    live in a :class:`~torchrl.data.TensorDictReplayBuffer` over a
    :class:`~torchrl.data.LazyTensorStorage` of ``num_slots * capacity`` rows;
    slot s owns rows ``[s * capacity, (s + 1) * capacity)`` used as a FIFO ring,
    written and read by index with the storage API (no random sampling: the
    default sampler draws with replacement and would repeat pairs).

    Guarantees: :meth:`pop_ready` returns, for every slot holding >= B pairs,
    its B *oldest* pairs, each exactly once; leftovers stay for the next
    update; extending past a slot's capacity raises instead of overwriting;
    extending with zero pairs is a no-op. Bookkeeping is vectorised over slots.

    Args:
        num_slots: S, the number of adaptation slots.
        batch_size: B, pairs per update. Defaults to 4.
        capacity: pairs a slot may hold before it must be popped. Defaults to 16.
        slot_key: the slot of a pair (inside the pair's inputs).
        device: storage device.

    Examples:
        >>> from tensordict import TensorDict
        >>> buf = PairBuffer(num_slots=2, batch_size=2)
        >>> pairs = TensorDict({"x": torch.arange(3.0), ("inputs", "t3vf", "slot"): torch.tensor([1, 1, 0])}, [3])
        >>> buf.extend(pairs)
        >>> slots, batch = buf.pop_ready()
        >>> slots.tolist(), batch["x"].tolist(), buf.counts.tolist()
        ([1], [[0.0, 1.0]], [1, 0])
    """

    def __init__(
        self,
        num_slots: int,
        *,
        batch_size: int = 4,
        capacity: int = 16,
        slot_key: NestedKey = ("inputs",) + tuple(K.SLOT_KEY),
        device: torch.device | str = "cpu",
    ):
        check_positive_int("num_slots", num_slots)
        check_positive_int("batch_size", batch_size)
        check_positive_int("capacity", capacity)
        if capacity < batch_size:
            raise ValueError(f"capacity={capacity} must be >= batch_size={batch_size}")
        self.num_slots = num_slots
        self.batch_size = batch_size
        self.capacity = capacity
        self.slot_key = slot_key
        self.device = torch.device(device)
        self.rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(num_slots * capacity, device=self.device), batch_size=batch_size
        )
        self.head = torch.zeros(num_slots, dtype=torch.long)  # oldest row of each slot's ring
        self.counts = torch.zeros(num_slots, dtype=torch.long)  # pairs held per slot
        self._offsets = torch.arange(batch_size)

    def __len__(self) -> int:
        return int(self.counts.sum())

    @property
    def storage(self) -> LazyTensorStorage:
        return self.rb.storage

    def extend(self, pairs: TensorDictBase, valid: torch.Tensor | None = None) -> None:
        """Add pairs ``[P]``, routed by their slot; only those flagged in ``valid`` (``bool [P]``) if given.

        Keys of ``pairs`` that the storage does not hold (e.g. ``valid``) are ignored
        once the storage exists; the first call defines the stored keys.
        """
        if pairs.batch_dims != 1:
            pairs = pairs.reshape(-1)
        select = None if valid is None else valid.reshape(-1).nonzero().squeeze(-1)
        num = pairs.shape[0] if select is None else select.numel()
        if num == 0:
            return  # an uninitialised LazyTensorStorage raises on empty writes
        slots = pairs.get(self.slot_key, None)
        if slots is None:
            raise KeyError(f"PairBuffer.extend: pairs have no slot key {self.slot_key!r}")
        slots = slots.reshape(-1).long().cpu()
        if select is not None:
            slots = slots.index_select(0, select.cpu())
        if slots.numel() and int(slots.min()) < 0:
            raise ValueError(f"PairBuffer.extend: negative slot values {slots[slots < 0].tolist()}")
        added = torch.bincount(slots, minlength=self.num_slots)
        if added.numel() > self.num_slots:  # a slot index >= num_slots
            raise ValueError(
                f"PairBuffer.extend: slot values up to {added.numel() - 1} outside "
                f"[0, {self.num_slots - 1}] (num_slots={self.num_slots})"
            )
        over = self.counts + added > self.capacity
        if over.any():
            s = int(over.nonzero()[0])
            raise RuntimeError(
                f"PairBuffer: slot {s} would hold {int(self.counts[s] + added[s])} pairs > "
                f"capacity={self.capacity}; pop_ready() more often or raise capacity (nothing was written)"
            )
        if int(added.max()) <= 1:
            rank = torch.zeros_like(slots)  # the common case: at most one new pair per slot
        else:
            # Rank of each pair among the new pairs of its slot, keeping arrival order (stable sort).
            order = torch.sort(slots, stable=True).indices
            sorted_slots = slots[order]
            first = torch.searchsorted(sorted_slots, sorted_slots, right=False)
            rank = torch.empty_like(slots)
            rank[order] = torch.arange(num) - first
        rows = slots * self.capacity + (self.head[slots] + self.counts[slots] + rank) % self.capacity
        if pairs.device is not None and pairs.device != self.device:
            pairs = pairs.to(self.device)  # a device-less tensordict is written leaf by leaf as is
        if not self.storage.initialized:
            # Materialise all rows once (the lazy storage counts written rows as its length),
            # then keep a view of them to write and read rows with the fast kernels.
            total = self.num_slots * self.capacity
            first = pairs[:1] if select is None else pairs[select[:1]]
            self.storage.set(torch.arange(total, device=self.device), first.expand(total).clone())
            self._rows = RowStore(self.storage.get(slice(None)))
        self._rows.put_(rows.to(self.device), pairs, select)
        self.counts += added

    def ready_slots(self) -> torch.Tensor:
        """Slots holding at least B pairs."""
        return (self.counts >= self.batch_size).nonzero().squeeze(-1)

    def pop_ready(self) -> tuple[torch.Tensor, TensorDictBase | None]:
        """Remove and return the B oldest pairs of every ready slot: ``(slots [R], pairs [R, B])``."""
        slots = self.ready_slots()
        if slots.numel() == 0:
            return slots, None
        head = self.head[slots]
        rows = slots.unsqueeze(1) * self.capacity + (head.unsqueeze(1) + self._offsets) % self.capacity
        batch = self._rows.take(rows)
        self.head[slots] = (head + self.batch_size) % self.capacity
        self.counts[slots] -= self.batch_size
        return slots, batch

    def clear(self, slots: torch.Tensor | None = None) -> None:
        """Drop the pairs of ``slots`` (all when ``None``), e.g. when their episode ended."""
        if slots is None:
            self.counts.zero_()
            self.head.zero_()
            return
        slots = torch.as_tensor(slots, dtype=torch.long).reshape(-1)
        self.counts[slots] = 0
        self.head[slots] = 0

    def state_dict(self) -> dict:
        return {"head": self.head.clone(), "counts": self.counts.clone(), "rb": self.rb.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.head.copy_(state["head"])
        self.counts.copy_(state["counts"])
        self.rb.load_state_dict(state["rb"])
        if self.storage.initialized:
            self._rows = RowStore(self.storage.get(slice(None)))
