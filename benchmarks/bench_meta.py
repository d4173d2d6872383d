"""Cost of one ``ttt-meta`` training step against one plain behaviour-cloning step, side by side.

    python benchmarks/bench_meta.py [--dataset runs/meta/demos] [--steps 10]

Times (in one process, alternating, one thread) a plain BC step of batch 32 and
the meta-step (E=8 episodes, B=4 inner pairs, C=4 outer steps, base batch 16)
in second- and first-order form, and with the oracle branch and alignment
term of ``tabletop-meta``, on the shipped ``tabletop-perturbed`` weights,
and prints the ratios. Without a dataset it uses random synthetic batches of
the same shapes.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

from t3vf_rl import keys as K
from t3vf_rl.modules.checkpoint import load_checkpoint
from t3vf_rl.modules.reference import CHUNK_MASK_KEY, FUTURE_IMAGE_KEY
from t3vf_rl.tokenizer import ByteTokenizer
from t3vf_rl.train.meta import MetaConfig, MetaObjective


def random_batch(*shape: int) -> TensorDict:
    g = torch.Generator().manual_seed(sum(shape))
    n = 1
    for s in shape:
        n *= s
    return TensorDict(
        {
            K.IMAGE_KEY: torch.randint(0, 256, (n, 3, 64, 64), dtype=torch.uint8, generator=g),
            K.STATE_KEY: torch.randn(n, 4, generator=g),
            K.INSTRUCTION_TOKENS_KEY: ByteTokenizer(64)(["push the blue cube to the zone"] * n),
            K.ACTION_CHUNK_KEY: torch.randn(n, 4, 4, generator=g),
            CHUNK_MASK_KEY: torch.ones(n, 4, dtype=torch.bool),
            FUTURE_IMAGE_KEY: torch.randint(0, 256, (n, 3, 64, 64), dtype=torch.uint8, generator=g),
        },
        batch_size=[n],
    ).reshape(*shape)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = load_checkpoint("tabletop-perturbed").train()
    second = MetaObjective(model, MetaConfig())
    first = MetaObjective(model, MetaConfig(first_order=True))
    full = MetaObjective(model, MetaConfig(oracle_weight=1.0, align_weight=0.5))  # tabletop-meta's objective
    inner, outer, base, bc = random_batch(8, 4), random_batch(8, 4), random_batch(16), random_batch(32)

    def bc_step() -> None:
        loss, _ = model.training_loss(bc.clone())
        loss.backward()

    def meta_step(obj: MetaObjective) -> None:
        loss, _ = obj(inner.clone(), outer.clone(), base.clone())
        loss.backward()

    runs = {"bc (batch 32)": bc_step, "ttt-meta 2nd order": lambda: meta_step(second),
            "ttt-meta 1st order": lambda: meta_step(first),
            "+ oracle + alignment": lambda: meta_step(full)}
    times: dict[str, list[float]] = {k: [] for k in runs}
    for fn in runs.values():  # warm-up
        fn()
        model.zero_grad()
    for _ in range(args.steps):
        for name, fn in runs.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
            model.zero_grad()
    ref = sorted(times["bc (batch 32)"])[len(times["bc (batch 32)"]) // 2]
    for name, ts in times.items():
        med = sorted(ts)[len(ts) // 2]
        print(f"{name:<22} median {1000 * med:7.1f} ms   x{med / ref:4.2f} of bc")


if __name__ == "__main__":
    main()
