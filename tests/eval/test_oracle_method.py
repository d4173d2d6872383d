"""The evaluator's ``oracle`` method (:mod:`t3vf_rl.eval.oracle`) and the dynamics table of ``t3vf-rl reproduce``."""

import json

import torch

from eval.test_diagnose import ExpertFakeSuite
from t3vf_rl.cli import eval as cli_eval
from t3vf_rl.cli import reproduce
from t3vf_rl.eval.diagnose import DiagnoseConfig, run_method
from t3vf_rl.eval.runner import EvalEpisode, load_backbone, load_suite, method_for, select_episodes

EXPERT = ["--suite", "eval.test_diagnose:ExpertFakeSuite", "--checkpoint", "eval.test_diagnose:action_loss_tiny"]


class DynamicsFakeSuite(ExpertFakeSuite):
    """ExpertFakeSuite whose three dimensions carry the dynamics dimensions' names."""

    names = {"robot": "bias", "camera": "rotation", "light": "latency"}

    def episodes(self, split):
        return [EvalEpisode(e.task, self.names.get(e.dimension, e.dimension), e.level, e.seed, e.index)
                for e in super().episodes(split)]


def _records(path):
    return [json.loads(x) for x in (path / "episodes.jsonl").read_text().splitlines()]


def test_eval_oracle_matches_the_diagnosis_oracle(tmp_path):
    """Same episodes, seeds and schedule: the evaluator's oracle succeeds exactly where the diagnosis' does."""
    out = tmp_path / "run"
    rc = cli_eval.main([*EXPERT, "--split", "validation", "--episodes", "4", "--num-envs", "2", "--batch-size", "1",
                        "--lr", "0.5", "--gap", "2", "--methods", "base", "oracle", "--videos", "0", "--no-plots",
                        "--output-dir", str(out)])
    assert rc == 0
    recs = _records(out)
    assert {r["method"] for r in recs} == {"base", "oracle"}
    cfg = DiagnoseConfig(suite=EXPERT[1], checkpoint=EXPERT[3], split="validation", episodes=4, num_envs=2,
                         batch_size=1, lr=0.5, gap=2, plots=False).validate()
    suite, backbone = load_suite(cfg.suite), load_backbone(cfg.checkpoint)
    episodes = select_episodes(suite.episodes("validation"), per_dimension=4)
    torch.manual_seed(123)  # the oracle's draws are seeded per episode: the global seed must not matter
    diag = {t.episode.key: t.success for t in run_method("oracle", method_for("oracle", cfg), episodes, backbone,
                                                          suite, cfg, oracle=True)}
    ours = {r["key"]: r["success"] for r in recs if r["method"] == "oracle"}
    assert ours == diag
    # the expert-label updates changed how episodes went (else the comparison proves nothing)
    steps = {m: {r["key"]: r["steps"] for r in recs if r["method"] == m} for m in ("base", "oracle")}
    assert steps["base"] != steps["oracle"]


def test_oracle_needs_an_expert(tmp_path, capsys):
    rc = cli_eval.main(["--suite", "eval.fakes:FakeSuite", "--checkpoint", "eval.test_diagnose:action_loss_tiny",
                        "--episodes", "1", "--methods", "base", "oracle", "--output-dir", str(tmp_path / "r")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--methods: 'oracle' needs a suite with expert_actions" in err and "Traceback" not in err
    assert not (tmp_path / "r" / "episodes.jsonl").exists()


def test_reproduce_dynamics_table(tmp_path, capsys):
    out = tmp_path / "rep"
    rc = reproduce.main(["--suite", "eval.test_oracle_method:DynamicsFakeSuite", "--tables", "dynamics",
                         "--dynamics-checkpoints", EXPERT[3], "eval.fakes:tiny_backbone_with_loss",
                         "--dynamics-dimensions", "bias", "rotation", "latency",
                         "--dynamics-episodes", "2", "--num-envs", "2", "--batch-size", "2", "--lr", "0.5",
                         "--gap", "2", "--videos", "0", "--no-plots", "--output-dir", str(out)])
    text = capsys.readouterr()
    assert rc == 2 and "tiny_backbone_with_loss" in text.err  # a checkpoint that does not exist is named
    rc = reproduce.main(["--suite", "eval.test_oracle_method:DynamicsFakeSuite", "--tables", "dynamics",
                         "--dynamics-checkpoints", EXPERT[3], "--dynamics-episodes", "2", "--num-envs", "2",
                         "--dynamics-dimensions", "bias", "rotation", "latency",
                         "--batch-size", "2", "--lr", "0.5", "--gap", "2", "--videos", "0", "--no-plots",
                         "--output-dir", str(out)])
    assert rc == 0
    assert "## Dynamics table" in capsys.readouterr().out
    (s,) = json.loads((out / "dynamics.json").read_text()).values()
    assert s["methods"] == ["base", "ttt", "t3vf", "oracle"]
    assert s["dimensions"] == ["bias", "rotation", "latency"]
    assert all(s["rates"][m]["bias"]["n"] == 2 for m in s["methods"])
    assert set(s["t3vf_share_of_oracle"]) == {"bias", "rotation", "latency", "avg"}
    assert "Δ Oracle" in (out / "dynamics.md").read_text()
    recs = _records(out / "dynamics" / "eval.test_diagnose_action_loss_tiny")
    assert len(recs) == 4 * 6
