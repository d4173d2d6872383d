"""Runner: episode selection/assignment, the resumable record store, fairness and batching invariance."""

import json

import pytest

from eval.fakes import FakeSuite, tiny_backbone
from t3vf_rl.eval.config import ConfigError, EvalConfig
from t3vf_rl.eval.runner import EvalEpisode, RecordStore, assign_episodes, evaluate, select_episodes


def _eps():
    return FakeSuite().episodes("eval")


def test_select_is_balanced_and_validated():
    sub = select_episodes(_eps(), per_dimension=4)
    assert len(sub) == 12
    robot = [e for e in sub if e.dimension == "robot"]
    assert {(e.task, e.level) for e in robot} == {("reach_a", 1), ("reach_a", 2), ("reach_b", 1), ("reach_b", 2)}
    assert len(select_episodes(_eps(), levels=[2], dimensions=["light"])) == 6
    with pytest.raises(ConfigError, match=r"--dimensions: invalid value 'lihgt'; did you mean 'light'"):
        select_episodes(_eps(), dimensions=["lihgt"])


def test_assign_round_robin():
    lists = assign_episodes(_eps()[:7], 3)
    assert [len(x) for x in lists] == [3, 2, 2]
    assert lists[1][0] is _eps()[1] or lists[1][0] == _eps()[1]


def test_record_store_drops_torn_line_and_duplicates(tmp_path):
    path = tmp_path / "episodes.jsonl"
    path.write_text(json.dumps({"method": "base", "key": "a"}) + "\n"
                    + json.dumps({"method": "base", "key": "a", "dup": 1}) + "\n"
                    + '{"method": "base", "ke')
    store = RecordStore(path)
    assert store.done() == {("base", "a")} and "dup" not in store.all()[0]
    store.append({"method": "t3vf", "key": "a"})
    lines = path.read_text().splitlines()
    assert [json.loads(x)["method"] for x in lines] == ["base", "base", "t3vf"]  # torn tail removed
    assert len(RecordStore(path)) == 2


def _run(tmp_path, name, **kw):
    cfg = EvalConfig(suite="eval.fakes:FakeSuite", checkpoint="x", batch_size=2, videos=0, **kw).validate()
    store = RecordStore(tmp_path / f"{name}.jsonl")
    eps = select_episodes(FakeSuite().episodes("eval"), per_dimension=cfg.episodes)
    return cfg, eps, store


def _results(store):
    return {(r["method"], r["key"]): (r["success"], r["steps"], r["updates"]) for r in store.all()}


def test_same_results_for_any_num_envs(tmp_path):
    out = {}
    for n in (1, 4):
        cfg, eps, store = _run(tmp_path, f"n{n}", methods=("base", "t3vf"), episodes=4, num_envs=n)
        evaluate(cfg, eps, suite=FakeSuite(), backbone=tiny_backbone(), store=store)
        out[n] = _results(store)
    assert len(out[1]) == 24
    assert out[1] == out[4]


def test_resume_after_a_crash_loses_and_repeats_nothing(tmp_path):
    cfg, eps, store = _run(tmp_path, "full", methods=("base", "ttt"), episodes=3, num_envs=3)
    evaluate(cfg, eps, suite=FakeSuite(), backbone=tiny_backbone(), store=store)
    reference = _results(store)

    cfg, eps, store = _run(tmp_path, "crash", methods=("base", "ttt"), episodes=3, num_envs=3)
    seen = []

    def crash(record):
        seen.append(record)
        if len(seen) == 7:
            raise KeyboardInterrupt  # killed mid-run, after 7 stored records

    with pytest.raises(KeyboardInterrupt):
        evaluate(cfg, eps, suite=FakeSuite(), backbone=tiny_backbone(), store=store, on_record=crash)
    assert len(RecordStore(store.path)) == 7
    store = RecordStore(store.path)
    evaluate(cfg, eps, suite=FakeSuite(), backbone=tiny_backbone(), store=store)
    lines = [json.loads(x) for x in store.path.read_text().splitlines()]
    assert len(lines) == len({(r["method"], r["key"]) for r in lines}) == 18
    assert _results(store) == reference  # resumed episodes give the same results


def test_eval_episode_key_is_unique_in_splits():
    keys = [e.key for e in FakeSuite().episodes("eval")]
    assert len(keys) == len(set(keys))
    assert EvalEpisode("t", "d", 1, 2, 0).info()["key"] == "t/d/1/2"
