"""Contract tests of the VF backbones (reference and Hugging Face), on tiny configs."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictSequential, set_interaction_type

from t3vf_rl import keys as K
from t3vf_rl.modules.action_variance import ActionVariance
from t3vf_rl.modules.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from t3vf_rl.modules.reference import FUTURE_IMAGE_KEY, ReferenceVF, ReferenceVFConfig
from t3vf_rl.modules.tokenizer import ByteTokenizer

BACKBONES = ["reference", "hf-qwen2", "hf-llama"]


def make(name: str, seed: int = 0, **overrides):
    torch.manual_seed(seed)
    if name == "reference":
        return ReferenceVF(ReferenceVFConfig.tiny(**overrides))
    pytest.importorskip("transformers")
    from t3vf_rl.modules.hf_backbone import HFVFBackbone, HFVFConfig

    return HFVFBackbone(HFVFConfig.tiny(arch=name.split("-")[1], **overrides))


def inputs(model, n: int = 3, seed: int = 0, slots=None) -> TensorDict:
    c = model.config
    g = torch.Generator().manual_seed(seed)
    texts = ["push the red cube", "open the drawer", "stack blue on green"]
    return TensorDict(
        {
            K.IMAGE_KEY: torch.randint(
                0, 256, (n, 3, c.image_size, c.image_size), dtype=torch.uint8, generator=g
            ),
            K.STATE_KEY: torch.randn(n, c.state_dim, generator=g),
            K.INSTRUCTION_TOKENS_KEY: ByteTokenizer(c.max_instruction_length)(
                [texts[i % 3] for i in range(n)]
            ),
            K.SLOT_KEY: torch.tensor(slots if slots is not None else [0] * n, dtype=torch.long),
        },
        batch_size=[n],
    )


def targets(model, n: int, seed: int = 1) -> torch.Tensor:
    s = model.config.image_size
    return torch.randint(
        0, 256, (n, 3, s, s), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed)
    )


def sharpen(model) -> None:
    """Give the untrained image head a non-trivial output so query gradients are O(1e-3), not ~0."""
    with torch.no_grad():
        model.image_head.out.weight.normal_(0, 0.3, generator=torch.Generator().manual_seed(3))


def actions(model, td, mode=InteractionType.DETERMINISTIC) -> torch.Tensor:
    with torch.no_grad(), set_interaction_type(mode):
        return model(td.clone())[K.ACTION_SAMPLES_KEY]


def fitted_loss_ratio(name: str, seed: int) -> float:
    """Training loss after 40 AdamW steps on one fixed batch, over the loss before them."""
    model = make(name, seed)
    c = model.config
    batch = inputs(model, 8, seed=seed)
    batch[K.ACTION_CHUNK_KEY] = torch.full((8, c.chunk_size, c.action_dim), 0.5)
    batch[FUTURE_IMAGE_KEY] = targets(model, 8, seed=seed + 1)
    opt = torch.optim.AdamW(model.parameter_groups(), lr=3e-3)
    torch.manual_seed(seed)
    first = model.training_loss(batch)[0].item()
    for _ in range(40):
        loss, _ = model.training_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.training_loss(batch)[0].item() / first


@pytest.fixture(params=BACKBONES)
def name(request) -> str:
    return request.param


class TestForward:
    def test_shapes_batched_and_unbatched(self, name):
        model = make(name, write_foresight=True)
        c = model.config
        td = model(inputs(model, 4))
        assert td[K.ACTION_SAMPLES_KEY].shape == (4, c.num_samples, c.chunk_size, c.action_dim)
        assert td[K.PREFIX_CACHE_KEY].shape == (4, model.cache_size)
        assert not td[K.PREFIX_CACHE_KEY].requires_grad
        assert td[K.FORESIGHT_KEY].shape == (4, 3, c.image_size, c.image_size)
        single = model(inputs(model, 1)[0])
        assert single.batch_size == torch.Size([])
        assert single[K.ACTION_SAMPLES_KEY].shape == (c.num_samples, c.chunk_size, c.action_dim)
        samples = td[K.ACTION_SAMPLES_KEY]
        assert samples.abs().max() <= 1.0

    def test_policy_with_action_variance(self, name):
        model = make(name)
        policy = TensorDictSequential(model, ActionVariance())
        td = policy(inputs(model, 2))
        assert td["action"].shape == (2, model.config.action_dim)
        assert td[K.ACTION_VARIANCE_KEY].shape == (2,)

    def test_random_samples_differ_deterministic_collapse(self, name):
        model = make(name)
        td = inputs(model, 2)
        rand = actions(model, td, InteractionType.RANDOM)
        # per env, some coordinate differs across the K samples (an untrained head may saturate others)
        assert rand.std(1).flatten(1).max(1).values.min() > 1e-4
        det = actions(model, td, InteractionType.DETERMINISTIC)
        assert det.std(1).max() == 0  # one sample K times (test_deterministic_samples_are_one_sample_k_times)
        # no interaction type set -> the config's default ("random")
        with torch.no_grad():
            spread = model(td.clone())[K.ACTION_SAMPLES_KEY].std(1).flatten(1).max(1).values
            assert spread.min() > 1e-4

    def test_seeded_determinism(self, name):
        model = make(name)
        td = inputs(model, 2)
        torch.manual_seed(7)
        a = actions(model, td, InteractionType.RANDOM)
        torch.manual_seed(7)
        b = actions(model, td, InteractionType.RANDOM)
        assert torch.equal(a, b)
        model.generator = torch.Generator().manual_seed(3)
        c = actions(model, td, InteractionType.RANDOM)
        model.generator = torch.Generator().manual_seed(3)
        assert torch.equal(c, actions(model, td, InteractionType.RANDOM))

    def test_two_stage_equals_joint_pass(self, name):
        model = make(name)
        inp, _ = model._read_inputs(inputs(model, 3), "test")
        prefix = model._prefix(inp["image"], inp["state"], inp["tokens"])
        two_stage = model._query_states(prefix, inp["slot"])
        joint = model._joint_query_states(inp)
        torch.testing.assert_close(two_stage, joint, atol=1e-5, rtol=1e-5)


class TestSlotsAndGroups:
    @pytest.mark.parametrize(
        "group", ["image_queries", "query_norm", "action_queries", "encoder_norm", "query_lora"]
    )
    def test_only_adapted_group_gets_gradient(self, name, group):
        model = make(name)
        sharpen(model)
        model.prepare_group(group)
        td = model(inputs(model, 3))
        loss = model.image_loss(td.select(*model.pair_input_keys), targets(model, 3), group=group)
        loss.sum().backward()
        adapted = set(model.adapted_parameters(group))
        got = {n for n, p in model.named_parameters() if p.grad is not None}
        assert got == adapted
        assert all(p.requires_grad for p in model.parameters())  # restored afterwards
        norm = sum(float(p.grad.abs().sum()) for p in model.adapted_parameters(group).values())
        if group == "action_queries":
            assert (
                norm == 0
            )  # after the image queries in causal order: the image loss cannot reach them
        else:
            assert norm > 0

    def test_default_group_is_every_adaptable_group(self, name):
        model = make(name)
        sharpen(model)
        td = model(inputs(model, 2))
        model.image_loss(td.select(*model.pair_input_keys), targets(model, 2)).sum().backward()
        got = {n for n, p in model.named_parameters() if p.grad is not None}
        # action queries sit after the image queries: no path from the image loss
        # the prefix group (encoder_norm) is constant under the cache
        expected = {
            *model.adapted_parameters("image_queries"),
            *model.adapted_parameters("query_norm"),
            *model.adapted_parameters("query_lora"),
        }
        assert got == expected

    def test_adapted_parameters_have_slot_dim(self, name):
        model = make(name)
        model.set_num_slots(3)
        for group in model.adaptable_groups:
            for p in model.adapted_parameters(group).values():
                assert p.shape[0] == 3
        with pytest.raises(ValueError, match="group='nope'"):
            model.adapted_parameters("nope")

    def test_per_slot_routing(self, name):
        model = make(name)
        model.set_num_slots(3)
        td = inputs(model, 3, slots=[0, 1, 2])
        before = actions(model, td)
        with torch.no_grad():  # random, not constant: LayerNorm would remove a constant shift
            model.image_queries.weight[1] += torch.randn_like(model.image_queries.weight[1])
        after = actions(model, td)
        assert torch.equal(before[[0, 2]], after[[0, 2]])
        assert (before[1] - after[1]).abs().max() > 1e-3

    def test_batched_update_equals_separate(self, name):
        model = make(name)
        sharpen(model)
        model.set_num_slots(3)
        slots = [0, 1, 2, 1, 0, 2]
        td = model(inputs(model, 6, slots=slots))
        pairs = td.select(*model.pair_input_keys)
        tgt = targets(model, 6)
        q = model.image_queries.weight
        losses = model.image_loss(pairs, tgt)
        slot_t = torch.tensor(slots)
        per_slot = torch.stack([losses[slot_t == s].mean() for s in range(3)])
        (batched,) = torch.autograd.grad(per_slot.sum(), [q])
        for s in range(3):
            idx = (slot_t == s).nonzero().squeeze(1)
            (sep,) = torch.autograd.grad(model.image_loss(pairs[idx], tgt[idx]).mean(), [q])
            torch.testing.assert_close(batched[s], sep[s], atol=1e-6, rtol=1e-5)
            others = [o for o in range(3) if o != s]
            assert sep[others].abs().max() == 0

    def test_bottleneck_image_queries_drive_actions(self, name):
        model = make(name)
        td = inputs(model, 2)
        before = actions(model, td)
        with torch.no_grad():
            model.image_queries.weight += torch.randn_like(model.image_queries.weight)
        assert (before - actions(model, td)).abs().max() > 1e-3
        c = model.config
        groups = model._allowed[model.prefix_length + c.num_image_queries :]
        start = model.num_instruction_tokens + 2
        img = slice(start, start + model.image_tokens.num_tokens)
        assert not groups[:, img].any()  # action queries never read the image tokens
        open_model = make(name, foresight_bottleneck=False)
        assert open_model._allowed[open_model.prefix_length + c.num_image_queries :, img].all()


class TestPredictImage:
    def test_is_the_foresight_the_image_loss_scores(self, name):
        model = make(name, write_foresight=True)
        sharpen(model)
        td = model(inputs(model, 3))
        pairs = td.select(*model.pair_input_keys)
        tgt = targets(model, 3)
        pred = model.predict_image(pairs)
        assert pred.shape == (3, 3, model.config.image_size, model.config.image_size)
        torch.testing.assert_close(pred.clamp(0, 1), td[K.FORESIGHT_KEY].float(), atol=1e-5, rtol=0)
        torch.testing.assert_close(model.predict_foresight(td.select(*model.in_keys)), pred.clamp(0, 1), atol=1e-5, rtol=0)
        current = td[K.IMAGE_KEY] if model.config.change_weight > 0 else None
        torch.testing.assert_close(model._pixel_loss(pred, tgt, current), model.image_loss(pairs, tgt),
                                   atol=1e-6, rtol=0)
        with pytest.raises(ValueError, match="is not an adaptable parameter group"):
            model.predict_image(pairs, group="no_such_group")


class TestPrefixCache:
    @pytest.mark.parametrize("group", ["image_queries", "query_norm", "query_lora"])
    def test_cached_gradient_equals_full_recompute(self, name, group):
        model = make(name)
        sharpen(model)
        model.set_num_slots(2)
        td = model(inputs(model, 4, slots=[0, 1, 1, 0]))
        tgt = targets(model, 4)
        params = list(model.adapted_parameters(group).values())
        cached = model.image_loss(td.select(*model.pair_input_keys), tgt, group=group)
        g_cached = torch.autograd.grad(cached.sum(), params)
        full = model.image_loss(td.select(*model.in_keys), tgt, group=group, use_cache=False)
        g_full = torch.autograd.grad(full.sum(), params)
        torch.testing.assert_close(cached, full, atol=1e-6, rtol=0)
        scale = max(float(b.abs().max()) for b in g_full)
        assert scale > 1e-7
        for a, b in zip(g_cached, g_full, strict=True):
            torch.testing.assert_close(a, b, atol=min(1e-5, 1e-3 * scale), rtol=0)

    def test_pair_input_keys(self, name):
        model = make(name)
        assert model.pair_input_keys == [K.PREFIX_CACHE_KEY, K.SLOT_KEY]
        assert model.pair_input_specs()[K.PREFIX_CACHE_KEY].shape == (model.cache_size,)
        assert make(name, cache_prefix=False).pair_input_keys == model.in_keys
        assert make(name, cache_prefix=False).pair_input_specs() == {}
        weighted = make(name, change_weight=2.0)
        assert K.IMAGE_KEY in weighted.pair_input_keys
        td = weighted(inputs(weighted, 2))
        assert weighted.image_loss(
            td.select(*weighted.pair_input_keys), targets(weighted, 2)
        ).shape == (2,)

    def test_uncached_model_uses_raw_inputs(self, name):
        model = make(name, cache_prefix=False)
        td = model(inputs(model, 2))
        assert K.PREFIX_CACHE_KEY not in td.keys(True)
        assert model.image_loss(td.select(*model.pair_input_keys), targets(model, 2)).shape == (2,)


class TestTraining:
    def test_training_loss(self, name):
        model = make(name)
        c = model.config
        batch = inputs(model, 4).exclude(K.SLOT_KEY)
        batch[K.ACTION_CHUNK_KEY] = torch.rand(4, c.chunk_size, c.action_dim) * 2 - 1
        batch[FUTURE_IMAGE_KEY] = targets(model, 4)
        loss, info = model.training_loss(batch)
        loss.backward()
        assert set(info) == {"loss", "loss_image", "loss_action"}
        assert model.image_queries.weight.grad.abs().sum() > 0
        assert model.action_queries.weight.grad.abs().sum() > 0
        assert model.image_tokens.patch.weight.grad.abs().sum() > 0
        groups = model.parameter_groups(0.01)
        assert sum(len(g["params"]) for g in groups) == len(list(model.parameters()))
        assert any(p is model.image_queries.weight for p in groups[1]["params"])

    def test_a_few_steps_reduce_the_loss(self, name):
        assert fitted_loss_ratio(name, seed=0) < 0.8

    @pytest.mark.slow
    @pytest.mark.parametrize("seed", range(10))
    def test_a_few_steps_reduce_the_loss_for_every_seed(self, name, seed):
        """Not a lucky seed: the same claim for 10 initialisations and batches."""
        assert fitted_loss_ratio(name, seed) < 0.8


class TestErrors:
    @pytest.mark.parametrize(
        "key", [K.IMAGE_KEY, K.STATE_KEY, K.INSTRUCTION_TOKENS_KEY, K.SLOT_KEY]
    )
    def test_missing_key_named(self, name, key):
        model = make(name)
        with pytest.raises(KeyError, match=f"missing input key .*{key[-1]}"):
            model(inputs(model, 2).exclude(key))

    def test_bad_shapes_named(self, name):
        model = make(name)
        td = inputs(model, 2)
        bad = td.clone()
        bad[K.IMAGE_KEY] = torch.zeros(2, 3, 16, 16, dtype=torch.uint8)
        with pytest.raises(ValueError, match="'observation', 'image'"):
            model(bad)
        bad = td.clone()
        bad[K.STATE_KEY] = torch.zeros(2, 7)
        with pytest.raises(ValueError, match="'observation', 'state'"):
            model(bad)
        bad = td.clone()
        bad[K.INSTRUCTION_TOKENS_KEY] = td[K.INSTRUCTION_TOKENS_KEY].float()
        with pytest.raises(TypeError, match="instruction_tokens"):
            model(bad)
        bad = td.clone().exclude(K.INSTRUCTION_TOKENS_KEY)
        bad[K.INSTRUCTION_TOKENS_KEY] = torch.ones(2, 500, dtype=torch.long)
        with pytest.raises(ValueError, match="instruction_tokens"):
            model(bad)
        bad = td.clone()
        bad[K.SLOT_KEY] = torch.tensor([0, 5])
        with pytest.raises(IndexError, match="slot"):
            model(bad)
        cached = model(td.clone()).select(*model.pair_input_keys)
        cached[K.PREFIX_CACHE_KEY] = cached[K.PREFIX_CACHE_KEY][:, :-1]
        with pytest.raises(ValueError, match="prefix_cache"):
            model.image_loss(cached, targets(model, 2))
        with pytest.raises(ValueError, match="target_image"):
            model.image_loss(model(td.clone()).select(*model.pair_input_keys), targets(model, 1))


class TestCheckpoint:
    def test_round_trip_bit_identical(self, name, tmp_path):
        model = make(name)
        model.set_num_slots(2)
        with torch.no_grad():
            model.image_queries.weight[1] += 1.0
        save_checkpoint(model, tmp_path / "ckpt", metadata={"note": "test"})
        loaded = load_checkpoint(tmp_path / "ckpt")
        assert type(loaded) is type(model) and loaded.num_slots == 2
        assert loaded.config == model.config
        sd, sd2 = model.state_dict(), loaded.state_dict()
        assert sd.keys() == sd2.keys()
        assert all(torch.equal(sd[k], sd2[k]) for k in sd)
        td = inputs(model, 2, slots=[0, 1])
        torch.manual_seed(1)
        a = actions(model, td, InteractionType.RANDOM)
        torch.manual_seed(1)
        assert torch.equal(a, actions(loaded, td, InteractionType.RANDOM))
        assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["metadata"] == {
            "note": "test"
        }

    def test_wrong_shape(self, name, tmp_path):
        model = make(name)
        save_checkpoint(model, tmp_path)
        cfg = json.loads((tmp_path / "config.json").read_text())
        cfg["config"]["action_hidden"] = 48
        (tmp_path / "config.json").write_text(json.dumps(cfg))
        with pytest.raises(
            CheckpointError, match=r"model\.safetensors: tensor 'action_head\.[a-z.0-9]+' has shape"
        ):
            load_checkpoint(tmp_path)

    def test_truncated_and_foreign_files(self, name, tmp_path):
        model = make(name)
        save_checkpoint(model, tmp_path)
        weights = tmp_path / "model.safetensors"
        data = weights.read_bytes()
        weights.write_bytes(data[: len(data) // 2])
        with pytest.raises(CheckpointError, match="model.safetensors: unreadable"):
            load_checkpoint(tmp_path)
        weights.write_bytes(b"\x80\x04\x95 this is a pickle, not safetensors")
        with pytest.raises(CheckpointError, match="model.safetensors: unreadable"):
            load_checkpoint(tmp_path)
        weights.write_bytes(data)
        (tmp_path / "config.json").write_text('{"model_type": "llama"}')
        with pytest.raises(CheckpointError, match="config.json: foreign file"):
            load_checkpoint(tmp_path)
        (tmp_path / "config.json").write_text('{"format": "t3vf_rl.checkpo')
        with pytest.raises(CheckpointError, match="config.json: not valid JSON"):
            load_checkpoint(tmp_path)
        (tmp_path / "config.json").unlink()
        with pytest.raises(CheckpointError, match="config.json: missing"):
            load_checkpoint(tmp_path)
        with pytest.raises(CheckpointError, match="neither a directory nor a packaged"):
            load_checkpoint(tmp_path / "nowhere")


@pytest.mark.parametrize("fast", [True, False])
def test_deterministic_samples_are_one_sample_k_times(monkeypatch, fast):
    """K zero-noise rows of one batched Euler pass may differ in the last bit (MKL's AVX2 kernels do, e.g. on
    an AMD EPYC): emulated by offsets of 1e-7 per row, on the no-grad (fast) and the autograd Euler loop."""
    model = make("reference")
    head, k = model.action_head, model.config.num_samples
    if fast:
        own = head._fast_euler  # returns [B * K, flat]
        monkeypatch.setattr(head, "_fast_euler",
                            lambda x, c, dt: own(x, c, dt) + 1e-7 * (torch.arange(x.shape[0] * k) % k)[:, None])
    else:
        own = head.velocity  # [B, K, flat]
        monkeypatch.setattr(head, "velocity", lambda x, t, c: own(x, t, c) + 1e-7 * torch.arange(float(k))[:, None])
    with torch.set_grad_enabled(not fast), set_interaction_type(InteractionType.DETERMINISTIC):
        det = model(inputs(model, 3))[K.ACTION_SAMPLES_KEY]
    assert torch.equal(det, det[:, :1].expand_as(det))


def test_unknown_config_field_rejected():
    with pytest.raises(ValueError, match="unknown config fields"):
        ReferenceVFConfig.from_dict({"dim": 32, "bogus": 1})


def test_hf_backbone_names_the_extra(monkeypatch):
    import sys

    from t3vf_rl.modules import hf_backbone

    monkeypatch.setitem(sys.modules, "transformers", None)
    with pytest.raises(ImportError, match=r"t3vf-rl\[hf\]"):
        hf_backbone.HFVFBackbone(hf_backbone.HFVFConfig.tiny())
