"""``t3vf-rl train``: behaviour cloning of the reference VF-VLA on a dataset (see ``docs/training.md``).

Options are parsed and checked before torch is imported; a bad one exits with
code 2 and one line naming it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from t3vf_rl.cli._args import configure_logging, run_command
from t3vf_rl.train._cli import VERBOSE, parse_values
from t3vf_rl.validation import (
    ConfigError,
    check_choice,
    check_float,
    check_int,
    check_output_dir,
)

PROG = "t3vf-rl train"
DESCRIPTION = ("Behaviour-clone the reference VF-VLA (L_img + lambda L_act) with AdamW and a cosine "
               "schedule; resumes from the latest checkpoint in --output; ends with a short clean evaluation.")


def check(values: dict[str, Any]) -> None:
    """Every option of ``t3vf-rl train`` (no torch needed); raises :class:`ConfigError`."""
    data = Path(values["dataset"]).expanduser()
    if not (data / "meta.json").is_file():
        why = "no such directory" if not data.exists() else "no meta.json in it"
        raise ConfigError(f"--dataset: {values['dataset']!r}: {why}; expected a dataset written by t3vf-rl collect")
    if values.get("base_dataset"):
        base = Path(values["base_dataset"]).expanduser()
        if not (base / "meta.json").is_file():
            why = "no such directory" if not base.exists() else "no meta.json in it"
            raise ConfigError(f"--base-dataset: {values['base_dataset']!r}: {why}; expected a dataset written by "
                              "t3vf-rl collect (or empty: --dataset)")
    check_output_dir("--output", values["output"])
    if not values.get("init_checkpoint"):
        check_choice("--preset", values["preset"], ("default", "tiny"))
    if values["model_overrides"]:
        try:
            overrides = json.loads(values["model_overrides"])
        except json.JSONDecodeError as err:
            raise ConfigError(f"--model-overrides: not valid JSON ({err.msg} at char {err.pos}); "
                              "expected an object such as '{\"depth\": 3}'") from None
        if not isinstance(overrides, dict):
            raise ConfigError(f"--model-overrides: got a JSON {type(overrides).__name__}; expected an object "
                              "such as '{\"depth\": 3}'")
    for name in ("steps", "batch_size", "log_every", "checkpoint_every", "keep_checkpoints", "eval_envs",
                 "num_threads"):
        check_int(f"--{name.replace('_', '-')}", values[name], min=1)
    for name in ("warmup_steps", "stop_after", "eval_episodes", "seed", "eval_seed"):
        check_int(f"--{name.replace('_', '-')}", values[name], min=0)
    gap = check_int("--gap", values["gap"])
    if gap != -1 and gap < 1:
        raise ConfigError(f"--gap: got {gap}; expected an integer >= 1, or -1 for the model's foresight_gap")
    check_float("--lr", values["lr"], min=0.0, min_open=True, max=1.0, what=" (the peak learning rate)")
    check_float("--min-lr-ratio", values["min_lr_ratio"], min=0.0, max=1.0)
    check_float("--max-memory-gb", values["max_memory_gb"], min=0.0, min_open=True)
    for name in ("weight_decay", "grad_clip", "action_weight", "image_weight", "max_minutes"):
        check_float(f"--{name.replace('_', '-')}", values[name], min=0.0)
    if values["action_weight"] == 0 and values["image_weight"] == 0:
        raise ConfigError("--action-weight, --image-weight: both are 0; nothing would be trained")
    check_float("--held-out", values["held_out"], min=0.0, max=1.0, max_open=True,
                what=" (a fraction of each task's episodes)")
    check_choice("--eval-mode", values["eval_mode"], ("random", "deterministic"))
    if "objective" in values:
        check_choice("--objective", values["objective"], ("bc", "ttt-meta"))
        check_choice("--meta-group", values["meta_group"],
                     ("image_queries", "action_queries", "query_norm", "encoder_norm", "query_lora"))
        check_choice("--meta-inner-rule", values["meta_inner_rule"], ("nsgd", "sgd"))
        check_float("--meta-inner-lr", values["meta_inner_lr"], min=0.0, min_open=True, max=1e4,
                    what=" (the inner step size alpha)")
        for name in ("meta_inner_steps", "meta_episodes", "meta_inner_pairs", "meta_outer_steps"):
            check_int(f"--{name.replace('_', '-')}", values[name], min=1, max=1024)
        for name in ("meta_base_weight", "meta_oracle_weight", "meta_align_weight"):
            check_float(f"--{name.replace('_', '-')}", values[name], min=0.0, max=1e3)
        if values["meta_align_weight"] > 0 and values["meta_first_order"]:
            raise ConfigError("--meta-align-weight: needs the second-order graph; drop --meta-first-order "
                              "or set --meta-align-weight 0")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    return run_command(PROG, lambda: _main(argv))


def _main(argv: list[str]) -> int:
    values = parse_values("t3vf_rl.train.bc", "TrainConfig", argv, PROG, DESCRIPTION, extra=[VERBOSE])
    check(values)
    configure_logging(values.pop("verbose"))
    from t3vf_rl.train.bc import TrainConfig, train

    cfg = TrainConfig(**values)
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
