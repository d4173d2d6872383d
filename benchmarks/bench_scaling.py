"""How the cost of base, TTT and T3VF grows with N envs, K samples, B pairs and the backbone's size.

Measured (one torch thread, as the collectors run; medians of thread-CPU time after warm-up):

* ``forward``: one act-time policy forward of the reference VF-VLA for N envs with K samples
  (the per-step cost every method pays), per call and per env;
* ``update``: one :class:`~t3vf_rl.ttt.TTTTrainer` update with N slots each holding B pairs (all
  slots in one batched forward/backward), per call and **per pair**: with batched slots the
  per-pair cost must stay flat in N;
* ``env``: one step of a :class:`~t3vf_rl.envs.TabletopEnv` (physics + render, 64 px).

Per-episode cost per env (a model built from the measured parts, labelled as such):
``steps x (env + forward / N) + updates x update / N``, with the episode length and the updates
per episode of the README's efficiency run (``tabletop-perturbed`` on Robot: base 0, T3VF 0.9, TTT 6.7
updates per episode, ~31 steps). Run::

    python benchmarks/bench_scaling.py --out docs/scaling.json        # table (.md/.json) + plot (.png)
    python benchmarks/bench_scaling.py --quick --out runs/scaling    # a smaller grid (CI-sized)
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type

from t3vf_rl import keys as K
from t3vf_rl.modules.reference import ReferenceVF
from t3vf_rl.modules.tokenizer import ByteTokenizer
from t3vf_rl.ttt import TTTConfig, TTTTrainer

#: Backbone sizes of the size sweep: name -> ReferenceVF config overrides (``default`` is the shipped one).
SIZES: dict[str, dict] = {"small": {"dim": 64, "depth": 2}, "default": {}, "large": {"dim": 256, "depth": 6}}


def cpu_ms(fn: Callable[[], object], repeats: int, warmup: int = 3,
           before: Callable[[], object] | None = None) -> float:
    """Median thread-CPU milliseconds of ``fn()`` (``before()`` runs untimed ahead of each call)."""
    times = []
    for i in range(warmup + repeats):
        if before is not None:
            before()
        t = time.thread_time()
        fn()
        if i >= warmup:
            times.append(time.thread_time() - t)
    return 1e3 * statistics.median(times)


def make_inputs(model: ReferenceVF, n: int, seed: int = 0) -> TensorDict:
    c = model.config
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            K.IMAGE_KEY: torch.randint(0, 256, (n, 3, c.image_size, c.image_size), dtype=torch.uint8, generator=g),
            K.STATE_KEY: torch.randn(n, c.state_dim, generator=g),
            K.INSTRUCTION_TOKENS_KEY: ByteTokenizer(c.max_instruction_length)(["put the red block on the plate"] * n),
            K.SLOT_KEY: torch.arange(n),
        },
        batch_size=[n],
    )


def time_forward(model: ReferenceVF, n: int, k: int, repeats: int) -> float:
    """Milliseconds of one act-time forward for ``n`` envs and ``k`` samples."""
    model.set_num_slots(n)
    model.num_samples = k
    td = make_inputs(model, n)

    def forward() -> None:
        with torch.no_grad(), set_interaction_type(InteractionType.RANDOM):
            model(td.clone(False))

    return cpu_ms(forward, repeats)


def time_update(model: ReferenceVF, n: int, b: int, repeats: int) -> float:
    """Milliseconds of one batched TTT update of ``n`` slots holding ``b`` pairs each."""
    model.set_num_slots(n)
    with torch.no_grad(), set_interaction_type(InteractionType.RANDOM):
        acted = model(make_inputs(model, n))
    inputs = acted.select(*model.pair_input_keys)
    pairs = TensorDict({"inputs": inputs, "target_image": make_inputs(model, n, seed=1)[K.IMAGE_KEY],
                        "valid": torch.ones(n, dtype=torch.bool)}, batch_size=[n])
    trainer = TTTTrainer(model, TTTConfig(batch_size=b, capacity=b + 1))

    def fill() -> None:  # B pairs per slot, every slot ready
        for _ in range(b):
            trainer.observe(pairs.clone())

    def update() -> None:
        result = trainer.update()
        assert result.slots.numel() == n, "every slot must update"

    ms = cpu_ms(update, repeats, before=fill)
    trainer.reset()
    return ms


def time_env(repeats: int) -> float:
    """Milliseconds of one tabletop env step (physics + 64 px render)."""
    from t3vf_rl.envs import TabletopEnv

    env = TabletopEnv(image_size=64)
    td = env.reset()
    action = torch.zeros(env.action_spec.shape)

    def step() -> None:
        nonlocal td
        td["action"] = action
        td = env.step(td)["next"].clone()
        if td["done"].any():
            td = env.reset()

    try:
        return cpu_ms(step, repeats * 4)
    finally:
        env.close()


def episode_cost(env_ms: float, forward_ms: float, update_ms: float, n: int, steps: float,
                 updates: float) -> float:
    """Per-env, per-episode milliseconds: ``steps (env + forward / n) + updates * update / n``.

    Examples:
        >>> episode_cost(2.0, 16.0, 40.0, 8, steps=10, updates=1)
        45.0
    """
    return steps * (env_ms + forward_ms / n) + updates * update_ms / n


def run(envs: Sequence[int], samples: Sequence[int], pairs: Sequence[int], sizes: Sequence[str], repeats: int,
        steps: float, updates: dict[str, float]) -> dict:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    out: dict = {"env_step_ms": time_env(repeats), "steps_per_episode": steps, "updates_per_episode": updates}
    model = ReferenceVF().eval()
    rows = []
    for n in envs:  # N at the defaults K = 5, B = 4
        f, u = time_forward(model, n, 5, repeats), time_update(model, n, 4, repeats)
        rows.append({"N": n, "forward_ms": f, "forward_per_env_ms": f / n, "update_ms": u, "update_per_pair_ms": u / (4 * n),
                     **{f"episode_{m}_ms": episode_cost(out["env_step_ms"], f, u, n, steps, k) for m, k in updates.items()}})
    out["by_envs"] = rows
    out["by_samples"] = [{"K": k, "forward_ms": time_forward(model, 8, k, repeats)} for k in samples]
    out["by_pairs"] = [{"B": b, "update_ms": (u := time_update(model, 8, b, repeats)), "update_per_pair_ms": u / (8 * b)}
                       for b in pairs]
    out["by_size"] = []
    for name in sizes:
        m = ReferenceVF(**SIZES[name]).eval()
        out["by_size"].append({"size": name, "params_M": sum(p.numel() for p in m.parameters()) / 1e6,
                               "forward_ms": time_forward(m, 8, 5, repeats), "update_ms": time_update(m, 8, 4, repeats)})
    return out


def to_markdown(r: dict) -> str:
    methods = list(r["updates_per_episode"])
    lines = [f"env step {r['env_step_ms']:.2f} ms; episode model: {r['steps_per_episode']:g} steps, updates per "
             "episode " + ", ".join(f"{m} {k:g}" for m, k in r["updates_per_episode"].items()), "",
             "| N envs | forward ms | forward / env | update ms (N slots x 4 pairs) | update / pair | "
             + " | ".join(f"{m} ms / episode / env" for m in methods) + " |",
             "|---:|---:|---:|---:|---:|" + "---:|" * len(methods)]
    for row in r["by_envs"]:
        lines.append(f"| {row['N']} | {row['forward_ms']:.1f} | {row['forward_per_env_ms']:.2f} | {row['update_ms']:.1f} | "
                     f"{row['update_per_pair_ms']:.2f} | " + " | ".join(f"{row[f'episode_{m}_ms']:.0f}" for m in methods) + " |")
    lines += ["", "| K samples (N = 8) | forward ms |", "|---:|---:|"]
    lines += [f"| {row['K']} | {row['forward_ms']:.1f} |" for row in r["by_samples"]]
    lines += ["", "| B pairs (N = 8) | update ms | update / pair |", "|---:|---:|---:|"]
    lines += [f"| {row['B']} | {row['update_ms']:.1f} | {row['update_per_pair_ms']:.2f} |" for row in r["by_pairs"]]
    lines += ["", "| backbone | params (M) | forward ms (N = 8, K = 5) | update ms (N = 8, B = 4) |", "|---|---:|---:|---:|"]
    lines += [f"| {row['size']} | {row['params_M']:.2f} | {row['forward_ms']:.1f} | {row['update_ms']:.1f} |"
              for row in r["by_size"]]
    return "\n".join(lines) + "\n"


def plot(r: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = [row["N"] for row in r["by_envs"]]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    axes[0].plot(ns, [row["forward_per_env_ms"] for row in r["by_envs"]], "o-", label="forward / env")
    axes[0].plot(ns, [row["update_per_pair_ms"] for row in r["by_envs"]], "s-", label="update / pair")
    axes[0].set(xscale="log", yscale="log", xlabel="N envs (slots)", ylabel="ms", title="per env / per pair")
    for m in r["updates_per_episode"]:
        axes[1].plot(ns, [row[f"episode_{m}_ms"] for row in r["by_envs"]], "o-", label=m)
    axes[1].set(xscale="log", xlabel="N envs", ylabel="ms per episode per env", title="episode cost (model)")
    axes[2].plot([row["K"] for row in r["by_samples"]], [row["forward_ms"] for row in r["by_samples"]], "o-")
    axes[2].set(xlabel="K samples (N = 8)", ylabel="forward ms", title="forward vs K")
    for ax in axes[:2]:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", type=int, nargs="+", default=[1, 2, 4, 8, 16, 32])
    p.add_argument("--samples", type=int, nargs="+", default=[1, 2, 5, 8, 16])
    p.add_argument("--pairs", type=int, nargs="+", default=[2, 4, 8])
    p.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--steps", type=float, default=31.0, help="episode length of the cost model")
    p.add_argument("--quick", action="store_true", help="N 1 4 16, K 1 5, B 4, default size, 5 repeats")
    p.add_argument("--out", default="", help="write OUT.json, OUT.md and OUT.png (any suffix of OUT is replaced)")
    args = p.parse_args(argv)
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its storage INFO lines
    for name in ("envs", "samples", "pairs"):
        if any(v < 1 or v > 256 for v in getattr(args, name)):
            p.error(f"--{name}: got {getattr(args, name)}; expected integers in [1, 256]")
    if args.quick:
        args.envs, args.samples, args.pairs, args.sizes, args.repeats = [1, 4, 16], [1, 5], [4], ["default"], 5
    result = run(args.envs, args.samples, args.pairs, args.sizes, args.repeats, args.steps,
                 {"base": 0.0, "t3vf": 0.9, "ttt": 6.7})
    md = to_markdown(result)
    print(md)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
        out.with_suffix(".md").write_text(md)
        plot(result, out.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
