"""Checkpoints: ``model.safetensors`` + ``config.json``; loading never unpickles.

A checkpoint directory holds::

    config.json         {"format": "t3vf_rl.checkpoint", "format_version": 1,
                         "model_class": "ReferenceVF", "config": {...}, "num_slots": 1,
                         "metadata": {...}}
    model.safetensors   every parameter and persistent buffer, by state-dict name

``load_checkpoint`` rebuilds the model from the config dataclass and loads the
tensors with strict name, shape and dtype checks. Every failure (missing,
truncated or foreign file, unknown model class, a config field of the wrong
type or range, wrong shape) raises :class:`CheckpointError` naming the file and
the problem. Config fields are type-checked against the config dataclass
before anything is built: ints are not bools, bools must be JSON booleans
(``"false"`` is refused, not read as true), sizes are >= 1.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from t3vf_rl.validation import UserError

__all__ = [
    "save_checkpoint",
    "load_checkpoint",
    "CheckpointError",
    "checkpoint_fingerprint",
    "resolve_checkpoint",
    "register_model_class",
    "CONFIG_NAME",
    "WEIGHTS_NAME",
]

logger = logging.getLogger(__name__)

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
FORMAT = "t3vf_rl.checkpoint"
FORMAT_VERSION = 1

#: Bundled checkpoints are looked up here by name (``load_checkpoint("reference-pick")``).
PACKAGED_DIR = Path(__file__).resolve().parent.parent / "checkpoints"


class CheckpointError(UserError, RuntimeError):
    """A checkpoint file is missing, truncated, foreign or does not fit the model."""


def _reference() -> type[nn.Module]:
    from t3vf_rl.modules.reference import ReferenceVF

    return ReferenceVF


def _hf() -> type[nn.Module]:
    from t3vf_rl.modules.hf_backbone import HFVFBackbone

    return HFVFBackbone


# Lazy: importing the HF backbone needs the optional ``hf`` extra.
_MODEL_CLASSES: dict[str, Callable[[], type[nn.Module]]] = {
    "ReferenceVF": _reference,
    "HFVFBackbone": _hf,
}


def register_model_class(name: str, factory: Callable[[], type[nn.Module]]) -> None:
    """Make ``load_checkpoint`` able to rebuild another backbone class (a zero-arg factory returning it)."""
    _MODEL_CLASSES[name] = factory


def save_checkpoint(
    model: nn.Module, directory: str | Path, metadata: dict[str, Any] | None = None
) -> Path:
    """Write ``config.json`` and ``model.safetensors`` for ``model`` into ``directory``.

    Args:
        model: a backbone with a dataclass ``config`` (``to_dict()``) and a class name
            known to :func:`load_checkpoint`.
        directory: created if needed; existing files are overwritten.
        metadata: JSON-serialisable extra information (training run, success rate, ...).

    Returns:
        The directory.

    Examples:
        >>> import tempfile
        >>> from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig
        >>> model = ReferenceVF(ReferenceVFConfig.tiny())
        >>> path = save_checkpoint(model, tempfile.mkdtemp())
        >>> loaded = load_checkpoint(path)
        >>> all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), loaded.state_dict().values()))
        True
    """
    from safetensors.torch import save_file

    name = type(model).__name__
    if name not in _MODEL_CLASSES:
        raise CheckpointError(
            f"cannot save {name}: not a registered model class {sorted(_MODEL_CLASSES)}"
        )
    config = getattr(model, "config", None)
    if config is None or not hasattr(config, "to_dict"):
        raise CheckpointError(f"cannot save {name}: it has no dataclass `config` with to_dict()")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model_class": name,
        "config_class": type(config).__name__,
        "config": config.to_dict(),
        "num_slots": int(getattr(model, "num_slots", 1)),
        "metadata": metadata or {},
    }
    try:
        text = json.dumps(payload, indent=2, sort_keys=True)
    except TypeError as err:
        raise CheckpointError(
            f"config or metadata of {name} is not JSON-serialisable: {err}"
        ) from err
    # Contiguous, de-aliased copies: safetensors refuses shared storage.
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    save_file(
        tensors, str(directory / WEIGHTS_NAME), metadata={"format": FORMAT, "model_class": name}
    )
    (directory / CONFIG_NAME).write_text(text + "\n")
    logger.info("saved %s checkpoint (%d tensors) to %s", name, len(tensors), directory)
    return directory


def resolve_checkpoint(dir_or_name: str | Path) -> Path:
    """The checkpoint directory of a path or a packaged name; raises :class:`CheckpointError`.

    Examples:
        >>> resolve_checkpoint("tabletop-clean").name
        'tabletop-clean'
    """
    if not isinstance(dir_or_name, (str, Path)) or not str(dir_or_name).strip():
        # Path("") is the working directory: never look there by accident
        raise CheckpointError(f"checkpoint {dir_or_name!r}: expected a checkpoint directory or a packaged name")
    path = Path(dir_or_name)
    if path.is_dir():
        return path
    packaged = PACKAGED_DIR / str(dir_or_name)
    if packaged.is_dir():
        return packaged
    available = (
        sorted(p.name for p in PACKAGED_DIR.iterdir() if p.is_dir())
        if PACKAGED_DIR.is_dir()
        else []
    )
    raise CheckpointError(
        f"checkpoint {str(dir_or_name)!r} is neither a directory nor a packaged checkpoint name; "
        f"packaged: {available}"
    )


_resolve = resolve_checkpoint


def checkpoint_fingerprint(dir_or_name: str | Path) -> str:
    """``"sha256:<hex>"`` of the checkpoint's ``model.safetensors``: names the weights, not the path.

    Examples:
        >>> checkpoint_fingerprint("tabletop-clean").startswith("sha256:")
        True
    """
    file = resolve_checkpoint(dir_or_name) / WEIGHTS_NAME
    if not file.is_file():
        raise CheckpointError(f"{file}: missing")
    digest = hashlib.sha256()
    with file.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return "sha256:" + digest.hexdigest()


#: Integer config fields that may be 0 (everything else sized must be >= 1).
_ZERO_OK: frozenset[str] = frozenset({"num_keypoints", "action_depth"})


def _check_field(file: Path, where: str, value: Any, tp: Any, name: str) -> None:
    bad = None
    origin = typing.get_origin(tp)
    if tp is bool:
        if not isinstance(value, bool):  # "false" must not load as True
            bad = "a JSON boolean (true/false)"
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            bad = "an integer"
        elif value < (0 if name in _ZERO_OK else 1):
            bad = f"an integer >= {0 if name in _ZERO_OK else 1}"
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            bad = "a finite number"
        elif value < 0 and name.endswith(("weight", "_std", "theta")):
            bad = "a number >= 0"
    elif tp is str:
        if not isinstance(value, str):
            bad = "a string"
    elif origin in (tuple, list):
        inner = (typing.get_args(tp) or (Any,))[0]
        if not isinstance(value, (list, tuple)):
            bad = "a list"
        else:
            for i, item in enumerate(value):
                _check_field(file, where, item, inner, f"{name}[{i}]")
            if origin is tuple and len(typing.get_args(tp)) > 1 and typing.get_args(tp)[1] is not Ellipsis \
                    and len(value) != len(typing.get_args(tp)):
                bad = f"a list of {len(typing.get_args(tp))} items"
    if bad is not None:
        raise CheckpointError(f"{file}: {where}{name!r} is {value!r}; expected {bad}")


def _check_config_types(file: Path, config_cls: type, config: Any) -> None:
    """Every field of the stored config has the dataclass field's type (ints are not bools, bools are strict)."""
    if not isinstance(config, dict):
        raise CheckpointError(f"{file}: 'config' is {type(config).__name__}; expected a JSON object")
    hints = typing.get_type_hints(config_cls)
    names = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(config) - names)
    if unknown:
        raise CheckpointError(f"{file}: unknown config fields {unknown} for {config_cls.__name__}")
    for name, value in config.items():
        _check_field(file, "config field ", value, hints[name], name)


def _read_config(file: Path) -> dict[str, Any]:
    if not file.is_file():
        raise CheckpointError(f"{file}: missing ({CONFIG_NAME} is required next to {WEIGHTS_NAME})")
    try:
        payload = json.loads(file.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(
            f"{file}: not valid JSON ({err}); truncated or not a t3vf_rl config"
        ) from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(
            f'{file}: foreign file (no "format": {FORMAT!r} entry); not a t3vf_rl checkpoint'
        )
    version = payload.get("format_version", 0)
    if isinstance(version, bool) or not isinstance(version, int):
        raise CheckpointError(f"{file}: format_version is {version!r}; expected an integer")
    if version > FORMAT_VERSION:
        raise CheckpointError(
            f"{file}: format_version {version} is newer than supported ({FORMAT_VERSION})"
        )
    for field in ("model_class", "config"):
        if field not in payload:
            raise CheckpointError(f"{file}: missing field {field!r}")
    if not isinstance(payload["model_class"], str):
        raise CheckpointError(f"{file}: model_class is {payload['model_class']!r}; expected a string")
    slots = payload.get("num_slots", 1)
    if isinstance(slots, bool) or not isinstance(slots, int) or slots < 1:
        raise CheckpointError(f"{file}: num_slots is {slots!r}; expected an integer >= 1")
    if not isinstance(payload.get("metadata", {}), dict):
        raise CheckpointError(f"{file}: metadata is {payload['metadata']!r}; expected a JSON object")
    return payload


def _read_weights(file: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    if not file.is_file():
        raise CheckpointError(f"{file}: missing")
    try:
        return load_file(str(file))  # safetensors: a JSON header + raw buffers, no pickle
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(
            f"{file}: unreadable safetensors file ({err}); truncated or foreign?"
        ) from err


def load_checkpoint(dir_or_name: str | Path, map_location: str | torch.device = "cpu") -> nn.Module:
    """Rebuild a backbone from a directory written by :func:`save_checkpoint` (or a packaged name).

    Args:
        dir_or_name: checkpoint directory, or the name of a checkpoint under ``t3vf_rl/checkpoints``.
        map_location: device for the loaded model.

    Returns:
        The model in eval mode, with the saved number of slots.

    Raises:
        CheckpointError: missing, truncated or foreign files; unknown model class; tensors
            missing, unexpected, or of the wrong shape/dtype (the message names file and tensor).
    """
    directory = _resolve(dir_or_name)
    cfg_file, w_file = directory / CONFIG_NAME, directory / WEIGHTS_NAME
    payload = _read_config(cfg_file)
    name = payload["model_class"]
    if name not in _MODEL_CLASSES:
        raise CheckpointError(
            f"{cfg_file}: unknown model_class {name!r}; known: {sorted(_MODEL_CLASSES)}"
        )
    cls = _MODEL_CLASSES[name]()
    config_cls = cls.config_class  # type: ignore[attr-defined]
    _check_config_types(cfg_file, config_cls, payload["config"])
    try:
        config = config_cls.from_dict(dict(payload["config"], num_slots=1))
        model = cls(config)
    except (TypeError, ValueError, AssertionError, RuntimeError, ZeroDivisionError) as err:
        raise CheckpointError(f"{cfg_file}: config does not build a {name}: {err}") from err
    num_slots = payload.get("num_slots", 1)
    if num_slots != 1:
        model.set_num_slots(num_slots)  # type: ignore[attr-defined]
    tensors = _read_weights(w_file)
    expected = model.state_dict()
    # identity-initialised adapter groups added after a checkpoint was written keep their init
    optional = getattr(model, "optional_state_keys", lambda: set())()
    tensors = {**{k: v for k, v in expected.items() if k in optional and k not in tensors}, **tensors}
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise CheckpointError(
            f"{w_file}: tensors do not match {name}: missing {missing[:8]}{'...' if len(missing) > 8 else ''}, "
            f"unexpected {unexpected[:8]}{'...' if len(unexpected) > 8 else ''}"
        )
    for key, ref in expected.items():
        got = tensors[key]
        if got.shape != ref.shape:
            raise CheckpointError(
                f"{w_file}: tensor {key!r} has shape {tuple(got.shape)}, the config builds {tuple(ref.shape)}"
            )
        if got.dtype != ref.dtype:
            raise CheckpointError(
                f"{w_file}: tensor {key!r} has dtype {got.dtype}, expected {ref.dtype}"
            )
    model.load_state_dict(tensors, strict=True)
    logger.info("loaded %s checkpoint from %s", name, directory)
    return model.to(map_location).eval()
