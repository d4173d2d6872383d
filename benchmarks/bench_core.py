"""Per-step cost of the T3VF bookkeeping: variance + gate + pairing + pair buffer, for N envs.

Everything but the backbone and the env: one step is ActionVariance on K=5
samples, the gate's decision, the pairing's store/emit of 64x64 image, state,
tokens and slot, and the buffer's extend + ready check. No per-env Python loop
is on this path, so the cost should grow far slower than N.

    python benchmarks/bench_core.py [--steps 300] [--envs 1 8 64]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Unbounded

from t3vf_rl import keys as K
from t3vf_rl.data import PairBuffer
from t3vf_rl.modules.action_variance import ActionVariance
from t3vf_rl.transforms import DelayedPairing, RollingQuantileGate

SPECS = {
    K.IMAGE_KEY: Unbounded((3, 64, 64), dtype=torch.uint8),
    K.STATE_KEY: Unbounded((4,)),
    K.INSTRUCTION_TOKENS_KEY: Bounded(0, 257, (64,), dtype=torch.long),
    K.SLOT_KEY: Categorical(64, (), dtype=torch.long),
}


def bench(num_envs: int, steps: int, k: int = 5, chunk: int = 4) -> float:
    variance = ActionVariance()
    gate = RollingQuantileGate(num_envs)
    pairing = DelayedPairing(num_envs, input_keys=list(SPECS), input_specs=SPECS)
    buffer = PairBuffer(num_envs, batch_size=4, capacity=16)
    torch.manual_seed(0)
    image = torch.randint(0, 256, (num_envs, 3, 64, 64), dtype=torch.uint8)
    times = []
    for _ in range(steps):
        td = TensorDict(
            {
                K.ACTION_SAMPLES_KEY: torch.randn(num_envs, k, chunk, 4),
                K.IMAGE_KEY: image,
                K.STATE_KEY: torch.randn(num_envs, 4),
                K.INSTRUCTION_TOKENS_KEY: torch.zeros(num_envs, 64, dtype=torch.long),
                K.SLOT_KEY: torch.arange(num_envs),
                ("next",) + K.IMAGE_KEY: image,
            },
            batch_size=[num_envs],
        )
        start = time.perf_counter()
        variance(td)
        next_td = td.get("next")
        gate._decide(td, next_td)
        pairing._pair(td, next_td)
        pairs = next_td.get(K.PAIR_KEY)
        buffer.extend(pairs.exclude("valid", "age"), pairs.get("valid"))
        buffer.pop_ready()
        times.append(time.perf_counter() - start)
    return statistics.median(times[steps // 10 :])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 8, 64])
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = {n: bench(n, args.steps) for n in args.envs}
    print("| envs N | per-step cost (ms, median) | per env (us) | ratio to N=1 |")
    print("|---:|---:|---:|---:|")
    base = results[args.envs[0]]
    for n, t in results.items():
        print(f"| {n} | {t * 1e3:.3f} | {t * 1e6 / n:.1f} | {t / base:.2f} |")


if __name__ == "__main__":
    main()
