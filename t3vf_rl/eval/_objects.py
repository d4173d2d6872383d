"""``module:object`` specs of ``--suite`` and ``--checkpoint``: import the object, or a one-line error."""

from __future__ import annotations

import importlib
from typing import Any

from t3vf_rl.validation import ConfigError

__all__ = ["import_object"]


def import_object(spec: str, arg: str) -> Any:
    module, _, attr = spec.partition(":")
    try:
        obj = importlib.import_module(module)
    except ImportError as err:
        raise ConfigError(f"{arg}: cannot import module {module!r} of {spec!r} ({err})") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ConfigError(f"{arg}: module {module!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj
