"""SlotQueryOptimizer: each slot behaves as torch.optim on its own tensor; others stay bit-identical."""

import pytest
import torch
from torch import nn

from t3vf_rl.ttt import SlotQueryOptimizer

CASES = [
    ("adam", dict(), lambda p: torch.optim.Adam([p], lr=0.1)),
    ("adam", dict(weight_decay=0.1), lambda p: torch.optim.Adam([p], lr=0.1, weight_decay=0.1)),
    ("adamw", dict(weight_decay=0.1), lambda p: torch.optim.AdamW([p], lr=0.1, weight_decay=0.1)),
    ("adamw", dict(), lambda p: torch.optim.AdamW([p], lr=0.1, weight_decay=0.0)),
    ("sgd", dict(momentum=0.9), lambda p: torch.optim.SGD([p], lr=0.1, momentum=0.9)),
    ("sgd", dict(), lambda p: torch.optim.SGD([p], lr=0.1)),
]


@pytest.mark.parametrize("kind, kwargs, make_ref", CASES)
def test_matches_torch_optim_per_slot(kind, kwargs, make_ref):
    torch.manual_seed(0)
    init = torch.randn(3, 4, 2)
    q = nn.Parameter(init.clone())
    opt = SlotQueryOptimizer({"q": q}, optimizer=kind, lr=0.1, **kwargs)
    refs = [nn.Parameter(init[s].clone()) for s in range(3)]
    ref_opts = [make_ref(p) for p in refs]
    schedule = [[0, 1, 2], [1], [0, 2], [1], [1, 2]]  # staggered: per-slot step counts differ
    for slots in schedule:
        grads = torch.randn(3, 4, 2)
        q.grad = grads.clone()
        before = q.detach().clone()
        opt.step(torch.tensor(slots))
        for s in range(3):
            if s in slots:
                refs[s].grad = grads[s].clone()
                ref_opts[s].step()
                torch.testing.assert_close(q.data[s], refs[s].data, atol=1e-6, rtol=0)
            else:
                assert torch.equal(q.data[s], before[s])  # untouched slots are bit-identical
    assert opt.steps.tolist() == [2, 4, 3]


def test_reset_restores_exactly_and_clears_state():
    q = nn.Parameter(torch.randn(2, 3))
    init = q.detach().clone()
    opt = SlotQueryOptimizer({"q": q}, lr=0.5)
    for _ in range(3):
        q.grad = torch.randn(2, 3)
        opt.step()
    opt.reset(torch.tensor([True, False]))
    assert torch.equal(q.data[0], init[0]) and not torch.equal(q.data[1], init[1])
    assert opt.steps.tolist() == [0, 3] and (opt.exp_avg["q"][0] == 0).all()
    # after a reset the slot's next step equals a fresh optimizer's first step
    fresh_q = nn.Parameter(init.clone())
    fresh = SlotQueryOptimizer({"q": fresh_q}, lr=0.5)
    g = torch.randn(2, 3)
    q.grad, fresh_q.grad = g.clone(), g.clone()
    opt.step(torch.tensor([0]))
    fresh.step(torch.tensor([0]))
    assert torch.equal(q.data[0], fresh_q.data[0])


@pytest.mark.parametrize(
    "kwargs, match",
    [(dict(optimizer="rmsprop"), "optimizer='rmsprop'"), (dict(lr=0.0), "lr=0.0"),
     (dict(weight_decay=-1.0), "weight_decay=-1.0"), (dict(betas=(1.0, 0.9)), "betas")],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SlotQueryOptimizer({"q": nn.Parameter(torch.zeros(2, 2))}, **kwargs)


def test_bad_slots_and_empty():
    with pytest.raises(ValueError, match="params is empty"):
        SlotQueryOptimizer({})
    opt = SlotQueryOptimizer({"q": nn.Parameter(torch.zeros(2, 2))})
    with pytest.raises(IndexError, match="outside"):
        opt.step(torch.tensor([2]))
    with pytest.raises(ValueError, match="duplicates"):
        opt.step(torch.tensor([1, 1]))


def test_nsgd_moves_each_slot_by_lr_per_coordinate_along_the_gradient():
    q = torch.nn.Parameter(torch.zeros(3, 4))
    b = torch.nn.Parameter(torch.zeros(3, 2))
    opt = SlotQueryOptimizer({"q": q, "b": b}, optimizer="nsgd", lr=0.1)
    q.grad = torch.arange(12.0).reshape(3, 4)
    b.grad = torch.ones(3, 2) * 5
    opt.step(torch.tensor([0, 2]))
    for s in (0, 2):
        g = torch.cat([q.grad[s], b.grad[s]])
        step = -torch.cat([q.data[s], b.data[s]])
        # one RMS over the slot's whole group: the step's RMS is lr, its direction the gradient's
        torch.testing.assert_close(step.pow(2).mean().sqrt(), torch.tensor(0.1))
        torch.testing.assert_close(step / step.norm(), g / g.norm())
    assert q.data[1].abs().sum() == 0 and b.data[1].abs().sum() == 0
    opt.reset()
    assert q.data.abs().sum() == 0
