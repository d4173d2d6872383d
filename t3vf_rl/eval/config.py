"""The evaluation config: one dataclass whose field docs become ``--help``, and its validation.

Field docstrings (the string literal under each field) are read from the
source with :mod:`ast`, CleanRL-style, so the documentation lives in one place.
Every validation error names the argument, the value received and what is
expected, with a did-you-mean suggestion for names.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from t3vf_rl._fields import field_docs
from t3vf_rl.ttt.recipe import GateConfig
from t3vf_rl.ttt.trainer import TTTConfig

__all__ = [
    "ConfigError",
    "EvalConfig",
    "EVAL_METHODS",
    "GATE_MODES",
    "build_parser",
    "config_from_args",
    "field_docs",
    "did_you_mean",
]

#: Methods selectable on the command line (the rows of Table 1 / Table 2).
EVAL_METHODS: tuple[str, ...] = ("base", "ttt", "ttt-fixed", "t3vf")
#: Gate modes of ``t3vf``: the paper's rolling window or the official code's whole-history gate.
GATE_MODES: tuple[str, ...] = ("rolling", "history")


class ConfigError(ValueError):
    """A bad command-line argument or config value (the message names both)."""


def did_you_mean(value: str, choices: Sequence[str]) -> str:
    """``"; did you mean 'x'?"`` for the closest choice, or ``""``.

    Examples:
        >>> did_you_mean("tt3vf", ["base", "t3vf"])
        "; did you mean 't3vf'?"
    """
    close = difflib.get_close_matches(value, list(choices), n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else ""


def check_choice(arg: str, value: str, choices: Sequence[str]) -> str:
    """Return ``value`` if it is one of ``choices``, else raise a :class:`ConfigError` naming ``arg``."""
    if value not in choices:
        raise ConfigError(
            f"{arg}: invalid value {value!r}{did_you_mean(value, choices)} (expected one of {list(choices)})"
        )
    return value


@dataclass
class EvalConfig:
    """Evaluate a checkpoint with several test-time methods on the same episodes."""

    checkpoint: str = "tabletop-perturbed"
    """Shipped checkpoint name, checkpoint directory, or ``module:function`` returning a backbone."""
    methods: tuple[str, ...] = ("base", "t3vf")
    """Methods to compare: base, ttt (unfiltered), ttt-fixed (fixed threshold), t3vf (adaptive buffer)."""
    gate_mode: str = "rolling"
    """Gate of t3vf: rolling (the paper's |V|-window quantile) or history (the official code)."""
    split: str = "eval"
    """Episode set: eval (report), validation-perturbed (choose hyperparameters), clean, eval-<dim>, ..."""
    dimensions: tuple[str, ...] = ()
    """Perturbation dimensions to run (empty: all)."""
    levels: tuple[int, ...] = ()
    """Difficulty levels 1-5 to run (empty: all)."""
    tasks: tuple[str, ...] = ()
    """Tasks to run (empty: all)."""
    episodes: int = 8
    """Episodes per dimension, balanced over tasks and levels (0: every episode of the split)."""
    num_envs: int = 8
    """Envs stepped together in one SerialEnv (one adaptation slot each)."""
    seed: int = 0
    """Run seed, mixed into every episode's policy-noise seed (same for all methods)."""
    output_dir: str = ""
    """Run directory (empty: runs/eval-<checkpoint>-<time>). An existing one is resumed."""
    device: str = "cpu"
    """Torch device of the model."""
    gap: int = 4
    """n: prediction gap (steps between o_t and the attained o_{t+n})."""
    batch_size: int = TTTConfig.batch_size
    """B: accepted pairs per query update."""
    num_samples: int = 5
    """K: action samples per step (the executed action is their mean, for every method)."""
    window: int = GateConfig.window
    """|V|: size of the rolling variance buffer."""
    rho: float | None = None
    """Gate quantile (default: 0.3 rolling, 0.7 history)."""
    warmup: int = GateConfig.warmup
    """history gate: accept-all steps at episode start."""
    fixed_threshold: float | None = None
    """tau of ttt-fixed (default: the rho-quantile of base variances on validation episodes)."""
    lr: float = TTTConfig.lr
    """Learning rate of the query optimizer."""
    optimizer: str = TTTConfig.optimizer
    """Query optimizer: adam, adamw or sgd."""
    weight_decay: float = TTTConfig.weight_decay
    """Weight decay of the query optimizer."""
    grad_steps: int = TTTConfig.grad_steps
    """Gradient steps per update on the same B pairs."""
    group: str = TTTConfig.group
    """Adapted parameter group of the backbone."""
    reset_policy: str = TTTConfig.reset_policy
    """episode: restore q at every episode start (the paper); never: continual adaptation."""
    chunk: int = 0
    """Episodes a method runs before the next method's turn (interleaved timing; 0: num_envs)."""
    videos: int = 2
    """Episodes per method recorded as video (attained frames beside the foresight)."""
    plots: bool = True
    """Write the plots (needs matplotlib)."""
    progress: bool = True
    """Show a progress bar (only on a terminal)."""
    suite: str = "tabletop"
    """Environment suite: tabletop, or ``module:object`` with episodes(split) and make_env(episodes, ...)."""
    threads: int = 1
    """torch intra-op threads (1 avoids stalls on small shared CPU machines; 0: torch's default)."""

    def __post_init__(self) -> None:
        self.methods = tuple(self.methods)
        self.dimensions = tuple(self.dimensions)
        self.levels = tuple(int(x) for x in self.levels)
        self.tasks = tuple(self.tasks)

    def validate(self) -> EvalConfig:
        """Check every value; raises :class:`ConfigError` naming the argument."""
        from t3vf_rl.ttt.query_optimizer import OPTIMIZERS
        from t3vf_rl.ttt.trainer import RESET_POLICIES

        if not self.methods:
            raise ConfigError("--methods: needs at least one method")
        for m in self.methods:
            check_choice("--methods", m, EVAL_METHODS)
        if len(set(self.methods)) != len(self.methods):
            raise ConfigError(f"--methods: duplicate methods in {list(self.methods)}")
        check_choice("--gate-mode", self.gate_mode, GATE_MODES)
        check_choice("--optimizer", self.optimizer, OPTIMIZERS)
        check_choice("--reset-policy", self.reset_policy, RESET_POLICIES)
        for name in ("num_envs", "gap", "batch_size", "window", "grad_steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')}: got {getattr(self, name)}; expected an integer >= 1")
        if self.num_samples < 2:
            raise ConfigError(f"--num-samples: got {self.num_samples}; the action variance needs K >= 2")
        for name in ("episodes", "chunk", "videos", "warmup", "threads"):
            if getattr(self, name) < 0:
                raise ConfigError(f"--{name}: got {getattr(self, name)}; expected an integer >= 0")
        if self.rho is not None and not 0.0 < self.rho < 1.0:
            raise ConfigError(f"--rho: got {self.rho}; expected a quantile in the open interval (0, 1)")
        if not self.lr > 0:
            raise ConfigError(f"--lr: got {self.lr}; expected a learning rate > 0")
        if self.weight_decay < 0:
            raise ConfigError(f"--weight-decay: got {self.weight_decay}; expected >= 0")
        for level in self.levels:
            if not 1 <= level <= 5:
                raise ConfigError(f"--levels: got {level}; expected levels in 1..5")
        if self.device != "cpu":
            import torch

            try:
                torch.device(self.device)
            except RuntimeError as err:
                raise ConfigError(f"--device: invalid value {self.device!r} ({err})") from None
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EvalConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


#: Fields that do not change any episode's result (may differ when resuming a run directory).
NON_RESULT_FIELDS: frozenset[str] = frozenset(
    {"num_envs", "output_dir", "chunk", "videos", "plots", "progress", "device", "episodes",
     "dimensions", "levels", "tasks", "methods", "threads", "split"}
)


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


class _Parser(argparse.ArgumentParser):
    """argparse that raises :class:`ConfigError` (with a did-you-mean for unknown options)."""

    def error(self, message: str) -> typing.NoReturn:  # type: ignore[override]
        if message.startswith("unrecognized arguments:"):
            opts = [o for a in self._actions for o in a.option_strings if o.startswith("--")]
            bad = message.split(":", 1)[1].split()
            hints = [f"{b!r}{did_you_mean(b.split('=')[0], opts)}" for b in bad if b.startswith("-")]
            if hints:
                message = "unrecognized arguments: " + ", ".join(hints)
        raise ConfigError(message)


def build_parser(cls: type = EvalConfig, *, prog: str = "t3vf-rl eval", description: str | None = None,
                 defaults: Any = None, exclude: Sequence[str] = ()) -> argparse.ArgumentParser:
    """An argument parser with one ``--kebab-case`` option per dataclass field, help from the field docs.

    Fields in ``exclude`` get no option (they keep their defaults).
    """
    docs = field_docs(cls)
    parser = _Parser(
        prog=prog,
        description=description or (cls.__doc__ or "").strip(),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    hints = typing.get_type_hints(cls)
    base = defaults if defaults is not None else cls()
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        tp, optional = _unwrap_optional(hints[f.name])
        opt = "--" + f.name.replace("_", "-")
        default = getattr(base, f.name)
        helptext = docs.get(f.name, "")
        if tp is bool:
            parser.add_argument(opt, dest=f.name, action=argparse.BooleanOptionalAction, default=default,
                                help=helptext)
        elif typing.get_origin(tp) is tuple:
            item = typing.get_args(tp)[0]
            parser.add_argument(opt, dest=f.name, nargs="*", default=default, metavar=item.__name__.upper(),
                                type=_list_item(opt, item), help=helptext + " Space- or comma-separated.")
        else:
            parser.add_argument(opt, dest=f.name, default=default, type=_scalar(opt, tp, optional),
                                metavar=tp.__name__.upper(), help=helptext)
    return parser


def _scalar(opt: str, tp: type, optional: bool):
    def convert(text: str):
        if optional and text.lower() in ("none", ""):
            return None
        try:
            return tp(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid {tp.__name__} value {text!r}") from None

    convert.__name__ = tp.__name__
    return convert


def _list_item(opt: str, tp: type):
    def convert(text: str):
        try:
            return [tp(t) for t in text.split(",") if t]
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid {tp.__name__} value {text!r}") from None

    convert.__name__ = tp.__name__
    return convert


def config_from_args(argv: Sequence[str], cls: type = EvalConfig, **parser_kwargs) -> Any:
    """Parse ``argv`` into ``cls`` and validate it; raises :class:`ConfigError` on bad arguments.

    Examples:
        >>> config_from_args(["--methods", "base,ttt", "--num-envs", "2"]).methods
        ('base', 'ttt')
    """
    parser = build_parser(cls, **parser_kwargs)
    ns = parser.parse_args(list(argv))
    values = {}
    for f in dataclasses.fields(cls):
        if not hasattr(ns, f.name):  # excluded
            continue
        v = getattr(ns, f.name)
        if isinstance(v, list):  # nargs="*" of comma lists -> flat tuple
            v = tuple(x for part in v for x in (part if isinstance(part, list) else [part]))
        values[f.name] = v
    config = cls(**values)
    if hasattr(config, "validate"):
        config.validate()
    return config
