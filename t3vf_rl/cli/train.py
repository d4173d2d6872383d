"""``t3vf-rl train``: behaviour cloning of the reference VF-VLA on a dataset (see ``docs/training.md``).

Options are parsed and checked before torch is imported; a bad one exits with
code 2 and one line naming it.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from t3vf_rl.cli._args import configure_logging, run_command
from t3vf_rl.cli._builder import ConfigParser, build_config, build_parser
from t3vf_rl.train.config import TrainConfig
from t3vf_rl.validation import ConfigError

PROG = "t3vf-rl train"
DESCRIPTION = ("Behaviour-clone the reference VF-VLA (L_img + lambda L_act) with AdamW and a cosine "
               "schedule; resumes from the latest checkpoint in --output; ends with a short clean evaluation.")


@dataclass
class TrainOptions:
    """The options of ``t3vf-rl train``: the run's :class:`TrainConfig` (unprefixed) and the command's own."""

    config: TrainConfig = field(default_factory=TrainConfig, metadata={"prefix": ""})
    """The training run."""
    verbose: bool = False
    """Show library INFO logs and third-party (torchrl) log lines."""

    def validate(self) -> TrainOptions:
        self.config.validate()
        return self


def parser() -> ConfigParser:
    """The parser of ``t3vf-rl train`` (one option per field of :class:`TrainOptions`, nested ones flattened)."""
    return build_parser(TrainOptions, prog=PROG, description=DESCRIPTION)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    return run_command(PROG, lambda: _main(argv))


def _main(argv: list[str]) -> int:
    options = build_config(TrainOptions, parser().parse_args(argv))
    configure_logging(options.verbose)
    from t3vf_rl.train.bc import train

    cfg = options.config
    cfg.progress = cfg.progress and sys.stderr.isatty()
    if not cfg.init_checkpoint:
        try:  # the model config (preset + overrides) before anything is allocated
            _check_overrides(cfg)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"--model-overrides: {err}") from None
    summary = train(cfg)
    brief = {k: summary.get(k) for k in ("steps", "train_wall_s", "total_wall_s", "held_out_foresight")}
    if "eval" in summary:
        brief["eval_success"] = summary["eval"]["success_rate"]
        brief["eval_by_task"] = summary["eval"]["by_task"]
    print(json.dumps(brief, indent=2))
    print(f"final model: {summary.get('model_dir', '(stopped early)')}")
    return 0


def _check_overrides(cfg: Any) -> None:
    """Build the model config the run would build (no weights): unknown fields or bad values raise."""
    from t3vf_rl.modules.checkpoint import CheckpointError, _check_config_types
    from t3vf_rl.modules.reference import ReferenceVFConfig

    base = ReferenceVFConfig() if cfg.preset == "default" else ReferenceVFConfig.tiny(image_size=64,
                                                                                      max_instruction_length=64)
    merged = {**base.to_dict(), **(json.loads(cfg.model_overrides) if cfg.model_overrides else {})}
    try:
        _check_config_types(Path("--model-overrides"), ReferenceVFConfig, merged)
    except CheckpointError as err:
        raise ValueError(str(err).replace("--model-overrides: ", "").replace("config field ", "field ")) from None
    ReferenceVFConfig(**merged)


if __name__ == "__main__":
    raise SystemExit(main())
