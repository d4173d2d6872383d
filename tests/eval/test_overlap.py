"""``--overlap``: env groups stepped concurrently give the in-process run's per-episode results."""

import pytest

from eval.fakes import FakeSuite, tiny_backbone
from t3vf_rl.cli.eval import config_from_args
from t3vf_rl.eval.config import ConfigError, EvalConfig
from t3vf_rl.eval.runner import RecordStore, evaluate


def _run(tmp_path, name, suite, backbone, eps, **kw):
    cfg = EvalConfig(suite="x", checkpoint="x", videos=0, **{"batch_size": 2, **kw}).validate()
    store = RecordStore(tmp_path / f"{name}.jsonl")
    evaluate(cfg, eps, suite=suite, backbone=backbone, store=store)
    return store


def _assert_same(store, ref, fields=("success", "steps", "updates", "accept_rate")):
    assert set(store.records) == set(ref.records)
    for k, r in ref.records.items():
        got = store.records[k]
        assert [got[f] for f in fields] == [r[f] for f in fields], k
        if r["ttt_loss"] is None:
            assert got["ttt_loss"] is None
        else:  # other batch partners in the forward: float rounding only
            assert got["ttt_loss"] == pytest.approx(r["ttt_loss"], rel=1e-5), k


@pytest.mark.parametrize("assignment", ["auto", "static"])
@pytest.mark.parametrize("groups", [2, 3])
def test_overlapped_groups_match_the_serial_run(tmp_path, groups, assignment):
    eps = FakeSuite().episodes("eval")[:14]
    kw = {"methods": ("base", "ttt", "t3vf"), "num_envs": 6, "assignment": assignment}
    ref = _run(tmp_path, "serial", FakeSuite(), tiny_backbone(), eps, **kw)
    got = _run(tmp_path, f"overlap{groups}", FakeSuite(), tiny_backbone(), eps, overlap=groups, **kw)
    assert len(got) == 42
    # fixed lists: also the same env (slot) per episode; a shared queue hands episodes to whichever is free
    _assert_same(got, ref, fields=("success", "steps", "updates", "accept_rate")
                 + (("env",) if assignment == "static" else ()))


def test_overlap_is_validated():
    with pytest.raises(ConfigError, match="--overlap: got 1"):
        config_from_args(["--overlap", "1"])
    with pytest.raises(ConfigError, match="--overlap: got 4 groups for --num-envs 2"):
        config_from_args(["--overlap", "4", "--num-envs", "2"])


@pytest.mark.slow
def test_overlap_on_the_shipped_checkpoint(tmp_path):
    from t3vf_rl.eval.runner import TabletopSuite, load_backbone, select_episodes

    suite = TabletopSuite()
    eps = select_episodes(suite.episodes("eval"), per_dimension=1)
    backbone = load_backbone("tabletop-perturbed")
    kw = {"methods": ("base", "t3vf"), "num_envs": 4, "batch_size": 4}
    ref = _run(tmp_path, "serial", suite, backbone, eps, **kw)
    got = _run(tmp_path, "overlap", suite, backbone, eps, overlap=2, **kw)
    _assert_same(got, ref)
