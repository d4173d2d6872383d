"""``t3vf-rl reproduce`` on the fake suite: Table 1, Table 2 and efficiency outputs in the paper's layout."""

import json

from t3vf_rl.cli import reproduce


def test_reproduce_writes_all_tables(tmp_path, capsys):
    out = tmp_path / "rep"
    rc = reproduce.main(["--suite", "eval.fakes:FakeSuite", "--checkpoints", "eval.fakes:tiny_backbone",
                         "eval.fakes:tiny_backbone_b", "--ablation-checkpoint", "eval.fakes:tiny_backbone",
                         "--episodes", "2", "--num-envs", "2", "--batch-size", "2", "--videos", "0",
                         "--no-plots", "--tables", "table1", "table2", "efficiency", "--output-dir", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "## Table 1" in text and "## Table 2" in text and "## Efficiency" in text
    t1 = json.loads((out / "table1.json").read_text())
    assert set(t1) == {"eval.fakes:tiny_backbone", "eval.fakes:tiny_backbone_b"}
    for s in t1.values():
        assert s["methods"] == ["base", "t3vf"]
        assert set(s["rates"]["base"]) == {"robot", "camera", "light", "avg"}
        assert "p_value" in s["deltas"]["t3vf"]["avg"]
    t2 = json.loads((out / "table2.json").read_text())
    assert [r["method"] for r in t2] == ["base", "ttt", "ttt-fixed", "t3vf"]
    assert all(r["success"]["n"] == 2 for r in t2)  # Robot only
    eff = json.loads((out / "efficiency.json").read_text())
    assert set(eff) == {"base", "ttt", "t3vf"} and eff["base"]["ratio"] == 1.0
    # ttt / ttt-fixed ran only the Robot episodes
    recs = [json.loads(x) for x in (out / "eval.fakes_tiny_backbone" / "episodes.jsonl").read_text().splitlines()]
    assert {r["dimension"] for r in recs if r["method"] == "ttt"} == {"robot"}
    assert sum(r["method"] == "base" for r in recs) == 6
    assert (out / "reproduce.md").read_text().count("| Δ |") == 2


def test_reproduce_bad_table_name(capsys):
    assert reproduce.main(["--tables", "tabel2"]) == 2
    assert "--tables: invalid value 'tabel2'; did you mean 'table2'?" in capsys.readouterr().err
