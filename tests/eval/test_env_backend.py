"""``--env-backend batched``: one ``BatchedTabletopEnv`` gives the per-episode results of the ``SerialEnv``."""

import pytest

from eval.backend_runs import FIELDS, lift_red_episodes, run_eval
from eval.fakes import FakeSuite, tiny_backbone
from t3vf_rl.cli.eval import config_from_args
from t3vf_rl.eval.config import ConfigError, EvalConfig
from t3vf_rl.eval.method_run import env_backend_of
from t3vf_rl.eval.runner import RecordStore, evaluate
from t3vf_rl.eval.suites import load_suite


@pytest.mark.parametrize("assignment", ["shared", pytest.param("static", marks=pytest.mark.slow)])
def test_batched_env_gives_the_serial_envs_per_episode_results(tmp_path, assignment):
    eps = lift_red_episodes()
    kw = {"methods": ("base", "t3vf"), "num_envs": 2, "assignment": assignment}
    ref = run_eval(tmp_path, "serial", eps, **kw)
    got = run_eval(tmp_path, "batched", eps, env_backend="batched", **kw)
    assert len(got) == len(ref) == 8
    assert set(got) == set(ref)
    for k, r in ref.items():
        assert [got[k][f] for f in FIELDS] == [r[f] for f in FIELDS], k
        if r["ttt_loss"] is not None:
            assert got[k]["ttt_loss"] == pytest.approx(r["ttt_loss"], rel=1e-5), k
    assert any(r["updates"] for r in ref.values())  # t3vf adapted: the comparison covers the TTT path


def test_env_backend_is_validated(tmp_path):
    assert config_from_args([]).env_backend == "auto"
    auto = config_from_args([])
    assert env_backend_of(auto, FakeSuite()) == "serial"  # the fake suite offers no batched env
    assert env_backend_of(auto, load_suite("tabletop")) == "batched"
    assert env_backend_of(config_from_args(["--env-processes"]), load_suite("tabletop")) == "serial"
    with pytest.raises(ConfigError, match="--env-backend: got 'batched' with --env-processes"):
        config_from_args(["--env-backend", "batched", "--env-processes"])
    with pytest.raises(ConfigError, match="--env-backend: invalid value 'parallel'"):
        config_from_args(["--env-backend", "parallel"])
    cfg = EvalConfig(suite="x", checkpoint="x", videos=0, batch_size=2, env_backend="batched").validate()
    eps = FakeSuite().episodes("eval")[:2]
    with pytest.raises(ConfigError, match="suite 'fake' has no batched env"):
        evaluate(cfg, eps, suite=FakeSuite(), backbone=tiny_backbone(), store=RecordStore(tmp_path / "e.jsonl"))
