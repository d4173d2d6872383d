"""The dataclass-to-CLI builder and the torch-free training configs it reads."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys
from dataclasses import dataclass, field

import pytest

from t3vf_rl.cli import collect as cli_collect
from t3vf_rl.cli import eval as cli_eval
from t3vf_rl.cli import train as cli_train
from t3vf_rl.cli._builder import build_config, parse_config
from t3vf_rl.train.config import INNER_RULES, META_GROUPS, CollectConfig, MetaConfig, TrainConfig
from t3vf_rl.validation import ConfigError

ROOT = pathlib.Path(__file__).resolve().parents[2]
PACKAGED = ROOT / "t3vf_rl" / "checkpoints"


def test_the_configs_and_their_parsers_import_no_torch():
    code = ("import sys\n"
            "import t3vf_rl.train.config, t3vf_rl.eval.config, t3vf_rl.eval.diagnose._config\n"
            "from t3vf_rl.cli import collect, diagnose, eval, reproduce, train\n"
            "for m in (collect, diagnose, eval, reproduce, train):\n"
            "    m.parser().parse_args([])\n"
            "print('torch' in sys.modules, 'argparse' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.stdout.split() == ["False", "True"], out.stdout + out.stderr


def test_no_argparse_outside_cli():
    offenders = [str(p.relative_to(ROOT)) for p in (ROOT / "t3vf_rl").rglob("*.py")
                 if "cli" not in p.relative_to(ROOT / "t3vf_rl").parts[:1] and "argparse" in p.read_text()
                 and "import argparse" in p.read_text()]
    assert offenders == []


def _help(parser) -> str:
    return " ".join(parser.format_help().split())


def test_choices_in_help_are_the_validators_constants():
    from t3vf_rl.eval.config import OPTIMIZER_CHOICES

    text = _help(cli_eval.parser())
    assert "--optimizer {" + ",".join(OPTIMIZER_CHOICES) + "}" in text and "nsgd" in OPTIMIZER_CHOICES
    train = _help(cli_train.parser())
    assert "--meta-group {" + ",".join(META_GROUPS) + "}" in train
    assert "--meta-inner-rule {" + ",".join(INNER_RULES) + "}" in train


def test_a_value_outside_the_choices_gets_the_validators_message():
    with pytest.raises(ConfigError, match=r"--optimizer: invalid value 'nsdg'; did you mean 'nsgd'\?"):
        cli_eval.config_from_args(["--optimizer", "nsdg"])
    with pytest.raises(ConfigError, match=r"--meta-inner-rule: invalid value 'adam'"):
        TrainConfig(meta=MetaConfig(inner_rule="adam")).meta.validate()


def test_nested_fields_flatten_and_build_the_nested_config():
    ns = cli_train.parser().parse_args(["--steps", "7", "--meta-inner-lr", "0.2", "--no-meta-learn-inner-lr",
                                        "--meta-outer-image-weight", "0.5", "--no-resume"])
    options = build_config(cli_train.TrainOptions, ns, validate=False)
    cfg = options.config
    assert (cfg.steps, cfg.resume) == (7, False)
    assert cfg.meta == MetaConfig(inner_lr=0.2, learn_inner_lr=False, outer_image_weight=0.5)


def test_lists_by_spaces_or_commas_in_every_command():
    ns = cli_collect.parser().parse_args(["--tasks", "lift_red,push_blue", "stack", "--dimensions", "camera"])
    cfg = build_config(cli_collect.CollectOptions, ns, validate=False).config
    assert cfg.tasks == ["lift_red", "push_blue", "stack"] and cfg.dimensions == ["camera"]  # lists stay lists
    assert cli_eval.config_from_args(["--levels", "1,2", "3"]).levels == (1, 2, 3)


def test_the_old_boolean_spelling_is_refused_with_the_new_one_named():
    with pytest.raises(ConfigError, match=r"'false' \(a boolean option is a flag, --x or --no-x"):
        cli_train.parser().parse_args(["--resume", "false"])
    with pytest.raises(ConfigError, match=r"'--meta-learn-lr'; did you mean '--meta-learn-inner-lr'\?"):
        cli_train.parser().parse_args(["--meta-learn-lr"])  # the old mirror's name of learn_inner_lr


def test_bad_values_name_the_option():
    with pytest.raises(ConfigError, match=r"argument --meta-episodes: invalid int value 'many'"):
        cli_train.parser().parse_args(["--meta-episodes", "many"])
    with pytest.raises(ConfigError, match=r"--meta-episodes: got 0; expected an integer in 1\.\.1024"):
        TrainConfig(meta=MetaConfig(episodes=0)).meta.validate()
    with pytest.raises(ConfigError, match=r"--meta-outer-image-weight: got nan"):
        MetaConfig(outer_image_weight=float("nan")).validate()


@pytest.mark.parametrize("name", ["tabletop-dynamics", "tabletop-onpolicy", "tabletop-meta", "tabletop-perturbed",
                                  "tabletop-clean"])
def test_stored_train_configs_load_and_round_trip(name):
    """Stored configs, flat (written before the nesting) or nested (tabletop-onpolicy), read as their run's."""
    flat = json.loads((PACKAGED / name / "train_config.json").read_text())
    cfg = TrainConfig.from_dict(flat)
    for key, value in flat.items():  # every old key lands on its field
        if key == "meta":  # the nested layout
            meta = json.loads(json.dumps(cfg.to_dict()))["meta"]
            assert {k: meta[k] for k in value} == value  # fields added since keep their defaults
            assert all(getattr(MetaConfig(), k) == v for k, v in meta.items() if k not in value)
        elif key.startswith("meta_"):
            field = {"meta_learn_lr": "learn_inner_lr"}.get(key, key[len("meta_"):])
            assert getattr(cfg.meta, field) == value, key
        else:
            assert getattr(cfg, key) == value, key
    stored = json.loads(json.dumps(cfg.to_dict()))  # what a run writes now: nested
    assert "meta" in stored and not any(k.startswith("meta_") for k in stored)
    assert TrainConfig.from_dict(stored) == cfg  # the same config, old layout or new


def test_shipped_meta_checkpoint_metadata_loads():
    """A checkpoint's ``train_config`` metadata (flat, written before the nesting) reads as its run's config."""
    meta = json.loads((PACKAGED / "tabletop-meta" / "config.json").read_text())["metadata"]
    cfg = TrainConfig.from_dict(meta["train_config"])
    assert (cfg.objective, cfg.meta.oracle_weight, cfg.meta.align_weight) == ("ttt-meta", 1.0, 0.5)
    assert meta["ttt"]["optimizer"] == cfg.meta.inner_rule and meta["ttt"]["batch_size"] == cfg.meta.inner_pairs


def test_collect_config_validate(tmp_path):
    CollectConfig(output=str(tmp_path / "d")).validate()
    with pytest.raises(ConfigError, match=r"--dimensions: got \['camera'\] with --pool none"):
        CollectConfig(output=str(tmp_path / "d"), dimensions=["camera"]).validate()
    with pytest.raises(ConfigError, match=r"--policy: invalid value 'tabletop-mta'; did you mean 'tabletop-meta'"):
        CollectConfig(output=str(tmp_path / "d"), policy="tabletop-mta").validate()


@dataclass
class _Inner:
    rate: float | None = None


@dataclass
class _Outer:
    name: str = "a"
    inner: _Inner = field(default_factory=_Inner)


def test_parse_config_of_any_dataclass():
    assert parse_config(["--inner-rate", "none"], _Outer, prog="x") == _Outer()
    assert parse_config(["--inner-rate", "2"], _Outer, prog="x").inner.rate == 2.0
