"""Each backbone runs the core collector-driven TTT loop unchanged (tiny configs, the counting env)."""

from __future__ import annotations

import pytest
import torch
from mocks import IMG, CountingVLAEnv
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv

from t3vf_rl import keys as K
from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig
from t3vf_rl.modules.tokenizer import ByteTokenizer
from t3vf_rl.ttt import TTTConfig, TTTTrainer, run_ttt
from t3vf_rl.ttt.recipe import GateConfig, make_policy, make_t3vf_env

# The counting env: 8x8 images, 2-D state and action, instructions tokenised to 64 bytes.
ENV_FIELDS = dict(
    image_size=IMG,
    state_dim=2,
    action_dim=2,
    max_instruction_length=64,
    patch_size=2,
    context_size=2,
    decoder_channels=(8,),
    num_keypoints=2,
    keypoints_per_token=2,
)


def make(name: str, **overrides):
    torch.manual_seed(0)
    fields = {**ENV_FIELDS, **overrides}
    if name == "reference":
        return ReferenceVF(ReferenceVFConfig.tiny(**fields))
    pytest.importorskip("transformers")
    from t3vf_rl.modules.hf_backbone import HFVFBackbone, HFVFConfig

    return HFVFBackbone(HFVFConfig.tiny(**fields))


@pytest.mark.parametrize("cache_prefix", [True, False])
@pytest.mark.parametrize("name", ["reference", "hf"])
def test_full_ttt_episodes(name, cache_prefix):
    n = 2
    backbone = make(name, cache_prefix=cache_prefix)
    base = SerialEnv(n, [lambda i=i: CountingVLAEnv(lengths=[10 + i, 12]) for i in range(n)])
    env = make_t3vf_env(base, backbone, num_envs=n, gap=2, gate=GateConfig(mode="off"))
    collector = Collector(
        env,
        make_policy(backbone),
        frames_per_batch=n,
        total_frames=-1,
        auto_register_policy_transforms=False,
    )
    trainer = TTTTrainer(backbone, TTTConfig(batch_size=2, lr=0.05))
    q0 = backbone.image_queries.weight.detach().clone()
    frozen = {k: v.clone() for k, v in backbone.state_dict().items() if "image_queries" not in k}
    records = list(run_ttt(collector, trainer, num_envs=n, max_episodes=3))
    collector.shutdown()
    assert len(records) == 3
    assert sum(r.updates for r in records) > 0
    assert all(r.ttt_loss == r.ttt_loss for r in records if r.updates)
    # only the queries moved (then the reset policy may restore them)
    assert all(torch.equal(v, backbone.state_dict()[k]) for k, v in frozen.items())
    assert backbone.image_queries.weight.shape == q0.shape


@pytest.mark.parametrize("group", ["image_queries", "query_norm", "encoder_norm", "query_lora"])
@pytest.mark.parametrize("name", ["reference", "hf"])
def test_trainer_updates_only_its_group(name, group):
    backbone = make(name)
    backbone.set_num_slots(2)
    backbone.prepare_group(group)
    with torch.no_grad():
        backbone.image_head.out.weight.normal_(0, 0.3)
    c = backbone.config
    g = torch.Generator().manual_seed(0)
    td = TensorDict(
        {
            K.IMAGE_KEY: torch.randint(0, 256, (4, 3, IMG, IMG), dtype=torch.uint8, generator=g),
            K.STATE_KEY: torch.randn(4, c.state_dim, generator=g),
            K.INSTRUCTION_TOKENS_KEY: ByteTokenizer(64)(["count"] * 4),
            K.SLOT_KEY: torch.tensor([0, 0, 1, 1]),
        },
        batch_size=[4],
    )
    with torch.no_grad():
        backbone(td)
    pairs = TensorDict(
        {
            "inputs": td.select(*backbone.pair_input_keys),
            "target_image": torch.randint(0, 256, (4, 3, IMG, IMG), dtype=torch.uint8, generator=g),
        },
        batch_size=[4],
    )
    trainer = TTTTrainer(backbone, TTTConfig(batch_size=2, lr=0.05, group=group))
    before = {k: v.clone() for k, v in backbone.state_dict().items()}
    trainer.observe(pairs)
    assert sorted(trainer.update().slots.tolist()) == [0, 1]
    after = backbone.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    adapted = set(backbone.adapted_parameters(group))
    if group == "query_lora":  # LoRA's A gets no gradient while B is still zero: only B moves
        assert changed and changed <= adapted and all(k.split(".")[-1].startswith("b") for k in changed)
    else:
        assert changed == adapted
