"""What one test-time step on q buys on held-out demonstrations, for each checkpoint, side by side.

    python benchmarks/heldout_adaptation.py tabletop-perturbed tabletop-meta [--dataset runs/meta/demos]

For each checkpoint: on the held-out episodes of the training split (5 %, seed 0,
as ``t3vf-rl train``), E=8 episodes per batch, an adaptation time tau per
episode, one inner step on q from B=4 early pairs — on L_img (what T3VF does)
and on the expert's action loss (the oracle) — then the later steps' action and
foresight losses against the unadapted q (same rows, same noise draws), and the
cosine between the two inner gradients (``t3vf_rl.train.meta.heldout_adaptation``).
The step rule is normalised SGD at ``--lr`` (the checkpoint's trained-for alpha
when it has one). ``--episodes all`` uses every episode of ``--dataset`` (a set
collected apart from any training data, e.g. on-policy rollouts of one dimension
with another ``--seed``), and ``--min-level`` keeps only the episodes at or above
a perturbation level (where the shift breaks the base policy)::

    python benchmarks/heldout_adaptation.py tabletop-onpolicy --dataset runs/diag-rotation \
        --episodes all --min-level 3
"""

from __future__ import annotations

import argparse
import json

import torch

from t3vf_rl.modules.checkpoint import CONFIG_NAME, load_checkpoint, resolve_checkpoint
from t3vf_rl.train.dataset import DemoDataset, split_episodes
from t3vf_rl.train.meta import MetaConfig, heldout_adaptation


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--dataset", default="runs/meta/demos", help="the perturbed demonstrations (t3vf-rl collect)")
    p.add_argument("--lr", type=float, default=0.0, help="step size (0: the checkpoint's, else 0.05)")
    p.add_argument("--batches", type=int, default=20)
    p.add_argument("--episodes", choices=("held-out", "all"), default="held-out",
                   help="the training split's 5 %% held-out episodes, or every episode of --dataset")
    p.add_argument("--inner-steps", type=int, default=1,
                   help="steps on the same early pairs (the test-time schedule makes several updates per episode)")
    p.add_argument("--min-level", type=int, default=0, help="keep episodes at this perturbation level or above")
    args = p.parse_args(argv)
    if not 1 <= args.inner_steps <= 32:
        p.error(f"--inner-steps={args.inner_steps}: expected an integer in [1, 32]")
    torch.set_num_threads(1)
    full = DemoDataset(args.dataset)
    chosen = split_episodes(full, 0.05, seed=0)[1] if args.episodes == "held-out" else range(len(full.all_episodes))
    chosen = [i for i in chosen if full.all_episodes[i].get("level", 0) >= args.min_level]
    if not chosen:
        p.error(f"--min-level={args.min_level}: no episode of --dataset={args.dataset!r} is at that level or above")
    data = DemoDataset(args.dataset, episodes=chosen)
    for name in args.checkpoints:
        meta = json.loads((resolve_checkpoint(name) / CONFIG_NAME).read_text()).get("metadata", {})
        lr = args.lr or meta.get("ttt", {}).get("lr", 0.05)
        config = MetaConfig(inner_rule="nsgd", inner_steps=args.inner_steps)
        res = heldout_adaptation(load_checkpoint(name), data, config, inner_lr=lr, gap=4, chunk=4, batches=args.batches)
        head = {"checkpoint": name, "lr": round(lr, 4), "episodes": len(chosen), "inner_steps": args.inner_steps}
        print(json.dumps({**head, **{k: round(v, 4) for k, v in res.items()}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
