"""Each backbone runs the core collector-driven TTT loop unchanged (tiny configs, the counting env)."""

from __future__ import annotations

import pytest
import torch
from mocks import IMG, CountingVLAEnv
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv

from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig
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
