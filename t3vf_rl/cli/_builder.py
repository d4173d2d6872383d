"""Dataclass config -> argparse parser: the one builder every config-driven command uses.

Every field of the config becomes one ``--kebab-case`` option, in one dialect
for every command:

* help is the field's attribute docstring (:func:`t3vf_rl._fields.field_docs`),
  with its default; a :func:`~t3vf_rl._fields.choice_field`'s choices are
  written from the config's own constant (the one its ``validate()`` checks);
* a nested dataclass field flattens to ``--<field>-<subfield>``
  (``TrainConfig.meta.inner_lr`` is ``--meta-inner-lr``) in its own help
  section; metadata ``{"prefix": ""}`` flattens it without a prefix (a
  command's options around a library config);
* a ``bool`` is a flag pair, ``--x`` / ``--no-x``;
* a ``tuple[...]`` / ``list[...]`` takes items separated by spaces or commas;
* ``T | None`` takes ``none`` (or an empty string) for None.

Values are converted here and checked by the config's ``validate()``, so a
bad value gets the config's message (the option, the value, what is
expected) as a :class:`~t3vf_rl.validation.ConfigError`; an unknown option gets a
did-you-mean. Nothing here imports torch.

Examples:
    >>> from t3vf_rl.train.config import TrainConfig
    >>> argv = ["--steps", "3", "--no-resume", "--meta-inner-lr", "0.5", "--meta-episodes", "2"]
    >>> cfg = parse_config(argv, TrainConfig, prog="demo", validate=False)
    >>> cfg.steps, cfg.resume, cfg.meta.inner_lr, cfg.meta.episodes
    (3, False, 0.5, 2)
    >>> from t3vf_rl.eval.config import EvalConfig
    >>> parse_config(["--levels", "1,2", "3"], EvalConfig, prog="demo").levels
    (1, 2, 3)
    >>> parse_config(["--meta-inner-lr", "x"], TrainConfig, prog="demo")
    Traceback (most recent call last):
    ...
    t3vf_rl.validation.ConfigError: argument --meta-inner-lr: invalid float value 'x'
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from collections.abc import Sequence
from typing import Any

from t3vf_rl._fields import field_choices, field_docs
from t3vf_rl.cli._args import Parser, scalar_type
from t3vf_rl.validation import ConfigError, did_you_mean, unwrap_optional

__all__ = ["ConfigParser", "build_parser", "build_config", "parse_config", "options"]

#: Words that were values of a boolean option before booleans became ``--x`` / ``--no-x`` flags.
_BOOL_WORDS = frozenset({"true", "false", "yes", "no", "on", "off", "0", "1"})


class ConfigParser(Parser):
    """A :class:`~t3vf_rl.cli._args.Parser` whose unknown-option errors carry a did-you-mean."""

    def error(self, message: str) -> typing.NoReturn:  # type: ignore[override]
        if message.startswith("unrecognized arguments:"):
            opts = [o for a in self._actions for o in a.option_strings if o.startswith("--")]
            bad = message.split(":", 1)[1].split()
            hints = [f"{b!r}{did_you_mean(b.split('=')[0], opts)}" if b.startswith("-")
                     else f"{b!r} (a boolean option is a flag, --x or --no-x, and takes no value)"
                     for b in bad if b.startswith("-") or b.lower() in _BOOL_WORDS]  # `--resume false`: old
            if hints:
                message = "unrecognized arguments: " + ", ".join(hints)
        raise ConfigError(message)


@dataclasses.dataclass(frozen=True)
class _Leaf:
    """One option: the field's path in the config, its flag, type, default, help, choices and section."""

    path: tuple[str, ...]
    option: str
    type: Any
    default: Any
    help: str
    choices: tuple[str, ...] | None
    section: tuple[str, str] | None  # (title, description) of a nested config's help section


def _leaves(cls: type, base: Any, exclude: Sequence[str] = (), prefix: str = "", path: tuple[str, ...] = (),
            section: tuple[str, str] | None = None) -> typing.Iterator[_Leaf]:
    """Every non-dataclass field of ``cls`` (defaults from the instance ``base``), nested ones flattened."""
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        where = (*path, f.name)
        if ".".join(where) in exclude:
            continue
        tp, default = hints[f.name], getattr(base, f.name)
        if dataclasses.is_dataclass(tp):
            sub = f.metadata.get("prefix", f"{f.name}_")
            title = f"--{(prefix + sub).replace('_', '-')}* options"
            yield from _leaves(tp, default, exclude, prefix + sub, where,
                               (title, docs.get(f.name, "")) if sub else section)
        else:
            yield _Leaf(where, "--" + (prefix + f.name).replace("_", "-"), tp, default, docs.get(f.name, ""),
                        field_choices(f), section)


def _add_option(group: Any, leaf: _Leaf) -> None:
    tp, optional = unwrap_optional(leaf.type)
    dest, metavar = ".".join(leaf.path), "{" + ",".join(leaf.choices) + "}" if leaf.choices else None
    if tp is bool:
        group.add_argument(leaf.option, dest=dest, action=argparse.BooleanOptionalAction, default=leaf.default,
                           help=leaf.help)
    elif typing.get_origin(tp) in (tuple, list):
        item = typing.get_args(tp)[0]
        group.add_argument(leaf.option, dest=dest, nargs="*", default=leaf.default, type=_list_item(item),
                           metavar=metavar or item.__name__.upper(), help=leaf.help + " Space- or comma-separated.")
    else:
        group.add_argument(leaf.option, dest=dest, default=leaf.default, type=scalar_type(tp, optional),
                           metavar=metavar or tp.__name__.upper(), help=leaf.help)


def build_parser(cls: type, *, prog: str, description: str | None = None,
                 exclude: Sequence[str] = ()) -> ConfigParser:
    """A parser with one option per (flattened) field of the dataclass ``cls``, defaults from ``cls()``.

    Fields in ``exclude`` (``"name"`` or ``"nested.name"``) get no option: they keep their defaults.
    """
    parser = ConfigParser(prog=prog, description=description or (cls.__doc__ or "").strip())
    groups: dict[tuple[str, str], Any] = {}
    for leaf in _leaves(cls, cls(), exclude):
        group: Any = parser
        if leaf.section is not None:  # a nested config: its own help section
            if leaf.section not in groups:
                groups[leaf.section] = parser.add_argument_group(leaf.section[0], leaf.section[1] or None)
            group = groups[leaf.section]
        _add_option(group, leaf)
    return parser


def _list_item(tp: type):
    def convert(text: str) -> list[Any]:
        try:
            return [tp(t) for t in text.split(",") if t]
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid {tp.__name__} value {text!r}") from None

    convert.__name__ = tp.__name__
    return convert


def _build(cls: type, values: dict[tuple[str, ...], Any], path: tuple[str, ...] = ()) -> Any:
    """An instance of ``cls`` from the parsed leaf values (absent ones keep the defaults)."""
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        where = (*path, f.name)
        if dataclasses.is_dataclass(hints[f.name]):
            kwargs[f.name] = _build(hints[f.name], values, where)
        elif where in values:
            v = values[where]
            if isinstance(v, list):  # nargs="*" of comma lists -> one flat list, in the field's container
                flat = [x for part in v for x in (part if isinstance(part, list) else [part])]
                v = list(flat) if typing.get_origin(unwrap_optional(hints[f.name])[0]) is list else tuple(flat)
            kwargs[f.name] = v
    return cls(**kwargs)


def build_config(cls: type, namespace: argparse.Namespace, *, validate: bool = True) -> Any:
    """The ``cls`` instance of a namespace parsed by :func:`build_parser` (``validate()``-d unless told not)."""
    config = _build(cls, {tuple(k.split(".")): v for k, v in vars(namespace).items()})
    if validate and hasattr(config, "validate"):
        config.validate()
    return config


def parse_config(argv: Sequence[str], cls: type, *, prog: str, description: str | None = None,
                 exclude: Sequence[str] = (), validate: bool = True) -> Any:
    """Parse ``argv`` into ``cls`` (and ``validate()`` it); raises :class:`ConfigError` on bad arguments.

    ``--help`` prints the help and raises ``SystemExit(0)``.
    """
    parser = build_parser(cls, prog=prog, description=description, exclude=exclude)
    return build_config(cls, parser.parse_args(list(argv)), validate=validate)


def options(cls: type, *, exclude: Sequence[str] = ()) -> dict[str, tuple[str, ...]]:
    """``{option: field path}`` of the parser of ``cls`` (the defaults test walks it).

    Examples:
        >>> from t3vf_rl.train.config import TrainConfig
        >>> options(TrainConfig)["--meta-inner-lr"]
        ('meta', 'inner_lr')
    """
    return {leaf.option: leaf.path for leaf in _leaves(cls, cls(), exclude)}
