"""PairBuffer: exactly B distinct oldest pairs per ready slot, leftovers stay, no silent overwrite."""

import pytest
import torch
from tensordict import TensorDict

from t3vf_rl.data import PairBuffer


def pairs(ids, slots):
    return TensorDict({"id": torch.tensor(ids), ("inputs", "t3vf", "slot"): torch.tensor(slots)}, [len(ids)])


def test_pop_exactly_b_oldest_distinct():
    buf = PairBuffer(3, batch_size=2, capacity=4)
    buf.extend(pairs([0, 1, 2, 3, 4], [2, 0, 2, 2, 1]))
    slots, batch = buf.pop_ready()
    assert slots.tolist() == [2] and batch["id"].tolist() == [[0, 2]]
    assert buf.counts.tolist() == [1, 1, 1]
    buf.extend(pairs([5, 6], [0, 2]))
    slots, batch = buf.pop_ready()
    assert slots.tolist() == [0, 2] and batch["id"].tolist() == [[1, 5], [3, 6]]
    assert len(buf) == 1


def test_ring_wraps_without_loss():
    buf = PairBuffer(1, batch_size=3, capacity=4)
    seen = []
    for start in range(0, 30, 2):
        buf.extend(pairs([start, start + 1], [0, 0]))
        _, batch = buf.pop_ready()
        if batch is not None:
            seen += batch["id"].reshape(-1).tolist()
    assert seen == list(range(len(seen))) and len(seen) + len(buf) == 30


def test_overflow_raises_and_writes_nothing():
    buf = PairBuffer(2, batch_size=2, capacity=2)
    buf.extend(pairs([0], [0]))
    with pytest.raises(RuntimeError, match="capacity=2"):
        buf.extend(pairs([1, 2, 3], [0, 0, 1]))
    assert buf.counts.tolist() == [1, 0]


def test_zero_pairs_and_errors():
    buf = PairBuffer(2, batch_size=2)
    buf.extend(pairs([], []))  # before the storage is initialised
    assert len(buf) == 0 and buf.pop_ready()[1] is None
    with pytest.raises(ValueError, match="outside"):
        buf.extend(pairs([1], [5]))
    with pytest.raises(KeyError, match="slot"):
        buf.extend(TensorDict({"id": torch.ones(2)}, [2]))
    with pytest.raises(ValueError, match="batch_size=0"):
        PairBuffer(2, batch_size=0)


def test_clear_and_state_dict():
    buf = PairBuffer(2, batch_size=2)
    buf.extend(pairs([0, 1, 2], [0, 1, 1]))
    buf.clear(torch.tensor([1]))
    assert buf.counts.tolist() == [1, 0]
    other = PairBuffer(2, batch_size=2)
    other.load_state_dict(buf.state_dict())
    other.extend(pairs([3], [0]))
    assert other.pop_ready()[1]["id"].tolist() == [[0, 3]]
