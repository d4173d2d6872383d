"""Hardening of the TTT update: all-or-nothing per slot, skipped updates counted per episode."""

import torch
from mocks import TinyBackbone

from t3vf_rl import keys as K
from t3vf_rl.ttt import EpisodeTracker, TTTConfig, TTTTrainer


def q_of(backbone):
    return backbone.image_queries.weight.detach().clone()


def _poison_second_call(monkeypatch, backbone, slot=1):
    """L_img of ``slot`` is NaN on the second call (grad step 2), finite on the first."""
    original = backbone.image_loss
    calls = {"n": 0}

    def poisoned(inputs, target, group=None):
        calls["n"] += 1
        loss = original(inputs, target, group)
        if calls["n"] == 2:
            loss = loss + torch.where(inputs.get(K.SLOT_KEY) == slot, float("nan"), 0.0)
        return loss

    monkeypatch.setattr(backbone, "image_loss", poisoned)


def test_non_finite_second_step_restores_q_and_adam_state(monkeypatch):
    backbone = TinyBackbone(num_slots=2)
    trainer = TTTTrainer(backbone, TTTConfig(batch_size=2, lr=0.1, grad_steps=2))
    # one clean update first, so the slot has non-trivial Adam moments to protect
    trainer.observe(TinyBackbone.random_pairs(4, slots=[0, 1, 0, 1], seed=1))
    trainer.update()
    q0 = q_of(backbone)
    state0 = trainer.optimizer.state_dict()
    _poison_second_call(monkeypatch, backbone)
    trainer.observe(TinyBackbone.random_pairs(4, slots=[0, 1, 0, 1], seed=2))
    result = trainer.update()
    assert result.slots.tolist() == [0] and result.skipped.tolist() == [1]
    # the skipped slot: q, both Adam moments and the step count exactly as before the update
    assert torch.equal(q_of(backbone)[1], q0[1])
    state = trainer.optimizer.state_dict()
    assert state["steps"].tolist() == [state0["steps"][0] + 2, state0["steps"][1]]
    for name in ("exp_avg", "exp_avg_sq"):
        for k in state[name]:
            assert torch.equal(state[name][k][1], state0[name][k][1]), (name, k)
            assert not torch.equal(state[name][k][0], state0[name][k][0])
    assert not torch.equal(q_of(backbone)[0], q0[0])  # the healthy slot took both steps


def test_non_finite_result_is_restored():
    backbone = TinyBackbone(num_slots=2)
    # SGD with an absurd step: the loss and gradient are finite, the updated q overflows to inf
    trainer = TTTTrainer(backbone, TTTConfig(batch_size=2, lr=1e38, optimizer="sgd", grad_steps=3))
    q0 = q_of(backbone)
    trainer.observe(TinyBackbone.random_pairs(4, slots=[0, 1, 0, 1], seed=3))
    result = trainer.update()
    assert sorted(result.skipped.tolist()) == [0, 1] and result.slots.numel() == 0
    assert torch.equal(q_of(backbone), q0) and torch.isfinite(q_of(backbone)).all()
    assert trainer.optimizer.steps.tolist() == [0, 0]


def test_skipped_updates_are_counted_per_episode():
    tracker = EpisodeTracker(3)
    env_slots = torch.tensor([0, 1, 2])
    tracker.record_skipped(env_slots, torch.tensor([1]))
    tracker.record_skipped(env_slots, torch.tensor([1, 2]))
    from tensordict import TensorDict

    step = TensorDict({("next", "done"): torch.ones(3, 1, dtype=torch.bool),
                       K.EPISODE_ID_KEY: torch.arange(3).reshape(3, 1)}, [3])
    records = tracker.finish(step, torch.ones(3, dtype=torch.bool))
    assert [r.skipped_updates for r in records] == [0, 2, 1]
    assert "skipped_updates" in records[0].to_dict()
    assert tracker.skipped.tolist() == [0, 0, 0]  # reset for the next episodes
