"""Checkpoints: ``model.safetensors`` + ``config.json``; loading never unpickles.

A checkpoint directory holds::

    config.json         {"format": "t3vf_rl.checkpoint", "format_version": 1,
                         "model_class": "ReferenceVF", "config": {...}, "num_slots": 1,
                         "metadata": {...}}
    model.safetensors   every parameter and persistent buffer, by state-dict name

``load_checkpoint`` rebuilds the model from the config dataclass and loads the
tensors with strict name, shape and dtype checks. Every failure (missing,
truncated or foreign file, unknown model class, wrong shape) raises
:class:`CheckpointError` naming the file and the problem.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = [
    "save_checkpoint",
    "load_checkpoint",
    "CheckpointError",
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


class CheckpointError(RuntimeError):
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


def _resolve(dir_or_name: str | Path) -> Path:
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
    if payload.get("format_version", 0) > FORMAT_VERSION:
        raise CheckpointError(
            f"{file}: format_version {payload.get('format_version')} is newer than supported ({FORMAT_VERSION})"
        )
    for field in ("model_class", "config"):
        if field not in payload:
            raise CheckpointError(f"{file}: missing field {field!r}")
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
    try:
        config = config_cls.from_dict(dict(payload["config"], num_slots=1))
        model = cls(config)
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{cfg_file}: config does not build a {name}: {err}") from err
    num_slots = int(payload.get("num_slots", 1))
    if num_slots != 1:
        model.set_num_slots(num_slots)  # type: ignore[attr-defined]
    tensors = _read_weights(w_file)
    expected = model.state_dict()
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
