"""``t3vf-rl collect``: scripted demonstrations -> a memory-mapped dataset (see ``docs/training.md``)."""

from __future__ import annotations

import json
import logging
import sys

from t3vf_rl.train._cli import parse_config
from t3vf_rl.train.collect import CollectConfig, collect


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(
        CollectConfig,
        list(sys.argv[1:] if argv is None else argv),
        prog="t3vf-rl collect",
        description="Run the scripted experts in batched tabletop envs and write a demonstration dataset "
        "(only successful episodes are kept; the dataset appears atomically when complete).",
    )
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    cfg.progress = cfg.progress and sys.stderr.isatty()
    try:
        meta = collect(cfg)
    except FileExistsError as err:
        print(f"t3vf-rl collect: {err}", file=sys.stderr)
        return 2
    print(json.dumps({k: meta[k] for k in ("num_episodes", "num_dropped", "num_transitions", "wall_time_s")}))
    print(f"dataset written to {cfg.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
