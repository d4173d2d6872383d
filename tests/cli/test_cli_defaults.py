"""Every option of every config-driven command defaults to its dataclass default, nested fields included.

The parsers are built from the dataclasses (``t3vf_rl.cli._builder``), so a
default can only drift if the builder loses or converts one: parse ``[]`` with
each command's own parser and compare every option's value with the field's.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing

import pytest

from t3vf_rl.cli import collect as cli_collect
from t3vf_rl.cli import diagnose as cli_diagnose
from t3vf_rl.cli import eval as cli_eval
from t3vf_rl.cli import reproduce as cli_reproduce
from t3vf_rl.cli import train as cli_train
from t3vf_rl.cli._builder import build_config, options

#: (command module, the dataclass its parser is built from, the fields it leaves out)
COMMANDS = {
    "eval": (cli_eval, cli_eval.EvalConfig, ()),
    "diagnose": (cli_diagnose, cli_diagnose.DiagnoseConfig, cli_diagnose.EXCLUDED_OPTIONS),
    "reproduce": (cli_reproduce, cli_reproduce.ReproduceConfig, cli_reproduce.EXCLUDED_OPTIONS),
    "train": (cli_train, cli_train.TrainOptions, ()),
    "collect": (cli_collect, cli_collect.CollectOptions, ()),
}


def _leaf_paths(cls: type, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every non-dataclass field of ``cls`` as a path, nested dataclasses walked."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            out += _leaf_paths(hints[f.name], (*path, f.name))
        else:
            out.append((*path, f.name))
    return out


def _get(obj, path: tuple[str, ...]):
    for name in path:
        obj = getattr(obj, name)
    return obj


@pytest.mark.parametrize("command", COMMANDS)
def test_every_option_defaults_to_its_dataclass_default(command):
    module, cls, excluded = COMMANDS[command]
    parser = module.parser()
    ns = parser.parse_args([])
    default = cls()
    dests = {a.dest for a in parser._actions if a.dest != "help"}
    expected = {p for p in _leaf_paths(cls) if p[0] not in excluded}
    assert {tuple(d.split(".")) for d in dests} == expected  # one option per field, no more, no less
    for dest in dests:
        assert getattr(ns, dest) == _get(default, tuple(dest.split("."))), f"{command} {dest}"
    assert build_config(cls, ns, validate=False) == default  # containers (tuple / list) kept too


def test_train_has_an_option_for_every_meta_field():
    """The old hand-written ``meta_*`` mirror had lost ``outer_image_weight``: the nesting cannot."""
    from t3vf_rl.train.config import MetaConfig

    opts = options(cli_train.TrainOptions)
    for f in dataclasses.fields(MetaConfig):
        assert opts[f"--meta-{f.name.replace('_', '-')}"] == ("config", "meta", f.name)
    assert "--config-steps" not in opts and opts["--steps"] == ("config", "steps")  # prefix "" flattens plainly


@pytest.mark.parametrize("command", COMMANDS)
def test_one_dialect_booleans_are_flag_pairs_and_lists_take_many(command):
    module, cls, _ = COMMANDS[command]
    parser = module.parser()
    hints = {}
    for path in _leaf_paths(cls):
        owner = cls
        for name in path[:-1]:
            owner = typing.get_type_hints(owner)[name]
        hints[".".join(path)] = typing.get_type_hints(owner)[path[-1]]
    for action in parser._actions:
        if action.dest == "help":
            continue
        tp = hints[action.dest]
        if tp is bool:
            assert isinstance(action, argparse.BooleanOptionalAction), action.dest
            assert any(o.startswith("--no-") for o in action.option_strings)
        elif typing.get_origin(tp) in (tuple, list):
            assert action.nargs == "*", action.dest
