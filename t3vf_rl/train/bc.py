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

The pieces live beside it: :mod:`t3vf_rl.train._state` (write, prune, find and
restore checkpoints) and :mod:`t3vf_rl.train._log` (``metrics.csv`` and
TensorBoard); this module keeps the config, the run's parts and the loop.
"""

from __future__ import annotations

import json
import logging
import math
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from t3vf_rl.modules.checkpoint import save_checkpoint
from t3vf_rl.modules.reference import FUTURE_IMAGE_KEY, ReferenceVF
from t3vf_rl.train._log import MetricsLogger, update_ema
from t3vf_rl.train._state import (
    latest_checkpoint,
    load_train_state,
    resume_latest,
    save_train_state,
    write_checkpoint,
)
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


# ---------------------------------------------------------------------- the run's parts
@dataclass
class _Data:
    """The datasets of a run: the training episodes (in memory), the held-out ones, the plain-loss batches'."""

    full: DemoDataset
    train_eps: list[int]
    held_eps: list[int]
    train: DemoDataset
    held: DemoDataset | None
    plain: DemoDataset

    @classmethod
    def load(cls, cfg: TrainConfig) -> _Data:
        full = DemoDataset(cfg.dataset)
        train_eps, held_eps = split_episodes(full, cfg.held_out, seed=cfg.seed)
        data = DemoDataset(cfg.dataset, episodes=train_eps, in_memory=True)
        held = DemoDataset(cfg.dataset, episodes=held_eps) if held_eps else None
        logger.info("training on %s (%d held-out episodes)", data, len(held_eps))
        plain = DemoDataset(cfg.base_dataset, in_memory=True) if cfg.base_dataset else data
        return cls(full, train_eps, held_eps, data, held, plain)


@dataclass
class _Run:
    """What the loop steps: the model, its objective (``meta``: None for ``bc``), AdamW and the LR schedule."""

    model: ReferenceVF
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    data: DemoDataset
    gap: int
    grad_clip: float
    meta: Any = None
    meta_sampler: Any = None

    @property
    def chunk(self) -> int:
        return self.model.config.chunk_size

    @classmethod
    def build(cls, cfg: TrainConfig, data: _Data) -> _Run:
        model = build_model(cfg)
        gap = model.config.foresight_gap if cfg.gap < 0 else cfg.gap
        groups = _shared_lr_groups(model.parameter_groups(cfg.weight_decay), model, cfg)
        meta, meta_sampler = _meta_objective(cfg, model, data.train, gap, groups)
        optimizer = torch.optim.AdamW(groups, lr=cfg.lr, betas=(0.9, 0.95))
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer,
            lambda s: cosine_with_warmup(s, total=cfg.steps, warmup=cfg.warmup_steps, min_ratio=cfg.min_lr_ratio),
        )
        return cls(model, optimizer, scheduler, data.train, gap, cfg.grad_clip, meta, meta_sampler)

    def step(self, batch: Any, step: int) -> tuple[dict[str, Any], torch.Tensor]:
        """One optimizer step on ``batch`` (plus step ``step``'s meta-batch): ``(loss terms, grad norm)``."""
        if self.meta is None:
            loss, info = self.model.training_loss(batch)
        else:
            from t3vf_rl.train.meta import meta_batch

            inner, outer = meta_batch(self.data, self.meta_sampler, step, gap=self.gap, chunk=self.chunk)
            loss, info = self.meta(inner, outer, batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        clipped = list(self.model.parameters()) + ([] if self.meta is None else [self.meta.log_inner_lr])
        gnorm = nn.utils.clip_grad_norm_(clipped, self.grad_clip if self.grad_clip > 0 else float("inf"))
        self.optimizer.step()
        self.scheduler.step()
        return info, gnorm

    def checkpoint(self, run_dir: Path, step: int, elapsed_s: float, *, keep: int) -> None:
        extra = {"elapsed_s": elapsed_s, **({} if self.meta is None else {"log_inner_lr": float(self.meta.log_inner_lr.detach())})}
        write_checkpoint(run_dir, self.model, self.optimizer, self.scheduler, step, keep=keep, extra=extra)

    def resume(self, run_dir: Path) -> tuple[int, float]:
        """Restore the latest checkpoint of ``run_dir`` (if any): ``(step, elapsed seconds)``."""
        start, elapsed_s, extra = resume_latest(run_dir, self.model, self.optimizer, self.scheduler)
        if self.meta is not None and "log_inner_lr" in extra:
            with torch.no_grad():
                self.meta.log_inner_lr.fill_(float(extra["log_inner_lr"]))
        return start, elapsed_s


def _shared_lr_groups(groups: list[dict[str, Any]], model: ReferenceVF, cfg: TrainConfig) -> list[dict[str, Any]]:
    """``groups`` with every weight outside ``cfg.meta.group`` at ``cfg.shared_lr_ratio`` x ``cfg.lr``.

    Each group is split in two (the adapted group at the full rate, the rest scaled) so weight decay
    stays as :meth:`parameter_groups` set it; LambdaLR then scales each group's own initial rate. With
    the ratio 1 the groups are returned unchanged (the optimizer state of earlier runs resumes as before).
    """
    if cfg.shared_lr_ratio == 1.0:
        return groups
    adapted = {id(p) for p in model.adapted_parameters(cfg.meta.group).values()}
    out: list[dict[str, Any]] = []
    for g in groups:
        own = [p for p in g["params"] if id(p) in adapted]
        shared = [p for p in g["params"] if id(p) not in adapted]
        out += [{**g, "params": own}] if own else []
        out += [{**g, "params": shared, "lr": cfg.lr * cfg.shared_lr_ratio}] if shared else []
    return out


def _meta_objective(cfg: TrainConfig, model: ReferenceVF, data: DemoDataset, gap: int,
                    groups: list[dict[str, Any]]) -> tuple[Any, Any]:
    """``(MetaObjective, MetaSampler)`` of ``ttt-meta`` (its learned step size joins ``groups``), or Nones for ``bc``."""
    if cfg.objective == "bc":
        return None, None
    if cfg.objective != "ttt-meta":
        raise ValueError(f"objective={cfg.objective!r} is unknown; expected 'bc' or 'ttt-meta'")
    from t3vf_rl.train.meta import MetaObjective, MetaSampler

    meta_cfg = cfg.meta
    meta = MetaObjective(model, meta_cfg)
    sampler = MetaSampler(data, meta_cfg, gap=gap, seed=cfg.seed)
    if cfg.meta.learn_inner_lr:
        groups.append({"params": [meta.log_inner_lr], "weight_decay": 0.0})
    return meta, sampler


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
    data = _Data.load(cfg)
    run = _Run.build(cfg, data)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    start, prior_elapsed = run.resume(run_dir) if cfg.resume else (0, 0.0)
    step, ema, stopped_early, train_s = _loop(cfg, run_dir, data, run, start, prior_elapsed)
    summary: dict[str, Any] = {
        "steps": step,
        "target_steps": cfg.steps,
        "stopped_early": stopped_early,
        "train_wall_s": round(train_s, 1),
        "dataset": {"path": str(cfg.dataset), **{k: data.full.meta[k] for k in ("num_episodes", "num_transitions")}},
        "train_episodes": len(data.train_eps),
        "held_out_episodes": len(data.held_eps),
        "final_loss_ema": ema,
    }
    if cfg.base_dataset:
        summary["base_dataset"] = {"path": cfg.base_dataset,
                                   **{k: data.plain.meta[k] for k in ("num_episodes", "num_transitions")}}
    if stopped_early and cfg.stop_after:
        return summary
    final_dir = _finish(cfg, run_dir, data, run, step, summary)
    summary["total_wall_s"] = round(time.time() - t_start + prior_elapsed, 1)
    summary["model_dir"] = str(final_dir)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _loop(cfg: TrainConfig, run_dir: Path, data: _Data, run: _Run, start: int,
          prior_elapsed: float) -> tuple[int, dict[str, float], bool, float]:
    """Steps ``start..cfg.steps`` with logs and checkpoints: ``(last step, loss EMAs, stopped early, seconds)``."""
    from tqdm.auto import tqdm

    sampler = EpisodeSampler(data.plain, cfg.batch_size, seed=cfg.seed)
    log = MetricsLogger(run_dir, start, cfg.tensorboard, meta=run.meta is not None)
    bar = tqdm(total=cfg.steps, initial=start, disable=not cfg.progress, desc="bc", dynamic_ncols=True)
    run.model.train()
    t_loop = time.time()
    step = start
    ema: dict[str, float] = {}
    stopped_early = False

    def elapsed() -> float:  # wall time of the whole run, resumed parts included
        return prior_elapsed + time.time() - t_loop

    while step < cfg.steps:
        info, gnorm = run.step(data.plain.batch(sampler.rows(step), gap=run.gap, chunk=run.chunk), step)
        step += 1
        update_ema(ema, info)
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            log.log({"step": step, **{k: float(v) for k, v in info.items()},
                     "lr": max(g["lr"] for g in run.optimizer.param_groups), "grad_norm": float(gnorm),
                     "elapsed_s": round(elapsed(), 1)})
            bar.set_postfix(img=f"{ema['loss_image']:.4f}", act=f"{ema['loss_action']:.3f}")
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            run.checkpoint(run_dir, step, elapsed(), keep=cfg.keep_checkpoints)
        if cfg.stop_after and step - start >= cfg.stop_after and step < cfg.steps:
            stopped_early = True
            break
        if cfg.max_minutes and elapsed() > cfg.max_minutes * 60 and step < cfg.steps:
            run.checkpoint(run_dir, step, elapsed(), keep=cfg.keep_checkpoints)
            stopped_early = True
            logger.warning("max_minutes=%s reached at step %d", cfg.max_minutes, step)
            break
    bar.close()
    log.close()
    return step, ema, stopped_early, elapsed()


def _finish(cfg: TrainConfig, run_dir: Path, data: _Data, run: _Run, step: int, summary: dict[str, Any]) -> Path:
    """The final model, the held-out foresight report and the clean evaluation (into ``summary``)."""
    model = run.model
    model.eval()
    metadata: dict[str, Any] = {"steps": step, "train_config": cfg.to_dict()}
    if run.meta is not None:
        # the test-time rule the objective trained for (choose on validation around it)
        metadata["ttt"] = summary["ttt"] = {
            "optimizer": cfg.meta.inner_rule, "lr": run.meta.inner_lr, "batch_size": cfg.meta.inner_pairs,
            "grad_steps": cfg.meta.inner_steps, "group": cfg.meta.group,
        }
    final_dir = save_checkpoint(model, run_dir / "model", metadata=metadata)
    if data.held is not None and len(data.held):
        summary["held_out_foresight"] = foresight_loss_report(model, data.held, gap=run.gap)
        logger.info("held-out foresight: %s", summary["held_out_foresight"])
    if cfg.eval_episodes > 0:
        from t3vf_rl.train.evaluate import evaluate_clean

        t_eval = time.time()
        summary["eval"] = evaluate_clean(
            model, episodes_per_task=cfg.eval_episodes, num_envs=cfg.eval_envs, mode=cfg.eval_mode,
            seed=cfg.eval_seed, progress=cfg.progress,
        )
        summary["eval_wall_s"] = round(time.time() - t_eval, 1)
    return final_dir
