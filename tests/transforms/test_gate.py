"""RollingQuantileGate: hand-computed sequences per mode + TorchRL's transform contract."""

import pytest
import torch
from mocks import CountingVLAEnv
from tensordict import TensorDict
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from t3vf_rl import keys as K
from t3vf_rl.transforms import DelayedPairing, RollingQuantileGate

SEQ = [3.0, 1.0, 2.0, 0.5, 4.0, 1.5]


def run(gate, values):
    out = []
    for v in values:
        td = TensorDict({K.ACTION_VARIANCE_KEY: torch.tensor([v])}, [1])
        out.append(bool(gate(td)[K.ACCEPT_KEY].item()))
    return out


@pytest.mark.parametrize(
    "kwargs, expected",
    [
        # first |V|=3 steps only fill the window; then the median of the last 3.
        (dict(mode="rolling", window=3, rho=0.5), [False, False, False, True, False, True]),
        # rho=0.3 linear: q = s0 + 0.6 (s1 - s0) of the sorted window.
        (dict(mode="rolling", window=3, rho=0.3), [False, False, False, True, False, False]),
        # "higher": q = s1 of the sorted window, so 1.5 <= 1.5 at the last step.
        (dict(mode="rolling", window=3, rho=0.3, interpolation="higher"), [False, False, False, True, False, True]),
        (dict(mode="rolling", window=1, rho=0.5), [False, True, True, True, True, True]),
        # history: accept during warm-up, then the median of everything seen (current included).
        (dict(mode="history", warmup=2, rho=0.5), [True, True, True, True, False, True]),
        (dict(mode="history", warmup=0, rho=0.3), [True, True, False, True, False, False]),
        (dict(mode="fixed", threshold=1.5), [False, True, False, True, False, True]),
        (dict(mode="off"), [True] * 6),
    ],
)
def test_hand_computed(kwargs, expected):
    assert run(RollingQuantileGate(1, **kwargs), SEQ) == expected


def test_defaults_are_the_papers():
    gate = RollingQuantileGate()
    assert (gate.mode, gate.window, gate.rho) == ("rolling", 10, 0.3)
    assert RollingQuantileGate(mode="history").rho == 0.7


def test_rolling_window_rejects_first_w_steps():
    gate = RollingQuantileGate(1, window=10)
    decisions = run(gate, [0.0] * 10 + [0.0])
    assert decisions == [False] * 10 + [True]


def test_missing_variance_rejects_and_keeps_state():
    gate = RollingQuantileGate(2, window=2, rho=0.5)
    td = TensorDict({}, [2])
    assert not gate(td)[K.ACCEPT_KEY].any()
    assert gate.count.tolist() == [0, 0]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(rho=0.0), "rho=0.0"),
        (dict(rho=1.0), "rho=1.0"),
        (dict(window=0), "window=0"),
        (dict(mode="median"), "mode='median'"),
        (dict(mode="fixed"), "threshold=None"),
        (dict(num_envs=0), "num_envs=0"),
        (dict(interpolation="cubic"), "interpolation='cubic'"),
        (dict(warmup=-1), "warmup=-1"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RollingQuantileGate(**kwargs)


def test_batch_mismatch():
    gate = RollingQuantileGate(2)
    with pytest.raises(ValueError, match="num_envs=2"):
        gate(TensorDict({K.ACTION_VARIANCE_KEY: torch.ones(3)}, [3]))


def test_state_dict_round_trip_and_to():
    a = RollingQuantileGate(1, window=3, rho=0.5)
    run(a, SEQ[:4])
    b = RollingQuantileGate(1, window=3, rho=0.5)
    b.load_state_dict(a.state_dict())
    assert run(a, SEQ[4:]) == run(b, SEQ[4:])
    c = b.to(torch.float64)
    assert c.values.dtype == torch.float64 and c.values.device.type == "cpu"


def test_compose_and_specs_single():
    env = TransformedEnv(CountingVLAEnv(), Compose(RollingQuantileGate(1)))
    check_env_specs(env)


def test_specs_serial():
    env = TransformedEnv(SerialEnv(3, CountingVLAEnv), RollingQuantileGate(3))
    check_env_specs(env)
    td = env.rollout(4)
    assert td["next", "t3vf", "accept"].shape == (3, 4)


def reference_gate(values, window, rho):
    """Algorithm 1, written independently with Python lists."""
    V, out = [], []
    for v in values:
        if len(V) < window:
            V.append(v)
            out.append(False)
            continue
        V.pop(0)
        V.append(v)
        out.append(v <= torch.quantile(torch.tensor(V), rho).item())
    return out


def test_partial_resets_match_offline_recomputation():
    torch.manual_seed(0)
    n = 3
    lengths = [[5, 9], [7], [4, 12, 3]]
    base = SerialEnv(n, [lambda i=i: CountingVLAEnv(lengths=lengths[i]) for i in range(n)])
    env = TransformedEnv(base, Compose(RollingQuantileGate(n, window=3, rho=0.4), DelayedPairing(n, gap=2, input_keys=[K.IMAGE_KEY])))

    def policy(td):
        td.set("action", env.action_spec.rand())
        td.set(K.ACTION_VARIANCE_KEY, torch.rand(n))
        return td

    roll = env.rollout(40, policy, break_when_any_done=False)
    for i in range(n):
        var = roll[i][K.ACTION_VARIANCE_KEY].tolist()
        acc = roll[i]["next", "t3vf", "accept"].tolist()
        done = roll[i]["next", "done"].reshape(-1).tolist()
        expected, segment = [], []
        for t in range(len(var)):
            segment.append(var[t])
            if done[t] or t == len(var) - 1:
                expected += reference_gate(segment, 3, 0.4)
                segment = []
        assert acc == expected, f"env {i}"
        assert sum(done) >= 2  # the test really crosses resets
