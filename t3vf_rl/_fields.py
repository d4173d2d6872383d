"""Attribute docstrings and choices of dataclass configs: the text every CLI shows as ``--help``."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
from collections.abc import Sequence
from typing import Any

__all__ = ["field_docs", "choice_field", "field_choices"]


def field_docs(cls: type) -> dict[str, str]:
    """``{field: docstring}`` read from the class source (attribute docstrings).

    Examples:
        >>> from t3vf_rl.ttt import TTTConfig
        >>> field_docs(TTTConfig)["batch_size"]
        'B: accepted pairs per update (per slot).'
    """
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body  # type: ignore[attr-defined]
        for node, nxt in zip(body, body[1:], strict=False):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def choice_field(choices: Sequence[str], default: Any) -> Any:
    """A dataclass field whose value (or each item, for a tuple) is one of ``choices``.

    The choices live in the field's metadata, so the command-line builder
    (``t3vf_rl.cli._builder``) writes them into ``--help`` from the same
    constant the config's ``validate()`` checks against: the help cannot drift.

    Examples:
        >>> from dataclasses import dataclass, fields
        >>> @dataclass
        ... class C:
        ...     rule: str = choice_field(("sgd", "nsgd"), "sgd")
        >>> C().rule, field_choices(fields(C)[0])
        ('sgd', ('sgd', 'nsgd'))
    """
    return dataclasses.field(default=default, metadata={"choices": tuple(choices)})


def field_choices(f: dataclasses.Field) -> tuple[str, ...] | None:
    """The choices of a :func:`choice_field` (None for any other field)."""
    return f.metadata.get("choices")
