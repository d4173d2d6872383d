"""``benchmarks/paired_flips.py``: paired gains and losses against a base run, and the surprise-test replay."""

from __future__ import annotations

import json

import pytest
from benchmark_loader import load_benchmark

pf = load_benchmark("paired_flips")


def _rec(method, dim, level, seed, success, loss=None, updates=0):
    return {"method": method, "key": f"t/{dim}/{level}/{seed}", "dimension": dim, "level": level,
            "success": success, "ttt_loss": loss, "updates": updates}


def test_flips_pool_levels_and_the_threshold_replay(tmp_path, capsys):
    base = [_rec("base", d, lv, s, ok) for d, lv, s, ok in
            [("rotation", 4, 0, False), ("rotation", 4, 1, True), ("bias", 1, 0, True), ("gain", 5, 0, False)]]
    run = [_rec("ttt", "rotation", 4, 0, True, 0.09, 1), _rec("ttt", "rotation", 4, 1, False, 0.05, 1),
           _rec("ttt", "bias", 1, 0, False, 0.04, 1), _rec("ttt", "gain", 5, 0, True, 0.10, 1),
           _rec("ttt", "rotation", 4, 9, True, 0.2, 1)]  # not in the base run: ignored
    assert pf.flips({r["key"]: r for r in base}, run) == (2, 2)
    assert pf.flips({r["key"]: r for r in base}, run, threshold=0.06) == (2, 0)  # the low-loss flips drop out
    assert pf.mcnemar(0, 0) == 1.0 and pf.mcnemar(10, 0) < 0.01
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "episodes.jsonl").write_text("\n".join(json.dumps(r) for r in base))
    (tmp_path / "r.jsonl").write_text("\n".join(json.dumps(r) for r in run))
    assert pf.main([str(tmp_path / "b"), str(tmp_path / "r.jsonl"), "--thresholds", "0.06"]) == 0
    out = capsys.readouterr().out.splitlines()
    # pooled over bias/rotation/latency only (gain's flip is outside the pool)
    assert "ttt min-loss 0.06 all:" in out[0] and out[0].endswith("pooled +1/-0 (p=1)")
    assert "rotation +50.0 (+1/-0" in out[2] and out[1].endswith("pooled +0/-0 (p=1)")  # L3-5 / L1-2


def test_familiarity_replay_drops_the_flips_of_unfamiliar_episodes(tmp_path, capsys):
    """``--familiarity Q``: a camera level-5 episode (its first frame unlike any clean one) counts as base,
    a dynamics episode (a clean-looking first frame) keeps its flip."""
    from t3vf_rl.eval.suites.tabletop import TabletopSuite

    suite = TabletopSuite()
    camera = next(e for e in suite.episodes("validation-perturbed") if e.dimension == "camera" and e.level == 5)
    rotation = next(e for e in suite.episodes("validation-dynamics") if e.dimension == "rotation")
    runs = {}
    for name, ep, split in (("vis", camera, "validation-perturbed"), ("dyn", rotation, "validation-dynamics")):
        d = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"config": {"split": split}}))
        rows = [_rec("base", ep.dimension, ep.level, ep.seed, False) | {"key": ep.key},
                _rec("ttt", ep.dimension, ep.level, ep.seed, True, 0.1, 1) | {"key": ep.key}]
        (d / "episodes.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
        runs[name] = d
    scores = pf.familiarity_scores(runs["vis"], [camera.key]) | pf.familiarity_scores(runs["dyn"], [rotation.key])
    cut = pf.familiarity_thresholds([0.95])[0.95]
    assert scores[camera.key] > cut >= scores[rotation.key]
    for name, kept in (("vis", "+0/-0"), ("dyn", "+1/-0")):
        assert pf.main([str(runs[name]), str(runs[name]), "--familiarity", "0.95", "--pool", "camera", "rotation"]) == 0
        line = capsys.readouterr().out.splitlines()[0]
        assert "ttt familiarity 0.95 all:" in line and line.endswith(f"pooled {kept} (p=1)"), line
    with pytest.raises(SystemExit) as exit_:
        pf.main([str(runs["vis"]), str(runs["vis"]), "--familiarity", "1.5"])
    assert exit_.value.code == 2 and "--familiarity: got [1.5]" in capsys.readouterr().err


def test_base_method_compares_against_another_adapted_run(tmp_path, capsys):
    """``--base-method t3vf``: a three-update run against the one-update run of the same model."""
    one = [_rec("base", "latency", 4, 0, False), _rec("t3vf", "latency", 4, 0, True, 0.1, 1),
           _rec("t3vf", "latency", 4, 1, True, 0.1, 1), _rec("t3vf", "rotation", 3, 0, False, 0.1, 1)]
    three = [_rec("base", "latency", 4, 0, False), _rec("t3vf", "latency", 4, 0, False, 0.1, 3),
             _rec("t3vf", "latency", 4, 1, True, 0.1, 3), _rec("t3vf", "rotation", 3, 0, True, 0.1, 2)]
    for name, rows in (("one", one), ("three", three)):
        (tmp_path / f"{name}.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    assert pf.main([str(tmp_path / "one.jsonl"), str(tmp_path / "three.jsonl"), "--base-method", "t3vf"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 3  # one line per level group: t3vf only
    assert out[0].endswith("pooled +1/-1 (p=1)") and " base " not in out[0], out  # the run's base is left out
    with pytest.raises(SystemExit) as exit_:
        pf.main([str(tmp_path / "one.jsonl"), str(tmp_path / "three.jsonl"), "--base-method", "ttt"])
    assert exit_.value.code == 2 and "--base-method: got 'ttt'" in capsys.readouterr().err
