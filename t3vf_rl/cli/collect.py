"""``t3vf-rl collect``: scripted demonstrations -> a memory-mapped dataset (see ``docs/training.md``).

Options are parsed and checked before torch is imported; a bad one exits with
code 2 and one line naming it. The collection's memory and disk needs are
estimated before anything is built (``--max-memory-gb``).
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path
from typing import Any

from t3vf_rl.cli._args import configure_logging, run_command
from t3vf_rl.train._cli import VERBOSE, FieldSpec, parse_values
from t3vf_rl.validation import (
    DEFAULT_MAX_MEMORY_GB,
    ConfigError,
    check_choice,
    check_float,
    check_int,
    check_memory,
    check_output_dir,
    did_you_mean,
)

PROG = "t3vf-rl collect"
DESCRIPTION = ("Run the scripted experts in batched tabletop envs and write a demonstration dataset "
               "(only successful episodes are kept; the dataset appears atomically when complete).")
MAX_MEMORY = FieldSpec("max_memory_gb", "float", DEFAULT_MAX_MEMORY_GB,
                       "Refuse to start when the estimated memory of the envs and the episode list exceeds this (GB).")
#: Image sides the tabletop renderer accepts (``t3vf_rl.envs.tabletop.MAX_IMAGE_SIZE``).
IMAGE_SIZES: tuple[int, int] = (8, 1024)
#: Measured (peak anonymous memory of ``collect``, sampled every ms, 1-6 envs at 64x64 and 256x256;
#: ``tests/train/test_memory.py``): each tabletop env ~14 MB plus ~16 bytes per pixel of its render
#: size, ~8 MB once (TorchRL's SerialEnv closes the env it builds for the specs before the others);
#: one planned episode (spec, env list, noise flag) well under 1 KB. Shared libraries (MuJoCo, EGL)
#: are file-backed pages, not counted.
ENV_MB, PIXEL_BYTES, ENV_BASE_MB, EPISODE_KB = 14.0, 16.0, 8.0, 1.0
#: Copies of an episode's frames held at once while it finishes (the per-step rows, then the stacked episode).
EPISODE_COPIES = 2
#: Bytes of one frame besides its image: state, action, instruction tokens, flags.
ROW_BYTES = 640
#: Where packaged checkpoints live (``t3vf_rl.modules.checkpoint.PACKAGED_DIR``, without importing torch).
PACKAGED_DIR = Path(__file__).resolve().parent.parent / "checkpoints"


def check(values: dict[str, Any]) -> None:
    """Every option of ``t3vf-rl collect`` (no torch needed); raises :class:`ConfigError`."""
    check_int("--episodes-per-task", values["episodes_per_task"], min=1)
    check_choice("--pool", values["pool"], ("none", "train"))
    check_float("--clean-fraction", values["clean_fraction"], min=0.0, max=1.0)
    check_int("--seed", values["seed"], min=0)
    check_int("--num-envs", values["num_envs"], min=1)
    check_int("--image-size", values["image_size"], min=IMAGE_SIZES[0], max=IMAGE_SIZES[1])
    check_float("--noise-std", values["noise_std"], min=0.0, what=" (action units)")
    check_float("--noise-fraction", values["noise_fraction"], min=0.0, max=1.0)
    check_float("--max-memory-gb", values["max_memory_gb"], min=0.0, min_open=True)
    if not values["tasks"]:
        raise ConfigError("--tasks: needs at least one task name, or 'all'")
    check_output_dir("--output", values["output"], must_not_exist=not values["overwrite"],
                     hint=" (pass --overwrite true to replace it)")
    check_float("--beta", values["beta"], min=0.0, max=1.0, what=" (the probability of executing the expert)")
    if values["policy"]:
        _check_policy(values["policy"])
    elif values["beta"] > 0:
        raise ConfigError(f"--beta: got {values['beta']} without --policy; beta mixes the expert into a "
                          "policy's rollouts: give --policy <checkpoint>, or leave --beta at 0")
    if not values["dimensions"]:
        raise ConfigError("--dimensions: needs at least one dimension name, or 'all'")
    if values["pool"] == "none" and values["dimensions"] not in (["all"], "all"):
        raise ConfigError(f"--dimensions: got {values['dimensions']} with --pool none (clean scenes only); "
                          "pass --pool train to collect perturbed episodes")


def _check_policy(policy: str) -> None:
    """``--policy`` names a checkpoint directory or a packaged checkpoint (torch-free)."""
    path = Path(policy).expanduser()
    if (path / "config.json").is_file() or (PACKAGED_DIR / policy / "config.json").is_file():
        return
    names = sorted(p.name for p in PACKAGED_DIR.iterdir() if (p / "config.json").is_file())
    raise ConfigError(f"--policy: invalid value {policy!r}{did_you_mean(policy, names)} (expected a "
                      f"checkpoint directory or one of {names})")


def check_resources(values: dict[str, Any], tasks: dict[str, Any]) -> None:
    """Known task names, memory within ``--max-memory-gb`` and the dataset within the free disk space."""
    names = list(tasks) if values["tasks"] in (["all"], "all") else values["tasks"]
    for t in names:
        if t not in tasks:
            raise ConfigError(f"--tasks: invalid value {t!r}{did_you_mean(t, list(tasks))} "
                              f"(expected 'all' or some of {list(tasks)})")
    from t3vf_rl.envs.perturbations import validate_dimension

    if values["dimensions"] not in (["all"], "all"):
        for d in values["dimensions"]:
            try:
                validate_dimension(d)
            except ValueError as err:
                raise ConfigError(f"--dimensions: {err}") from None
    check_memory("--max-memory-gb", memory_gb(values, tasks, names), values["max_memory_gb"])
    side = values["image_size"]
    rows = sum(tasks[t].horizon + 1 for t in names) * values["episodes_per_task"]
    need = rows * (3 * side * side + 256) / 1024**3  # image + state/action/tokens/indices per row
    out = Path(values["output"]).expanduser()
    root = out if out.exists() else out.parent
    while not root.exists():
        root = root.parent
    free = shutil.disk_usage(root).free / 1024**3
    if need > free:
        raise ConfigError(f"--episodes-per-task: the dataset can take up to {need:.1f} GB ({rows} frames of "
                          f"{side}x{side}), but {root} has {free:.1f} GB free")


def memory_gb(values: dict[str, Any], tasks: dict[str, Any], names: list[str]) -> dict[str, float]:
    """``{description: GB}`` the collection will hold: the envs, the episodes in flight, the episode list.

    The dataset itself is written to memory-mapped files as it grows (page
    cache, not counted; its disk space is checked separately).

    Examples:
        >>> from types import SimpleNamespace
        >>> parts = memory_gb({"episodes_per_task": 10, "num_envs": 4, "image_size": 64},
        ...                   {"lift": SimpleNamespace(horizon=40)}, ["lift"])
        >>> round(sum(parts.values()) * 1024)  # MB
        68
    """
    episodes = len(names) * values["episodes_per_task"]
    envs = min(values["num_envs"], episodes)
    side = values["image_size"]
    env_mb = ENV_MB + PIXEL_BYTES * side**2 / 1024**2
    frames = max(tasks[t].horizon for t in names) + 1
    flight_mb = EPISODE_COPIES * frames * (3 * side * side + ROW_BYTES) / 1024**2
    return {
        f"{envs} envs x {env_mb:.0f} MB": envs * env_mb / 1024,
        f"renderer and simulator, once: {ENV_BASE_MB:g} MB": ENV_BASE_MB / 1024,
        f"{envs} episodes in flight x {frames} frames of {side}x{side}": envs * flight_mb / 1024,
        f"{episodes} planned episodes x {EPISODE_KB:g} KB": episodes * EPISODE_KB / 1024**2,
    }


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    return run_command(PROG, lambda: _main(argv))


def _main(argv: list[str]) -> int:
    values = parse_values("t3vf_rl.train.collect", "CollectConfig", argv, PROG, DESCRIPTION,
                          extra=[MAX_MEMORY, VERBOSE])
    check(values)
    verbose = values.pop("verbose")
    configure_logging(verbose)
    from t3vf_rl.envs import TASKS
    from t3vf_rl.train.collect import CollectConfig, collect

    check_resources(values, TASKS)
    values.pop("max_memory_gb")
    cfg = CollectConfig(**values)
    cfg.progress = cfg.progress and sys.stderr.isatty()
    try:
        if cfg.policy:  # the policy's own rollouts, labelled by the experts (DAgger)
            from t3vf_rl.train.onpolicy import collect_onpolicy

            meta = collect_onpolicy(cfg)
        else:
            meta = collect(cfg)
    except FileExistsError as err:
        raise ConfigError(f"--output: {err}") from None
    print(json.dumps({k: meta[k] for k in ("num_episodes", "num_dropped", "num_transitions", "wall_time_s")}))
    print(f"dataset written to {cfg.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
