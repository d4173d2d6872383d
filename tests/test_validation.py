"""The ground validation layer: user errors are one class tree, reported by ``run_command`` whatever is imported."""

from __future__ import annotations

import pickle
import subprocess
import sys

import pytest

from t3vf_rl.cli._args import run_command
from t3vf_rl.validation import ConfigError, UserError, is_user_error


def _user_error_classes():
    from t3vf_rl._finite import NonFiniteError
    from t3vf_rl.envs._gl import GLContextError
    from t3vf_rl.eval.guard import NonFiniteError as GuardNonFinite
    from t3vf_rl.modules.checkpoint import CheckpointError

    assert GuardNonFinite is NonFiniteError
    return [(ConfigError, ValueError), (CheckpointError, RuntimeError), (NonFiniteError, ValueError),
            (GLContextError, RuntimeError)]


@pytest.mark.parametrize("index", range(4))
def test_every_user_error_derives_from_user_error_and_its_builtin(index):
    cls, builtin = _user_error_classes()[index]
    assert issubclass(cls, UserError) and issubclass(cls, builtin)


def test_run_command_reports_any_user_error_subclass_in_one_line(capsys):
    class MyError(UserError):  # a user error run_command has never heard of by name
        pass

    def body() -> int:
        raise MyError("--thing: got 3\nsecond line")

    assert run_command("t3vf-rl x", body) == 2
    assert capsys.readouterr().err == "t3vf-rl x: error: --thing: got 3\n"
    assert not is_user_error(KeyError("x")) and is_user_error(MyError("y"))


def test_user_errors_pickle_with_their_class():
    """Ray ships a worker's user error to the driver: the class and message must survive."""
    from t3vf_rl._finite import NonFiniteError
    from t3vf_rl.modules.checkpoint import CheckpointError

    for err in (ConfigError("--lr: got 0"), CheckpointError("truncated"),
                NonFiniteError("nan", env=1, episode_id=3, key="action")):
        back = pickle.loads(pickle.dumps(err))
        assert type(back) is type(err) and str(back) == str(err) and is_user_error(back)


def test_validation_and_the_cli_shell_import_no_torch():
    code = ("import sys, t3vf_rl.validation, t3vf_rl.cli._args, t3vf_rl.train; "
            "print(sorted(m for m in ('torch', 'torchrl', 'tensordict', 'numpy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
