"""DelayedPairing: exact t <-> t+n alignment across staggered resets + the transform contract."""

import pytest
import torch
from mocks import CountingVLAEnv
from tensordict import TensorDict
from torchrl.data import Unbounded
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from t3vf_rl import keys as K
from t3vf_rl.transforms import (
    AdaptationSlot,
    DelayedPairing,
    RollingQuantileGate,
    TokenizeInstruction,
)

LENGTHS = [[5, 9, 2], [7, 3], [4, 12, 1]]


def make_env(n, gap, accept_key=K.ACCEPT_KEY, gate=None):
    base = SerialEnv(n, [lambda i=i: CountingVLAEnv(lengths=LENGTHS[i], offset=i) for i in range(n)])
    transforms = [TokenizeInstruction(n), AdaptationSlot(n)]
    if gate is not None:
        transforms.append(gate)
    transforms.append(DelayedPairing(n, gap=gap, accept_key=accept_key))
    return TransformedEnv(base, Compose(*transforms))


@pytest.mark.parametrize("gap", [1, 4])
def test_alignment_with_resets(gap):
    n = 3
    env = make_env(n, gap, accept_key=None)
    roll = env.rollout(45, break_when_any_done=False)
    for i in range(n):
        r = roll[i]
        episode = r[K.STATE_KEY][:, 1].long().tolist()
        t_in_ep = r[K.STATE_KEY][:, 0].long().tolist()
        done = r["next", "done"].reshape(-1).tolist()
        pair = r["next", "t3vf", "pair"]
        valid = pair["valid"].tolist()
        got = set()
        for s in range(r.shape[0]):
            if not valid[s]:
                continue
            inp = int(pair["inputs", "observation", "image"][s].flatten()[0])
            tgt = int(pair["target_image"][s].flatten()[0])
            # the target is o_{s+1}; the inputs are those of step s+1-gap of the same episode
            assert tgt == int(r["next", "observation", "image"][s].flatten()[0])
            assert inp == (tgt - gap) % 256
            assert int(pair["inputs", "observation", "state"][s][1]) == episode[s]
            assert int(pair["age"][s]) == gap
            got.add((episode[s], t_in_ep[s] + 1 - gap))
        # every (episode, t) with t + gap inside a completed episode appears exactly once
        expected, ended = set(), set()
        start = 0
        for s in range(r.shape[0]):
            if done[s]:
                length = s - start + 1
                expected |= {(episode[s], t) for t in range(length - gap + 1)}
                ended.add(episode[s])
                start = s + 1
        assert {e for e in got if e[0] in ended} == expected
        n_valid = sum(valid[s] for s in range(r.shape[0]) if episode[s] in ended)
        assert n_valid == len(expected)  # no duplicates
        assert sum(done) >= 2


def test_validity_requires_acceptance_at_t():
    n, gap = 3, 2
    env = make_env(n, gap, gate=RollingQuantileGate(n, mode="fixed", threshold=0.5))
    torch.manual_seed(1)

    def policy(td):
        td.set("action", env.action_spec.rand())
        td.set(K.ACTION_VARIANCE_KEY, torch.rand(n))
        return td

    roll = env.rollout(40, policy, break_when_any_done=False)
    for i in range(n):
        r = roll[i]
        acc = r["next", "t3vf", "accept"].tolist()
        episode = r[K.STATE_KEY][:, 1].long().tolist()
        valid = r["next", "t3vf", "pair", "valid"].tolist()
        for s in range(r.shape[0]):
            t = s + 1 - gap
            same = t >= 0 and episode[t] == episode[s] and not bool(r["next", "done"][t])
            assert valid[s] == (same and acc[t]), (i, s)


def test_no_env_call_and_missing_keys_store_zeros():
    spec = {K.IMAGE_KEY: Unbounded((2,), dtype=torch.uint8), K.STATE_KEY: Unbounded((1,))}
    p = DelayedPairing(2, gap=1, input_keys=[K.IMAGE_KEY, K.STATE_KEY], input_specs=spec, accept_key=None)
    td = TensorDict({K.IMAGE_KEY: torch.ones(2, 2, dtype=torch.uint8),
                     ("next",) + K.IMAGE_KEY: torch.full((2, 2), 7, dtype=torch.uint8)}, [2])
    pair = p(td)["next", "t3vf", "pair"]
    assert pair["valid"].all() and (pair["inputs", "observation", "state"] == 0).all()
    assert (pair["target_image"] == 7).all()


def test_specs_single_and_serial():
    single = TransformedEnv(CountingVLAEnv(), Compose(TokenizeInstruction(), AdaptationSlot(), RollingQuantileGate(), DelayedPairing()))
    check_env_specs(single)
    check_env_specs(make_env(3, 4, gate=RollingQuantileGate(3)))


def test_state_dict_round_trip_before_attach():
    env = make_env(3, 2, accept_key=None)
    env.rollout(5, break_when_any_done=False)
    pairing = env.transform[-1]
    fresh = DelayedPairing(3, gap=2, accept_key=None)
    fresh.load_state_dict(pairing.state_dict())
    for key in pairing.input_keys:
        assert torch.equal(fresh.ring(key), pairing.ring(key))
    assert torch.equal(fresh.filled, pairing.filled)


def test_spec_missing_for_policy_key():
    env = TransformedEnv(CountingVLAEnv(), DelayedPairing(input_keys=[K.PREFIX_CACHE_KEY]))
    with pytest.raises(KeyError, match="prefix_cache"):
        _ = env.observation_spec


@pytest.mark.parametrize("kwargs, match", [(dict(gap=0), "gap=0"), (dict(num_envs=-1), "num_envs=-1"),
                                           (dict(input_keys=[]), "input_keys")])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DelayedPairing(**kwargs)
