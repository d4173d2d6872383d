"""``--env-backend process``: each env group's simulations in one worker process give the in-process results."""

import functools

import pytest
import torch

from eval.backend_runs import FIELDS, lift_red_episodes, run_eval
from eval.fakes import FakeSuite, tiny_backbone
from t3vf_rl.cli.eval import config_from_args
from t3vf_rl.eval.config import ConfigError, EvalConfig
from t3vf_rl.eval.runner import RecordStore, evaluate


def _assert_same(got, ref):
    assert set(got) == set(ref)
    for k, r in ref.items():
        assert [got[k][f] for f in FIELDS] == [r[f] for f in FIELDS], k
        if r["ttt_loss"] is not None:  # other batch partners in the forward: float rounding only
            assert got[k]["ttt_loss"] == pytest.approx(r["ttt_loss"], rel=1e-5), k


@pytest.mark.parametrize("groups", [2, pytest.param(0, marks=pytest.mark.slow)])
def test_group_worker_processes_give_the_in_process_results(tmp_path, monkeypatch, groups):
    from t3vf_rl.envs.process_env import ProcessEnv

    workers = []
    init = ProcessEnv.__init__

    def counted(self, *args, **kwargs):
        workers.append(self)
        init(self, *args, **kwargs)

    monkeypatch.setattr(ProcessEnv, "__init__", counted)
    eps = lift_red_episodes()
    kw = {"methods": ("base", "t3vf"), "num_envs": 4}
    ref = run_eval(tmp_path, "serial", eps, assignment="static", **kw)
    # 2 groups of 2 envs per method, each group's 2 simulations in one worker process (0: groups from the cores)
    got = run_eval(tmp_path, "process", eps, env_backend="process", overlap=groups, **kw)
    assert len(got) == len(ref) == 8
    assert len(workers) == 2 * (groups or EvalConfig(num_envs=4, env_backend="process").env_groups())
    assert all(w.batch_size == (4 // (groups or len(workers) // 2),) and w.is_closed for w in workers)
    _assert_same(got, ref)
    assert any(r["updates"] for r in ref.values())  # t3vf adapted: the comparison covers the TTT path


def test_process_env_forwards_the_batched_env():
    from t3vf_rl.envs import BatchedTabletopEnv, get_episode_set
    from t3vf_rl.envs.process_env import ProcessEnv, WorkerError
    from t3vf_rl.eval.method_run import forkserver_start

    eps = get_episode_set("eval")[:4]
    make = functools.partial(BatchedTabletopEnv, 2, env_episodes=[eps[0::2], eps[1::2]])
    env, ref = ProcessEnv(make, start_method=forkserver_start()), make()
    try:
        assert env.batch_size == ref.batch_size and env.full_observation_spec == ref.full_observation_spec
        outs = []
        for e in (env, ref):
            e.set_seed(3)
            torch.manual_seed(0)  # the same random actions
            outs.append(e.rollout(45, break_when_any_done=False))  # past lift_red's horizon: a partial reset
        a, b = outs
        for k in b.keys(True, True):
            if "language_instruction" not in (k if isinstance(k, tuple) else (k,)):
                assert torch.equal(a.get(k), b.get(k)), k
        assert a["next", "language_instruction"].tolist() == b["next", "language_instruction"].tolist()
        with pytest.raises(WorkerError, match="in the env worker"):  # the worker's error, and it keeps serving
            env._step(a[:, 0].exclude("action"))
        assert env.rand_step()["next", "observation", "image"].shape == (2, 3, 64, 64)
    finally:
        env.close()
        ref.close()
    with pytest.raises(WorkerError, match="closed"):
        env._step(a[:, 0])


def test_env_backend_process_is_validated(tmp_path):
    with pytest.raises(ConfigError, match="--assignment: got 'shared' with --env-backend process"):
        config_from_args(["--env-backend", "process", "--assignment", "shared"])
    with pytest.raises(ConfigError, match="--env-backend: got 'process' with --env-processes"):
        config_from_args(["--env-backend", "process", "--env-processes"])
    with pytest.raises(ConfigError, match="--env-backend: got 'process' with --methods oracle"):
        config_from_args(["--env-backend", "process", "--methods", "base", "oracle"])
    with pytest.raises(ConfigError, match="--overlap: got 4 groups for --num-envs 2"):
        config_from_args(["--env-backend", "process", "--overlap", "4", "--num-envs", "2"])
    assert config_from_args(["--env-backend", "process", "--num-envs", "8"]).env_groups(cores=3) == 3
    cfg = EvalConfig(suite="x", checkpoint="x", videos=0, batch_size=2, env_backend="process").validate()
    eps = FakeSuite().episodes("eval")[:2]
    with pytest.raises(ConfigError, match="got 'process', but suite 'fake' has no batched env"):
        evaluate(cfg, eps, suite=FakeSuite(), backbone=tiny_backbone(), store=RecordStore(tmp_path / "e.jsonl"))
