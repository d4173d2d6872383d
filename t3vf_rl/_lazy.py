"""Lazy re-exports for a package's ``__init__`` (PEP 562): a name is imported from its submodule on first use.

Why: the command lines parse and refuse bad arguments before torch is imported, so
packages whose submodules import torch (``t3vf_rl.ttt``, ``t3vf_rl.eval.diagnose``,
the HF backbone of ``t3vf_rl.modules``) re-export their names lazily.

Examples:
    >>> __getattr__ = lazy_getattr("json", {"JSONDecoder": "decoder"}, {})
    >>> __getattr__("JSONDecoder").__module__
    'json.decoder'
    >>> __getattr__("nope")
    Traceback (most recent call last):
    ...
    AttributeError: module 'json' has no attribute 'nope'
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["lazy_getattr"]


def lazy_getattr(package: str, exports: Mapping[str, str], namespace: dict[str, Any]) -> Callable[[str], Any]:
    """The module ``__getattr__`` of ``package``: ``exports`` maps a public name to its submodule; the
    value found is cached in ``namespace`` (the package's ``globals()``), so each name is looked up once."""

    def __getattr__(name: str) -> Any:
        if name in exports:
            value = getattr(importlib.import_module(f"{package}.{exports[name]}"), name)
            namespace[name] = value
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__
