"""ActionVariance: the paper's sigma^2, the executed action, and its errors."""

import pytest
import torch
from tensordict import TensorDict

from t3vf_rl import keys as K
from t3vf_rl.modules.action_variance import ActionVariance


def td_of(samples):
    return TensorDict({K.ACTION_SAMPLES_KEY: samples}, batch_size=samples.shape[:-3])


def test_formula_against_explicit_loop():
    torch.manual_seed(0)
    samples = torch.randn(6, 5, 4, 3)
    out = ActionVariance()(td_of(samples))
    for i in range(6):
        mean = samples[i].mean(0)
        expected = sum(((samples[i, k] - mean) ** 2).sum() for k in range(5)) / 5
        torch.testing.assert_close(out[K.ACTION_VARIANCE_KEY][i], expected)
    torch.testing.assert_close(out["action"], samples.mean(1)[:, 0])
    torch.testing.assert_close(out[K.ACTION_CHUNK_KEY], samples.mean(1))


def test_first_sample_and_mean_reduction():
    samples = torch.randn(2, 3, 4, 2)
    out = ActionVariance(select="first", reduction="mean")(td_of(samples))
    torch.testing.assert_close(out["action"], samples[:, 0, 0])
    expected = samples.var(1, unbiased=False).mean((-1, -2))  # the official code's scale
    torch.testing.assert_close(out[K.ACTION_VARIANCE_KEY], expected)


def test_no_chunk_and_unbatched():
    samples = torch.randn(4, 2)  # [K, A], no batch, no chunk
    td = TensorDict({K.ACTION_SAMPLES_KEY: samples}, [])
    out = ActionVariance(has_chunk=False)(td)
    assert out["action"].shape == (2,) and out[K.ACTION_VARIANCE_KEY].shape == ()


def test_identical_samples_have_zero_variance():
    samples = torch.ones(3, 5, 4, 4)
    assert (ActionVariance()(td_of(samples))[K.ACTION_VARIANCE_KEY] == 0).all()


def test_errors():
    with pytest.raises(ValueError, match="K=1"):
        ActionVariance()(td_of(torch.randn(2, 1, 4, 4)))
    with pytest.raises(KeyError, match="action_samples"):
        ActionVariance()(TensorDict({}, [2]))
    with pytest.raises(ValueError, match="select='median'"):
        ActionVariance(select="median")
    with pytest.raises(ValueError, match="execute_index=9"):
        ActionVariance(execute_index=9)(td_of(torch.randn(2, 3, 4, 4)))
