"""``t3vf-rl train``: behaviour cloning of the reference VF-VLA on a dataset (see ``docs/training.md``)."""

from __future__ import annotations

import json
import logging
import sys

from t3vf_rl.train._cli import parse_config
from t3vf_rl.train.bc import TrainConfig, train


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(
        TrainConfig,
        list(sys.argv[1:] if argv is None else argv),
        prog="t3vf-rl train",
        description="Behaviour-clone the reference VF-VLA (L_img + lambda L_act) with AdamW and a cosine "
        "schedule; resumes from the latest checkpoint in --output; ends with a short clean evaluation.",
    )
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg.progress = cfg.progress and sys.stderr.isatty()
    summary = train(cfg)
    brief = {k: summary.get(k) for k in ("steps", "train_wall_s", "total_wall_s", "held_out_foresight")}
    if "eval" in summary:
        brief["eval_success"] = summary["eval"]["success_rate"]
        brief["eval_by_task"] = summary["eval"]["by_task"]
    print(json.dumps(brief, indent=2))
    print(f"final model: {summary.get('model_dir', '(stopped early)')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
