"""TorchRL and gymnasium API contracts."""

import gymnasium as gym
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs

from t3vf_rl import keys
from t3vf_rl.envs import TASKS, EpisodeSpec, ScriptedExpert, TabletopEnv, expert_actions


def test_check_env_specs_single():
    env = TabletopEnv("put_red_on_plate", seed=0)
    check_env_specs(env)
    td = env.reset()
    assert td[keys.IMAGE_KEY].shape == (3, 64, 64) and td[keys.IMAGE_KEY].dtype == torch.uint8
    assert td[keys.STATE_KEY].dtype == torch.float32 and td[keys.STATE_KEY].shape == (4,)
    assert td[keys.INSTRUCTION_KEY] == TASKS["put_red_on_plate"].instruction
    assert td[keys.SUCCESS_KEY].dtype == torch.bool and td[keys.SUCCESS_KEY].shape == (1,)
    assert td[keys.EPISODE_ID_KEY].tolist() == [-1]


def test_check_env_specs_serial_and_partial_reset():
    env = SerialEnv(2, lambda: TabletopEnv(None, image_size=32))
    check_env_specs(env)
    env.set_seed(0)
    td = env.reset()
    assert td[keys.IMAGE_KEY].shape == (2, 3, 32, 32)
    assert list(td[keys.INSTRUCTION_KEY]) and len(td[keys.INSTRUCTION_KEY]) == 2
    before = td[keys.STATE_KEY].clone()
    td.set(keys.ACTION_KEY, torch.ones(2, 4))
    td = env.step(td)["next"]
    reset = torch.tensor([[True], [False]])
    out = env.reset(td.set("_reset", reset))
    # env 0 restarted (back at its start pose), env 1 kept its stepped state
    assert not torch.equal(out[keys.STATE_KEY][1], before[1])
    env.close()


def test_expert_in_serial_env_succeeds():
    env = SerialEnv(2, lambda: TabletopEnv("lift_red", image_size=32))
    env.set_seed(1)
    policy = ScriptedExpert(env)
    td = env.rollout(40, policy, break_when_any_done=False)
    assert td["next", keys.SUCCESS_KEY].any(dim=1).all()
    assert expert_actions(env).shape == (2, 4)
    env.close()


def test_episode_list_and_episode_id():
    specs = [EpisodeSpec("lift_red", seed=s) for s in range(2)]
    env = TabletopEnv(episodes=specs)
    ids = [int(env.reset()[keys.EPISODE_ID_KEY]) for _ in range(3)]
    assert ids == [0, 1, -1] and env.episode_spec == specs[-1]
    env.set_episodes(specs[:1])
    assert int(env.reset()[keys.EPISODE_ID_KEY]) == 0


def test_terminated_on_success_truncated_at_horizon():
    env = TabletopEnv("lift_red", seed=0)
    td = env.rollout(100, ScriptedExpert(env))
    assert td[-1]["next", "terminated"].item() and td[-1]["next", "success"].item()
    assert td[-1]["next", "reward"].item() == 1.0
    td = env.reset()
    steps = 0
    while not td["done"].item() and steps < 100:
        td = env.step(td.set(keys.ACTION_KEY, torch.zeros(4)))["next"]
        steps += 1
    assert steps == TASKS["lift_red"].horizon
    assert td["truncated"].item() and not td["terminated"].item()


@pytest.mark.parametrize("task", ["put_red_on_plate"])
def test_gymnasium_checker(task):
    env = gym.make(TASKS[task].gym_id, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    obs, info = env.reset(seed=0, options={"dimension": "camera", "level": 2})
    assert obs["image"].shape == (64, 64, 3) and info["episode"].dimension == "camera"
    assert env.render().shape == (64, 64, 3)
    env.close()


def test_all_gym_ids_registered():
    for t in TASKS.values():
        assert t.gym_id in gym.registry
