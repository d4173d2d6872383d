"""MantisAdapter on a tiny stand-in with Mantis' shape (tests/mantis_standin.py)."""

import copy
import json

import pytest
import torch
from mantis_standin import NQ, VOCAB, TinyMantis
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torch import nn

from t3vf_rl import keys as K
from t3vf_rl.modules.adapters import MantisAdapter, MantisLike
from t3vf_rl.ttt import TTTConfig, TTTTrainer


def _batch(n=3, slot=None):
    g = torch.Generator().manual_seed(1)
    return TensorDict({
        K.IMAGE_KEY: torch.randint(0, 255, (n, 3, 8, 8), dtype=torch.uint8, generator=g),
        K.STATE_KEY: torch.zeros(n, 2),
        K.INSTRUCTION_TOKENS_KEY: torch.randint(2, 200, (n, 16), generator=g),
        K.SLOT_KEY: torch.arange(n) if slot is None else slot,
    }, batch_size=[n])


def test_contract_and_injected_noise():
    model = TinyMantis()
    assert isinstance(model, MantisLike)
    backbone = MantisAdapter(model, model.meta_query_ids, num_samples=4, num_slots=3)
    assert backbone.action_noise_shape == (4, 4) and backbone.image_size is None
    td = _batch()
    noise = torch.randn(3, 4, 4)
    a = backbone(td.clone().set(K.ACTION_NOISE_KEY, noise))[K.ACTION_SAMPLES_KEY]
    b = backbone(td.clone().set(K.ACTION_NOISE_KEY, noise))[K.ACTION_SAMPLES_KEY]
    c = backbone(td.clone().set(K.ACTION_NOISE_KEY, noise + 1))[K.ACTION_SAMPLES_KEY]
    assert a.shape == (3, 4, 2, 2) and torch.equal(a, b) and not torch.allclose(a, c)
    assert a.std(1).mean() > 0  # K distinct samples from one pass
    with set_interaction_type(InteractionType.DETERMINISTIC):
        d = backbone(td.clone())[K.ACTION_SAMPLES_KEY]
    assert torch.equal(d, d[:, :1].expand_as(d))  # one sample K times (next test), so bitwise on any CPU
    # untouched query copies == the model's own table: the adapter changes nothing until TTT
    inputs = model.prepare_inputs(td)
    own = model.sample_actions(model.embed_tokens(inputs["input_ids"]), inputs, noise.reshape(3, 4, 2, 2))
    assert torch.allclose(a, own)


def test_deterministic_samples_are_one_sample_k_times(monkeypatch):
    """K zero-noise rows of one batched pass may differ in the last bit (MKL's AVX2 kernels do, e.g. on an
    AMD EPYC): emulated by a model whose rows differ by 1e-7; the collapsed samples are still equal."""
    model = TinyMantis()
    backbone = MantisAdapter(model, model.meta_query_ids, num_samples=4, num_slots=3)
    own = model.sample_actions
    monkeypatch.setattr(model, "sample_actions",
                        lambda e, i, noise: own(e, i, noise) + 1e-7 * torch.arange(4.0).view(1, 4, 1, 1))
    with set_interaction_type(InteractionType.DETERMINISTIC):
        d = backbone(_batch())[K.ACTION_SAMPLES_KEY]
    assert torch.equal(d, d[:, :1].expand_as(d))
    with set_interaction_type(InteractionType.RANDOM):  # random samples are left as the model drew them
        r = backbone(_batch().set(K.ACTION_NOISE_KEY, torch.zeros(3, 4, 4)))[K.ACTION_SAMPLES_KEY]
    assert not torch.equal(r, r[:, :1].expand_as(r))


def test_ttt_updates_only_the_slots_copies():
    model = TinyMantis()
    backbone = MantisAdapter(model, model.meta_query_ids, num_samples=4, num_slots=2)
    table = model.embed_tokens.weight.detach().clone()
    before = backbone.queries.weight.detach().clone()
    trainer = TTTTrainer(backbone, TTTConfig(batch_size=2, lr=1e-1))
    inputs = _batch(2, slot=torch.tensor([1, 1])).select(*backbone.pair_input_keys)
    pairs = TensorDict({"inputs": inputs, "target_image": torch.randint(0, 255, (2, 3, 8, 8), dtype=torch.uint8)},
                       batch_size=[2])
    trainer.observe(pairs, torch.ones(2, dtype=torch.bool))
    result = trainer.update()
    after = backbone.queries.weight.detach()
    assert result.slots.tolist() == [1]
    assert torch.equal(after[0], before[0])  # slot 0 untouched
    assert not torch.allclose(after[1], before[1])  # slot 1 adapted
    assert torch.equal(model.embed_tokens.weight, table)  # the table itself never moves
    assert all(not p.requires_grad for p in model.parameters())


def test_bad_models_and_outputs_fail_clearly():
    with pytest.raises(TypeError, match="lacks"):
        MantisAdapter(nn.Linear(2, 2), [0])
    model = TinyMantis()
    with pytest.raises(ValueError, match="row_ids must lie in"):
        MantisAdapter(model, [VOCAB + NQ])
    broken = copy.deepcopy(model)
    broken.foresight_loss = lambda e, i, t: torch.zeros(())
    backbone = MantisAdapter(broken, broken.meta_query_ids, num_slots=3)
    with pytest.raises(ValueError, match="one loss per pair"):
        backbone.image_loss(_batch(), torch.zeros(3, 3, 8, 8, dtype=torch.uint8))


def test_runs_through_the_eval_cli(tmp_path):
    from t3vf_rl.cli import eval as cli_eval

    out = tmp_path / "run"
    rc = cli_eval.main(["--suite", "eval.fakes:FakeSuite", "--checkpoint", "mantis_standin:tiny_mantis_backbone",
                        "--episodes", "1", "--dimensions", "robot", "--num-envs", "1", "--methods", "base", "ttt",
                        "--batch-size", "1", "--gap", "1", "--num-samples", "3", "--videos", "0", "--no-plots",
                        "--output-dir", str(out)])
    assert rc == 0
    records = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    ttt = next(r for r in records if r["method"] == "ttt")
    assert ttt["updates"] > 0  # gap 1, B=1, no gate: pairs reached the flow-matching loss and updated q
