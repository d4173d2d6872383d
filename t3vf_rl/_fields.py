"""Attribute docstrings of dataclass configs: the text every CLI shows as ``--help``."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap

__all__ = ["field_docs"]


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
