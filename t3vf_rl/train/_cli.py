"""Dataclass configs -> argparse, without importing the module that defines them (which imports torch).

:func:`fields_from_source` reads a config dataclass's fields (name, annotation,
literal default, attribute docstring) from its module's source with
:mod:`ast`: the dataclass stays the single source of truth for options, types,
defaults and ``--help``, and ``t3vf-rl collect`` / ``t3vf-rl train`` can parse
and refuse a bad argument before torch is imported. :func:`parse_values` gives
the option values; the command checks them (:mod:`t3vf_rl.validation`), then
imports the module and builds the dataclass.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib.util
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from t3vf_rl._fields import field_docs
from t3vf_rl.validation import ConfigError, did_you_mean, scalar_type

__all__ = ["VERBOSE", "FieldSpec", "field_docs", "fields_from_source", "parser_for", "parse_values", "parse_config"]


@dataclass(frozen=True)
class FieldSpec:
    """One dataclass field as written in the source."""

    name: str
    annotation: str
    default: Any
    doc: str


def _literal(node: ast.expr | None, where: str) -> Any:
    if node is None:
        raise ConfigError(f"{where}: a config field needs a default to become an option")
    if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "field":  # field(default_factory=...)
        for kw in node.keywords:
            if kw.arg == "default":
                return ast.literal_eval(kw.value)
            if kw.arg == "default_factory" and isinstance(kw.value, ast.Lambda):
                return ast.literal_eval(kw.value.body)
    return ast.literal_eval(node)


def fields_from_source(module: str, cls: str) -> list[FieldSpec]:
    """The fields of dataclass ``cls`` in ``module``, read from the source (the module is not executed).

    Examples:
        >>> [f.name for f in fields_from_source("t3vf_rl.train.collect", "CollectConfig")][:3]
        ['output', 'tasks', 'episodes_per_task']
    """
    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        raise ImportError(f"cannot find module {module!r}")
    tree = ast.parse(Path(spec.origin).read_text())
    node = next((n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == cls), None)
    if node is None:
        raise ImportError(f"{module} has no class {cls!r}")
    out = []
    for item, nxt in zip(node.body, [*node.body[1:], None], strict=True):
        if not (isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name)):
            continue
        doc = ""
        if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
            doc = " ".join(nxt.value.value.split())
        out.append(FieldSpec(item.target.id, ast.unparse(item.annotation),
                             _literal(item.value, f"{cls}.{item.target.id}"), doc))
    return out


def _bool(text: str) -> bool:
    low = text.lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean (true/false), got {text!r}")


class _Parser(argparse.ArgumentParser):
    """argparse that raises :class:`ConfigError` (with a did-you-mean for unknown options)."""

    def error(self, message: str):  # type: ignore[override]
        if message.startswith("unrecognized arguments:"):
            opts = [o for a in self._actions for o in a.option_strings if o.startswith("--")]
            bad = message.split(":", 1)[1].split()
            hints = [f"{b!r}{did_you_mean(b.split('=')[0], opts)}" for b in bad if b.startswith("-")]
            if hints:
                message = "unrecognized arguments: " + ", ".join(hints)
        raise ConfigError(message)


_SCALARS: dict[str, type] = {"int": int, "float": float, "str": str}


def parser_for(fields: list[FieldSpec] | type, prog: str, description: str) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` with one ``--field-name`` option per field (a dataclass or :class:`FieldSpec` list)."""
    if isinstance(fields, type):
        docs = field_docs(fields)
        fields = [FieldSpec(f.name, f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "str"),
                            f.default if f.default is not dataclasses.MISSING else f.default_factory(),  # type: ignore[misc]
                            docs.get(f.name, "")) for f in dataclasses.fields(fields)]
    parser = _Parser(prog=prog, description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in fields:
        kwargs: dict[str, Any] = {"default": f.default, "help": f.doc}
        ann = f.annotation.replace(" ", "")
        if ann == "bool":
            kwargs.update(type=_bool, metavar="BOOL")
        elif ann.startswith(("list[", "tuple[")):
            inner = ann.split("[", 1)[1].split(",")[0].rstrip("]")
            kwargs.update(type=scalar_type(_SCALARS.get(inner, str)), nargs="+")
        elif ann in _SCALARS:
            kwargs.update(type=scalar_type(_SCALARS[ann]))
        parser.add_argument("--" + f.name.replace("_", "-"), dest=f.name, **kwargs)
    return parser


def parse_values(module: str, cls: str, argv: list[str], prog: str, description: str,
                 extra: list[FieldSpec] = ()) -> dict[str, Any]:
    """``{field: value}`` of ``argv`` for dataclass ``cls`` of ``module``, without importing ``module``.

    ``extra``: command-only options (not fields of ``cls``, e.g. ``--verbose``).
    Raises :class:`ConfigError` for an unknown option or a value of the wrong type
    (``--help`` raises ``SystemExit(0)``).
    """
    ns = parser_for([*fields_from_source(module, cls), *extra], prog, description).parse_args(argv)
    return vars(ns)


#: Options every training-side command adds to its config's.
VERBOSE = FieldSpec("verbose", "bool", False, "Show library INFO logs and third-party (torchrl) log lines.")


def parse_config(cls: type, argv: list[str], prog: str, description: str) -> Any:
    """Parse ``argv`` into an instance of the (already imported) dataclass ``cls``."""
    ns = parser_for(cls, prog, description).parse_args(argv)
    return cls(**vars(ns))
