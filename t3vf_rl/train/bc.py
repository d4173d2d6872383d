"""Behaviour cloning of a VF-VLA on a demonstration dataset (paper Eq. 3: L_img + lambda L_act).

:func:`train` reads top to bottom: dataset and held-out split, model, AdamW
with a linear-warmup cosine schedule, a deterministic sampler, the loop
(progress bar, CSV/TensorBoard logs, periodic checkpoints), then the final
checkpoint, the held-out image loss against the copy-the-current-frame
baseline and a short in-distribution success evaluation.

Checkpoints never pickle. A training checkpoint ``<run>/checkpoints/step_XXXXXXX/`` holds

* ``model.safetensors`` + ``config.json`` (:func:`~t3vf_rl.modules.checkpoint.save_checkpoint`);
* ``optimizer.safetensors``: the AdamW moment/step tensors by ``"<param index>.<name>"``;
* ``trainer_state.json``: step, param groups, the LR scheduler's state, the
  Python/NumPy RNG states and the torch RNG state (as a list of bytes).

It is written to a temporary directory and renamed, so the latest complete
checkpoint is always loadable. Resuming restores all of it, and the data order
is a pure function of ``(seed, step)`` (:class:`~t3vf_rl.train.dataset.EpisodeSampler`),
so an interrupted and resumed run ends with the same weights as an
uninterrupted one (tested bit for bit).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import random
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from t3vf_rl.modules.checkpoint import load_checkpoint, save_checkpoint
from t3vf_rl.modules.reference import FUTURE_IMAGE_KEY, ReferenceVF
from t3vf_rl.train.config import TrainConfig  # re-exported: the torch-free config lives there
from t3vf_rl.train.dataset import DemoDataset, EpisodeSampler, split_episodes
from t3vf_rl.train.model import build_model

__all__ = [
    "TrainConfig",
    "train",
    "build_model",
    "cosine_with_warmup",
    "save_train_state",
    "load_train_state",
    "latest_checkpoint",
    "foresight_loss_report",
]

logger = logging.getLogger(__name__)


def cosine_with_warmup(step: int, *, total: int, warmup: int, min_ratio: float) -> float:
    """LR multiplier: linear warmup to 1, then cosine decay to ``min_ratio`` at ``total``.

    Examples:
        >>> [round(cosine_with_warmup(s, total=10, warmup=2, min_ratio=0.0), 2) for s in (0, 1, 2, 6, 10)]
        [0.5, 1.0, 1.0, 0.5, 0.0]
    """
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


# ---------------------------------------------------------------------- checkpoints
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


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    """The complete training checkpoint with the highest step in ``run_dir/checkpoints``, if any."""
    root = Path(run_dir) / "checkpoints"
    if not root.is_dir():
        return None
    done = [p for p in root.glob("step_*") if (p / "trainer_state.json").is_file()]
    return max(done, key=lambda p: int(p.name.split("_")[1]), default=None)


# ---------------------------------------------------------------------- reports
@torch.no_grad()
def foresight_loss_report(
    model: ReferenceVF, dataset: DemoDataset, *, gap: int, batch_size: int = 64, max_rows: int = 2048
) -> dict[str, float]:
    """Held-out per-pixel MSE of the foresight vs. the copy-the-current-frame baseline.

    Uses only rows whose target is the exact ``o_{t+n}`` (not clamped at an
    episode end), in the model's [0, 1] pixel scale.
    """
    rows = dataset.action_rows
    fut, valid = dataset.future_rows(rows, gap)
    rows = rows[valid]
    if rows.numel() > max_rows:
        rows = rows[torch.linspace(0, rows.numel() - 1, max_rows).long()]
    model_sum = copy_sum = 0.0
    for i in range(0, rows.numel(), batch_size):
        b = dataset.batch(rows[i : i + batch_size], gap=gap, chunk=model.config.chunk_size)
        b.set(("t3vf", "slot"), torch.zeros(b.batch_size[0], dtype=torch.long))
        pred = model.predict_foresight(b)
        target = b[FUTURE_IMAGE_KEY].float() / 255.0
        current = b[("observation", "image")].float() / 255.0
        model_sum += float((pred - target).pow(2).flatten(1).mean(1).sum())
        copy_sum += float((current - target).pow(2).flatten(1).mean(1).sum())
    n = max(1, rows.numel())
    out = {"image_mse": model_sum / n, "copy_baseline_mse": copy_sum / n, "rows": int(rows.numel())}
    out["ratio"] = out["image_mse"] / max(out["copy_baseline_mse"], 1e-12)
    return out


class _Logger:
    """CSV (always) + TensorBoard (optional) scalar logger; resuming truncates rows past the resumed step."""

    META_FIELDS = ["loss_inner_image", "loss_outer_image", "loss_outer_image_base", "loss_outer_action",
                   "loss_outer_action_base", "loss_oracle_action", "grad_cosine", "inner_lr"]

    def __init__(self, run_dir: Path, start_step: int, tensorboard: bool, meta: bool = False):
        self.path = run_dir / "metrics.csv"
        self.fields = ["step", "loss", "loss_image", "loss_action", "lr", "grad_norm", "elapsed_s"]
        if meta:
            self.fields[-1:-1] = self.META_FIELDS
        rows = []
        if self.path.exists() and start_step > 0:
            with open(self.path) as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= start_step]
        with open(self.path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields)
            w.writeheader()
            w.writerows(rows)
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(run_dir / "tensorboard"), purge_step=start_step or None)
            except ImportError:
                logger.info("tensorboard is not installed (pip install 't3vf-rl[logging]'); CSV only")

    def log(self, row: dict[str, float]) -> None:
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields).writerow({k: row.get(k, "") for k in self.fields})
        if self.tb is not None:
            for k, v in row.items():
                if k != "step":
                    self.tb.add_scalar(f"train/{k}", v, int(row["step"]))

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


# ---------------------------------------------------------------------- the loop
def train(cfg: TrainConfig) -> dict[str, Any]:
    """Run behaviour cloning; return the summary written to ``<output>/summary.json``.

    Examples:
        >>> import os, tempfile
        >>> from t3vf_rl.train.collect import CollectConfig, collect
        >>> tmp = tempfile.TemporaryDirectory()
        >>> _ = collect(CollectConfig(output=f"{tmp.name}/demos", tasks=["lift_red"], episodes_per_task=1,
        ...                           num_envs=1, progress=False))
        >>> summary = train(TrainConfig(dataset=f"{tmp.name}/demos", output=f"{tmp.name}/run", preset="tiny",
        ...                             steps=2, batch_size=4, warmup_steps=1, held_out=0.0, eval_episodes=0,
        ...                             tensorboard=False, progress=False))
        >>> summary["steps"], sorted(os.listdir(f"{tmp.name}/run/model"))
        (2, ['config.json', 'model.safetensors'])
        >>> tmp.cleanup()
    """
    torch.set_num_threads(cfg.num_threads)
    from t3vf_rl.train.memory import check_train_memory

    estimate = check_train_memory(cfg)  # before anything big is allocated or any file written
    logger.info("memory estimate: %.2f GB (limit %g GB)", estimate, cfg.max_memory_gb)
    run_dir = Path(cfg.output)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
    t_start = time.time()

    full = DemoDataset(cfg.dataset)
    train_eps, held_eps = split_episodes(full, cfg.held_out, seed=cfg.seed)
    data = DemoDataset(cfg.dataset, episodes=train_eps, in_memory=True)
    held = DemoDataset(cfg.dataset, episodes=held_eps) if held_eps else None
    logger.info("training on %s (%d held-out episodes)", data, len(held_eps))
    plain = DemoDataset(cfg.base_dataset, in_memory=True) if cfg.base_dataset else data

    model = build_model(cfg)
    gap = model.config.foresight_gap if cfg.gap < 0 else cfg.gap
    chunk = model.config.chunk_size
    groups = model.parameter_groups(cfg.weight_decay)
    meta = None
    if cfg.objective == "ttt-meta":
        from t3vf_rl.train.meta import MetaObjective, MetaSampler, meta_batch

        meta = MetaObjective(model, cfg.meta)
        meta_sampler = MetaSampler(data, cfg.meta, gap=gap, seed=cfg.seed)
        if cfg.meta.learn_inner_lr:
            groups.append({"params": [meta.log_inner_lr], "weight_decay": 0.0})
    elif cfg.objective != "bc":
        raise ValueError(f"objective={cfg.objective!r} is unknown; expected 'bc' or 'ttt-meta'")
    optimizer = torch.optim.AdamW(groups, lr=cfg.lr, betas=(0.9, 0.95))
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer,
        lambda s: cosine_with_warmup(s, total=cfg.steps, warmup=cfg.warmup_steps, min_ratio=cfg.min_lr_ratio),
    )
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    start = 0
    prior_elapsed = 0.0
    ckpt = latest_checkpoint(run_dir) if cfg.resume else None
    if ckpt is not None:
        start = load_train_state(ckpt, model, optimizer, scheduler)
        extra = json.loads((ckpt / "trainer_state.json").read_text())["extra"]
        prior_elapsed = float(extra.get("elapsed_s", 0))
        if meta is not None and "log_inner_lr" in extra:
            with torch.no_grad():
                meta.log_inner_lr.fill_(float(extra["log_inner_lr"]))
        logger.info("resumed from %s (step %d)", ckpt, start)
    sampler = EpisodeSampler(plain, cfg.batch_size, seed=cfg.seed)
    log = _Logger(run_dir, start, cfg.tensorboard, meta=meta is not None)

    from tqdm.auto import tqdm

    bar = tqdm(total=cfg.steps, initial=start, disable=not cfg.progress, desc="bc", dynamic_ncols=True)
    model.train()
    t_loop = time.time()
    step = start
    ema: dict[str, float] = {}
    stopped_early = False

    def elapsed() -> float:
        return prior_elapsed + time.time() - t_loop

    def checkpoint(at: int) -> None:
        save_train_state(
            run_dir / "checkpoints" / f"step_{at:07d}", model, optimizer, scheduler, at,
            extra={"elapsed_s": elapsed(), **({} if meta is None else {"log_inner_lr": float(meta.log_inner_lr)})},
        )
        done = sorted((run_dir / "checkpoints").glob("step_*"), key=lambda p: int(p.name.split("_")[1]))
        for old in done[: -cfg.keep_checkpoints]:
            shutil.rmtree(old, ignore_errors=True)

    while step < cfg.steps:
        batch = plain.batch(sampler.rows(step), gap=gap, chunk=chunk)
        if meta is None:
            loss, info = model.training_loss(batch)
        else:
            inner, outer = meta_batch(data, meta_sampler, step, gap=gap, chunk=chunk)
            loss, info = meta(inner, outer, batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        clipped = list(model.parameters()) + ([] if meta is None else [meta.log_inner_lr])
        gnorm = nn.utils.clip_grad_norm_(clipped, cfg.grad_clip if cfg.grad_clip > 0 else float("inf"))
        optimizer.step()
        scheduler.step()
        step += 1
        for k, v in info.items():
            ema[k] = float(v) if k not in ema else 0.98 * ema[k] + 0.02 * float(v)
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            row = {
                "step": step,
                **{k: float(v) for k, v in info.items()},
                "lr": optimizer.param_groups[0]["lr"],
                "grad_norm": float(gnorm),
                "elapsed_s": round(elapsed(), 1),
            }
            log.log(row)
            bar.set_postfix(img=f"{ema['loss_image']:.4f}", act=f"{ema['loss_action']:.3f}")
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            checkpoint(step)
        if cfg.stop_after and step - start >= cfg.stop_after and step < cfg.steps:
            stopped_early = True
            break
        if cfg.max_minutes and elapsed() > cfg.max_minutes * 60 and step < cfg.steps:
            checkpoint(step)
            stopped_early = True
            logger.warning("max_minutes=%s reached at step %d", cfg.max_minutes, step)
            break
    bar.close()
    log.close()
    train_s = elapsed()
    summary: dict[str, Any] = {
        "steps": step,
        "target_steps": cfg.steps,
        "stopped_early": stopped_early,
        "train_wall_s": round(train_s, 1),
        "dataset": {"path": str(cfg.dataset), **{k: full.meta[k] for k in ("num_episodes", "num_transitions")}},
        "train_episodes": len(train_eps),
        "held_out_episodes": len(held_eps),
        "final_loss_ema": ema,
    }
    if cfg.base_dataset:
        summary["base_dataset"] = {"path": cfg.base_dataset,
                                   **{k: plain.meta[k] for k in ("num_episodes", "num_transitions")}}
    if stopped_early and cfg.stop_after:
        return summary
    model.eval()
    metadata: dict[str, Any] = {"steps": step, "train_config": cfg.to_dict()}
    if meta is not None:
        # the test-time rule the objective trained for (choose on validation around it)
        metadata["ttt"] = summary["ttt"] = {
            "optimizer": cfg.meta.inner_rule, "lr": meta.inner_lr, "batch_size": cfg.meta.inner_pairs,
            "grad_steps": cfg.meta.inner_steps, "group": cfg.meta.group,
        }
    final_dir = save_checkpoint(model, run_dir / "model", metadata=metadata)
    if held is not None and len(held):
        summary["held_out_foresight"] = foresight_loss_report(model, held, gap=gap)
        logger.info("held-out foresight: %s", summary["held_out_foresight"])
    if cfg.eval_episodes > 0:
        from t3vf_rl.train.evaluate import evaluate_clean

        t_eval = time.time()
        summary["eval"] = evaluate_clean(
            model, episodes_per_task=cfg.eval_episodes, num_envs=cfg.eval_envs, mode=cfg.eval_mode,
            seed=cfg.eval_seed, progress=cfg.progress,
        )
        summary["eval_wall_s"] = round(time.time() - t_eval, 1)
    summary["total_wall_s"] = round(time.time() - t_start + prior_elapsed, 1)
    summary["model_dir"] = str(final_dir)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
