"""What one test-time step on q buys on held-out demonstrations, for each checkpoint, side by side.

    python benchmarks/heldout_adaptation.py tabletop-perturbed tabletop-meta [--dataset runs/meta/demos]

For each checkpoint: on the held-out episodes of the training split (5 %, seed 0,
as ``t3vf-rl train``), E=8 episodes per batch, an adaptation time tau per
episode, one inner step on q from B=4 early pairs — on L_img (what T3VF does)
and on the expert's action loss (the oracle) — then the later steps' action and
foresight losses against the unadapted q (same rows, same noise draws), and the
cosine between the two inner gradients (``t3vf_rl.train.meta.heldout_adaptation``).
The step rule is normalised SGD at ``--lr`` (the checkpoint's trained-for alpha
when it has one).
"""

from __future__ import annotations

import argparse
import json

import torch

from t3vf_rl.modules.checkpoint import CONFIG_NAME, load_checkpoint, resolve_checkpoint
from t3vf_rl.train.dataset import DemoDataset, split_episodes
from t3vf_rl.train.meta import MetaConfig, heldout_adaptation


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--dataset", default="runs/meta/demos", help="the perturbed demonstrations (t3vf-rl collect)")
    p.add_argument("--lr", type=float, default=0.0, help="step size (0: the checkpoint's, else 0.05)")
    p.add_argument("--batches", type=int, default=20)
    args = p.parse_args()
    torch.set_num_threads(1)
    full = DemoDataset(args.dataset)
    _, held = split_episodes(full, 0.05, seed=0)
    data = DemoDataset(args.dataset, episodes=held)
    for name in args.checkpoints:
        meta = json.loads((resolve_checkpoint(name) / CONFIG_NAME).read_text()).get("metadata", {})
        lr = args.lr or meta.get("ttt", {}).get("lr", 0.05)
        res = heldout_adaptation(load_checkpoint(name), data, MetaConfig(inner_rule="nsgd"), inner_lr=lr,
                                 gap=4, chunk=4, batches=args.batches)
        print(json.dumps({"checkpoint": name, "lr": round(lr, 4), **{k: round(v, 4) for k, v in res.items()}}))


if __name__ == "__main__":
    main()
