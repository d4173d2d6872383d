"""Every public example (``>>>``) of the core modules runs and prints what it says."""

import doctest
import importlib

import pytest

MODULES = [
    "t3vf_rl._fields",
    "t3vf_rl.keys",
    "t3vf_rl.modules.action_variance",
    "t3vf_rl.modules.contract",
    "t3vf_rl.modules.check",
    "t3vf_rl.eval.report",
    "t3vf_rl.modules.queries",
    "t3vf_rl.envs.libero",
    "t3vf_rl.envs._gl",
    "t3vf_rl.envs.queue",
    "t3vf_rl.tokenizer",
    "t3vf_rl.transforms.action_variance",
    "t3vf_rl.transforms.gate",
    "t3vf_rl.transforms.pairing",
    "t3vf_rl.transforms.slot",
    "t3vf_rl.transforms.tokenize",
    "t3vf_rl.data.pair_buffer",
    "t3vf_rl.ttt.query_optimizer",
    "t3vf_rl.ttt.trainer",
    "t3vf_rl.ttt.recipe",
]


@pytest.mark.parametrize("name", MODULES)
def test_doctests(name, monkeypatch):
    import pathlib

    monkeypatch.chdir(pathlib.Path(__file__).resolve().parents[1])  # examples import tests/mocks.py
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0, f"{name} has no examples"
    assert result.failed == 0
