"""The slot-range check of the query modules: exact on the CPU, no host sync on CUDA."""

import pytest
import torch
from torch import nn

from t3vf_rl.modules.queries import EmbeddingRowQueries, SlotQueries, check_slot_range


@pytest.mark.parametrize("bad", [[0, 3], [-1, 1]])
def test_out_of_range_slots_raise_on_cpu(bad):
    q = SlotQueries(2, 4, num_slots=3)
    with pytest.raises(IndexError, match=rf"got values in \[{min(bad)}, {max(bad)}\], expected \[0, 2\]"):
        q(torch.tensor(bad))
    rows = EmbeddingRowQueries(nn.Embedding(10, 4), [8, 9], num_slots=3)
    with pytest.raises(IndexError, match="slot index out of range"):
        rows(torch.tensor([[1, 8, 9], [2, 8, 9]]), torch.tensor(bad))


def test_in_range_and_empty_slots_pass():
    check_slot_range(torch.tensor([0, 1, 2]), 3)
    check_slot_range(torch.zeros(0, dtype=torch.long), 1)
    with pytest.raises(IndexError, match="^M: slot index"):
        check_slot_range(torch.tensor([5]), 3, who="M: ")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_no_host_sync_on_cuda():
    q = SlotQueries(2, 4, num_slots=3).cuda()
    slot = torch.tensor([0, 2], device="cuda")
    torch.cuda.set_sync_debug_mode("error")
    try:
        out = q(slot)  # raises if the check reads the values back
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert out.shape == (2, 2, 4)
