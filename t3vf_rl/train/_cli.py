"""Dataclass configs -> argparse: each field's docstring (the string literal after it) becomes its ``--help``."""

from __future__ import annotations

import argparse
import dataclasses
import typing
from typing import Any

from t3vf_rl._fields import field_docs

__all__ = ["field_docs", "parser_for", "parse_config"]


def _bool(text: str) -> bool:
    low = text.lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean (true/false), got {text!r}")


def parser_for(cls: type, prog: str, description: str) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` with one ``--field-name`` option per dataclass field."""
    parser = argparse.ArgumentParser(
        prog=prog, description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        kwargs: dict[str, Any] = {"default": default, "help": docs.get(f.name, "")}
        origin = typing.get_origin(hint)
        if hint is bool:
            kwargs.update(type=_bool, metavar="BOOL")
        elif origin in (list, tuple):
            (inner, *_) = typing.get_args(hint) or (str,)
            kwargs.update(type=inner, nargs="+")
        elif hint in (int, float, str):
            kwargs.update(type=hint)
        parser.add_argument("--" + f.name.replace("_", "-"), dest=f.name, **kwargs)
    return parser


def parse_config(cls: type, argv: list[str], prog: str, description: str) -> Any:
    """Parse ``argv`` into an instance of the dataclass ``cls``."""
    ns = parser_for(cls, prog, description).parse_args(argv)
    return cls(**vars(ns))
