"""``--env-backend batched``: one ``BatchedTabletopEnv`` gives the per-episode results of the ``SerialEnv``."""

import pytest
from mocks import TinyBackbone

from eval.fakes import FakeSuite, tiny_backbone
from t3vf_rl.cli.eval import config_from_args
from t3vf_rl.eval.config import ConfigError, EvalConfig
from t3vf_rl.eval.runner import RecordStore, TabletopSuite, evaluate

FIELDS = ("success", "steps", "updates", "accept_rate", "env")


def _run(tmp_path, name, eps, **kw):
    cfg = EvalConfig(suite="x", checkpoint="x", videos=0, batch_size=2, **kw).validate()
    store = RecordStore(tmp_path / f"{name}.jsonl")
    # a tabletop-shaped tiny backbone (4-D state and action, any image size): the full T3VF transforms
    backbone = TinyBackbone(num_slots=1, num_samples=5, action_dim=4, state_dim=4, seed=0)
    evaluate(cfg, eps, suite=TabletopSuite(), backbone=backbone, store=store)
    return store.records


@pytest.mark.parametrize("assignment", ["shared", pytest.param("static", marks=pytest.mark.slow)])
def test_batched_env_gives_the_serial_envs_per_episode_results(tmp_path, assignment):
    # 4 short episodes (lift_red: horizon 40) over several perturbations, a layout one among them
    eps = [e for e in TabletopSuite().episodes("eval") if e.task == "lift_red"]
    eps = [next(e for e in eps if e.dimension == d) for d in ("camera", "noise", "layout", "light")]
    kw = {"methods": ("base", "t3vf"), "num_envs": 2, "assignment": assignment}
    ref = _run(tmp_path, "serial", eps, **kw)
    got = _run(tmp_path, "batched", eps, env_backend="batched", **kw)
    assert len(got) == len(ref) == 8
    assert set(got) == set(ref)
    for k, r in ref.items():
        assert [got[k][f] for f in FIELDS] == [r[f] for f in FIELDS], k
        if r["ttt_loss"] is not None:
            assert got[k]["ttt_loss"] == pytest.approx(r["ttt_loss"], rel=1e-5), k
    assert any(r["updates"] for r in ref.values())  # t3vf adapted: the comparison covers the TTT path


def test_env_backend_is_validated(tmp_path):
    assert config_from_args([]).env_backend == "serial"
    with pytest.raises(ConfigError, match="--env-backend: got 'batched' with --env-processes"):
        config_from_args(["--env-backend", "batched", "--env-processes"])
    with pytest.raises(ConfigError, match="--env-backend: invalid value 'parallel'"):
        config_from_args(["--env-backend", "parallel"])
    cfg = EvalConfig(suite="x", checkpoint="x", videos=0, batch_size=2, env_backend="batched").validate()
    eps = FakeSuite().episodes("eval")[:2]
    with pytest.raises(ConfigError, match="suite 'fake' has no batched env"):
        evaluate(cfg, eps, suite=FakeSuite(), backbone=tiny_backbone(), store=RecordStore(tmp_path / "e.jsonl"))
