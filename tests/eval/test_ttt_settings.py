"""A checkpoint carries its test-time settings: eval / diagnose / reproduce use them unless an option overrides.

A tiny reference checkpoint with ``metadata["ttt"]`` on a fake suite whose
images fit it; the shipped checkpoints without metadata keep the paper's
defaults exactly.
"""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from t3vf_rl.cli import eval as cli_eval
from t3vf_rl.eval.config import ConfigError, EvalConfig
from t3vf_rl.eval.session import run_evaluation
from t3vf_rl.eval.ttt_settings import (
    PAPER_TTT_SETTINGS,
    TTT_SETTINGS,
    checkpoint_ttt,
    resolve_ttt_settings,
    write_checkpoint_ttt,
)
from t3vf_rl.modules.checkpoint import save_checkpoint
from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig

from .fakes import FakeListEnv, FakeSuite

SIZE = 32
META = {"optimizer": "nsgd", "lr": 0.3, "batch_size": 2, "group": "image_queries", "grad_steps": 2}


class SizedFakeSuite(FakeSuite):
    """The fake suite at the checkpoint's image size (the tiny reference model reads 32x32 images).

    Like the tabletop suite's dynamics dimensions, ``--dimensions light`` runs another split (a new
    config object, which must keep the resolved settings' sources).
    """

    def make_env(self, episodes, *, image_size: int):
        return FakeListEnv(episodes, image_size=image_size)

    def split_for(self, split: str, dimensions: tuple) -> str:
        return "validation" if dimensions == ("light",) and split == "eval" else split


def _checkpoint(path, ttt=None):
    torch.manual_seed(0)
    model = ReferenceVF(ReferenceVFConfig.tiny(image_size=SIZE, state_dim=2, action_dim=2, max_instruction_length=64))
    return str(save_checkpoint(model, path, metadata={"steps": 1, **({"ttt": ttt} if ttt else {})}))


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    return _checkpoint(root / "meta", META), _checkpoint(root / "plain")


def _cfg(checkpoint, out, **kw) -> EvalConfig:
    base = dict(suite="eval.test_ttt_settings:SizedFakeSuite", checkpoint=checkpoint, methods=("base", "ttt"),
                episodes=2, num_envs=2, videos=0, plots=False, output_dir=str(out))
    return EvalConfig(**{**base, **kw}).validate()


def _results(run) -> list:
    """What an episode's outcome depends on: success, length, updates (same config twice: same numbers)."""
    return [(r["method"], r["key"], r["success"], r["steps"], r["updates"], r["ttt_loss"])
            for r in run.records]


def test_resolution_sources(ckpts):
    meta, plain = ckpts
    cfg = EvalConfig(checkpoint=meta, lr=0.01)
    table = resolve_ttt_settings(cfg)
    assert {n: e["source"] for n, e in table.items()} == {
        "optimizer": "checkpoint", "lr": "option", "batch_size": "checkpoint", "group": "checkpoint",
        "grad_steps": "checkpoint", "gate_mode": "default"}
    assert (cfg.optimizer, cfg.lr, cfg.batch_size, cfg.grad_steps) == ("nsgd", 0.01, 2, 2)
    assert resolve_ttt_settings(cfg) == table  # idempotent: the sources survive a second call
    for name in (plain, "tabletop-clean", "tabletop-perturbed", "eval.fakes:tiny_backbone"):
        cfg = EvalConfig(checkpoint=name)
        table = resolve_ttt_settings(cfg)
        assert all(e["source"] == "default" for e in table.values()), name
        assert {n: getattr(cfg, n) for n in TTT_SETTINGS} == PAPER_TTT_SETTINGS


def test_shipped_checkpoints_resolve_to_the_old_defaults_exactly():
    """tabletop-clean / -perturbed carry no ttt metadata: every field is what EvalConfig held before."""
    old = {"batch_size": 4, "lr": 5e-2, "optimizer": "adam", "grad_steps": 1, "group": "image_queries"}
    for name in ("tabletop-clean", "tabletop-perturbed"):
        assert checkpoint_ttt(name) == {}
        cfg = EvalConfig(checkpoint=name)
        resolve_ttt_settings(cfg)
        assert {n: getattr(cfg, n) for n in old} == old
    assert checkpoint_ttt("tabletop-meta")["optimizer"] == "nsgd"  # the one that was trained for a rule


def test_malformed_metadata_is_a_user_error(tmp_path):
    bad = _checkpoint(tmp_path / "bad", {**META, "lr": "fast"})
    with pytest.raises(ConfigError, match=r"metadata ttt.lr = 'fast' is not a valid --lr"):
        resolve_ttt_settings(EvalConfig(checkpoint=bad))
    resolve_ttt_settings(EvalConfig(checkpoint=bad, lr=0.1))  # an explicit option needs no metadata value


def test_eval_runs_the_checkpoint_rule_and_records_where_it_came_from(ckpts, tmp_path):
    meta, plain = ckpts
    implicit = run_evaluation(_cfg(meta, tmp_path / "implicit"))
    saved = json.loads((tmp_path / "implicit" / "config.json").read_text())
    assert {k: saved["config"][k] for k in META} == META
    assert all(saved["resolved"]["ttt_settings"][n]["source"] == "checkpoint" for n in META)
    # the same rule given as options: the very same run (same call on the same data)
    explicit = run_evaluation(_cfg(meta, tmp_path / "explicit", **META))
    assert _results(implicit) == _results(explicit)
    assert all(explicit.ttt_settings[n]["source"] == "option" for n in META)
    # the paper's rule on the same weights is another run: the checkpoint's settings were really used
    paper = run_evaluation(_cfg(meta, tmp_path / "paper", **PAPER_TTT_SETTINGS))
    assert _results(paper) != _results(implicit)
    # an option overrides the checkpoint's value, the rest still comes from it
    mixed = run_evaluation(_cfg(meta, tmp_path / "mixed", optimizer="adam"))
    assert mixed.ttt_settings["optimizer"] == {"value": "adam", "source": "option"}
    assert mixed.ttt_settings["lr"] == {"value": 0.3, "source": "checkpoint"}


def test_sources_survive_a_split_resolved_by_the_suite(ckpts, tmp_path):
    meta, _ = ckpts
    res = run_evaluation(_cfg(meta, tmp_path / "light", dimensions=("light",), lr=0.2))
    assert res.split == "validation"
    assert res.ttt_settings["optimizer"]["source"] == "checkpoint" and res.ttt_settings["lr"]["source"] == "option"


def test_checkpoint_without_metadata_is_bit_identical_to_the_paper_defaults(ckpts, tmp_path):
    _, plain = ckpts
    unset = run_evaluation(_cfg(plain, tmp_path / "unset"))
    paper = run_evaluation(_cfg(plain, tmp_path / "paper", **PAPER_TTT_SETTINGS))
    assert _results(unset) == _results(paper)  # same config values, same code path: bitwise
    assert all(e["source"] == "default" for e in unset.ttt_settings.values())


def test_resume_refuses_a_run_made_with_other_settings(ckpts, tmp_path):
    meta, _ = ckpts
    run_evaluation(_cfg(meta, tmp_path / "run", **PAPER_TTT_SETTINGS))
    with pytest.raises(ConfigError, match=r"--optimizer \(run has 'adam', got 'nsgd'\)"):
        run_evaluation(_cfg(meta, tmp_path / "run"))  # the checkpoint's rule is not what ran there


def test_eval_cli_prints_the_settings_and_their_sources(ckpts, tmp_path, capsys):
    meta, _ = ckpts
    rc = cli_eval.main(["--suite", "eval.test_ttt_settings:SizedFakeSuite", "--checkpoint", meta,
                        "--methods", "base,t3vf", "--episodes", "1", "--num-envs", "2", "--videos", "0",
                        "--no-plots", "--lr", "0.2", "--output-dir", str(tmp_path / "cli")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "test-time settings: optimizer nsgd (checkpoint), lr 0.2 (option), batch-size 2 (checkpoint)" in out


def test_diagnose_uses_the_checkpoint_settings(ckpts, tmp_path):
    from t3vf_rl.eval.diagnose import DiagnoseConfig, run_diagnose

    meta, _ = ckpts
    cfg = DiagnoseConfig(suite="eval.test_ttt_settings:SizedFakeSuite", checkpoint=meta, split="validation",
                         episodes=1, num_envs=2, updates=(1,), plots=False, oracle=False,
                         output_dir=str(tmp_path / "diag")).validate()
    res = run_diagnose(cfg)
    assert {k: res.data["config"][k] for k in META} == META
    assert res.data["ttt_settings"]["lr"] == {"value": 0.3, "source": "checkpoint"}
    assert "nsgd (checkpoint)" in res.markdown


def test_reproduce_gives_each_checkpoint_its_own_rule(ckpts, tmp_path, capsys):
    from t3vf_rl.cli import reproduce

    meta, plain = ckpts
    out = tmp_path / "rep"
    rc = reproduce.main(["--suite", "eval.test_ttt_settings:SizedFakeSuite", "--checkpoints", meta, plain,
                         "--tables", "table1", "--episodes", "1", "--num-envs", "2", "--videos", "0",
                         "--no-plots", "--output-dir", str(out)])
    assert rc == 0
    settings = json.loads((out / "reproduce.json").read_text())["ttt_settings"]
    assert settings[meta]["optimizer"] == {"value": "nsgd", "source": "checkpoint"}
    assert settings[plain]["optimizer"] == {"value": "adam", "source": "default"}


def test_unset_fields_round_trip_through_the_dataclass():
    cfg = EvalConfig()
    assert all(getattr(cfg, n) is None for n in TTT_SETTINGS)
    assert EvalConfig.from_dict(dataclasses.asdict(cfg)) == cfg


SCHEDULE = {"gate_mode": "history", "max_drift": 0.15, "max_updates": 1, "min_loss": 0.01}


def test_a_checkpoint_carries_its_schedule_and_paper_schedule_ignores_it(tmp_path):
    path = _checkpoint(tmp_path / "sched", META)
    assert write_checkpoint_ttt(path, {**SCHEDULE, "familiarity": 0.9}) == {**META, **SCHEDULE, "familiarity": 0.9}
    cfg = EvalConfig(checkpoint=path, max_updates=3)
    table = resolve_ttt_settings(cfg)
    assert (cfg.gate_mode, cfg.max_drift, cfg.max_updates, cfg.min_loss, cfg.familiarity) == (
        "history", 0.15, 3, 0.01, 0.9)
    assert table["max_updates"]["source"] == "option" and table["familiarity"]["source"] == "checkpoint"
    paper = EvalConfig(checkpoint=path, paper_schedule=True)
    table = resolve_ttt_settings(paper)
    assert (paper.gate_mode, paper.max_drift, paper.max_updates, paper.min_loss, paper.familiarity) == (
        "rolling", None, None, None, None)
    assert paper.optimizer == "nsgd"  # the update rule it was trained for still comes from the checkpoint
    assert "max_drift" not in table and table["gate_mode"] == {"value": "rolling", "source": "default"}
    # None removes a setting; a bad value is refused by name and leaves the file as it was
    write_checkpoint_ttt(path, {"familiarity": None})
    assert "familiarity" not in checkpoint_ttt(path)
    before = (tmp_path / "sched" / "config.json").read_text()
    with pytest.raises(ConfigError, match=r"--max-updates: got 0"):
        write_checkpoint_ttt(path, {"max_drift": 0.2, "max_updates": 0})
    with pytest.raises(ConfigError, match="rho: not a test-time setting"):
        write_checkpoint_ttt(path, {"rho": 0.5})
    assert (tmp_path / "sched" / "config.json").read_text() == before


def test_eval_runs_the_checkpoint_schedule(tmp_path):
    path = _checkpoint(tmp_path / "sched", META)
    write_checkpoint_ttt(path, SCHEDULE)
    methods = ("base", "ttt", "t3vf")
    implicit = run_evaluation(_cfg(path, tmp_path / "implicit", methods=methods))
    explicit = run_evaluation(_cfg(path, tmp_path / "explicit", methods=methods, **SCHEDULE))
    assert _results(implicit) == _results(explicit)
    assert all(r["updates"] <= 1 for r in implicit.records)
    paper = run_evaluation(_cfg(path, tmp_path / "paper", methods=methods, paper_schedule=True))
    assert paper.ttt_settings["gate_mode"] == {"value": "rolling", "source": "default"}
    assert max(r["updates"] for r in paper.records) > 1  # the paper's schedule updates on every B pairs


def test_set_ttt_command(tmp_path, capsys):
    from t3vf_rl.cli import set_ttt

    path = _checkpoint(tmp_path / "c", META)
    assert set_ttt.main([path, "--max-updates", "1", "--gate-mode", "history"]) == 0
    assert checkpoint_ttt(path) == {**META, "max_updates": 1, "gate_mode": "history"}
    assert set_ttt.main([path, "--clear", "max_updates"]) == 0
    assert "max_updates" not in checkpoint_ttt(path)
    capsys.readouterr()
    assert set_ttt.main([path, "--familiarity", "1.5"]) == 2
    assert "--familiarity: got 1.5" in capsys.readouterr().err
    assert set_ttt.main([str(tmp_path / "nowhere"), "--max-updates", "1"]) == 2
    assert "checkpoint_dir" in capsys.readouterr().err
    assert set_ttt.main([path]) == 2
    assert "no setting given" in capsys.readouterr().err


def test_tabletop_dynamics_carries_the_schedule_chosen_for_it():
    cfg = EvalConfig(checkpoint="tabletop-dynamics")
    table = resolve_ttt_settings(cfg)
    assert (cfg.optimizer, cfg.grad_steps, cfg.gate_mode, cfg.max_drift, cfg.max_updates, cfg.min_loss,
            cfg.familiarity) == ("nsgd", 3, "history", 0.15, 1, 0.063, 0.95)
    assert all(e["source"] == "checkpoint" for e in table.values())
    paper = EvalConfig(checkpoint="tabletop-dynamics", paper_schedule=True)
    resolve_ttt_settings(paper)
    assert (paper.gate_mode, paper.max_updates, paper.familiarity) == ("rolling", None, None)
