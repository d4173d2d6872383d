"""TTTTrainer: batched == sequential, only q moves, reset and NaN safety."""

import copy

import pytest
import torch
from mocks import TinyBackbone

from t3vf_rl import keys as K
from t3vf_rl.ttt import TTTConfig, TTTTrainer


def q_of(backbone):
    return backbone.image_queries.weight.detach().clone()


@pytest.mark.parametrize("optimizer", ["adam", "sgd"])
def test_batched_equals_sequential(optimizer):
    n, rounds = 3, 4
    cfg = TTTConfig(batch_size=2, lr=0.05, optimizer=optimizer, grad_steps=2)
    batched = TinyBackbone(num_slots=n)
    trainer = TTTTrainer(batched, cfg)
    singles = [TinyBackbone(num_slots=1) for _ in range(n)]
    single_trainers = [TTTTrainer(b, cfg) for b in singles]
    traj_b, traj_s = [], [[] for _ in range(n)]
    for r in range(rounds):
        slots = [0, 1, 2, 2, 1, 0] if r % 2 == 0 else [2, 1, 0, 1, 2, 0]
        pairs = TinyBackbone.random_pairs(6, slots=slots, seed=r)
        trainer.observe(pairs)
        assert trainer.update().slots.tolist() == [0, 1, 2]
        traj_b.append(q_of(batched))
        for s in range(n):
            mine = pairs[pairs["inputs", "t3vf", "slot"] == s].clone()
            mine["inputs", "t3vf", "slot"].zero_()
            single_trainers[s].observe(mine)
            single_trainers[s].update()
            traj_s[s].append(q_of(singles[s])[0])
    for r in range(rounds):
        for s in range(n):
            torch.testing.assert_close(traj_b[r][s], traj_s[s][r], atol=1e-6, rtol=0)
    assert not torch.equal(traj_b[-1], traj_b[0])


def test_only_q_changes_and_reset_restores():
    backbone = TinyBackbone(num_slots=2)
    frozen = {k: v.clone() for k, v in backbone.state_dict().items() if "image_queries" not in k}
    q0 = q_of(backbone)
    trainer = TTTTrainer(backbone, TTTConfig(batch_size=2, lr=0.1))
    for seed in range(3):
        trainer.observe(TinyBackbone.random_pairs(4, slots=[0, 1, 0, 1], seed=seed))
        trainer.update()
    for k, v in backbone.state_dict().items():
        if k in frozen:
            assert torch.equal(v, frozen[k]), k
    assert not torch.equal(q_of(backbone), q0)
    assert all(p.grad is None for p in backbone.parameters())
    trainer.end_episodes(torch.tensor([1]))
    assert torch.equal(q_of(backbone)[1], q0[1]) and not torch.equal(q_of(backbone)[0], q0[0])
    assert trainer.buffer.counts[1] == 0


def test_never_reset_policy_keeps_q():
    backbone = TinyBackbone(num_slots=1)
    trainer = TTTTrainer(backbone, TTTConfig(batch_size=2, reset_policy="never"))
    trainer.observe(TinyBackbone.random_pairs(2, slots=[0, 0]))
    trainer.update()
    q = q_of(backbone)
    trainer.end_episodes(torch.tensor([0]))
    assert torch.equal(q_of(backbone), q)


def test_anchor_reset_policy_carries_a_bounded_fraction_of_the_drift():
    backbone = TinyBackbone(num_slots=2)
    q0 = q_of(backbone)
    trainer = TTTTrainer(backbone, TTTConfig(batch_size=2, lr=0.1, reset_policy="anchor", anchor_carry=0.25))
    trainer.observe(TinyBackbone.random_pairs(4, slots=[0, 0, 1, 1]))
    trainer.update()
    q = q_of(backbone)
    assert not torch.equal(q[0], q0[0])
    trainer.end_episodes(torch.tensor([0]))
    after = q_of(backbone)
    torch.testing.assert_close(after[0], q0[0] + 0.25 * (q[0] - q0[0]))  # a quarter of the offset is carried
    assert torch.equal(after[1], q[1])  # the other slot's episode goes on
    assert trainer.optimizer.steps[0] == 0 and trainer.buffer.counts[0] == 0
    # the carried offset is bounded however many episodes pass: sum_k carry^k d <= max|d| / (1 - carry)
    drifts = []
    for seed in range(12):
        before = q_of(backbone)[0]
        trainer.observe(TinyBackbone.random_pairs(2, slots=[0, 0], seed=seed))
        trainer.update()
        drifts.append(float((q_of(backbone)[0] - before).norm()))
        trainer.end_episodes(torch.tensor([0]))
    assert float((q_of(backbone)[0] - q0[0]).norm()) <= max(drifts) / (1 - 0.25) + 1e-6


def test_deferred_reset_policy_starts_at_q0_and_adds_the_offset_at_the_first_update():
    """``deferred``: anchor's carried offset, held back until the next episode's first update."""
    cfg = dict(batch_size=2, lr=0.1, anchor_carry=0.25)
    backbone, twin = TinyBackbone(num_slots=2), TinyBackbone(num_slots=2)
    twin.load_state_dict(backbone.state_dict())
    q0 = q_of(backbone)
    trainer = TTTTrainer(backbone, TTTConfig(reset_policy="deferred", **cfg))
    anchor = TTTTrainer(twin, TTTConfig(reset_policy="anchor", **cfg))
    for t in (trainer, anchor):
        t.observe(TinyBackbone.random_pairs(4, slots=[0, 0, 1, 1]))
        t.update()
    q = q_of(backbone)
    trainer.end_episodes(torch.tensor([0]))
    anchor.end_episodes(torch.tensor([0]))
    after = q_of(backbone)
    assert torch.equal(after[0], q0[0])  # the next episode starts exactly where the paper's reset would
    assert torch.equal(after[1], q[1])  # the other slot's episode goes on
    assert trainer.optimizer.steps[0] == 0 and trainer.buffer.counts[0] == 0
    trainer.end_episodes(torch.tensor([0]))  # an episode without an update: the held offset shrinks again
    anchor.end_episodes(torch.tensor([0]))
    assert torch.equal(q_of(backbone)[0], q0[0]) and trainer._holding[0]
    # the first update of an episode: the held offset joins q first, so q moves exactly as anchor's does
    for t in (trainer, anchor):
        t.observe(TinyBackbone.random_pairs(2, slots=[0, 0], seed=3))
        t.update()
    torch.testing.assert_close(q_of(backbone)[0], q_of(twin)[0])
    assert not trainer._holding[0] and all(not h[0].any() for h in trainer._held.values())
    trainer.reset()
    assert torch.equal(q_of(backbone), q0) and not trainer._holding.any()


@pytest.mark.parametrize("carry", [1.0, -0.1, float("nan")])
def test_anchor_carry_is_a_fraction(carry):
    with pytest.raises(ValueError, match="--anchor-carry: got"):  # a ConfigError, still a ValueError
        TTTConfig(reset_policy="anchor", anchor_carry=carry)


def test_nan_loss_leaves_q_untouched(monkeypatch):
    backbone = TinyBackbone(num_slots=2)
    trainer = TTTTrainer(backbone, TTTConfig(batch_size=2, lr=0.1))
    q0 = q_of(backbone)
    original = backbone.image_loss

    def poisoned(inputs, target, group=None):
        loss = original(inputs, target, group)
        return loss + torch.where(inputs.get(K.SLOT_KEY) == 1, float("nan"), 0.0)

    monkeypatch.setattr(backbone, "image_loss", poisoned)
    trainer.observe(TinyBackbone.random_pairs(4, slots=[0, 1, 0, 1]))
    result = trainer.update()
    assert result.slots.tolist() == [0] and result.skipped.tolist() == [1]
    assert torch.equal(q_of(backbone)[1], q0[1]) and not torch.equal(q_of(backbone)[0], q0[0])
    assert trainer.num_skipped == 1 and trainer.optimizer.steps.tolist() == [1, 0]


def test_errors():
    with pytest.raises(ValueError, match="--batch-size: got 0; expected an integer >= 1"):
        TTTConfig(batch_size=0)
    with pytest.raises(ValueError, match="--reset-policy: invalid value 'sometimes'"):
        TTTConfig(reset_policy="sometimes")
    with pytest.raises(ValueError, match="group='norm'"):
        TTTTrainer(TinyBackbone(), TTTConfig(group="norm"))
    trainer = TTTTrainer(copy.deepcopy(TinyBackbone()), TTTConfig(batch_size=1))
    bad = TinyBackbone.random_pairs(1, slots=[0]).exclude(("inputs", "observation", "state"))
    trainer.observe(bad)
    with pytest.raises(KeyError, match="state"):
        trainer.update()


def test_trainer_adapts_the_configured_group_of_the_reference_model():
    from t3vf_rl.modules import ReferenceVF, ReferenceVFConfig

    torch.manual_seed(0)
    model = ReferenceVF(ReferenceVFConfig.tiny())
    model.set_num_slots(2)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    trainer = TTTTrainer(model, TTTConfig(batch_size=2, lr=0.1, group="query_norm"))
    size = model.config.image_size
    from tensordict import TensorDict

    inputs = TensorDict(
        {
            K.IMAGE_KEY: torch.randint(0, 256, (4, 3, size, size), dtype=torch.uint8),
            K.STATE_KEY: torch.rand(4, 4),
            K.INSTRUCTION_TOKENS_KEY: torch.randint(2, 100, (4, model.config.max_instruction_length)),
            K.SLOT_KEY: torch.tensor([0, 0, 1, 1]),
        },
        [4],
    )
    model.eval()
    inputs = model(inputs.clone()).select(*model.pair_input_keys)
    pairs = TensorDict({"inputs": inputs, "target_image": torch.randint(0, 256, (4, 3, size, size), dtype=torch.uint8),
                        "valid": torch.ones(4, dtype=torch.bool)}, [4])
    trainer.observe(pairs)
    assert trainer.update().slots.tolist() == [0, 1]
    changed = {k for k, v in model.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith("query_norm.") for k in changed), changed


def test_stale_parameters_are_an_error():
    backbone = TinyBackbone(num_slots=1)
    trainer = TTTTrainer(backbone, TTTConfig(batch_size=1))
    backbone.set_num_slots(2)  # new Parameters: the trainer's optimizer would update orphans
    trainer.observe(TinyBackbone.random_pairs(1, slots=[0]))
    with pytest.raises(RuntimeError, match="set_num_slots"):
        trainer.update()


def test_max_drift_keeps_every_slot_within_the_ball_and_moves_only_the_slots_beyond_it():
    """``max_drift``: after any number of updates q stays within RMS ``r`` of q0; unbounded it leaves the ball."""
    radius, lr = 0.1, 0.05
    bounded, free = TinyBackbone(num_slots=2), TinyBackbone(num_slots=2)
    q0 = q_of(bounded)
    tb = TTTTrainer(bounded, TTTConfig(batch_size=2, lr=lr, optimizer="nsgd", max_drift=radius))
    tf = TTTTrainer(free, TTTConfig(batch_size=2, lr=lr, optimizer="nsgd"))
    for r in range(6):  # 6 nsgd steps of lr per coordinate each: the free slot ends well beyond 2 * lr
        pairs = TinyBackbone.random_pairs(4, slots=[0, 0, 1, 1], seed=r)
        tb.observe(pairs.clone()), tf.observe(pairs.clone())
        tb.update(), tf.update()
        drift = tb.optimizer.drift()
        assert (drift <= radius * (1 + 1e-5)).all(), drift
        if r == 0:  # one step of lr (< radius) is inside the ball: both trainers agree exactly
            torch.testing.assert_close(q_of(bounded), q_of(free), atol=0, rtol=0)
    assert (tf.optimizer.drift() > radius).all()
    # the bounded q is the free direction's projection only in the first step; later it is its own path,
    # but it points from q0 along where it was pushed (not shrunk to q0)
    assert (tb.optimizer.drift() > 0.9 * radius).all()
    tb.end_episodes(torch.tensor([0, 1]))
    torch.testing.assert_close(q_of(bounded), q0, atol=0, rtol=0)


def test_max_drift_is_checked():
    with pytest.raises(ValueError, match="--max-drift"):
        TTTConfig(max_drift=0.0)


def test_max_updates_caps_each_episode_and_the_count_restarts_with_the_next_episode():
    backbone = TinyBackbone(num_slots=2)
    trainer = TTTTrainer(backbone, TTTConfig(batch_size=2, lr=0.05, max_updates=2))
    done = []
    for r in range(4):
        trainer.observe(TinyBackbone.random_pairs(4, slots=[0, 0, 1, 1], seed=r))
        done.append(trainer.update().slots.tolist())
        if r == 2:
            q_capped = q_of(backbone)
    assert done == [[0, 1], [0, 1], [], []]
    torch.testing.assert_close(q_of(backbone), q_capped, atol=0, rtol=0)  # a capped slot's q stays put
    assert trainer.episode_updates.tolist() == [2, 2] and trainer.num_updates.tolist() == [2, 2]
    trainer.end_episodes(torch.tensor([1]))  # slot 1's next episode may update again, slot 0 still capped
    trainer.observe(TinyBackbone.random_pairs(4, slots=[0, 0, 1, 1], seed=9))
    assert trainer.update().slots.tolist() == [1]
    with pytest.raises(ValueError, match="--max-updates"):
        TTTConfig(max_updates=0)


def test_min_loss_drops_the_batches_below_it_and_updates_the_others_as_without_it():
    pairs = TinyBackbone.random_pairs(4, slots=[0, 0, 1, 1], seed=3)
    free = TinyBackbone(num_slots=2)
    tf = TTTTrainer(free, TTTConfig(batch_size=2, lr=0.05))
    tf.observe(pairs.clone())
    losses = tf.update().losses
    assert losses[0] != losses[1]
    cut = float(losses.mean())  # between the two slots' losses
    gated = TinyBackbone(num_slots=2)
    q0 = q_of(gated)
    tg = TTTTrainer(gated, TTTConfig(batch_size=2, lr=0.05, min_loss=cut))
    tg.observe(pairs.clone())
    res = tg.update()
    hi = int(losses.argmax())
    assert res.slots.tolist() == [hi] and tg.num_quiet == 1 and tg.num_updates.tolist()[1 - hi] == 0
    torch.testing.assert_close(q_of(gated)[hi], q_of(free)[hi], atol=1e-6, rtol=0)  # the kept slot: as without
    torch.testing.assert_close(q_of(gated)[1 - hi], q0[1 - hi], atol=0, rtol=0)  # the quiet one never moved
    # the test is made once per episode: the quiet slot's later batches are dropped whatever their loss
    tg.observe(TinyBackbone.random_pairs(4, slots=[0, 0, 1, 1], seed=4))
    assert tg.update().slots.tolist() == [hi] and tg.num_quiet == 1
    tg.end_episodes(torch.tensor([0, 1]))  # a new episode is tested again
    tg.observe(pairs.clone())
    assert tg.update().slots.tolist() == [hi] and tg.num_quiet == 2
    with pytest.raises(ValueError, match="--min-loss"):
        TTTConfig(min_loss=-1.0).validate()
