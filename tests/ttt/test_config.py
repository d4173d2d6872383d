"""The torch-free test-time settings: TTTConfig and GateConfig, their validate() and where they are re-exported."""

from __future__ import annotations

import pathlib
import subprocess
import sys

import pytest

from t3vf_rl.ttt.config import MAX_LR, GateConfig, TTTConfig
from t3vf_rl.validation import ConfigError

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_the_settings_and_the_package_import_no_torch():
    code = ("import sys, t3vf_rl.ttt.config, t3vf_rl.ttt\n"
            "from t3vf_rl.ttt import GateConfig, TTTConfig, OPTIMIZERS, RESET_POLICIES\n"
            "print('torch' in sys.modules)\n"
            "from t3vf_rl.ttt import TTTTrainer\n"  # the torch side still loads on first use
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.stdout.split() == ["False", "True"], out.stdout + out.stderr


def test_old_import_paths_are_the_same_objects():
    import t3vf_rl.ttt as ttt
    from t3vf_rl.ttt import config, query_optimizer, recipe, trainer

    assert trainer.TTTConfig is ttt.TTTConfig is config.TTTConfig
    assert recipe.GateConfig is ttt.GateConfig is config.GateConfig
    assert query_optimizer.OPTIMIZERS is ttt.OPTIMIZERS is config.OPTIMIZERS
    assert trainer.RESET_POLICIES is ttt.RESET_POLICIES is config.RESET_POLICIES
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        ttt.Nope  # noqa: B018


def test_defaults_pass_validate():
    assert TTTConfig().validate() == TTTConfig() and GateConfig().validate() == GateConfig()
    assert GateConfig(mode="fixed", threshold=0.0).validate().threshold == 0.0


@pytest.mark.parametrize("kwargs, message", [
    ({"batch_size": 0}, "--batch-size: got 0; expected an integer >= 1"),
    ({"grad_steps": 1.5}, "--grad-steps: got 1.5; expected an integer"),
    ({"capacity": 0}, "--capacity: got 0"),
    ({"reset_policy": "sometimes"}, "--reset-policy: invalid value 'sometimes'"),
    ({"anchor_carry": 1.0}, r"--anchor-carry: got 1.0; expected a fraction in \[0, 1\)"),
    ({"anchor_carry": float("nan")}, "--anchor-carry: got nan"),
])
def test_construction_refuses_what_no_update_can_run(kwargs, message):
    with pytest.raises(ConfigError, match=message) as err:
        TTTConfig(**kwargs)
    assert isinstance(err.value, ValueError)  # what library callers catch


@pytest.mark.parametrize("kwargs, message", [
    ({"lr": 0.0}, "--lr: got 0.0; expected a finite number > 0 and <= 10 (a learning rate)"),
    ({"lr": MAX_LR * 2}, "--lr: got 20.0"),
    ({"lr": float("inf")}, "--lr: got inf"),
    ({"weight_decay": -1.0}, "--weight-decay: got -1.0; expected a finite number >= 0 and <= 10"),
    ({"optimizer": "nsdg"}, "--optimizer: invalid value 'nsdg'; did you mean 'nsgd'?"),
    ({"group": ""}, "--group: got ''; expected the name of a parameter group"),
])
def test_validate_adds_the_command_line_bounds(kwargs, message):
    cfg = TTTConfig(**kwargs)  # a library caller may go there (tests/test_hardening_ttt.py: lr=1e38)
    with pytest.raises(ConfigError) as err:
        cfg.validate()
    assert str(err.value).startswith(message), str(err.value)


@pytest.mark.parametrize("kwargs, message", [
    ({"mode": "sometimes"}, "--gate-mode: invalid value 'sometimes'"),
    ({"window": 0}, "--window: got 0; expected an integer >= 1"),
    ({"warmup": -1}, "--warmup: got -1; expected an integer >= 0"),
    ({"rho": 1.0}, "--rho: got 1.0; expected a quantile in the open interval (0, 1)"),
    ({"rho": "high"}, "--rho: got 'high'"),
    ({"threshold": -0.5}, "--fixed-threshold: got -0.5; expected a finite number >= 0"),
    ({"mode": "fixed"}, "--fixed-threshold: the fixed gate needs a threshold tau"),
    ({"interpolation": "cubic"}, "interpolation: invalid value 'cubic'"),
])
def test_gate_validate(kwargs, message):
    cfg = GateConfig(**kwargs)  # no check at construction, as before
    with pytest.raises(ConfigError) as err:
        cfg.validate()
    assert str(err.value).startswith(message), str(err.value)


def test_a_valid_gate_config_builds_the_transform():
    """What validate() lets through, the torch-side gate accepts (and the reverse for the refused)."""
    from t3vf_rl.transforms import RollingQuantileGate

    for cfg in (GateConfig(), GateConfig(mode="history", rho=0.7, warmup=0), GateConfig(mode="off"),
                GateConfig(mode="fixed", threshold=0.1, interpolation="nearest")):
        cfg.validate()
        RollingQuantileGate(2, mode=cfg.mode, window=cfg.window, rho=cfg.rho, warmup=cfg.warmup,
                            threshold=cfg.threshold, interpolation=cfg.interpolation)
    for cfg in (GateConfig(mode="bogus"), GateConfig(window=0), GateConfig(rho=1.0), GateConfig(mode="fixed"),
                GateConfig(interpolation="cubic")):
        with pytest.raises(ConfigError):
            cfg.validate()
        with pytest.raises(ValueError):
            RollingQuantileGate(2, mode=cfg.mode, window=cfg.window, rho=cfg.rho, warmup=cfg.warmup,
                                threshold=cfg.threshold, interpolation=cfg.interpolation)
