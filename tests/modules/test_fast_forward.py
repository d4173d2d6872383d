"""The act-time shortcuts of the reference backbone (``act_time_caches``) leave every output unchanged.

Shortcuts: the pooled instruction reused while the instruction tokens and the
pooler's weights stay the same, the action head's per-step time embeddings
computed once, the identity ``query_lora`` / ``encoder_norm`` adapters skipped.
Measured by ``benchmarks/bench_modules.py`` (``forward_old_ms`` vs ``forward_ms``).
"""

import pytest
import torch
from forward_inputs import act_inputs
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type

from t3vf_rl import keys as K
from t3vf_rl.modules import load_checkpoint
from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig

TOL = 1e-5



def _act(model, td: TensorDict, fast: bool) -> TensorDict:
    model.act_time_caches = fast
    with torch.no_grad(), set_interaction_type(InteractionType.RANDOM):
        return model(td.clone())


def _assert_same(model, td: TensorDict) -> None:
    old, new = _act(model, td, False), _act(model, td, True)
    for key in (K.ACTION_SAMPLES_KEY, K.PREFIX_CACHE_KEY):
        if key in old.keys(True):
            assert (new[key] - old[key]).abs().max().item() <= TOL, key


@pytest.mark.parametrize("name", ["tabletop-perturbed", "tabletop-clean", "tabletop-meta", "tabletop-onpolicy"])
def test_shipped_checkpoints_unchanged_batch8_k5(name):
    model = load_checkpoint(name).eval()
    model.set_num_slots(8)
    assert model.config.num_samples == 5
    texts = ["put the red block on the plate"] * 3 + ["push the blue block to the zone"] * 2 + ["lift red"]
    for step, text in enumerate(texts):  # the instruction changes mid-sequence: the cache must follow
        _assert_same(model, act_inputs(model, 8, text, seed=step))
    # a different batch size with the same text: no stale reuse
    _assert_same(model, act_inputs(model, 3, texts[-1], seed=99))


def test_cache_follows_weight_changes_and_adapter_values():
    model = ReferenceVF(ReferenceVFConfig.tiny()).eval()
    model.set_num_slots(2)
    td = act_inputs(model, 2, "push the cube", seed=0)
    _assert_same(model, td)
    # trained weights change in place (an optimizer step, load_state_dict): the cached pooling follows
    with torch.no_grad():
        model.instruction.queries.add_(0.5)
        model.action_head.time[0].weight.mul_(1.5)
    _assert_same(model, td)
    # adapters written through .data (as the per-slot query optimizer does, bumping no version) are seen at once
    before = _act(model, td, True)
    model.query_lora.b0.data[1] = 0.3
    model.encoder_norm.bias0.data[0] = 0.2
    _assert_same(model, td)
    after = _act(model, td, True)
    assert not torch.equal(before[K.PREFIX_CACHE_KEY][0], after[K.PREFIX_CACHE_KEY][0])  # encoder_norm, slot 0
    assert not torch.equal(before[K.ACTION_SAMPLES_KEY][1], after[K.ACTION_SAMPLES_KEY][1])  # query_lora, slot 1


def test_instruction_pooled_once_per_episode():
    model = ReferenceVF(ReferenceVFConfig.tiny()).eval()
    calls = []
    model.instruction.register_forward_hook(lambda *a: calls.append(1))
    td = act_inputs(model, 2, "push the cube", seed=0)
    for seed in range(3):  # three steps of the same episodes: pooled once
        _act(model, act_inputs(model, 2, "push the cube", seed=seed), True)
    assert len(calls) == 1
    _act(model, act_inputs(model, 2, "lift the cube", seed=0), True)  # a new instruction: pooled again
    _act(model, td, False)  # the plain path always pools
    assert len(calls) == 3


def test_identity_adapters_still_get_gradients():
    model = ReferenceVF(ReferenceVFConfig.tiny()).eval()
    model.set_num_slots(2)
    model.act_time_caches = True
    td = act_inputs(model, 2, "push the cube", seed=0)
    assert model.query_lora.b0.abs().max() == 0  # identity at init: skipped at act time
    for group in ("query_lora", "encoder_norm"):
        model.prepare_group(group)
        params = list(model.adapted_parameters(group).values())
        loss = model.image_loss(td.select(*model.in_keys), td[K.IMAGE_KEY], use_cache=False, group=group)
        grads = torch.autograd.grad(loss.sum(), params)
        assert any(g.abs().max() > 0 for g in grads), group


# ---------------------------------------------------------------- the joint act-time pass (issue 12)
def _assert_close(model, td: TensorDict, keys=(K.ACTION_SAMPLES_KEY, K.PREFIX_CACHE_KEY)) -> TensorDict:
    old, new = _act(model, td, False), _act(model, td, True)
    for key in keys:
        assert (new[key] - old[key]).abs().max().item() <= TOL, key
    return new


def _ttt_update(model, td: TensorDict, slots: torch.Tensor, group: str = "image_queries") -> None:
    """One query-optimizer step from the cached pairs of ``td`` (writes through ``.data``, no version bump)."""
    from t3vf_rl.ttt.query_optimizer import SlotQueryOptimizer

    acted = _act(model, td, True)
    params = model.adapted_parameters(group)
    opt = SlotQueryOptimizer(params, lr=0.05)
    loss = model.image_loss(acted.select(*model.pair_input_keys), td[K.IMAGE_KEY], group=group)
    grads = torch.autograd.grad(loss.sum(), list(params.values()))
    for p, g in zip(params.values(), grads, strict=True):
        p.grad = g
    opt.step(slots)


@pytest.mark.parametrize("name", ["tabletop-perturbed", "tabletop-clean", "tabletop-meta", "tabletop-onpolicy"])
def test_shipped_checkpoints_fast_path_after_ttt_and_with_adapters(name):
    model = load_checkpoint(name).eval()
    model.set_num_slots(8)
    td = act_inputs(model, 8, "put the red block on the plate", seed=1)
    before = _assert_close(model, td)
    # a TTT update of q in some slots: the act-time path must see the new q at once
    slots = torch.tensor([0, 3, 5])
    _ttt_update(model, td, slots)
    after = _assert_close(model, td)
    moved = (after[K.ACTION_SAMPLES_KEY] - before[K.ACTION_SAMPLES_KEY]).flatten(1).abs().amax(1)
    assert (moved[slots] > 1e-4).all() and (moved[[1, 2, 4, 6, 7]] == 0).all()
    # a new instruction, then non-identity encoder_norm / query_lora (first and last layer)
    _assert_close(model, act_inputs(model, 8, "push the blue block to the zone", seed=2))
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        model.encoder_norm.weight1.data[2] += 0.1 * torch.randn(model.encoder_norm.weight1.shape[1], generator=g)
        model.encoder_norm.bias2.data[6] += 0.1
        last = model.query_lora.num_targets - 2  # qkv of the last block
        for j in (0, last, last + 1):
            b = getattr(model.query_lora, f"b{j}")
            b.data[[1, 6]] = 0.05 * torch.randn(2, *b.shape[1:], generator=g)
    assert not model.encoder_norm.is_identity() and not model.query_lora.is_identity()
    adapted = _assert_close(model, td)
    assert not torch.equal(adapted[K.ACTION_SAMPLES_KEY][1], after[K.ACTION_SAMPLES_KEY][1])


def test_fast_path_taken_only_at_act_time():
    from t3vf_rl.modules.reference._model import _Block

    model = ReferenceVF(ReferenceVFConfig.tiny()).eval()
    calls = []
    orig = _Block.fast_forward

    def counting(self, *a, **k):
        calls.append(1)
        return orig(self, *a, **k)

    td = act_inputs(model, 2, "push the cube", seed=0)
    _Block.fast_forward = counting
    try:
        _act(model, td, True)
        assert len(calls) == len(model.blocks)
        _act(model, td, False)
        with set_interaction_type(InteractionType.RANDOM):
            model.act_time_caches = True
            model(td.clone())  # autograd on: the plain path
        assert len(calls) == len(model.blocks)
    finally:
        _Block.fast_forward = orig


@pytest.mark.parametrize("overrides", [{}, {"bidirectional_prefix": False}, {"write_foresight": True},
                                       {"foresight_bottleneck": False, "depth": 1}])
def test_fast_path_configs_and_in_place_weight_updates(overrides):
    model = ReferenceVF(ReferenceVFConfig.tiny(**overrides)).eval()
    model.set_num_slots(2)
    keys = [K.ACTION_SAMPLES_KEY, K.PREFIX_CACHE_KEY] + ([K.FORESIGHT_KEY] if model.config.write_foresight else [])
    td = act_inputs(model, 2, "push the cube", seed=0)
    first = _assert_close(model, td, keys)
    # optimizer-style in-place updates of trunk, encoder and head weights: the cached transposes follow
    with torch.no_grad():
        model.blocks[0].mlp[0].weight.mul_(1.2)
        model.blocks[-1].qkv.weight.add_(0.05)
        model.image_tokens.stem[1].weight.mul_(1.1)
        model.image_tokens.patch.weight.mul_(0.9)
        model.action_head.blocks[0].net[1].weight.add_(0.02)
    second = _assert_close(model, td, keys)
    assert not torch.equal(first[K.ACTION_SAMPLES_KEY], second[K.ACTION_SAMPLES_KEY])
    # float images in [0, 1] take the other folded input scaling
    td_float = td.clone()
    td_float[K.IMAGE_KEY] = td[K.IMAGE_KEY].float() / 255
    _assert_close(model, td_float, keys)


def test_predict_foresight_and_losses_unchanged_by_fast_path():
    model = ReferenceVF(ReferenceVFConfig.tiny()).eval()
    model.set_num_slots(2)
    td = act_inputs(model, 2, "push the cube", seed=0)
    acted = _act(model, td, True)
    outs = []
    for fast in (False, True):
        model.act_time_caches = fast
        with torch.no_grad():
            pred = model.predict_foresight(td)
        loss = model.image_loss(acted.select(*model.pair_input_keys), td[K.IMAGE_KEY], group="image_queries")
        (grad,) = torch.autograd.grad(loss.sum(), [model.image_queries.weight])
        outs.append((pred, loss.detach(), grad))
    for a, b in zip(*outs, strict=True):
        assert (a - b).abs().max().item() <= TOL
