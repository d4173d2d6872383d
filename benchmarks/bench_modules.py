"""Speed of the VF backbones on CPU: act-time forward and prefix-cached vs full TTT updates.

Measures, with one thread (``torch.set_num_threads(1)``, as the collectors run):

* ``forward_ms``: one batched policy forward for ``--envs`` envs with K samples
  (no grad, RANDOM exploration), including writing the prefix cache, with the
  act-time shortcuts (``act_time_caches``: the instruction pooled once per
  episode, the Euler-time embeddings once, identity adapters skipped; for the
  reference model also prefix and queries in one joint pass with the last layer
  only for the rows that are read, explicit-math attention, the image encoder's
  input scaling and CoordConv channels folded into its first layer, a functional
  Euler loop in the action head) on the ``"fused"`` kernels (``act_time_path``,
  the default: oneDNN matmuls and convs on weights packed once, GELU and residual
  adds fused into them, the image encoder channels-last, small matmuls as
  ``addmm``; see ``t3vf_rl/modules/_kernels.py``);
* ``forward_prev_ms``: the same forward on the ``"prev"`` kernels (``addmm`` with
  cached transposed weights: the act-time path before the fused kernels), and
  ``forward_old_ms`` without any shortcut (the plain path); the three alternate
  in blocks of 5 calls (after 2 untimed) over ``max(9, --repeats)`` rounds in the
  same run, medians over all timed calls (``forward_speedup_vs_prev`` = prev / new CPU time,
  ``forward_speedup`` = old / new); ``forward_max_abs_diff_vs_prev``: the largest
  difference between the new and the prev path over the action samples (the same
  injected noise), the predicted image (``write_foresight`` on for the check) and
  the prefix cache; ``forward_new_instruction_ms`` with a new instruction at every
  call (the first step of new episodes);
* ``stage_*_ms`` (``--stages 1``): thread-CPU split of the new forward (and
  ``stage_prev_*_ms`` of the prev one): image encoder, trunk (all blocks), action
  head, prefix-cache packing, input checks (``_read_inputs``), the instruction
  cache, the ``encoder_norm`` / ``query_lora`` identity checks, the state encoder,
  the rest (token concatenation, low-res context, final norm, NaN check,
  tensordict);
* ``update_cached_ms`` / ``update_full_ms``: one TTT update on ``--pairs`` pairs,
  i.e. ``image_loss`` + ``autograd.grad`` w.r.t. the image queries, from the
  stored prefix cache or recomputing the prefix from the raw inputs, and their ratio;
* ``train_step_ms``: one behaviour-cloning AdamW step on a batch of ``--train-batch``.

Timings are medians over ``--repeats`` runs after warm-up, as wall time and as
this thread's CPU time (``*_cpu_ms``; steadier when other jobs share the cores;
the cached/full ratio uses it). Run::

    python benchmarks/bench_modules.py                 # reference model
    python benchmarks/bench_modules.py --backbone hf   # Qwen2 backbone (needs the hf extra)
    python benchmarks/bench_modules.py --checkpoint tabletop-perturbed --envs 8 --samples 5

The last, 2026-12-25 on this 2-core AVX-512 machine (AMD EPYC) shared with other
jobs (load average 2.2-2.5), thread-CPU medians, one run: forward **16.26 ms (prev)
-> 11.16 ms (new), 1.46x, i.e. 0.69x** (old 20.64 ms, 1.85x; 12.83 ms with a new
instruction at every call), ``forward_max_abs_diff_vs_prev`` 3.2e-6 (the prefix cache;
actions <= 1e-6); stages new / prev: image encoder 2.95 / 4.17, trunk 4.11 / 7.56,
action head 1.76 / 2.66, cache packing 0.14 / 0.26, input checks 0.12 / 0.12,
instruction cache 0.09 / 0.09, state encoder 0.13 / 0.13, adapter identity checks
(in "rest" for new) - / 0.28, rest 1.02 / 1.00 ms. Three more runs of the same
command in the same hour: 1.59x, 1.49x, 1.43x (0.63-0.70x).
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type

from t3vf_rl import keys as K
from t3vf_rl.modules.reference import FUTURE_IMAGE_KEY, ReferenceVF
from t3vf_rl.modules.tokenizer import ByteTokenizer

logger = logging.getLogger("bench_modules")


@dataclass
class Args:
    """Benchmark arguments."""

    backbone: str = "reference"
    """``reference`` or ``hf``."""
    checkpoint: str = ""
    """A shipped checkpoint name or directory to time instead of an untrained backbone."""
    envs: int = 8
    """Batched envs of the act-time forward."""
    samples: int = 5
    """K, action samples per forward."""
    pairs: int = 4
    """B, pairs per TTT update."""
    train_batch: int = 64
    """Batch of the behaviour-cloning step (0 skips it)."""
    repeats: int = 30
    """Timed repetitions (median reported)."""
    threads: int = 1
    """torch threads."""
    stages: int = 1
    """1: also time the stages of the new forward (``stage_*_ms``); 0: skip."""


def _median_ms(fn: Callable[[], object], repeats: int, warmup: int = 5) -> tuple[float, float]:
    """(wall, thread-CPU) medians in ms; on a shared machine the CPU time is the steadier figure."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.thread_time()
        fn()
        cpu.append(time.thread_time() - c)
        wall.append(time.perf_counter() - w)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu)


def _alternating_ms(
    fns: dict[str, Callable[[], object]], rounds: int, block: int = 5, warmup: int = 2
) -> dict[str, tuple[float, float]]:
    """(wall, thread-CPU) medians in ms of each of ``fns``, timed in alternating blocks.

    Every round runs each function ``warmup`` untimed then ``block`` timed calls, in turn:
    a slow phase of a shared machine hits all of them alike, and each is timed with its
    own weights and kernels warm in the caches, as in a rollout that runs only one of them
    (call-by-call alternation evicts each path's working set with the others').
    """
    wall: dict[str, list[float]] = {k: [] for k in fns}
    cpu: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            for _ in range(warmup):
                fn()
            for _ in range(block):
                w, c = time.perf_counter(), time.thread_time()
                fn()
                cpu[k].append(time.thread_time() - c)
                wall[k].append(time.perf_counter() - w)
    return {k: (1e3 * statistics.median(wall[k]), 1e3 * statistics.median(cpu[k])) for k in fns}


def stage_split(model, forward: Callable[[], object], repeats: int) -> dict[str, float]:
    """Median thread-CPU ms per stage of ``forward()``, timed by wrappers set on the instances."""
    from collections import defaultdict

    acc: dict[str, float] = defaultdict(float)

    def wrap(name: str, obj, meth: str) -> None:
        orig = getattr(obj, meth)

        def timed(*a, **k):
            t = time.thread_time()
            try:
                return orig(*a, **k)
            finally:
                acc[name] += time.thread_time() - t

        setattr(obj, meth, timed)

    wrap("image_encoder", model.image_tokens, "forward")
    for block in getattr(model, "blocks", []):
        wrap("trunk", block, "fast_forward" if hasattr(block, "fast_forward") else "forward")
    if not hasattr(model, "blocks"):
        wrap("trunk", model, "_trunk")
    wrap("action_head", model.action_head, "sample")
    wrap("pack", model, "_pack")
    wrap("read_inputs", model, "_read_inputs")
    wrap("instruction", model, "_instruction")
    wrap("adapter_checks", model, "_encoder_norm")
    wrap("adapter_checks", model, "_lora_slot")
    wrap("state", model.state_encoder, "forward")
    rows: dict[str, list[float]] = defaultdict(list)
    try:
        for i in range(repeats + 5):
            acc.clear()
            t = time.thread_time()
            forward()
            total = time.thread_time() - t
            if i >= 5:
                for name, v in acc.items():
                    rows[name].append(v)
                rows["rest"].append(total - sum(acc.values()))
    finally:
        for obj in [model, model.image_tokens, model.action_head, model.state_encoder,
                    *getattr(model, "blocks", [])]:
            for meth in ("forward", "fast_forward", "_trunk", "sample", "_pack", "_read_inputs",
                         "_instruction", "_encoder_norm", "_lora_slot"):
                obj.__dict__.pop(meth, None)
    return {f"stage_{k}_ms": 1e3 * statistics.median(v) for k, v in rows.items()}


def max_abs_diff_vs_prev(model, td: TensorDict) -> float:
    """Largest |new - prev| over the action samples (the same injected noise), the predicted
    image (``write_foresight`` switched on for the check) and the prefix cache."""
    c = model.config
    batch = td.clone()
    g = torch.Generator().manual_seed(1)
    batch[K.ACTION_NOISE_KEY] = torch.randn(
        batch.shape[0], model.num_samples, c.chunk_size * c.action_dim, generator=g
    )
    keys = [K.ACTION_SAMPLES_KEY, K.PREFIX_CACHE_KEY, K.FORESIGHT_KEY]
    foresight = c.write_foresight
    outs = {}
    try:
        c.write_foresight = True
        model.act_time_caches = True
        for path in ("prev", "fused"):
            model.act_time_path = path
            with torch.no_grad(), set_interaction_type(InteractionType.RANDOM):
                outs[path] = model(batch.clone())
    finally:
        c.write_foresight = foresight
        model.act_time_path = "fused"
    return max(
        (outs["fused"][k] - outs["prev"][k]).abs().max().item()
        for k in keys if k in outs["prev"].keys(True)
    )


def make_backbone(name: str, samples: int):
    if name == "reference":
        return ReferenceVF(num_samples=samples)
    if name == "hf":
        from t3vf_rl.modules.hf_backbone import HFVFBackbone

        return HFVFBackbone(num_samples=samples)
    raise ValueError(f"backbone={name!r}; expected 'reference' or 'hf'")


def make_inputs(model, n: int) -> TensorDict:
    c = model.config
    g = torch.Generator().manual_seed(0)
    s = c.image_size
    return TensorDict(
        {
            K.IMAGE_KEY: torch.randint(0, 256, (n, 3, s, s), dtype=torch.uint8, generator=g),
            K.STATE_KEY: torch.randn(n, c.state_dim, generator=g),
            K.INSTRUCTION_TOKENS_KEY: ByteTokenizer(c.max_instruction_length)(
                ["put the red block on the plate"] * n
            ),
            K.SLOT_KEY: torch.arange(n) % model.num_slots,
        },
        batch_size=[n],
    )


def run(args: Args) -> dict[str, float]:
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.checkpoint:
        from t3vf_rl.modules.checkpoint import load_checkpoint

        model = load_checkpoint(args.checkpoint).eval()
        model.num_samples = args.samples
    else:
        model = make_backbone(args.backbone, args.samples).eval()
    model.set_num_slots(args.envs)
    td = make_inputs(model, args.envs)
    out: dict[str, float] = {"params_M": sum(p.numel() for p in model.parameters()) / 1e6}

    has_paths = hasattr(model, "act_time_path")

    def forward(fast: bool = True, batch: TensorDict = td, path: str = "fused") -> None:
        model.act_time_caches = fast
        if has_paths:
            model.act_time_path = path
        with torch.no_grad(), set_interaction_type(InteractionType.RANDOM):
            model(batch.clone(False))

    # old, prev and new alternate in blocks of 5 calls over --repeats rounds (at least 9)
    variants = {"forward_old": lambda: forward(False), "forward": lambda: forward(True)}
    if has_paths:
        variants["forward_prev"] = lambda: forward(True, path="prev")
    for k, (wall, cpu) in _alternating_ms(variants, max(9, args.repeats)).items():
        out[f"{k}_ms"], out[f"{k}_cpu_ms"] = wall, cpu
    out["forward_speedup"] = out["forward_old_cpu_ms"] / out["forward_cpu_ms"]
    if has_paths:
        out["forward_speedup_vs_prev"] = out["forward_prev_cpu_ms"] / out["forward_cpu_ms"]
        out["forward_max_abs_diff_vs_prev"] = max_abs_diff_vs_prev(model, td)
        model.act_time_path = "fused"
    other = make_inputs(model, args.envs)
    other[K.INSTRUCTION_TOKENS_KEY] = ByteTokenizer(model.config.max_instruction_length)(
        ["push the blue block into the zone"] * args.envs
    )
    flip = [td, other]

    def forward_new_instruction() -> None:
        flip.reverse()
        forward(True, flip[0])

    out["forward_new_instruction_ms"], out["forward_new_instruction_cpu_ms"] = _median_ms(
        forward_new_instruction, args.repeats
    )
    if args.stages:
        out.update(stage_split(model, forward, args.repeats))
        if has_paths:
            prev = stage_split(model, lambda: forward(True, path="prev"), args.repeats)
            out.update({k.replace("stage_", "stage_prev_"): v for k, v in prev.items()})
    model.act_time_caches = True
    if has_paths:
        model.act_time_path = "fused"

    with torch.no_grad():
        acted = model(td.clone())
    pairs = acted[: args.pairs]
    target = make_inputs(model, args.pairs)[K.IMAGE_KEY]
    q = model.image_queries.weight
    cached_in = pairs.select(*model.pair_input_keys)
    full_in = pairs.select(*model.in_keys)

    def update(inputs: TensorDict, use_cache: bool) -> None:
        loss = model.image_loss(inputs, target, use_cache=use_cache)
        torch.autograd.grad(loss.mean(), [q])

    out["update_cached_ms"], out["update_cached_cpu_ms"] = _median_ms(
        lambda: update(cached_in, True), args.repeats
    )
    out["update_full_ms"], out["update_full_cpu_ms"] = _median_ms(
        lambda: update(full_in, False), args.repeats
    )
    out["update_ratio_cached_over_full"] = out["update_cached_cpu_ms"] / out["update_full_cpu_ms"]

    if args.train_batch:
        model.set_num_slots(1)
        model.train()
        batch = make_inputs(model, args.train_batch)
        c = model.config
        batch[K.ACTION_CHUNK_KEY] = torch.rand(args.train_batch, c.chunk_size, c.action_dim) * 2 - 1
        batch[FUTURE_IMAGE_KEY] = batch[K.IMAGE_KEY]
        opt = torch.optim.AdamW(model.parameter_groups(0.01), lr=1e-4)

        def step() -> None:
            loss, _ = model.training_loss(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        out["train_step_ms"], out["train_step_cpu_ms"] = _median_ms(
            step, max(3, args.repeats // 5), warmup=2
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    for name, field in Args.__dataclass_fields__.items():
        parser.add_argument(
            f"--{name.replace('_', '-')}", type=type(field.default), default=field.default
        )
    args = Args(**vars(parser.parse_args()))
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    result = run(args)
    logger.info(
        json.dumps({"args": vars(args), **{k: float(f"{v:.4g}") if "diff" in k else round(v, 3) for k, v in result.items()}}, indent=2)
    )


if __name__ == "__main__":
    main()
