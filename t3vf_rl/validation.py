"""The library's validation vocabulary: user errors, argument checks and resource limits (no torch).

Every config and every command checks its values with these helpers, so a
bad argument is refused in well under a second (importing torch and torchrl
takes 4-12 s). Every check raises :class:`ConfigError` with the option, the
value received and what is expected. Every error that is the user's to fix
derives from :class:`UserError`; the commands' ``run_command``
(``t3vf_rl.cli._args``) turns one into one line on stderr and exit code 2,
never a traceback.

Resource limits: a command estimates the memory its options will allocate
before allocating it (:func:`check_memory`) and refuses, with the estimate and
the parts it is made of, when the estimate exceeds ``--max-memory-gb``
(default :data:`DEFAULT_MAX_MEMORY_GB`, raise it to go further).

This is the ground layer: it imports nothing from ``t3vf_rl`` (torch only
inside :func:`check_device_available`, which runs after torch is loaded).

Examples:
    >>> check_int("--steps", 3, min=1)
    3
    >>> issubclass(ConfigError, UserError) and issubclass(ConfigError, ValueError)
    True
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = [
    "UserError",
    "ConfigError",
    "is_user_error",
    "DEFAULT_MAX_MEMORY_GB",
    "did_you_mean",
    "check_choice",
    "check_int",
    "check_float",
    "unwrap_optional",
    "check_types",
    "check_device",
    "check_device_available",
    "check_output_dir",
    "check_output_file",
    "check_input_file",
    "check_memory",
]

#: Default of every ``--max-memory-gb``: estimates above it are refused before anything is allocated.
DEFAULT_MAX_MEMORY_GB: float = 8.0


class UserError(Exception):
    """Base of every error that is the user's to fix (a bad option, checkpoint, input or system setup).

    :func:`t3vf_rl.cli._args.run_command` reports any subclass as one line on
    stderr with exit code 2, never a traceback: :class:`ConfigError` here,
    ``t3vf_rl.modules.checkpoint.CheckpointError``,
    ``t3vf_rl.eval.guard.NonFiniteError`` and ``t3vf_rl.envs._gl.GLContextError``.
    A subclass also derives from the builtin its callers catch (``ValueError``,
    ``RuntimeError``), so existing ``except`` clauses keep working.
    """


class ConfigError(UserError, ValueError):
    """A bad command-line argument or config value (the message names both)."""


def is_user_error(err: BaseException | None) -> bool:
    """Whether ``err`` is a :class:`UserError` (reported in one line with exit code 2, not a traceback).

    Examples:
        >>> is_user_error(ConfigError("--lr: got 0")), is_user_error(KeyError("x"))
        (True, False)
    """
    return isinstance(err, UserError)


def did_you_mean(value: str, choices: Sequence[str]) -> str:
    """``"; did you mean 'x'?"`` for the closest choice, or ``""``.

    Examples:
        >>> did_you_mean("tt3vf", ["base", "t3vf"])
        "; did you mean 't3vf'?"
    """
    close = difflib.get_close_matches(str(value), [str(c) for c in choices], n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else ""


def check_choice(arg: str, value: Any, choices: Sequence[str]) -> Any:
    """Return ``value`` if it is one of ``choices``, else raise a :class:`ConfigError` naming ``arg``.

    Examples:
        >>> check_choice("--pool", "eval", ["none", "train"])
        Traceback (most recent call last):
        ...
        t3vf_rl.validation.ConfigError: --pool: invalid value 'eval' (expected one of ['none', 'train'])
    """
    if value not in choices:
        raise ConfigError(
            f"{arg}: invalid value {value!r}{did_you_mean(value, choices)} (expected one of {list(choices)})"
        )
    return value


def check_int(arg: str, value: Any, *, min: int | None = None, max: int | None = None, what: str = "") -> int:
    """``value`` if it is an int (not a bool) in ``[min, max]``.

    Examples:
        >>> check_int("--steps", 0, min=1)
        Traceback (most recent call last):
        ...
        t3vf_rl.validation.ConfigError: --steps: got 0; expected an integer >= 1
    """
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{arg}: got {value!r}; expected an integer{what}")
    if (min is not None and value < min) or (max is not None and value > max):
        if max is None:
            bound = f">= {min}"
        elif min is None:
            bound = f"<= {max}"
        else:
            bound = f"in {min}..{max}"
        raise ConfigError(f"{arg}: got {value}; expected an integer {bound}{what}")
    return value


def check_float(arg: str, value: Any, *, min: float | None = None, max: float | None = None,
                min_open: bool = False, max_open: bool = False, what: str = "") -> float:
    """``value`` if it is a finite number in the interval (``*_open``: bound excluded).

    Examples:
        >>> check_float("--lr", float("nan"), min=0, min_open=True)
        Traceback (most recent call last):
        ...
        t3vf_rl.validation.ConfigError: --lr: got nan; expected a finite number > 0
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{arg}: got {value!r}; expected a number{what}")
    lo = "" if min is None else (f"> {min:g}" if min_open else f">= {min:g}")
    hi = "" if max is None else (f"< {max:g}" if max_open else f"<= {max:g}")
    expected = "expected a finite number" + (" " + " and ".join(x for x in (lo, hi) if x) if lo or hi else "")
    if not math.isfinite(value):
        raise ConfigError(f"{arg}: got {value}; {expected}{what}")
    if min is not None and (value < min or (min_open and value == min)):
        raise ConfigError(f"{arg}: got {value}; {expected}{what}")
    if max is not None and (value > max or (max_open and value == max)):
        raise ConfigError(f"{arg}: got {value}; {expected}{what}")
    return float(value)


def unwrap_optional(tp: Any) -> tuple[Any, bool]:
    """``(T, True)`` for ``T | None`` / ``Optional[T]``, else ``(tp, False)``.

    Examples:
        >>> unwrap_optional(int | None), unwrap_optional(str)
        ((<class 'int'>, True), (<class 'str'>, False))
    """
    import types

    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _fits(value: Any, tp: Any) -> bool:
    if tp is Any:
        return True
    origin = typing.get_origin(tp)
    if origin is typing.Literal:
        return value in typing.get_args(tp)
    if origin in (tuple, list):
        inner = (typing.get_args(tp) or (Any,))[0]
        return isinstance(value, (tuple, list)) and all(_fits(v, inner) for v in value)
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(tp, type):
        return isinstance(value, tp)
    return True


def check_types(config: Any, *, exclude: Sequence[str] = ()) -> None:
    """Every field of the dataclass ``config`` has its annotated type (ints are not bools, bools are strict).

    Catches values set from JSON (``--hparams``, a saved config) that argparse never converted.

    Examples:
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class C:
        ...     lr: float = 0.1
        >>> check_types(C(lr="fast"))
        Traceback (most recent call last):
        ...
        t3vf_rl.validation.ConfigError: --lr: got 'fast'; expected float
    """
    hints = typing.get_type_hints(type(config))
    for f in dataclasses.fields(config):
        if f.name in exclude:
            continue
        tp, optional = unwrap_optional(hints[f.name])
        value = getattr(config, f.name)
        if value is None and optional:
            continue
        if not _fits(value, tp):
            name = getattr(tp, "__name__", str(tp))
            raise ConfigError(f"--{f.name.replace('_', '-')}: got {value!r}; expected {name}")


_DEVICE = re.compile(r"^(cpu|meta|mps|(cuda|xpu|npu|hpu)(:\d+)?)$")


def check_device(arg: str, value: str) -> str:
    """The syntax of a torch device string, checked without importing torch (availability is checked later).

    Examples:
        >>> check_device("--device", "cuda:1")
        'cuda:1'
    """
    if not isinstance(value, str) or not _DEVICE.match(value):
        raise ConfigError(f"{arg}: invalid value {value!r}; expected a torch device such as cpu, cuda or cuda:0")
    return value


def check_device_available(arg: str, value: str) -> None:
    """After torch is imported: the device exists on this machine."""
    import torch

    kind = value.split(":")[0]
    if kind == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"{arg}: got {value!r} but CUDA is not available on this machine (use --device cpu)")
        index = int(value.split(":")[1]) if ":" in value else 0
        if index >= torch.cuda.device_count():
            raise ConfigError(f"{arg}: got {value!r}; this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif kind == "mps" and not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
        raise ConfigError(f"{arg}: got {value!r} but MPS is not available on this machine")
    elif kind not in ("cpu", "meta", "cuda", "mps"):
        try:
            torch.empty(0, device=value)
        except (RuntimeError, AssertionError) as err:
            raise ConfigError(f"{arg}: device {value!r} is not usable here ({err})") from None


#: Virtual filesystems no run output can live on.
_VIRTUAL = ("/proc", "/sys", "/dev")


def check_output_dir(arg: str, value: str | os.PathLike, *, must_not_exist: bool = False,
                     hint: str = "") -> Path:
    """A directory that is (or can be created) writable: not a file, not under /proc, not read-only.

    Nothing is created. ``must_not_exist``: an existing path is refused (``hint`` says how to override).

    Examples:
        >>> check_output_dir("--output-dir", "/proc/run")
        Traceback (most recent call last):
        ...
        t3vf_rl.validation.ConfigError: --output-dir: '/proc/run' is on a virtual filesystem (/proc); expected a writable directory
    """
    text = os.fspath(value)
    if not text.strip():
        raise ConfigError(f"{arg}: got an empty path; expected a directory")
    path = Path(text).expanduser()
    real = os.path.realpath(path)
    for root in _VIRTUAL:
        if real == root or real.startswith(root + "/"):
            raise ConfigError(f"{arg}: {text!r} is on a virtual filesystem ({root}); expected a writable directory")
    if path.exists():
        if must_not_exist:
            raise ConfigError(f"{arg}: {text!r} already exists{hint}")
        if not path.is_dir():
            raise ConfigError(f"{arg}: {text!r} is a file; expected a directory")
    ancestor = path if path.exists() else path.parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ConfigError(f"{arg}: {text!r} lies under {str(ancestor)!r}, which is a file; expected a directory")
    readonly = bool(os.statvfs(ancestor).f_flag & os.ST_RDONLY)
    if readonly or not os.access(ancestor, os.W_OK | os.X_OK):
        why = "a read-only filesystem" if readonly else "not writable"
        raise ConfigError(f"{arg}: cannot write {text!r}: {str(ancestor)!r} is {why}")
    if path.is_dir():
        blocked = _unwritable_entry(path)
        if blocked is not None:
            raise ConfigError(f"{arg}: cannot write {text!r}: {str(blocked)!r} in it is not writable by this "
                              "user; fix its permissions or use another directory")
    return path


def check_output_file(arg: str, value: str | os.PathLike) -> Path:
    """A file path that can be written: not a directory, in a directory that is (or can be created) writable.

    Nothing is created.

    Examples:
        >>> check_output_file("--out", "/proc/table.md")
        Traceback (most recent call last):
        ...
        t3vf_rl.validation.ConfigError: --out: '/proc' is on a virtual filesystem (/proc); expected a writable directory
    """
    text = os.fspath(value)
    if not text.strip():
        raise ConfigError(f"{arg}: got an empty path; expected a file")
    path = Path(text).expanduser()
    if path.is_dir():
        raise ConfigError(f"{arg}: {text!r} is a directory; expected a file")
    check_output_dir(arg, path.parent)
    if path.exists() and not os.access(path, os.W_OK):
        raise ConfigError(f"{arg}: cannot write {text!r}: it is not writable by this user")
    return path


def check_input_file(arg: str, value: str | os.PathLike, *, what: str = "a file") -> Path:
    """An existing, readable file (``what`` names it in the message).

    Examples:
        >>> check_input_file("--from-diagnose", "/nowhere/diagnose.json", what="a diagnose.json")
        Traceback (most recent call last):
        ...
        t3vf_rl.validation.ConfigError: --from-diagnose: '/nowhere/diagnose.json' does not exist; expected a diagnose.json
    """
    text = os.fspath(value)
    path = Path(text).expanduser()
    if not text.strip() or not path.exists():
        raise ConfigError(f"{arg}: {text!r} does not exist; expected {what}")
    if not path.is_file():
        raise ConfigError(f"{arg}: {text!r} is not a file; expected {what}")
    if not os.access(path, os.R_OK):
        raise ConfigError(f"{arg}: cannot read {text!r}")
    return path


#: Entries of an existing output directory checked by :func:`check_output_dir` (a run directory,
#: a dataset or a training run holds a few hundred at most).
_MAX_CHECKED_ENTRIES = 20_000


def _unwritable_entry(root: Path) -> Path | None:
    """The first file or directory under ``root`` this user cannot write (or list), else ``None``.

    A run rewrites, appends to or deletes what its output directory holds
    (resume, ``--overwrite``, old checkpoints), so one entry it cannot change
    would fail the run midway, after part of the directory was rewritten.
    """
    seen = 0
    for top, dirs, files in os.walk(root, onerror=lambda err: None):
        if not os.access(top, os.W_OK | os.X_OK | os.R_OK):
            return Path(top)
        for name, mode in [*((d, os.R_OK | os.W_OK | os.X_OK) for d in dirs), *((f, os.W_OK) for f in files)]:
            entry = Path(top) / name
            if not entry.is_symlink() and not os.access(entry, mode):
                return entry
            seen += 1
            if seen >= _MAX_CHECKED_ENTRIES:
                return None
    return None


def check_memory(arg: str, parts: Mapping[str, float], limit_gb: float) -> float:
    """Refuse an estimated allocation above ``limit_gb``; ``parts`` maps a description to its GB.

    Returns the total estimate (GB).

    Examples:
        >>> check_memory("--max-memory-gb", {"10000 envs x 3.5 MB": 35.0}, 8.0)
        Traceback (most recent call last):
        ...
        t3vf_rl.validation.ConfigError: --max-memory-gb: these options need about 35.0 GB (10000 envs x 3.5 MB: 35.0 GB), above the limit of 8 GB; lower them or raise --max-memory-gb
    """
    total = float(sum(parts.values()))
    if total > limit_gb:
        detail = ", ".join(f"{k}: {v:.1f} GB" for k, v in sorted(parts.items(), key=lambda kv: -kv[1]) if v >= 0.05)
        raise ConfigError(f"{arg}: these options need about {total:.1f} GB ({detail}), above the limit of "
                          f"{limit_gb:g} GB; lower them or raise --max-memory-gb")
    return total
