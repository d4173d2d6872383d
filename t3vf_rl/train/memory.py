"""The memory a training run will hold, estimated from its config before anything big is allocated.

``t3vf-rl train`` (and :func:`~t3vf_rl.train.bc.train`) refuses a run whose
estimate exceeds ``--max-memory-gb``, like ``t3vf-rl eval``. The parts:

* **dataset in RAM**: the run copies the dataset's ``steps/`` memmap into
  memory (``DemoDataset(in_memory=True)``), so its files' size, plus the
  per-row index tensors of the three dataset views;
* **model**: weights, gradients and AdamW's two moments, 16 bytes per float32
  parameter (counted on the ``meta`` device, or from the checkpoint's
  safetensors header: nothing allocated);
* **one step**: what autograd keeps for the backward of one step, measured by
  running the step's loss on zero inputs of batch 1 and 2 with a
  ``saved_tensors_hooks`` probe on a copy of the model (bytes per sample, and
  a constant), times the batch (``ttt-meta``: per episode of the meta-batch,
  times ``meta.episodes``, plus the plain batch), plus the batch's own
  tensors. The backward's transient gradients are not saved tensors: a factor
  :data:`BACKWARD_FACTOR` covers them (measured peak / saved bytes on the
  reference model);
* **final evaluation**: ``eval_envs`` tabletop envs (``eval_episodes > 0``).

Departure from an exact count: allocator slack and torch's own buffers are
not modelled, nor the page cache of the dataset's files while they are copied
(reclaimable); ``tests/train/test_memory.py`` compares the estimate with the
peak anonymous memory of real runs (within a factor of 2; measured 0.9-1.3x).

Examples:
    >>> from t3vf_rl.train.bc import TrainConfig
    >>> parts = model_memory_gb(TrainConfig(preset="tiny"))
    >>> [(k, round(v, 4)) for k, v in parts.items()]  # doctest: +ELLIPSIS
    [('model, gradients and AdamW state (... parameters x 16 B)', 0.0...)]
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from t3vf_rl import keys as K

__all__ = ["train_memory_gb", "check_train_memory", "model_memory_gb", "dataset_memory_gb", "step_memory_gb",
           "BACKWARD_FACTOR", "EVAL_ENV_MB"]

GB = 1024**3
#: Peak memory of a step over the bytes autograd saved in its forward, per sample (the backward's
#: transient gradients, forward temporaries, allocator slack): measured ~1.5x on the default reference
#: model and ~2.3x on the tiny preset (batch 32-256, 64x64 images); 2.0 keeps both within 1.3x.
BACKWARD_FACTOR: float = 2.0
#: One tabletop env with its renderer (``t3vf_rl.eval.session.TABLETOP_ENV_MB``).
EVAL_ENV_MB: float = 20.0
#: Per row and dataset view: row start, length, step (int64) and the action-row index.
INDEX_BYTES_PER_ROW: int = 4 * 8


def _parameter_count(cfg: Any) -> int:
    """Parameters of the model ``cfg`` trains, without allocating them."""
    from t3vf_rl.train.model import build_model

    if cfg.init_checkpoint:
        from safetensors import safe_open

        from t3vf_rl.modules.checkpoint import WEIGHTS_NAME, resolve_checkpoint

        count = 0
        with safe_open(str(resolve_checkpoint(cfg.init_checkpoint) / WEIGHTS_NAME), framework="pt") as f:
            for name in f.keys():
                shape = f.get_slice(name).get_shape()
                count += int(torch.Size(shape).numel())
        return count
    with torch.device("meta"), torch.random.fork_rng():
        model = build_model(cfg)
    return sum(p.numel() for p in model.parameters())


def model_memory_gb(cfg: Any) -> dict[str, float]:
    """``{description: GB}`` of the model's weights, gradients and AdamW moments (4 x 4 bytes a parameter)."""
    n = _parameter_count(cfg) + (1 if cfg.objective == "ttt-meta" else 0)
    return {f"model, gradients and AdamW state ({n} parameters x 16 B)": 16 * n / GB}


def dataset_memory_gb(path: str | Path) -> dict[str, float]:
    """``{description: GB}`` of the dataset copied into RAM: its ``steps/`` files and the row indices."""
    steps = Path(path) / "steps"
    size = sum(f.stat().st_size for f in steps.rglob("*") if f.is_file() and f.suffix == ".memmap")
    meta = json.loads((Path(path) / "meta.json").read_text())
    rows = int(meta.get("num_rows", 0))
    return {f"dataset in RAM ({rows} rows)": (size + 3 * rows * INDEX_BYTES_PER_ROW) / GB}


def _zeros_batch(config: Any, shape: tuple[int, ...]) -> TensorDict:
    """A demonstration batch of ``shape`` laid out like ``DemoDataset.batch`` (zeros, model's sizes)."""
    from t3vf_rl.modules.reference import CHUNK_MASK_KEY, FUTURE_IMAGE_KEY
    from t3vf_rl.train.dataset import FUTURE_VALID_KEY

    s, c = config.image_size, config.chunk_size
    return TensorDict({
        K.IMAGE_KEY: torch.zeros(*shape, 3, s, s, dtype=torch.uint8),
        K.STATE_KEY: torch.zeros(*shape, config.state_dim),
        K.INSTRUCTION_TOKENS_KEY: torch.zeros(*shape, config.max_instruction_length, dtype=torch.long),
        K.ACTION_CHUNK_KEY: torch.zeros(*shape, c, config.action_dim),
        CHUNK_MASK_KEY: torch.ones(*shape, c, dtype=torch.bool),
        FUTURE_IMAGE_KEY: torch.zeros(*shape, 3, s, s, dtype=torch.uint8),
        FUTURE_VALID_KEY: torch.ones(*shape, dtype=torch.bool),
        "episode": torch.zeros(*shape, dtype=torch.long),
        "step": torch.zeros(*shape, dtype=torch.long),
    }, batch_size=list(shape))


def _saved_bytes(model: torch.nn.Module, loss_fn) -> int:
    """Bytes of the distinct non-parameter storages autograd saves while ``loss_fn()`` runs."""
    params = {p.untyped_storage().data_ptr() for p in model.parameters()}
    seen: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        storage = t.untyped_storage()
        if storage.data_ptr() not in params:
            seen[storage.data_ptr()] = storage.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss = loss_fn()
    del loss
    return sum(seen.values())


def step_memory_gb(cfg: Any) -> dict[str, float]:
    """``{description: GB}`` of one optimisation step at ``cfg``'s batch (measured per sample, see above)."""
    from t3vf_rl.train.model import build_model

    with torch.random.fork_rng():  # the probe never moves the run's random streams
        model = build_model(cfg).train()
        mc = model.config
        batch_bytes = sum(v.numel() * v.element_size() for v in _zeros_batch(mc, (1,)).values(True, True))
        if cfg.objective == "ttt-meta":
            from t3vf_rl.train.meta import META_STAGE_KEY, MetaObjective

            m = cfg.meta
            meta = MetaObjective(model, dataclasses.replace(m, episodes=1))

            def outer(e: int):
                td = _zeros_batch(mc, (e, m.outer_steps))
                if m.inner_updates > 1:  # the last stage: every update's graph is kept
                    td.set(META_STAGE_KEY, torch.full((e, m.outer_steps), m.inner_updates, dtype=torch.long))
                return td

            def at(e: int, b: int) -> int:
                return _saved_bytes(model, lambda: meta(_zeros_batch(mc, (e, m.inner_updates * m.inner_pairs)),
                                                        outer(e), _zeros_batch(mc, (b,)))[0])

            one = at(1, 1)
            per_episode, per_sample = at(2, 1) - one, at(1, 2) - one
            saved = one + (m.episodes - 1) * per_episode + (cfg.batch_size - 1) * per_sample
            rows = cfg.batch_size + m.episodes * (m.inner_updates * m.inner_pairs + m.outer_steps)
            what = (f"one ttt-meta step ({m.episodes} episodes x {m.inner_updates * m.inner_pairs}+"
                    f"{m.outer_steps} rows + batch {cfg.batch_size})")
        else:
            one = _saved_bytes(model, lambda: model.training_loss(_zeros_batch(mc, (1,)))[0])
            per_sample = _saved_bytes(model, lambda: model.training_loss(_zeros_batch(mc, (2,)))[0]) - one
            saved = one + (cfg.batch_size - 1) * per_sample
            rows = cfg.batch_size
            what = f"one step (batch {cfg.batch_size}, {mc.image_size}x{mc.image_size} images)"
    return {what: (BACKWARD_FACTOR * max(saved, 0) + rows * batch_bytes) / GB}


def train_memory_gb(cfg: Any) -> dict[str, float]:
    """Every part of the estimate, ``{description: GB}`` (checked against ``max_memory_gb`` by ``train``).

    The model and dataset parts need no allocation; the step part builds the
    model once (run it after those two passed the limit: see :func:`check_train_memory`).
    """
    parts = {**dataset_memory_gb(cfg.dataset), **model_memory_gb(cfg), **step_memory_gb(cfg)}
    return {**parts, **(_eval_part(cfg) if cfg.eval_episodes > 0 else {})}


def check_train_memory(cfg: Any) -> float:
    """Refuse ``cfg`` (``ConfigError`` naming ``--max-memory-gb``) if its estimate exceeds ``cfg.max_memory_gb``.

    The dataset and the model are checked first (nothing allocated), then the
    step is probed. Returns the total estimate in GB.
    """
    from t3vf_rl.validation import check_memory

    parts = {**dataset_memory_gb(cfg.dataset), **model_memory_gb(cfg)}
    check_memory("--max-memory-gb", parts, cfg.max_memory_gb)
    parts.update(step_memory_gb(cfg))
    if cfg.eval_episodes > 0:
        parts.update(_eval_part(cfg))
    return check_memory("--max-memory-gb", parts, cfg.max_memory_gb)


def _eval_part(cfg: Any) -> dict[str, float]:
    return {f"final evaluation ({cfg.eval_envs} envs x {EVAL_ENV_MB:g} MB)": cfg.eval_envs * EVAL_ENV_MB / 1024}
