"""A group the loss cannot move is refused when the trainer is built; an update that moves nothing is no update."""

import pytest
import torch
from mocks import CountingVLAEnv, TinyBackbone
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv

from t3vf_rl import keys as K
from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig
from t3vf_rl.modules.tokenizer import ByteTokenizer
from t3vf_rl.ttt import TTTConfig, TTTTrainer, run_ttt
from t3vf_rl.ttt.recipe import GateConfig, make_policy, make_t3vf_env


def reference(**overrides) -> ReferenceVF:
    torch.manual_seed(0)
    model = ReferenceVF(ReferenceVFConfig.tiny(**overrides))
    model.set_num_slots(2)
    return model


def zero_loss(backbone, pairs, group):
    """A loss with an identically zero gradient in q (what L_img is for a group it cannot reach)."""
    return backbone.image_loss(pairs.get("inputs"), pairs.get("target_image"), group) * 0.0


@pytest.mark.parametrize("optimizer", ["adam", "nsgd"])
def test_group_the_image_loss_cannot_move_is_refused_at_build(optimizer):
    with pytest.raises(ValueError, match=r"group='action_queries' cannot be adapted with ReferenceVF.image_loss"):
        TTTTrainer(reference(), TTTConfig(group="action_queries", optimizer=optimizer))
    TTTTrainer(reference(), TTTConfig(group="query_norm", optimizer=optimizer))
    # a custom loss is the caller's business (e.g. the diagnose oracle's action loss): only the name is checked
    TTTTrainer(reference(), TTTConfig(group="action_queries"), loss_fn=zero_loss)


def test_prefix_group_without_prepare_group_is_refused_at_build_not_at_the_first_update():
    # the README's composition, with the pairing built from the backbone's keys before the trainer
    model = reference()
    with pytest.raises(ValueError, match=r"group='encoder_norm' adapts the prefix.*prepare_group"):
        TTTTrainer(model, TTTConfig(group="encoder_norm"))
    model.prepare_group("encoder_norm")
    TTTTrainer(model, TTTConfig(group="encoder_norm"))
    other = reference()
    make_t3vf_env(SerialEnv(2, CountingVLAEnv), other, num_envs=2, group="encoder_norm")  # the builder prepares it
    TTTTrainer(other, TTTConfig(group="encoder_norm"))


def _pairs(model, n: int = 4) -> TensorDict:
    c = model.config
    g = torch.Generator().manual_seed(0)
    td = TensorDict({
        K.IMAGE_KEY: torch.randint(0, 256, (n, 3, c.image_size, c.image_size), dtype=torch.uint8, generator=g),
        K.STATE_KEY: torch.randn(n, c.state_dim, generator=g),
        K.INSTRUCTION_TOKENS_KEY: ByteTokenizer(c.max_instruction_length)(["push"] * n),
        K.SLOT_KEY: torch.zeros(n, dtype=torch.long),
    }, [n])
    with torch.no_grad():
        model(td)
    return TensorDict({"inputs": td.select(*model.pair_input_keys), "target_image": td[K.IMAGE_KEY].flip(-1),
                       "valid": torch.ones(n, dtype=torch.bool)}, [n])


@pytest.mark.parametrize("optimizer", ["adam", "nsgd", "sgd"])
def test_an_update_that_moves_nothing_is_not_counted(optimizer):
    backbone = TinyBackbone(num_slots=2)
    trainer = TTTTrainer(backbone, TTTConfig(batch_size=2, lr=0.1, optimizer=optimizer), loss_fn=zero_loss)
    q0 = backbone.image_queries.weight.detach().clone()
    trainer.observe(TinyBackbone.random_pairs(4, slots=[0, 1, 0, 1]))
    result = trainer.update()
    assert result.slots.tolist() == [] and result.unchanged.tolist() == [0, 1] and result.skipped.tolist() == []
    assert trainer.num_updates.tolist() == [0, 0] and trainer.num_unchanged == 2
    assert torch.equal(backbone.image_queries.weight, q0)
    assert trainer.optimizer.steps.tolist() == [0, 0]  # restored: as if the update had not happened
    real = TTTTrainer(TinyBackbone(num_slots=2), TTTConfig(batch_size=2, lr=0.1, optimizer=optimizer))
    real.observe(TinyBackbone.random_pairs(4, slots=[0, 1, 0, 1]))
    out = real.update()
    assert out.slots.tolist() == [0, 1] and out.unchanged.tolist() == []


def test_reference_action_queries_with_a_zero_gradient_are_never_counted():
    # what `--group action_queries` did before it was refused: every "update" moved nothing
    model = reference()
    trainer = TTTTrainer(model, TTTConfig(group="action_queries", batch_size=4),
                         loss_fn=lambda bb, pairs, group: bb.image_loss(pairs["inputs"], pairs["target_image"], group))
    before = {k: v.detach().clone() for k, v in model.adapted_parameters("action_queries").items()}
    trainer.observe(_pairs(model))
    result = trainer.update()
    assert result.slots.numel() == 0 and result.unchanged.tolist() == [0]
    assert all(torch.equal(v, before[k]) for k, v in model.adapted_parameters("action_queries").items())


def test_loop_records_count_no_update_that_moved_nothing():
    n = 2
    torch.manual_seed(0)
    backbone = TinyBackbone(num_slots=n)
    base = SerialEnv(n, [lambda i=i: CountingVLAEnv(lengths=[10 + i]) for i in range(n)])
    env = make_t3vf_env(base, backbone, num_envs=n, gap=2, gate=GateConfig(mode="off"))
    collector = Collector(env, make_policy(backbone), frames_per_batch=n, total_frames=-1,
                          auto_register_policy_transforms=False)
    trainer = TTTTrainer(backbone, TTTConfig(batch_size=2), loss_fn=zero_loss)
    records = list(run_ttt(collector, trainer, num_envs=n, max_episodes=2))
    collector.shutdown()
    assert [r.updates for r in records] == [0, 0] and [r.skipped_updates for r in records] == [0, 0]
    assert trainer.num_unchanged > 0

