"""The commands' shell: logging set-up and the exit-code wrapper every ``t3vf-rl`` command runs in.

The validation vocabulary (:class:`ConfigError`, the ``check_*`` helpers,
resource limits) lives in :mod:`t3vf_rl.validation`, the ground layer the
library's configs use too; it is re-exported here for old imports. Nothing here
imports torch: every command parses and validates its options first, so a bad
argument is refused in well under a second. :func:`run_command` turns a
:class:`~t3vf_rl.validation.UserError` into one line on stderr and exit code 2,
never a traceback.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Callable
from typing import Any, TypeVar

# Re-exported for old imports (``from t3vf_rl.cli._args import ConfigError``); new code imports t3vf_rl.validation.
from t3vf_rl.validation import (  # noqa: F401
    DEFAULT_MAX_MEMORY_GB,
    ConfigError,
    UserError,
    check_choice,
    check_device,
    check_device_available,
    check_float,
    check_int,
    check_memory,
    check_output_dir,
    check_types,
    did_you_mean,
    is_user_error,
    unwrap_optional,
)

T = TypeVar("T")

__all__ = [
    "ConfigError",
    "UserError",
    "scalar_type",
    "DEFAULT_MAX_MEMORY_GB",
    "is_user_error",
    "did_you_mean",
    "check_choice",
    "check_int",
    "check_float",
    "check_types",
    "check_device",
    "check_output_dir",
    "check_memory",
    "configure_logging",
    "run_command",
    "parse_or_code",
    "Parser",
]


def scalar_type(tp: type, optional: bool = False) -> Callable[[str], Any]:
    """An argparse ``type=`` converting to ``tp`` (``optional``: "none"/"" gives None), named for its errors.

    Examples:
        >>> scalar_type(float, optional=True)("none") is None, scalar_type(int)("3")
        (True, 3)
    """

    def convert(text: str) -> Any:
        if optional and text.lower() in ("none", ""):
            return None
        try:
            return tp(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid {tp.__name__} value {text!r}") from None

    convert.__name__ = tp.__name__
    return convert


class Parser(argparse.ArgumentParser):
    """An argparse parser whose refusals raise :class:`ConfigError` (one line, exit code 2 in :func:`run_command`).

    Examples:
        >>> Parser(prog="t3vf-rl x").parse_args(["--bogus"])
        Traceback (most recent call last):
        ...
        t3vf_rl.validation.ConfigError: unrecognized arguments: --bogus
    """

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", argparse.ArgumentDefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):  # type: ignore[override]
        raise ConfigError(message)


def configure_logging(verbose: bool, *, level: int = logging.WARNING) -> None:
    """Library logs at ``level`` (INFO with ``verbose``); third-party INFO lines (torchrl's) and robosuite's
    macro-file warnings only with ``verbose``.

    Call before torch/torchrl are imported: torchrl installs its own handler at
    the level of ``RL_LOGGING_LEVEL`` when it is first imported.
    """
    if not verbose:
        os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    logging.basicConfig(level=logging.INFO if verbose else level, format="%(levelname)s %(name)s: %(message)s")
    if not verbose and "torchrl" in sys.modules:
        logging.getLogger("torchrl").setLevel(logging.WARNING)
    # robosuite (LIBERO) warns at import that it has no private macro file, through its own handler and the
    # root one (so twice): start-up noise, shown with ``verbose`` only. A filter, so its other warnings stay.
    robosuite = logging.getLogger("robosuite_logs")
    for f in [f for f in robosuite.filters if isinstance(f, _MacroFileFilter)]:
        robosuite.removeFilter(f)
    if not verbose:
        robosuite.addFilter(_MacroFileFilter())


class _MacroFileFilter(logging.Filter):
    """Drops robosuite's start-up lines about its private macro file."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return "private macro file" not in message and "setup_macros.py" not in message


def parse_or_code(prog: str, parse: Callable[[], T]) -> T | int:
    """``parse()``'s config, or the exit code to return: 2 after a one-line ``ConfigError`` message
    that points to ``--help``, 0 after ``--help`` itself.

    Examples:
        >>> parse_or_code("t3vf-rl x", lambda: 7)
        7
    """
    try:
        return parse()
    except ConfigError as err:
        print(f"{prog}: error: {err} (see '{prog} --help')", file=sys.stderr)
        return 2
    except SystemExit as exit_:  # --help
        return int(exit_.code or 0)


def run_command(prog: str, body: Callable[[], int]) -> int:
    """Run a command's ``body``; a user error becomes ``<prog>: error: <message>`` on stderr and exit code 2.

    User errors: every :class:`~t3vf_rl.validation.UserError` (:class:`ConfigError`,
    the checkpoint loader's ``CheckpointError``, the evaluation's ``NonFiniteError``,
    the renderer's ``GLContextError``), plus
    ``OSError`` on a path the user named (shown with its path, no traceback).
    Anything else is a bug and keeps its traceback.
    """
    try:
        return int(body() or 0)
    except SystemExit as exit_:  # --help
        return int(exit_.code or 0) if isinstance(exit_.code, (int, type(None))) else 2
    except (KeyboardInterrupt, BrokenPipeError):
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # noqa: BLE001 - re-raised below unless it is a user error
        if isinstance(err, UserError):
            message = " ".join(str(err).split("\n")[0].split()) if str(err) else type(err).__name__
            print(f"{prog}: error: {message}", file=sys.stderr)
            return 2
        if isinstance(err, OSError) and getattr(err, "filename", None):
            print(f"{prog}: error: {err.filename}: {err.strerror or err}", file=sys.stderr)
            return 2
        raise
