"""Resumable training state of :func:`t3vf_rl.train.bc.train`: write, prune, find and restore checkpoints.

A training checkpoint ``<run>/checkpoints/step_XXXXXXX/`` holds the model
(``model.safetensors`` + ``config.json``), the AdamW moments
(``optimizer.safetensors``) and ``trainer_state.json`` (step, param groups,
scheduler, Python/NumPy/torch RNG states, free-form ``extra``). No pickle.

Examples:
    >>> import tempfile
    >>> from t3vf_rl.train.bc import TrainConfig, build_model
    >>> tmp = tempfile.TemporaryDirectory()
    >>> model = build_model(TrainConfig(preset="tiny"))
    >>> opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    >>> sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    >>> for step in (1, 2, 3):
    ...     _ = write_checkpoint(tmp.name, model, opt, sched, step, keep=2)
    >>> latest_checkpoint(tmp.name).name, len(list((Path(tmp.name) / "checkpoints").iterdir()))
    ('step_0000003', 2)
    >>> resume_latest(tmp.name, model, opt, sched)
    (3, 0.0, {})
    >>> tmp.cleanup()
"""

from __future__ import annotations

import json
import logging
import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from t3vf_rl.modules.checkpoint import load_checkpoint, save_checkpoint

__all__ = ["save_train_state", "load_train_state", "latest_checkpoint", "write_checkpoint", "resume_latest"]

logger = logging.getLogger(__name__)


def _rng_state() -> dict[str, Any]:
    py = random.getstate()
    return {
        "torch": torch.get_rng_state().tolist(),
        "numpy": json.loads(json.dumps(np.random.get_state()[1:], default=lambda a: a.tolist())),
        "numpy_key": np.random.get_state()[0],
        "python": [py[0], list(py[1]), py[2]],
    }


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
    keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((state["numpy_key"], np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


def save_train_state(
    directory: str | os.PathLike,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    step: int,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a resumable training checkpoint (safetensors + JSON, no pickle) atomically."""
    from safetensors.torch import save_file

    directory = Path(directory)
    tmp = directory.parent / f".{directory.name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    save_checkpoint(model, tmp, metadata={"step": step})
    opt_state = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, Any] = {}
    for pid, st in opt_state["state"].items():
        for name, value in st.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{pid}.{name}"] = value.detach().cpu().contiguous().clone()
            else:
                scalars[f"{pid}.{name}"] = value
    save_file(tensors, str(tmp / "optimizer.safetensors"))
    sched = {k: v for k, v in scheduler.state_dict().items() if k != "lr_lambdas"}
    state = {
        "step": step,
        "param_groups": opt_state["param_groups"],
        "optimizer_scalars": scalars,
        "scheduler": sched,
        "rng": _rng_state(),
        "extra": extra or {},
    }
    (tmp / "trainer_state.json").write_text(json.dumps(state))
    if directory.exists():
        shutil.rmtree(directory)
    os.replace(tmp, directory)
    return directory


def load_train_state(
    directory: str | os.PathLike,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
) -> int:
    """Restore model, optimizer, scheduler and RNG from :func:`save_train_state`; return the step."""
    from safetensors.torch import load_file

    directory = Path(directory)
    loaded = load_checkpoint(directory)
    model.load_state_dict(loaded.state_dict())
    state = json.loads((directory / "trainer_state.json").read_text())
    tensors = load_file(str(directory / "optimizer.safetensors"))
    per_param: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        pid, name = key.split(".", 1)
        per_param.setdefault(int(pid), {})[name] = value
    for key, value in state["optimizer_scalars"].items():
        pid, name = key.split(".", 1)
        per_param.setdefault(int(pid), {})[name] = value
    groups = state["param_groups"]
    for g in groups:
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
    optimizer.load_state_dict({"state": per_param, "param_groups": groups})
    sched = dict(state["scheduler"])
    sched["lr_lambdas"] = [None] * len(optimizer.param_groups)
    scheduler.load_state_dict(sched)
    _set_rng_state(state["rng"])
    return int(state["step"])


def _step_of(path: Path) -> int:
    return int(path.name.split("_")[1])


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    """The complete training checkpoint with the highest step in ``run_dir/checkpoints``, if any."""
    root = Path(run_dir) / "checkpoints"
    if not root.is_dir():
        return None
    done = [p for p in root.glob("step_*") if (p / "trainer_state.json").is_file()]
    return max(done, key=_step_of, default=None)


def write_checkpoint(
    run_dir: str | os.PathLike,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    step: int,
    *,
    keep: int,
    extra: dict[str, Any] | None = None,
) -> Path:
    """:func:`save_train_state` to ``run_dir/checkpoints/step_<step>``, then delete all but the newest ``keep``."""
    root = Path(run_dir) / "checkpoints"
    path = save_train_state(root / f"step_{step:07d}", model, optimizer, scheduler, step, extra=extra)
    for old in sorted(root.glob("step_*"), key=_step_of)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return path


def resume_latest(
    run_dir: str | os.PathLike,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
) -> tuple[int, float, dict[str, Any]]:
    """Restore the latest checkpoint of ``run_dir`` if there is one: ``(step, elapsed seconds, extra)``.

    ``(0, 0.0, {})`` when there is none (a fresh run; nothing is touched).
    """
    ckpt = latest_checkpoint(run_dir)
    if ckpt is None:
        return 0, 0.0, {}
    start = load_train_state(ckpt, model, optimizer, scheduler)
    extra = json.loads((ckpt / "trainer_state.json").read_text())["extra"]
    logger.info("resumed from %s (step %d)", ckpt, start)
    return start, float(extra.get("elapsed_s", 0)), extra
