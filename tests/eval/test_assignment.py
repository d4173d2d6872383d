"""``--assignment``: a shared episode queue gives the fixed lists' per-episode results with fewer idle env steps."""

import pytest
import torch

from eval.fakes import FakeListEnv, FakeSuite, tiny_backbone
from t3vf_rl.cli.eval import config_from_args
from t3vf_rl.envs.queue import EpisodeQueue
from t3vf_rl.eval.config import ConfigError, EvalConfig
from t3vf_rl.eval.runner import RecordStore, evaluate, shares_episodes
from t3vf_rl.eval.seeding import EpisodeNoise

FIELDS = ("success", "steps", "updates", "accept_rate")


def _run(tmp_path, name, eps, suite=None, stop_after=None, **kw):
    cfg = EvalConfig(suite="x", checkpoint="x", videos=0, **{"batch_size": 2, **kw}).validate()
    store = RecordStore(tmp_path / f"{name}.jsonl")
    before = FakeListEnv.steps_taken
    evaluate(cfg, eps, suite=suite or FakeSuite(), backbone=tiny_backbone(), store=store, stop_after=stop_after)
    return store, FakeListEnv.steps_taken - before


def _same(a, b):
    assert set(a.records) == set(b.records)
    for k, r in b.records.items():
        assert [a.records[k][f] for f in FIELDS] == [r[f] for f in FIELDS], k
        if r["ttt_loss"] is not None:  # other batch partners: float rounding only
            assert a.records[k]["ttt_loss"] == pytest.approx(r["ttt_loss"], rel=1e-5), k


def test_shared_queue_matches_fixed_lists_with_fewer_env_steps(tmp_path):
    eps = FakeSuite().episodes("eval")[:13]
    kw = {"methods": ("base", "ttt", "t3vf"), "num_envs": 4}
    static, static_steps = _run(tmp_path, "static", eps, assignment="static", **kw)
    shared, shared_steps = _run(tmp_path, "shared", eps, assignment="shared", **kw)
    assert len(shared) == len(static) == 39
    _same(shared, static)
    useful = sum(r["steps"] for r in static.records.values())
    # fixed lists: envs whose episodes ended early replay idle until the longest list is done
    assert useful < shared_steps < static_steps, (useful, shared_steps, static_steps)
    envs = {r["env"] for r in shared.records.values()}
    assert envs == {0, 1, 2, 3}


def test_auto_is_shared_only_where_results_cannot_depend_on_it():
    suite = FakeSuite()
    assert shares_episodes(EvalConfig().validate(), suite)
    assert not shares_episodes(EvalConfig(reset_policy="never").validate(), suite)
    assert not shares_episodes(EvalConfig(assignment="static").validate(), suite)

    class ListsOnly(FakeSuite):
        shares_episodes = False

    assert not shares_episodes(EvalConfig().validate(), ListsOnly())
    with pytest.raises(ConfigError, match="--assignment: got 'shared' but suite"):
        shares_episodes(EvalConfig(assignment="shared").validate(), ListsOnly())
    with pytest.raises(ConfigError, match="--assignment: got 'shared' with --reset-policy never"):
        config_from_args(["--assignment", "shared", "--reset-policy", "never"])
    with pytest.raises(ConfigError, match="--assignment: invalid value 'dynamic'"):
        config_from_args(["--assignment", "dynamic"])


def test_shared_queue_resumes_without_loss_or_duplicates(tmp_path):
    eps = FakeSuite().episodes("eval")[:10]
    kw = {"methods": ("base", "t3vf"), "num_envs": 3, "assignment": "shared"}
    full, _ = _run(tmp_path, "full", eps, **kw)
    part, _ = _run(tmp_path, "part", eps, stop_after=7, **kw)
    assert len(part) == 7
    resumed, _ = _run(tmp_path, "part", eps, **kw)  # same file: the stored episodes are skipped
    assert len(resumed) == 20
    _same(resumed, full)


def test_episode_noise_shared_seeds_equal_per_env_rows():
    seeds = torch.tensor([5, 6, 7, 8])
    td = {"ids": torch.tensor([[2], [0], [-1]]), "t": torch.tensor([[3], [1], [4]])}
    from tensordict import TensorDict

    batch = TensorDict({("t3vf", "episode_id"): td["ids"], "step_count": td["t"]}, [3])
    shared = EpisodeNoise(seeds, num_samples=2, flat_dim=3)(batch.clone())["t3vf", "action_noise"]
    rows = EpisodeNoise(seeds.expand(3, -1), num_samples=2, flat_dim=3)(batch.clone())["t3vf", "action_noise"]
    torch.testing.assert_close(shared, rows, rtol=0, atol=0)  # element-wise hash_normal: bitwise in any layout
    with pytest.raises(ValueError, match="seeds must be"):
        EpisodeNoise(torch.zeros(2, 2, 2, dtype=torch.long), num_samples=2, flat_dim=3)


def test_tabletop_envs_share_a_queue():
    from t3vf_rl.envs import EpisodeSpec, TabletopEnv

    specs = [EpisodeSpec("lift_red", "light", 1, seed=s) for s in range(3)]
    queue = EpisodeQueue(specs)
    view = queue.view()
    a, b = TabletopEnv(episodes=view), TabletopEnv(episodes=view)
    try:
        ids = [int(env.reset()["t3vf", "episode_id"]) for env in (a, b, a, b)]
        assert ids == [0, 1, 2, -1]  # whoever resets next takes the next spec; then replays, uncounted
        assert view.taken == 3 and queue.remaining == 0
        assert b.episode_spec == specs[-1]
    finally:
        a.close()
        b.close()


def test_env_processes_match_the_in_process_run(tmp_path):
    eps = FakeSuite().episodes("eval")[:6]
    kw = {"methods": ("base", "t3vf"), "num_envs": 2}
    ref, _ = _run(tmp_path, "serial", eps, **kw)
    got, _ = _run(tmp_path, "procs", eps, env_processes=True, **kw)  # TorchRL ParallelEnv, forkserver start
    assert len(got) == 12
    _same(got, ref)
    with pytest.raises(ConfigError, match="--assignment: got 'shared' with --env-processes"):
        config_from_args(["--env-processes", "--assignment", "shared"])
    # groups in threads, each group's envs in worker processes: a group's env steps beside another's forward
    both, _ = _run(tmp_path, "procs-overlap", eps, env_processes=True, overlap=2, **kw)
    _same(both, ref)
