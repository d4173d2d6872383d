"""Bad input fails with errors naming the argument and the value."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from t3vf_rl import keys
from t3vf_rl.envs import TASKS, EpisodeSpec, TabletopEnv, get_episode_set, get_task


def test_unknown_task_did_you_mean():
    with pytest.raises(ValueError, match=r"Unknown task 'lift_rad'.*Did you mean \['lift_red'\]"):
        get_task("lift_rad")
    with pytest.raises(ValueError, match="Unknown task"):
        TabletopEnv("push_red")
    with pytest.raises(ValueError, match="Unknown task"):
        EpisodeSpec("nope")


def test_unknown_dimension_did_you_mean():
    with pytest.raises(ValueError, match=r"Unknown dimension 'camra'.*Did you mean \['camera'\]"):
        EpisodeSpec("lift_red", "camra", 1, 0)
    with pytest.raises(ValueError, match="Unknown dimension 'lite'"):
        EpisodeSpec("lift_red", "camera+lite", 1, 0)


@pytest.mark.parametrize("level", [0, 6, -1])
def test_level_out_of_range(level):
    with pytest.raises(ValueError, match=f"level must be in 1-5.*level={level}"):
        EpisodeSpec("lift_red", "camera", level, 0)
    with pytest.raises(ValueError, match="level must be 0 for dimension='clean'"):
        EpisodeSpec("lift_red", "clean", 3, 0)


def test_nan_action_raises_and_out_of_bounds_clips(sim):
    sim.reset(EpisodeSpec("lift_red"))
    with pytest.raises(ValueError, match="action must be finite.*nan"):
        sim.step([0.0, np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="action must have 4 elements"):
        sim.step([0.0, 0.0])
    sim.reset(EpisodeSpec("lift_red"))
    big = sim.step([50.0, 0, 0, 0])[0]["state"]
    sim.reset(EpisodeSpec("lift_red"))
    one = sim.step([1.0, 0, 0, 0])[0]["state"]
    np.testing.assert_array_equal(big, one)  # clipped to the bound


def test_nan_action_torchrl_and_gym():
    env = TabletopEnv("lift_red", seed=0)
    td = env.reset().set(keys.ACTION_KEY, torch.tensor([float("nan"), 0, 0, 0]))
    with pytest.raises(ValueError, match="action must be finite"):
        env.step(td)
    genv = gym.make(TASKS["lift_red"].gym_id).unwrapped
    genv.reset(seed=0)
    with pytest.raises(ValueError, match="action must be finite"):
        genv.step(np.array([0, 0, np.inf, 0], np.float32))


def test_unknown_episode_set_did_you_mean():
    with pytest.raises(ValueError, match=r"Unknown episode set 'evl'.*Did you mean"):
        get_episode_set("evl")


def test_bad_constructor_args():
    with pytest.raises(ValueError, match="pool must be"):
        TabletopEnv("lift_red", pool="test")
    with pytest.raises(TypeError, match=r"episodes\[0\] must be an EpisodeSpec"):
        TabletopEnv(episodes=[("lift_red", "clean", 0, 0)])
