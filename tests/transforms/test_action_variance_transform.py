"""ActionVarianceTransform equals the module ActionVariance: standalone, and on an env before the gate."""

import itertools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from t3vf_rl import keys as K
from t3vf_rl.modules import ActionVariance
from t3vf_rl.transforms import ActionVarianceTransform, RollingQuantileGate


@pytest.mark.parametrize("select, reduction, has_chunk",
                         list(itertools.product(("mean", "first"), ("sum", "mean"), (True, False))))
def test_standalone_equals_module(select, reduction, has_chunk):
    g = torch.Generator().manual_seed(0)
    shape = (3, 2, 5, 4, 7) if has_chunk else (3, 2, 5, 7)  # [*B, K, (chunk,) A]
    td = TensorDict({K.ACTION_SAMPLES_KEY: torch.randn(shape, generator=g)}, batch_size=[3, 2])
    kw = dict(select=select, reduction=reduction, has_chunk=has_chunk, execute_index=1 if has_chunk else 0)
    a = ActionVariance(**kw)(td.clone())
    b = ActionVarianceTransform(**kw)(td.clone())
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key


def test_errors_match_the_module():
    td = TensorDict({K.ACTION_SAMPLES_KEY: torch.zeros(2, 1, 4, 3)}, [2])
    with pytest.raises(ValueError, match="K=1 samples"):
        ActionVarianceTransform()(td)
    with pytest.raises(ValueError, match="select='median' is not supported"):
        ActionVarianceTransform(select="median")
    with pytest.raises(KeyError, match="missing samples key"):
        ActionVarianceTransform()(TensorDict({}, [2]))


class Sampler(TensorDictModuleBase):
    """K deterministic 'samples' that depend on the observed state (so the trajectory depends on the action)."""

    def __init__(self):
        super().__init__()
        self.in_keys, self.out_keys = [K.STATE_KEY], [K.ACTION_SAMPLES_KEY]

    def forward(self, td):
        s = td.get(K.STATE_KEY)  # [N, 4]
        k = torch.arange(5.0).view(1, 5, 1, 1)
        c = torch.arange(2.0).view(1, 1, 2, 1)
        samples = torch.tanh(torch.sin(3 * s[:, None, None, :] + k * (0.3 + s[:, None, None, :1])) + 0.1 * c)
        td.set(K.ACTION_SAMPLES_KEY, samples)
        return td


def test_on_env_equals_module_in_the_policy():
    from t3vf_rl.envs import TabletopEnv

    torch.manual_seed(0)

    def env(transforms):
        base = SerialEnv(2, lambda: TabletopEnv("push_blue_to_zone", seed=0))
        out = TransformedEnv(base, Compose(*transforms))
        out.set_seed(0)
        return out

    with_module = env([RollingQuantileGate(2, window=3, rho=0.5)])
    a = with_module.rollout(25, TensorDictSequential(Sampler(), ActionVariance()), break_when_any_done=False)
    with_transform = env([ActionVarianceTransform(), RollingQuantileGate(2, window=3, rho=0.5)])
    b = with_transform.rollout(25, Sampler(), break_when_any_done=False)
    assert torch.equal(a["next", K.STATE_KEY], b["next", K.STATE_KEY])  # the same actions were executed
    assert torch.equal(a[K.ACTION_VARIANCE_KEY], b["next", K.ACTION_VARIANCE_KEY])
    accepted = b["next", K.ACCEPT_KEY]
    assert torch.equal(a["next", K.ACCEPT_KEY], accepted) and accepted.any() and not accepted.all()
    check_env_specs(with_transform)  # no samples: the action is passed through, sigma^2 = NaN
    with_module.close()
    with_transform.close()
