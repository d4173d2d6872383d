"""The ``"fused"`` act-time kernels (``act_time_path``, issue 19) equal the ``"prev"`` ones to float rounding.

``"prev"`` is the act-time path before the fused kernels (``addmm`` on cached
transposes); ``"fused"`` (the default) runs oneDNN's matmuls / convs on packed
weights. Compared on the action samples (the same injected noise), the prefix
cache and the predicted image, within 1e-5: at batch 8, K=5 on the shipped
checkpoints, after TTT steps and partial resets of the queries (written through
``.data``), with non-identity adapters, after in-place weight updates, on copies.
Measured by ``benchmarks/bench_modules.py`` (``forward_prev_ms`` vs ``forward_ms``).
"""

import copy
import pickle
import warnings

import pytest
import torch
from forward_inputs import act_inputs
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type

from t3vf_rl import keys as K
from t3vf_rl.modules import _kernels, load_checkpoint
from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig
from t3vf_rl.ttt.query_optimizer import SlotQueryOptimizer

TOL = 1e-5
ONEDNN = torch.backends.mkldnn.is_available() and _kernels.ONEDNN_LINEAR is not None
KEYS = (K.ACTION_SAMPLES_KEY, K.PREFIX_CACHE_KEY, K.FORESIGHT_KEY)



def _act(model, td: TensorDict, path: str) -> TensorDict:
    model.act_time_caches, model.act_time_path = True, path
    with torch.no_grad(), set_interaction_type(InteractionType.RANDOM):
        return model(td.clone())


def _assert_close(model, td: TensorDict) -> tuple[TensorDict, float]:
    prev, fused = _act(model, td, "prev"), _act(model, td, "fused")
    worst = 0.0
    for key in KEYS:
        if key in prev.keys(True):
            diff = (fused[key] - prev[key]).abs().max().item()
            assert diff <= TOL, (key, diff)
            worst = max(worst, diff)
    return fused, worst


def _ttt_step(model, td: TensorDict, opt: SlotQueryOptimizer, slots: torch.Tensor) -> None:
    acted = _act(model, td, "fused")
    params = model.adapted_parameters("image_queries")
    loss = model.image_loss(acted.select(*model.pair_input_keys), td[K.IMAGE_KEY], group="image_queries")
    grads = torch.autograd.grad(loss.sum(), list(params.values()))
    for p, g in zip(params.values(), grads, strict=True):
        p.grad = g
    opt.step(slots)  # writes through .data: no version bump, nothing cached may go stale


@pytest.mark.parametrize("name", ["tabletop-perturbed", "tabletop-clean", "tabletop-meta", "tabletop-onpolicy"])
def test_shipped_checkpoints_fused_equals_prev_batch8_k5(name):
    model = load_checkpoint(name).eval()
    model.set_num_slots(8)
    model.config.write_foresight = True  # the predicted image is compared too
    td = act_inputs(model, 8, "put the red block on the plate", seed=1)
    before, _ = _assert_close(model, td)
    # TTT steps of q in some slots, then a partial reset of one of them: both paths see the new q at once
    opt = SlotQueryOptimizer(model.adapted_parameters("image_queries"), lr=0.05)
    slots = torch.tensor([0, 3, 5])
    for _ in range(2):
        _ttt_step(model, td, opt, slots)
    after, _ = _assert_close(model, td)
    moved = (after[K.ACTION_SAMPLES_KEY] - before[K.ACTION_SAMPLES_KEY]).flatten(1).abs().amax(1)
    assert (moved[slots] > 1e-4).all() and (moved[[1, 2, 4, 6, 7]] == 0).all()
    opt.reset(torch.tensor([3]))
    reset, _ = _assert_close(model, td)
    assert (reset[K.ACTION_SAMPLES_KEY][3] - before[K.ACTION_SAMPLES_KEY][3]).abs().max() <= TOL
    # a new instruction, then non-identity encoder_norm / query_lora (first and last layer)
    _assert_close(model, act_inputs(model, 8, "push the blue block to the zone", seed=2))
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        model.encoder_norm.weight1.data[2] += 0.1 * torch.randn(model.encoder_norm.weight1.shape[1], generator=g)
        model.encoder_norm.bias2.data[6] += 0.1
        last = model.query_lora.num_targets - 2
        for j in (0, last, last + 1):
            b = getattr(model.query_lora, f"b{j}")
            b.data[[1, 6]] = 0.05 * torch.randn(2, *b.shape[1:], generator=g)
    adapted, _ = _assert_close(model, td)
    assert not torch.equal(adapted[K.ACTION_SAMPLES_KEY][1], after[K.ACTION_SAMPLES_KEY][1])


@pytest.mark.parametrize("overrides", [{}, {"bidirectional_prefix": False}, {"write_foresight": True},
                                       {"foresight_bottleneck": False, "depth": 1}])
def test_tiny_configs_and_in_place_weight_updates(overrides):
    model = ReferenceVF(ReferenceVFConfig.tiny(**overrides)).eval()
    model.set_num_slots(2)
    td = act_inputs(model, 2, "push the cube", seed=0)
    first, _ = _assert_close(model, td)
    # optimizer-style in-place updates (version bumps): every packed / derived weight is rebuilt
    with torch.no_grad():
        model.blocks[0].mlp[0].weight.mul_(1.2)
        model.blocks[-1].qkv.weight.add_(0.05)
        model.blocks[-1].qkv.bias.add_(0.05)  # kept as a view of the bias: seen without a rebuild
        model.image_tokens.stem[1].weight.mul_(1.1)
        model.image_tokens.stem[4][0].weight.mul_(0.9)
        model.image_tokens.patch.weight.mul_(0.9)
        model.image_tokens.heat.weight.mul_(1.1)
        model.action_head.blocks[0].net[1].weight.add_(0.02)
        model.action_head.inp.weight.mul_(1.1)
        model.action_head.out[1].weight.mul_(1.1)
        model.action_head.cond[1].weight.mul_(0.9)
    second, _ = _assert_close(model, td)
    assert not torch.equal(first[K.ACTION_SAMPLES_KEY], second[K.ACTION_SAMPLES_KEY])
    # a replaced parameter object (not an in-place update) is seen too
    model.blocks[0].proj.weight = torch.nn.Parameter(model.blocks[0].proj.weight.detach() * 1.3)
    third, _ = _assert_close(model, td)
    assert not torch.equal(second[K.ACTION_SAMPLES_KEY], third[K.ACTION_SAMPLES_KEY])
    # a replaced submodule invalidates the cached plans (head, encoder, trunk block)
    torch.manual_seed(1)
    fc = model.action_head.blocks[0].net[1]
    model.action_head.blocks[0].net[1] = torch.nn.Linear(fc.in_features, fc.out_features)
    model.image_tokens.stem[4][0] = torch.nn.Conv2d(*model.image_tokens.stem[4][0].weight.shape[:2][::-1], 3, padding=1)
    model.blocks[-1].mlp[2] = torch.nn.Linear(model.blocks[-1].mlp[2].in_features, model.blocks[-1].mlp[2].out_features)
    fourth, _ = _assert_close(model, td)
    assert not torch.equal(third[K.PREFIX_CACHE_KEY], fourth[K.PREFIX_CACHE_KEY])
    td_float = td.clone()  # float images in [0, 1]
    td_float[K.IMAGE_KEY] = td[K.IMAGE_KEY].float() / 255
    _assert_close(model, td_float)
    _assert_close(model, act_inputs(model, 5, "push the cube", seed=3))  # another batch size


@pytest.mark.skipif(not ONEDNN, reason="oneDNN not built in")
def test_fused_uses_onednn_and_prev_never(monkeypatch):
    model = ReferenceVF(ReferenceVFConfig.tiny()).eval()
    td = act_inputs(model, 2, "push the cube", seed=0)
    calls = []
    real = _kernels.ONEDNN_LINEAR

    def counting(*a):
        calls.append(1)
        return real(*a)

    for mod in ("t3vf_rl.modules._kernels", "t3vf_rl.modules.heads", "t3vf_rl.modules.reference._layers",
                "t3vf_rl.modules.reference._model"):
        monkeypatch.setattr(f"{mod}.ONEDNN_LINEAR", counting, raising=False)
    _act(model, td, "prev")
    assert not calls
    _act(model, td, "fused")
    assert calls
    calls.clear()
    with warnings.catch_warnings():  # oneDNN switched off: the prev kernels, bit for bit
        warnings.simplefilter("ignore")  # the flags' TF32 note, irrelevant on CPU
        with torch.backends.mkldnn.flags(enabled=False):
            off = _act(model, td, "fused")
            prev = _act(model, td, "prev")
    assert not calls
    for key in (K.ACTION_SAMPLES_KEY, K.PREFIX_CACHE_KEY):
        assert torch.equal(off[key], prev[key])


def test_training_and_losses_never_take_the_fused_path(monkeypatch):
    model = ReferenceVF(ReferenceVFConfig.tiny()).eval()
    td = act_inputs(model, 2, "push the cube", seed=0)
    monkeypatch.setattr(_kernels, "packed_weight", lambda *a, **k: pytest.fail("packed kernels under autograd"))
    with set_interaction_type(InteractionType.RANDOM):
        model(td.clone())  # autograd on: the plain path
    acted = _act(model, td, "prev")
    loss = model.image_loss(acted.select(*model.pair_input_keys), td[K.IMAGE_KEY], group="image_queries")
    torch.autograd.grad(loss.sum(), [model.image_queries.weight])


def test_copies_after_a_fused_forward():
    model = ReferenceVF(ReferenceVFConfig.tiny()).eval()
    td = act_inputs(model, 2, "push the cube", seed=0)
    ref = _act(model, td, "fused")  # packed weights (opaque oneDNN tensors) now cached on the modules
    for clone in (copy.deepcopy(model), pickle.loads(pickle.dumps(model))):
        out = _act(clone, td, "fused")
        assert torch.equal(out[K.ACTION_SAMPLES_KEY], ref[K.ACTION_SAMPLES_KEY])
        with torch.no_grad():  # the copy's weights are its own: its packed cache follows them, not the original's
            clone.blocks[0].qkv.weight.mul_(1.5)
        assert not torch.equal(_act(clone, td, "fused")[K.ACTION_SAMPLES_KEY], ref[K.ACTION_SAMPLES_KEY])
    assert torch.equal(_act(model, td, "fused")[K.ACTION_SAMPLES_KEY], ref[K.ACTION_SAMPLES_KEY])


def test_deterministic_samples_and_bad_path():
    model = ReferenceVF(ReferenceVFConfig.tiny()).eval()
    td = act_inputs(model, 2, "push the cube", seed=0).exclude(K.ACTION_NOISE_KEY)
    model.act_time_path = "fused"
    with torch.no_grad(), set_interaction_type(InteractionType.DETERMINISTIC):
        d = model(td.clone())[K.ACTION_SAMPLES_KEY]
    assert torch.equal(d, d[:, :1].expand_as(d))
    model.act_time_path = "compiled"
    with pytest.raises(ValueError, match="act_time_path"), torch.no_grad():
        model(td.clone())


def test_packed_linear_matches_linear():
    torch.manual_seed(0)
    lin = torch.nn.Linear(64, 96)
    x, other = torch.randn(4, 100, 64), torch.randn(4, 100, 96)  # above SMALL_MACS: oneDNN
    with torch.no_grad():
        ref = lin(x)
        for packed in (True, False):
            assert (_kernels.packed_linear(x, lin, packed=packed) - ref).abs().max() < 1e-5
            gelu = _kernels.packed_linear(x, lin, act="gelu", packed=packed)
            assert (gelu - torch.nn.functional.gelu(ref)).abs().max() < 1e-5
            added = _kernels.packed_linear(x, lin, add=other, packed=packed)
            assert (added - (ref + other)).abs().max() < 1e-5
            rows = _kernels.packed_linear(x[:, 8:], lin, slice(32, None), packed=packed)  # row-sliced input
            assert (rows - ref[:, 8:, 32:]).abs().max() < 1e-5
        small = _kernels.packed_linear(x[:1, :2], lin)  # under SMALL_MACS: addmm, bit for bit
        assert torch.equal(small, _kernels.fast_linear(x[:1, :2], lin))
        with pytest.raises(ValueError, match="fused add"):
            _kernels.packed_linear(x, lin, act="gelu", add=other)


def test_identity_adapters_agree_with_is_identity():
    model = ReferenceVF(ReferenceVFConfig.tiny())
    model.set_num_slots(3)

    def check():
        want = (model.encoder_norm.is_identity(), model.query_lora.is_identity())
        assert model._identity_adapters() == want
        return want

    assert check() == (True, True)
    tiny = torch.finfo(torch.float32).tiny / 4  # a denormal: not zero
    for edit, expected in [
        (lambda: model.encoder_norm.bias1.data.__setitem__((2, 0), -0.0), (True, True)),  # -0.0 == 0
        (lambda: model.query_lora.b3.data.__setitem__((1, 0, 0), tiny), (True, False)),
        (lambda: model.encoder_norm.weight0.data.__setitem__((0, 1), 1.0 + 2**-23), (False, False)),
    ]:
        edit()
        assert check() == expected
    model.encoder_norm.weight0.data.fill_(1.0)
    model.query_lora.b3.data.zero_()
    model.encoder_norm.bias2.data[1, 3] = float("nan")  # a NaN is not the identity
    assert check() == (False, True)
