"""FamiliarityGate: the first-frame test, hand-made frames, and TorchRL's transform contract."""

import pytest
import torch
from mocks import IMG, CountingVLAEnv
from tensordict import TensorDict
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from t3vf_rl import keys as K
from t3vf_rl.transforms import (
    DelayedPairing,
    FamiliarityGate,
    RollingQuantileGate,
    frame_descriptor,
)


def _frames(*values: int) -> torch.Tensor:
    return torch.stack([torch.full((3, IMG, IMG), v, dtype=torch.uint8) for v in values])


# RMS over the 13 entries of a resolution-2 descriptor, 12 of which differ for two flat frames
S = (12 / 13) ** 0.5


def _gate(num_envs: int, familiar_values=tuple(range(0, 250, 20)), calibration=(1, 21), quantile=1.0):
    # CountingVLAEnv's first frame of episode e is the uniform value 10 e: the even episodes look familiar
    return FamiliarityGate.calibrate(num_envs, _frames(*familiar_values), _frames(*calibration),
                                     quantile=quantile, resolution=2)


def test_descriptor_sees_colour_and_noise():
    flat = _frames(100)
    noisy = flat.float() + 20 * torch.randn(1, 3, IMG, IMG, generator=torch.Generator().manual_seed(0))
    noisy = noisy.clamp(0, 255).to(torch.uint8)
    d_flat, d_noisy, d_bright = frame_descriptor(torch.cat([flat, noisy, _frames(200)]), resolution=2)
    assert d_flat.shape == (13,) and d_flat[-1] == 0  # a flat frame has no high-frequency energy
    assert (d_noisy[:-1] - d_flat[:-1]).abs().max() < 0.03 < d_noisy[-1]  # pooling hides noise, the energy term does not
    assert (d_bright[:-1] - 200 / 255).abs().max() < 1e-6
    channels_last = frame_descriptor(flat.permute(0, 2, 3, 1), resolution=2)
    assert torch.equal(channels_last[0], d_flat)


def test_calibrated_threshold_is_the_clean_quantile():
    gate = _gate(1, calibration=(1, 2, 3, 4, 6))
    scores = gate.scores(_frames(1, 2, 3, 4, 6))
    assert torch.allclose(scores, torch.tensor([1, 2, 3, 4, 6]) / 255 * S, atol=1e-6)
    assert gate.threshold == pytest.approx(6 / 255 * S, rel=1e-5)
    median = _gate(1, calibration=(1, 2, 3, 4, 6), quantile=0.5)
    assert median.threshold == pytest.approx(3 / 255 * S, rel=1e-5)
    assert median.scores(_frames(20, 24)).tolist() == pytest.approx([0.0, 4 / 255 * S], abs=1e-6)


def test_contract_and_partial_resets():
    # env 0: episodes of 3 steps, env 1: of 5; episode e of either env is familiar iff e is even
    env = TransformedEnv(
        SerialEnv(2, [lambda: CountingVLAEnv(lengths=(3,)), lambda: CountingVLAEnv(lengths=(5,))]),
        Compose(RollingQuantileGate(2, mode="off"), _gate(2),
                DelayedPairing(2, gap=1, input_keys=[K.IMAGE_KEY], accept_key=K.ACCEPT_KEY)),
    )
    check_env_specs(env)

    def policy(td):  # a constant action and variance: the "off" gate accepts every step
        td.set("action", torch.zeros(2, 2))
        td.set(K.ACTION_VARIANCE_KEY, torch.zeros(2))
        return td

    td = env.rollout(16, policy, break_when_any_done=False)
    episode = td[K.EPISODE_ID_KEY].squeeze(-1)  # [2, T]: the episode of step t
    familiar = episode % 2 == 0
    assert torch.equal(td["next", K.ACCEPT_KEY], familiar)
    assert (episode.max(1).values - episode.min(1).values >= 2).all()  # both envs ran 3+ episodes
    score = td[K.FAMILIARITY_KEY]
    assert torch.allclose(score[familiar], torch.zeros(()), atol=1e-6)
    assert (score[~familiar] > 9 / 255 * S).all()
    # no pair of an unfamiliar episode is ever valid
    assert not (td["next", K.PAIR_VALID_KEY] & ~familiar).any()
    assert td["next", K.PAIR_VALID_KEY].any()


def test_without_a_gate_decision_only_the_score_is_written():
    gate = _gate(2)
    gate._reset(TensorDict({"_reset": torch.tensor([True, True])}, [2]),
                TensorDict({K.IMAGE_KEY: _frames(0, 10)}, [2]))
    out = gate._step(TensorDict({}, [2]), TensorDict({}, [2]))
    assert K.ACCEPT_KEY not in out.keys(include_nested=True)
    assert out[K.FAMILIARITY_KEY].tolist() == pytest.approx([0.0, 10 / 255 * S], abs=1e-6)
    # a partial reset rescored env 1 only
    gate._reset(TensorDict({"_reset": torch.tensor([False, True])}, [2]),
                TensorDict({K.IMAGE_KEY: _frames(255, 20)}, [2]))
    assert gate.familiar.tolist() == [True, True]


@pytest.mark.parametrize("kwargs, match", [
    (dict(reference=torch.zeros(3, 5)), r"reference has shape \(3, 5\); expected \[M >= 1, 13\]"),
    (dict(reference=torch.zeros(0, 13)), "reference has shape"),
    (dict(threshold=float("nan")), "threshold=nan must be a finite distance"),
    (dict(threshold=-1.0), "threshold=-1.0"),
    (dict(resolution=0), "resolution=0 must be an integer >= 1"),
])
def test_bad_arguments_are_named(kwargs, match):
    args = dict(num_envs=1, reference=torch.zeros(2, 13), threshold=0.1, resolution=2) | kwargs
    with pytest.raises(ValueError, match=match):
        FamiliarityGate(**args)


def test_bad_quantile_and_missing_frame():
    with pytest.raises(ValueError, match=r"quantile=0 must be in \(0, 1\]"):
        _gate(1, quantile=0)
    with pytest.raises(KeyError, match="reset output has no"):
        _gate(1)._reset(TensorDict({}, [1]), TensorDict({}, [1]))
