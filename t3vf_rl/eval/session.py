"""One evaluation run end to end: run directory, resume check, calibration, progress, outputs.

Run directory layout::

    <output_dir>/
      config.json          the EvalConfig + resolved values (tau, rho, image size, episodes)
      episodes.jsonl       one record per finished (method, episode), append-only (resume key)
      episodes.csv         the same records as CSV
      eval_info.json       LeRobot-style: per_episode + aggregated (per dimension, level, task)
      results.md           per-dimension success table (95% CI) and Δ vs base (exact McNemar)
      results.csv          the table in long format
      timing.json          active seconds per method, per session (interleaved)
      plots/               success_by_dimension.png, adaptation.png
      videos/<method>/     a few episodes: attained | foresight (adapted) | foresight (checkpoint)
"""

from __future__ import annotations

import json
import logging
import re
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from t3vf_rl.eval.config import NON_RESULT_FIELDS, ConfigError, EvalConfig
from t3vf_rl.eval.report import eval_info, rows_to_csv, success_table, summary_rows
from t3vf_rl.eval.runner import (
    RECORD_FIELDS,
    EvalEpisode,
    RecordStore,
    calibrate_threshold,
    evaluate,
    load_backbone,
    load_suite,
    select_episodes,
)

__all__ = ["RunResult", "run_evaluation", "default_output_dir", "write_outputs"]

logger = logging.getLogger(__name__)


@dataclass
class RunResult:
    """What :func:`run_evaluation` produced."""

    run_dir: Path
    records: list[dict[str, Any]]
    summary: dict[str, Any]
    table: str
    seconds: dict[str, float] = field(default_factory=dict)
    new_records: int = 0


def default_output_dir(config: EvalConfig) -> Path:
    """``runs/eval-<checkpoint>-<UTC time>``."""
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(config.checkpoint).name or config.checkpoint).strip("_")
    return Path("runs") / f"eval-{name}-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}"


def _check_resume(run_dir: Path, config: EvalConfig) -> dict[str, Any] | None:
    path = run_dir / "config.json"
    if not path.exists():
        return None
    saved = json.loads(path.read_text())
    old = saved.get("config", {})
    new = config.to_dict()
    diff = [k for k in new if k not in NON_RESULT_FIELDS and k in old and _norm(old[k]) != _norm(new[k])]
    if diff:
        parts = ", ".join(f"--{k.replace('_', '-')} (run has {old[k]!r}, got {new[k]!r})" for k in diff)
        raise ConfigError(f"--output-dir: {run_dir} holds a run with other settings: {parts}; "
                          "use another --output-dir or the same settings to resume it")
    return saved


def _norm(v: Any) -> Any:
    return list(v) if isinstance(v, (list, tuple)) else v


class _Progress:
    """tqdm bar with the running success rate of every method (off when stderr is not a TTY)."""

    def __init__(self, total: int, enabled: bool):
        self.bar = None
        self.counts: dict[str, list[int]] = defaultdict(lambda: [0, 0])
        if enabled and total and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="ep", dynamic_ncols=True, file=sys.stderr)

    def __call__(self, record: dict[str, Any]) -> None:
        c = self.counts[record["method"]]
        c[0] += int(record["success"])
        c[1] += 1
        if self.bar is not None:
            self.bar.set_postfix_str("  ".join(f"{m} {100 * s / n:.0f}%" for m, (s, n) in self.counts.items()))
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def write_outputs(run_dir: Path, records: Sequence[dict[str, Any]], config: dict[str, Any], *,
                  plots: bool = True) -> tuple[dict[str, Any], str]:
    """eval_info.json, episodes.csv, results.md/csv and the plots; returns (summary, markdown table)."""
    info = eval_info(records, config=config)
    (run_dir / "eval_info.json").write_text(json.dumps(info, indent=1, default=str))
    (run_dir / "episodes.csv").write_text(rows_to_csv(records, RECORD_FIELDS))
    summary = info["summary"]
    table = success_table(summary)
    (run_dir / "results.md").write_text(
        f"# Evaluation of `{config.get('config', {}).get('checkpoint', '?')}`\n\n"
        "Success rate (%) with 95% Wilson intervals; Δ = method − base in points, "
        "p = exact McNemar on the paired episodes.\n\n" + table + "\n"
    )
    (run_dir / "results.csv").write_text(rows_to_csv(summary_rows(summary)))
    if plots and records:
        from t3vf_rl.eval.plots import write_plots

        write_plots(records, run_dir / "plots")
    return summary, table


def run_evaluation(
    config: EvalConfig,
    *,
    episodes: Sequence[EvalEpisode] | None = None,
    method_episodes: dict[str, Sequence[EvalEpisode]] | None = None,
    backbone: torch.nn.Module | None = None,
    stop_after: int | None = None,
    on_record: Callable[[dict[str, Any]], None] | None = None,
) -> RunResult:
    """Evaluate ``config`` into its run directory (resuming it if it exists) and write every output.

    Args:
        config: a validated :class:`EvalConfig`.
        episodes: the episode selection (default: from ``config.split`` and the filters).
        method_episodes: per-method selections overriding ``episodes`` (Table 2's Robot-only rows).
        backbone: an already-loaded checkpoint (default: ``load_backbone(config.checkpoint)``).
        stop_after: stop after this many new records (tests).
        on_record: extra per-record callback.

    Examples:
        >>> import sys; sys.path.insert(0, "tests")
        >>> import tempfile
        >>> cfg = EvalConfig(suite="eval.fakes:FakeSuite", checkpoint="eval.fakes:tiny_backbone",
        ...                  episodes=1, num_envs=2, videos=0, plots=False, output_dir=tempfile.mkdtemp())
        >>> result = run_evaluation(cfg.validate())
        >>> len(result.records), sorted(result.summary["rates"])
        (6, ['base', 't3vf'])
    """
    if config.threads:
        torch.set_num_threads(config.threads)
    suite = load_suite(config.suite)
    if episodes is None:
        episodes = select_episodes(suite.episodes(config.split), dimensions=config.dimensions,
                                   levels=config.levels, tasks=config.tasks, per_dimension=config.episodes)
    if not episodes:
        raise ConfigError("no episode matches --split/--dimensions/--levels/--tasks")
    run_dir = Path(config.output_dir) if config.output_dir else default_output_dir(config)
    saved = _check_resume(run_dir, config)
    run_dir.mkdir(parents=True, exist_ok=True)
    if backbone is None:
        backbone = load_backbone(config.checkpoint, config.device)
    resolved = dict(saved.get("resolved", {})) if saved else {}
    tau = config.fixed_threshold if config.fixed_threshold is not None else resolved.get("fixed_threshold")
    if "ttt-fixed" in config.methods and tau is None:
        tau = calibrate_threshold(config, suite, backbone, quantile=config.rho or 0.3)
    resolved.update({
        "fixed_threshold": tau,
        "rho": config.rho if config.rho is not None else (0.3 if config.gate_mode == "rolling" else 0.7),
        "suite": getattr(suite, "name", config.suite),
        "num_episodes": len(episodes),
        "backbone": type(backbone).__name__,
        "num_parameters": sum(p.numel() for p in backbone.parameters()),
    })
    meta = {"config": config.to_dict(), "resolved": resolved,
            "started": saved.get("started") if saved else time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    (run_dir / "config.json").write_text(json.dumps(meta, indent=1))

    store = RecordStore(run_dir / "episodes.jsonl")
    wanted = {(m, e.key) for m in config.methods
              for e in (method_episodes.get(m, episodes) if method_episodes else episodes)}
    remaining = len(wanted - store.done())
    progress = _Progress(remaining, config.progress)
    videos_dir = run_dir / "videos"

    def on_video(record: dict[str, Any], frames: dict[str, torch.Tensor]) -> None:
        from t3vf_rl.eval.video import write_video

        path = videos_dir / record["method"] / record["key"].replace("/", "_")
        path.parent.mkdir(parents=True, exist_ok=True)
        write_video(path, frames, gap=config.gap)

    def on_rec(record: dict[str, Any]) -> None:
        progress(record)
        if on_record is not None:
            on_record(record)

    before = len(store)
    start = time.perf_counter()
    try:
        seconds = evaluate(config, episodes, suite=suite, backbone=backbone, store=store, fixed_threshold=tau,
                           on_record=on_rec, on_video=on_video, method_episodes=method_episodes,
                           stop_after=stop_after)
    finally:
        progress.close()
    timing_path = run_dir / "timing.json"
    timing = json.loads(timing_path.read_text()) if timing_path.exists() else []
    timing.append({"wall_seconds": time.perf_counter() - start, "method_seconds": seconds,
                   "new_records": len(store) - before, "num_envs": config.num_envs})
    timing_path.write_text(json.dumps(timing, indent=1))
    records = [r for r in store.all() if (r["method"], r["key"]) in wanted]
    records.sort(key=lambda r: (config.methods.index(r["method"]) if r["method"] in config.methods else 99,
                                r["index"]))
    summary, table = write_outputs(run_dir, records, meta, plots=config.plots)
    return RunResult(run_dir, records, summary, table, seconds, len(store) - before)
