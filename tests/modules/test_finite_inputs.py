"""The reference and HF backbones refuse non-finite inputs (and outputs from finite inputs), naming key and rows."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type

from t3vf_rl import keys as K
from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig
from t3vf_rl.modules.tokenizer import ByteTokenizer
from t3vf_rl.transforms import NonFiniteError

BACKBONES = ["reference", "hf-qwen2"]


def make(name: str):
    torch.manual_seed(0)
    if name == "reference":
        model = ReferenceVF(ReferenceVFConfig.tiny())
    else:
        pytest.importorskip("transformers")
        from t3vf_rl.modules.hf_backbone import HFVFBackbone, HFVFConfig

        model = HFVFBackbone(HFVFConfig.tiny(arch=name.split("-")[1]))
    model.set_num_slots(3)
    return model


def inputs(model, float_image: bool = False) -> TensorDict:
    c = model.config
    g = torch.Generator().manual_seed(0)
    image = torch.randint(0, 256, (3, 3, c.image_size, c.image_size), dtype=torch.uint8, generator=g)
    return TensorDict({
        K.IMAGE_KEY: image.float() / 255 if float_image else image,
        K.STATE_KEY: torch.randn(3, c.state_dim, generator=g),
        K.INSTRUCTION_TOKENS_KEY: ByteTokenizer(c.max_instruction_length)(["push", "open", "stack"]),
        K.SLOT_KEY: torch.arange(3),
    }, [3])


@pytest.fixture(params=BACKBONES)
def name(request) -> str:
    return request.param


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_state_is_refused_naming_key_and_rows(name, value):
    model = make(name)
    td = inputs(model)
    td[K.STATE_KEY][1, 0] = value
    td[K.STATE_KEY][2, 1] = value
    with pytest.raises(NonFiniteError, match=r"forward: input \('observation', 'state'\) is non-finite \(NaN or "
                                             r"inf\) in batch rows \[1, 2\]; nothing was written") as err:
        model(td)
    assert isinstance(err.value, ValueError) and (err.value.env, err.value.key) == (1, K.STATE_KEY)
    assert K.ACTION_SAMPLES_KEY not in td.keys(True)


def test_float_image_with_nan_is_refused(name):
    model = make(name)
    td = inputs(model, float_image=True)
    td[K.IMAGE_KEY][2, 0, 3, 4] = float("nan")
    with pytest.raises(NonFiniteError, match=r"input \('observation', 'image'\) is non-finite .* rows \[2\]"):
        model(td)


def test_huge_finite_state_that_overflows_is_refused_with_its_magnitude(name):
    # 1e30 is finite, but squared in the state encoder's LayerNorm it overflows float32: NaN actions
    model = make(name)
    td = inputs(model)
    td[K.STATE_KEY][0, 0] = 1e30
    td.set(K.EPISODE_ID_KEY, torch.tensor([[7], [8], [9]]))
    with pytest.raises(NonFiniteError, match=r"output \('t3vf', 'action_samples'\) is non-finite in batch rows "
                                             r"\[0\] from finite inputs \(row 0: \('observation', 'state'\) max "
                                             r"\|x\| = 1e\+30\).*\(env 0, episode id 7\)") as err:
        model(td)
    assert (err.value.env, err.value.episode_id) == (0, 7)


def test_finite_inputs_give_bit_identical_outputs_with_and_without_the_check(name, monkeypatch):
    model = make(name)
    td = inputs(model, float_image=True)
    td[K.STATE_KEY][1] = 1e6  # large but finite, and stays finite: the model's business, not refused
    td.set(K.ACTION_NOISE_KEY, torch.randn(3, *model.action_noise_shape, generator=torch.Generator().manual_seed(1)))
    with torch.no_grad(), set_interaction_type(InteractionType.RANDOM):
        checked = model(td.clone())
        import t3vf_rl.modules.reference._base as base

        monkeypatch.setattr(base, "check_forward", lambda *a, **k: None)
        plain = model(td.clone())
    # the same call on the same data twice (same kernels): the check only reads, so bitwise equal
    for key in (K.ACTION_SAMPLES_KEY, K.PREFIX_CACHE_KEY):
        assert torch.equal(checked[key], plain[key]), key
    assert torch.isfinite(checked[K.ACTION_SAMPLES_KEY]).all()


def test_unbatched_input_is_checked_too():
    model = make("reference")
    td = inputs(model)[1]
    td[K.STATE_KEY][0] = float("nan")
    with pytest.raises(NonFiniteError, match=r"batch rows \[0\]"):
        model(td)


def test_mantis_adapter_refuses_a_nan_state_too():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from mantis_standin import TinyMantis

    from t3vf_rl.modules.adapters import MantisAdapter

    model = TinyMantis()
    backbone = MantisAdapter(model, model.meta_query_ids, num_samples=4, num_slots=2)
    td = TensorDict({
        K.IMAGE_KEY: torch.zeros(2, 3, 8, 8, dtype=torch.uint8), K.STATE_KEY: torch.zeros(2, 2),
        K.INSTRUCTION_TOKENS_KEY: torch.full((2, 16), 5), K.SLOT_KEY: torch.arange(2),
    }, [2])
    backbone(td.clone())  # finite: fine
    td[K.STATE_KEY][1, 1] = float("nan")
    with pytest.raises(NonFiniteError, match=r"MantisAdapter.forward: input \('observation', 'state'\) .* rows \[1\]"):
        backbone(td)


def test_an_empty_batch_passes_the_check():
    from t3vf_rl._finite import check_forward

    empty = torch.zeros(0, 4)
    check_forward(TensorDict({}, [0]), {K.STATE_KEY: empty}, {K.ACTION_SAMPLES_KEY: empty}, n=0, who="M")
