"""FiniteCheck: NaN/inf observations and actions refused on the env, naming the env and the key."""

import functools
import pickle

import pytest
import torch
from mocks import CountingVLAEnv, TinyBackbone
from tensordict import TensorDict
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from t3vf_rl import keys as K
from t3vf_rl.transforms import AdaptationSlot, FiniteCheck, NonFiniteError
from t3vf_rl.ttt.recipe import make_t3vf_env


class BadStateEnv(CountingVLAEnv):
    """A CountingVLAEnv whose state turns to ``value`` from step ``at`` (``at=0``: at the reset); counts steps."""

    def __init__(self, value=float("nan"), at=2, **kwargs):
        super().__init__(**kwargs)
        self.value, self.at, self.stepped = value, at, 0

    def _obs(self):
        out = super()._obs()
        if self.t >= self.at:
            out.set(K.STATE_KEY, out.get(K.STATE_KEY) * 0 + self.value)
        return out

    def _step(self, tensordict):
        self.stepped += 1
        return super()._step(tensordict)


def _env(*bad, check=None):
    """A SerialEnv of 3 envs; env i bad as ``bad[i]`` (kwargs of BadStateEnv, or None: always finite)."""
    makers = [(lambda kw=kw: BadStateEnv(**kw)) if kw is not None else (lambda: BadStateEnv(at=10**9))
              for kw in bad]
    return TransformedEnv(SerialEnv(len(makers), makers), Compose(check or FiniteCheck(), AdaptationSlot(len(makers))))


def test_finite_data_passes_unchanged_and_specs_hold():
    check_env_specs(_env(None, None, None))
    env = _env(None, None, None)
    plain = TransformedEnv(SerialEnv(3, lambda: BadStateEnv(at=10**9)), AdaptationSlot(3))
    torch.manual_seed(0)
    a = env.rollout(5, break_when_any_done=False)
    torch.manual_seed(0)
    b = plain.rollout(5, break_when_any_done=False)
    # same env, same seed, same calls: the check only reads, so every value is bit-identical
    assert (a == b).all()


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_observation_after_a_step_names_env_episode_and_key(value):
    env = _env(None, {"value": value, "at": 2}, None)
    with pytest.raises(NonFiniteError, match=r"env 1 \(episode id 0\): non-finite observation "
                                             r"\('observation', 'state'\) \(NaN or inf\) from the env at a step") as err:
        env.rollout(5, break_when_any_done=False)
    assert (err.value.env, err.value.episode_id, err.value.key) == (1, 0, K.STATE_KEY)
    assert isinstance(err.value, ValueError)


def test_observation_at_reset_is_refused():
    env = _env(None, None, {"at": 0})
    with pytest.raises(NonFiniteError, match=r"env 2 \(episode id 0\).*at a reset"):
        env.reset()


def test_nan_action_is_refused_before_any_env_steps():
    env = _env(None, None, None)
    td = env.rand_action(env.reset())
    td["action"][2, 1] = float("nan")
    with pytest.raises(NonFiniteError, match=r"env 2 \(episode id 0\): the policy's action 'action' is non-finite "
                                             r"\(observations: \('observation', 'state'\) max \|x\| = 0\)"):
        env.step(td)
    assert [e.stepped for e in env.base_env._envs] == [0, 0, 0]  # not one env stepped, not only env 2


def test_integer_and_unlisted_keys_are_not_checked():
    # a finite 1e30 is not refused here (the backbone refuses what overflows), nor an unlisted key
    env = _env({"value": 1e30, "at": 0}, None, None)
    env.rollout(2, break_when_any_done=False)
    only_image = _env({"at": 0}, None, None, check=FiniteCheck(observation_keys=[K.IMAGE_KEY]))
    only_image.rollout(2, break_when_any_done=False)


def test_parallel_env_and_standalone_call():
    makers = [functools.partial(BadStateEnv, at=10**9), functools.partial(BadStateEnv, at=1)]
    env = TransformedEnv(ParallelEnv(2, makers, mp_start_method="fork"), FiniteCheck())
    try:
        with pytest.raises(NonFiniteError, match="env 1 "):
            env.rollout(3, break_when_any_done=False)
    finally:
        env.close()
    td = TensorDict({K.STATE_KEY: torch.tensor([[0.0], [float("nan")]])}, [2])
    with pytest.raises(NonFiniteError, match=r"env 1 \(episode id -1\).*at a forward"):
        FiniteCheck()(td)


def test_make_t3vf_env_checks_by_default_and_opts_out():
    def base():
        return SerialEnv(2, [lambda: BadStateEnv(at=10**9), lambda: BadStateEnv(at=1)])

    env = make_t3vf_env(base(), TinyBackbone(num_slots=2), num_envs=2, gap=2)
    assert isinstance(env.transform[0], FiniteCheck)
    with pytest.raises(NonFiniteError, match="env 1 "):
        env.rollout(3, break_when_any_done=False)
    off = make_t3vf_env(base(), TinyBackbone(num_slots=2), num_envs=2, gap=2, check_finite=False)
    assert not any(isinstance(t, FiniteCheck) for t in off.transform)
    off.rollout(3, break_when_any_done=False)  # the opt-out: the NaN state goes through


def test_error_pickles_with_its_attributes():
    err = NonFiniteError("env 1 (episode id 4): x", env=1, episode_id=4, key=K.STATE_KEY)
    back = pickle.loads(pickle.dumps(err))
    assert (str(back), back.env, back.episode_id, back.key) == (str(err), 1, 4, K.STATE_KEY)
