"""``BatchedTabletopEnv``: TorchRL's env contract, and the results of a ``SerialEnv`` of ``TabletopEnv``s."""


import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from t3vf_rl import keys as K
from t3vf_rl.envs import (
    BatchedTabletopEnv,
    EpisodeQueue,
    EpisodeSpec,
    ScriptedExpert,
    TabletopEnv,
    expert_actions,
    find_sims,
    get_episode_set,
)

# short-horizon tasks the expert solves in ~20-40 steps, one with sensor noise, one a layout
# episode (another compiled structure), so the shared renderers draw more than one model
EPISODES = [
    EpisodeSpec("lift_red", "clean", 0, seed=1),
    EpisodeSpec("lift_red", "noise", 3, seed=2),
    EpisodeSpec("lift_red", "light", 2, seed=3),
    EpisodeSpec("lift_red", "layout", 3, seed=4),
]
ENV_EPISODES = [EPISODES[0::2], EPISODES[1::2]]


def _serial(env_episodes) -> SerialEnv:
    return SerialEnv(len(env_episodes), TabletopEnv, create_env_kwargs=[{"episodes": e} for e in env_episodes])


def _expert_actions(steps: int) -> torch.Tensor:
    """The expert's actions over a SerialEnv run of ENV_EPISODES: fixed actions for both envs."""
    env = _serial(ENV_EPISODES)
    try:
        td = env.rollout(steps, ScriptedExpert(env), break_when_any_done=False)
    finally:
        env.close()
    return td[K.ACTION_KEY]


def _replay(env, actions: torch.Tensor) -> TensorDict:
    it = iter(actions.unbind(1))  # a rollout is [N, T]
    try:
        return env.rollout(actions.shape[1], lambda td: td.set(K.ACTION_KEY, next(it)), break_when_any_done=False)
    finally:
        env.close()


def test_specs_pass_check_env_specs_and_equal_the_serial_env():
    env = BatchedTabletopEnv(3, "lift_red", seed=0)
    ref = SerialEnv(3, lambda: TabletopEnv("lift_red"))
    try:
        check_env_specs(env, seed=0)
        assert env.batch_size == ref.batch_size == torch.Size([3])
        for name in ("full_observation_spec", "full_action_spec", "full_reward_spec", "full_done_spec"):
            assert getattr(env, name) == getattr(ref, name), name
    finally:
        env.close()
        ref.close(raise_if_closed=False)


def test_a_rollout_equals_the_serial_env_with_the_same_episodes():
    actions = _expert_actions(70)  # long enough that each env ends an episode and resets into its next
    ref = _replay(_serial(ENV_EPISODES), actions)
    env = BatchedTabletopEnv(2, env_episodes=ENV_EPISODES)
    got = _replay(env, actions)
    assert env.renderers.builds == 2  # one renderer for the clean structure, one for the layout's, not 4
    for key in ref.keys(True, True):
        a, b = ref.get(key), got.get(key)
        if key[-1] == "state":  # the same MuJoCo calls, but do not rely on bit-equal floats
            torch.testing.assert_close(b, a, rtol=0, atol=1e-6)
        else:  # images: the same renderer code, uint8; flags, rewards, ids
            assert b.dtype == a.dtype and torch.equal(a, b), key
    assert got[K.INSTRUCTION_KEY].tolist() == ref[K.INSTRUCTION_KEY].tolist()
    # each env solved both its episodes (reward on the success step), then held still with id -1
    success = got["next", K.SUCCESS_KEY].squeeze(-1)
    assert success.sum(1).tolist() == [2, 2]
    assert torch.equal(got["next", "reward"].squeeze(-1), success.float())
    for ids in got["next", K.EPISODE_ID_KEY].squeeze(-1):
        assert torch.unique_consecutive(ids).tolist() == [0, 1, -1]


def test_partial_reset_resets_only_the_masked_envs_which_take_their_next_episode():
    queue = EpisodeQueue(EPISODES[:3])
    env = BatchedTabletopEnv(2, episodes=queue.view())  # one queue shared by both envs
    try:
        td = env.reset()
        assert td[K.EPISODE_ID_KEY].flatten().tolist() == [0, 1]
        td = env.step(td.set(K.ACTION_KEY, expert_actions(env)))["next"]
        before = td.clone()
        td.set("_reset", torch.tensor([[False], [True]]))
        out = env.reset(td)
        assert out[K.EPISODE_ID_KEY].flatten().tolist() == [0, 2]  # env 1 took the queue's next
        assert env.episode_specs == [EPISODES[0], EPISODES[2]]
        assert torch.equal(out[K.IMAGE_KEY][0], before[K.IMAGE_KEY][0])  # env 0 untouched
        assert torch.equal(out[K.STATE_KEY][0], before[K.STATE_KEY][0])
        fresh = BatchedTabletopEnv(1, episodes=[EPISODES[2]])
        try:  # env 1 is at the start of its new episode, as a fresh env would be
            assert torch.equal(out[K.IMAGE_KEY][1], fresh.reset()[K.IMAGE_KEY][0])
        finally:
            fresh.close()
        # the queue is empty: the next reset of env 0 replays its last spec with id -1 and holds still
        out = env.reset(out.set("_reset", torch.tensor([[True], [False]])))
        assert out[K.EPISODE_ID_KEY].flatten().tolist() == [-1, 2]
        held = out[K.IMAGE_KEY][0].clone()
        nxt = env.step(out.set(K.ACTION_KEY, torch.ones(2, 4)))["next"]
        assert torch.equal(nxt[K.IMAGE_KEY][0], held) and not nxt["done"].any()
        assert not torch.equal(nxt[K.IMAGE_KEY][1], out[K.IMAGE_KEY][1])  # env 1 moved
    finally:
        env.close()


def test_set_episodes_per_env_and_for_all():
    env = BatchedTabletopEnv(2)
    try:
        env.set_episodes([EPISODES[1]], env=1)
        env.set_episodes([EPISODES[2]], env=0)
        assert env.reset()[K.EPISODE_ID_KEY].flatten().tolist() == [0, 0]
        assert env.episode_specs == [EPISODES[2], EPISODES[1]]
        env.set_episodes("clean")
        env.reset()
        assert env.episode_specs == [get_episode_set("clean")[0]] * 2
        with pytest.raises(TypeError, match=r"episodes\[0\] must be an EpisodeSpec"):
            env.set_episodes(["lift_red"], env=0)
        with pytest.raises(ValueError, match="env_episodes has 1 entries for 2 envs"):
            BatchedTabletopEnv(2, env_episodes=[EPISODES])
    finally:
        env.close()


def test_the_expert_reads_the_batched_env_inside_a_transformed_env():
    from torchrl.envs import StepCounter

    env = TransformedEnv(BatchedTabletopEnv(2, "lift_red", seed=0), StepCounter())
    try:
        assert find_sims(env) == env.base_env.sims
        td = env.rollout(60, ScriptedExpert(env), break_when_any_done=False)
        assert td["next", K.SUCCESS_KEY].any(1).all()  # both envs solved lift_red
    finally:
        env.close()


def test_free_running_seeds_follow_the_serial_env_seed_chain():
    env, ref = BatchedTabletopEnv(2, "lift_red"), SerialEnv(2, lambda: TabletopEnv("lift_red"))
    try:
        assert env.set_seed(5) == ref.set_seed(5)
        env.reset()
        ref.reset()
        assert env.episode_specs == [e.episode_spec for e in ref._envs]
    finally:
        env.close()
        ref.close(raise_if_closed=False)


def test_a_shared_renderer_draws_each_sims_own_model_even_after_eviction():
    from t3vf_rl.envs import TabletopSim
    from t3vf_rl.envs.render import RendererCache

    cache = RendererCache(64, 64, capacity=1)  # two structures, one slot: each render may remake one
    shared = [TabletopSim(renderers=cache) for _ in range(2)]
    own = [TabletopSim() for _ in range(2)]
    try:
        for spec in (EPISODES[2], EPISODES[3], EPISODES[1]):  # light, then layout beside it, then noise
            for a, b, s in zip(shared, own, (spec, EPISODES[0]), strict=True):
                assert (a.reset(s)["image"] == b.reset(s)["image"]).all()
            for a, b in zip(shared, own, strict=True):
                assert (a.step([0.5, 0, -0.5, 1])[0]["image"] == b.step([0.5, 0, -0.5, 1])[0]["image"]).all()
        assert len(cache) == 1 and cache.builds > 2
        with pytest.raises(ValueError, match="renderers make 64x64 images, this sim 32x32"):
            TabletopSim(image_size=32, renderers=cache)
    finally:
        for s in shared + own:
            s.close()
        cache.close()
