"""``t3vf-rl collect``: scripted demonstrations -> a memory-mapped dataset (see ``docs/training.md``).

Options are parsed and checked before torch is imported; a bad one exits with
code 2 and one line naming it. The collection's memory and disk needs are
estimated before anything is built (``--max-memory-gb``).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from t3vf_rl.cli._args import configure_logging, run_command
from t3vf_rl.cli._builder import ConfigParser, build_config, build_parser
from t3vf_rl.train.config import IMAGE_SIZES, PACKAGED_DIR, CollectConfig  # noqa: F401 - re-exported
from t3vf_rl.validation import (
    DEFAULT_MAX_MEMORY_GB,
    ConfigError,
    check_float,
    check_memory,
    did_you_mean,
)

PROG = "t3vf-rl collect"
DESCRIPTION = ("Run the scripted experts in batched tabletop envs and write a demonstration dataset "
               "(only successful episodes are kept; the dataset appears atomically when complete).")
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


@dataclass
class CollectOptions:
    """The options of ``t3vf-rl collect``: the :class:`CollectConfig` (unprefixed) and the command's own."""

    config: CollectConfig = field(default_factory=CollectConfig, metadata={"prefix": ""})
    """The collection."""
    max_memory_gb: float = DEFAULT_MAX_MEMORY_GB
    """Refuse to start when the estimated memory of the envs and the episode list exceeds this (GB)."""
    verbose: bool = False
    """Show library INFO logs and third-party (torchrl) log lines."""

    def validate(self) -> CollectOptions:
        check_float("--max-memory-gb", self.max_memory_gb, min=0.0, min_open=True)
        self.config.validate()
        return self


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


def parser() -> ConfigParser:
    """The parser of ``t3vf-rl collect`` (one option per field of :class:`CollectOptions`)."""
    return build_parser(CollectOptions, prog=PROG, description=DESCRIPTION)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    return run_command(PROG, lambda: _main(argv))


def _main(argv: list[str]) -> int:
    options = build_config(CollectOptions, parser().parse_args(argv))
    configure_logging(options.verbose)
    from t3vf_rl.envs import TASKS
    from t3vf_rl.train.collect import collect

    cfg = options.config
    check_resources({**dataclasses.asdict(cfg), "max_memory_gb": options.max_memory_gb}, TASKS)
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
