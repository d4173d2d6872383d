"""Which loss moves which group (``loss_groups``, checked against the real gradients) and a prefix group's pairs."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from t3vf_rl import keys as K
from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig
from t3vf_rl.modules.tokenizer import ByteTokenizer

BACKBONES = ["reference", "hf-qwen2"]


def make(name: str, **overrides):
    torch.manual_seed(0)
    if name == "reference":
        return ReferenceVF(ReferenceVFConfig.tiny(**overrides))
    pytest.importorskip("transformers")
    from t3vf_rl.modules.hf_backbone import HFVFBackbone, HFVFConfig

    return HFVFBackbone(HFVFConfig.tiny(arch=name.split("-")[1], **overrides))


def inputs(model, n: int = 3) -> TensorDict:
    c = model.config
    g = torch.Generator().manual_seed(0)
    return TensorDict({
        K.IMAGE_KEY: torch.randint(0, 256, (n, 3, c.image_size, c.image_size), dtype=torch.uint8, generator=g),
        K.STATE_KEY: torch.randn(n, c.state_dim, generator=g),
        K.INSTRUCTION_TOKENS_KEY: ByteTokenizer(c.max_instruction_length)(["push the red cube"] * n),
        K.SLOT_KEY: torch.zeros(n, dtype=torch.long),
    }, [n])


def perturb(model) -> None:
    """Move the identity-initialised adapters (and the image head) off their init: every path carries gradient."""
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        model.image_head.out.weight.normal_(0, 0.3, generator=g)
        for group in ("query_norm", "encoder_norm", "query_lora"):
            for p in model.adapted_parameters(group).values():
                p.add_(torch.randn(p.shape, generator=g) * 0.1)


def grad_norm(model, group: str, loss: str) -> float:
    model.prepare_group(group)
    td = inputs(model)
    model(td)
    pairs = td.select(*model.pair_input_keys)
    if loss == "image_loss":
        value = model.image_loss(pairs, td[K.IMAGE_KEY].flip(-1), group=group)
    else:
        chunk = torch.rand(3, model.chunk_size, model.action_dim, generator=torch.Generator().manual_seed(2))
        value = model.action_loss(pairs, chunk * 2 - 1, group=group)
    params = list(model.adapted_parameters(group).values())
    grads = torch.autograd.grad(value.sum(), params, allow_unused=True)
    return sum(0.0 if g is None else float(g.abs().sum()) for g in grads)


@pytest.mark.parametrize("name", BACKBONES)
@pytest.mark.parametrize("loss", ["image_loss", "action_loss"])
def test_loss_groups_declares_exactly_the_groups_with_gradient(name, loss):
    model = make(name)
    perturb(model)
    reached = {g for g in model.adaptable_groups if grad_norm(model, g, loss) > 0}
    assert set(model.loss_groups(loss)) == reached
    if loss == "image_loss":
        assert "action_queries" not in reached  # after the image queries in causal order


def test_check_group_with_a_loss_names_the_group_and_the_loss():
    model = make("reference")
    model.check_group("action_queries")  # the name alone is valid (recording, ablations)
    model.check_group("image_queries", loss="image_loss")
    with pytest.raises(ValueError, match=r"group='action_queries' cannot be adapted with ReferenceVF.image_loss: "
                                         r"the loss has no gradient in it"):
        model.check_group("action_queries", loss="image_loss")
    model.check_group("action_queries", loss="action_loss")


def test_prefix_group_needs_prepare_group_or_raw_inputs():
    model = make("reference")
    with pytest.raises(ValueError, match=r"group='encoder_norm' adapts the prefix: .*call "
                                         r"backbone.prepare_group\('encoder_norm'\) before building the env"):
        model.check_pair_inputs("encoder_norm")
    model.check_pair_inputs("image_queries")
    model.prepare_group("encoder_norm")
    model.check_pair_inputs("encoder_norm")
    make("reference", cache_prefix=False).check_pair_inputs("encoder_norm")  # pairs hold the raw inputs anyway
