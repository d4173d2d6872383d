"""The diagnosis end to end: three closed-loop runs, the offline replays, aggregation, outputs."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from t3vf_rl.eval.config import ConfigError
from t3vf_rl.eval.diagnose._config import DiagnoseConfig
from t3vf_rl.eval.diagnose._record import Trajectory, run_method
from t3vf_rl.eval.diagnose._replay import action_shifts, heldout_gains, replay_versions
from t3vf_rl.eval.diagnose._report import aggregate_cell, markdown_report, write_plots
from t3vf_rl.eval.fit import check_backbone_fits
from t3vf_rl.eval.foresight_quality import quality_table, summarize_quality, trajectory_quality
from t3vf_rl.eval.oracle import ttt_config_of
from t3vf_rl.eval.runner import (
    EvalEpisode,
    load_backbone,
    load_suite,
    method_for,
    resolve_split,
    select_episodes,
)
from t3vf_rl.eval.ttt_settings import resolve_ttt_settings
from t3vf_rl.validation import check_output_dir

__all__ = ["DiagnoseResult", "run_diagnose", "diagnose_episodes", "iter_diagnose", "base_foresight_quality",
           "diagnose_on", "diagnose_ray",
           "merge_quality_sums", "summarize_quality_sums", "default_output_dir"]

logger = logging.getLogger(__name__)

#: Steps per episode assumed by the memory estimate when the suite has no ``max_episode_steps``.
MAX_STEPS_GUESS = 200


@dataclass
class DiagnoseResult:
    """What :func:`run_diagnose` wrote: the output directory, the diagnose.json dict and the markdown."""

    output_dir: Path
    data: dict[str, Any]
    markdown: str
    seconds: float


def default_output_dir(config: DiagnoseConfig) -> Path:
    name = Path(config.checkpoint).name.replace(":", "_")
    return Path("runs") / f"diagnose-{name}-{config.split}-{time.strftime('%Y%m%d-%H%M%S')}"


def _setup(config: DiagnoseConfig) -> tuple[Any, nn.Module, list[EvalEpisode]]:
    resolve_ttt_settings(config)  # unset options: the checkpoint's ttt metadata, else the paper's
    if config.threads:
        torch.set_num_threads(config.threads)
    suite = load_suite(config.suite)
    backbone = load_backbone(config.checkpoint, config.device)
    check_backbone_fits(suite, backbone, checkpoint=config.checkpoint)  # before any env is built
    try:
        backbone.check_group(config.group, loss="image_loss")  # a group the TTT loss moves
    except ValueError as err:
        raise ConfigError(f"--group: {err}") from None
    episodes = select_episodes(suite.episodes(config.split), dimensions=config.dimensions, levels=config.levels,
                               tasks=config.tasks, per_dimension=config.episodes)
    if not episodes:
        raise ConfigError(f"--split: no episode of {config.split!r} matches the selection")
    _check_memory(config, suite, backbone, len(episodes))
    return suite, backbone, episodes


def _check_memory(config: DiagnoseConfig, suite: Any, backbone: nn.Module, episodes: int) -> None:
    """Refuse a selection whose recorded trajectories would exceed ``--max-memory-gb`` (estimated up front)."""
    from t3vf_rl.validation import check_memory

    size = int(backbone.image_size or 64)
    steps = int(getattr(suite, "max_episode_steps", MAX_STEPS_GUESS))
    per_step = 3 * size * size + 1024  # uint8 image; tokens, state, action, bookkeeping
    runs = 3 if config.oracle else 2
    # x2: the per-call records are stacked once at the end of each run
    gb = 2 * episodes * runs * steps * per_step / 1e9
    check_memory("--episodes", {f"{episodes} episodes x {runs} runs x <= {steps} steps of recorded inputs": gb},
                 config.max_memory_gb)


def base_foresight_quality(config: DiagnoseConfig) -> tuple[dict[str, Any], dict[str, Any], int]:
    """Run the base policy on ``config``'s episodes; foresight quality per dimension, overall, episode count."""
    suite, backbone, episodes = _setup(config)
    base = run_method("base", method_for("base", config), episodes, backbone, suite, config)
    quality = summarize_quality_sums(_quality_sums(backbone, base, config))
    return quality["per_dimension"], quality["overall"], len(base)


def _quality_sums(backbone: nn.Module, trajs: Sequence[Trajectory], config: DiagnoseConfig) -> dict[str, Any]:
    """The foresight-quality sums of ``trajs`` per dimension and overall (summed, not summarised: mergeable)."""
    sums: dict[str, dict[str, float]] = {}
    total: dict[str, float] = {}
    for t in trajs:
        s = trajectory_quality(backbone, t.inputs, gap=config.gap, threshold=config.change_threshold)
        acc = sums.setdefault(t.episode.dimension, {})
        for k, v in s.items():
            acc[k] = acc.get(k, 0.0) + v
            total[k] = total.get(k, 0.0) + v
    return {"per_dimension": sums, "overall": total}


def merge_quality_sums(parts: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Add the quality sums of several shards (as :func:`diagnose_episodes` returns them).

    Examples:
        >>> a = {"per_dimension": {"camera": {"pairs": 2.0}}, "overall": {"pairs": 2.0}}
        >>> b = {"per_dimension": {"camera": {"pairs": 1.0}, "light": {"pairs": 3.0}}, "overall": {"pairs": 4.0}}
        >>> merge_quality_sums([a, b])
        {'per_dimension': {'camera': {'pairs': 3.0}, 'light': {'pairs': 3.0}}, 'overall': {'pairs': 6.0}}
    """
    per_dim: dict[str, dict[str, float]] = {}
    total: dict[str, float] = {}
    for part in parts:
        for d, sums in part["per_dimension"].items():
            acc = per_dim.setdefault(d, {})
            for k, v in sums.items():
                acc[k] = acc.get(k, 0.0) + v
        for k, v in part["overall"].items():
            total[k] = total.get(k, 0.0) + v
    return {"per_dimension": per_dim, "overall": total}


def summarize_quality_sums(sums: dict[str, Any]) -> dict[str, Any]:
    """``{"per_dimension": {dim: summary}, "overall": summary}`` from (merged) quality sums."""
    return {"per_dimension": {d: summarize_quality(s) for d, s in sums["per_dimension"].items()},
            "overall": summarize_quality(sums["overall"]) if sums["overall"] else {}}


def iter_diagnose(config: DiagnoseConfig, suite: Any, backbone: nn.Module, episodes: Sequence[EvalEpisode]):
    """:func:`diagnose_episodes` as a generator: ``("stage", message)`` per stage, then ``("result", (rows, sums))``.

    What the Ray workers run (:meth:`~t3vf_rl.eval.ray_backend.RayEvaluator.diagnose` streams the stages).
    """
    ks = list(config.updates)
    resolve_ttt_settings(config)
    ttt_cfg = ttt_config_of(config)
    t0 = time.perf_counter()
    yield "stage", f"base: {len(episodes)} episodes"
    base = run_method("base", method_for("base", config), episodes, backbone, suite, config)
    yield "stage", f"{config.method}: closed loop ({time.perf_counter() - t0:.0f}s)"
    method = method_for(config.method, config)
    adapted = run_method(config.method, method, episodes, backbone, suite, config, record_group=config.group)
    oracle: list[Trajectory] | None = None
    has_expert = hasattr(suite, "expert_actions")
    has_loss = hasattr(backbone, "action_loss")
    if config.oracle and has_expert and has_loss:
        yield "stage", f"oracle: expert action loss in place of L_img ({time.perf_counter() - t0:.0f}s)"
        # the action loss's (noise, time) draws are keyed per episode and update (ExpertOracle), not global
        oracle = run_method("oracle", method_for("oracle", config), episodes,
                            backbone, suite, config, oracle=True)
    elif config.oracle:
        logger.warning("oracle ceiling skipped: %s", "the suite has no expert_actions" if not has_expert
                       else f"{type(backbone).__name__} has no action_loss")
    yield "stage", f"replay on the base trajectories ({time.perf_counter() - t0:.0f}s)"
    use_gate = method.gate.mode != "off"
    replayed = replay_versions(backbone, base, ttt_cfg, gap=config.gap, max_updates=max(ks), use_gate=use_gate)
    yield "stage", f"held-out losses and action shifts ({time.perf_counter() - t0:.0f}s)"
    gains = heldout_gains(backbone, base, replayed, group=config.group, gap=config.gap, ks=ks,
                          early_steps=config.early_steps)
    shifts = action_shifts(backbone, base, replayed, group=config.group, ks=ks, window=config.shift_steps,
                           run_seed=config.seed)
    closed = heldout_gains(backbone, adapted, [t.versions for t in adapted], group=config.group, gap=config.gap,
                           ks=ks, early_steps=config.early_steps)
    yield "stage", f"foresight quality ({time.perf_counter() - t0:.0f}s)"
    quality = _quality_sums(backbone, base, config)
    by_key = {t.episode.key: t for t in adapted}
    by_key_closed = {t.episode.key: g for t, g in zip(adapted, closed, strict=True)}
    oracle_by_key = {t.episode.key: t for t in oracle} if oracle is not None else {}
    rows = []
    for traj, g, s in zip(base, gains, shifts, strict=True):
        ep = traj.episode
        run = by_key[ep.key]
        rows.append({
            **ep.info(),
            "base_success": traj.success,
            "method_success": run.success,
            "oracle_success": oracle_by_key[ep.key].success if ep.key in oracle_by_key else None,
            "steps_base": traj.length, "steps_method": run.length, "updates_method": run.updates,
            "gain_replay": g["gain"], "heldout_pairs_replay": g["pairs"],
            "gain_closed": by_key_closed[ep.key]["gain"], "heldout_pairs_closed": by_key_closed[ep.key]["pairs"],
            "early_error": g["early_error"],
            "action_shift": s["action_shift"], "noise_shift": s["noise_shift"],
        })
    order = {e.key: i for i, e in enumerate(episodes)}
    rows.sort(key=lambda r: order[r["key"]])
    yield "result", (rows, quality)


def diagnose_episodes(config: DiagnoseConfig, suite: Any, backbone: nn.Module, episodes: Sequence[EvalEpisode],
                      on_stage: Callable[[str], None] | None = None) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Per-episode diagnostics of ``episodes`` (the rows the cells aggregate) and the foresight-quality sums.

    Runs base, the method (closed loop, versions recorded) and, where possible,
    the expert oracle; then replays test-time training on the base trajectories
    and evaluates every version offline. Returns ``(rows, sums)``: one row per
    episode in the order of ``episodes``, and the quality sums
    (:func:`merge_quality_sums` adds those of several shards,
    :func:`summarize_quality_sums` turns them into the report's numbers).

    A row depends only on its episode, not on which episodes share the call
    (the shard of a Ray worker), up to float rounding from batching several
    episodes in one model call: the action noise, the oracle's action-loss
    draws and q's resets are all per episode (``--reset-policy never`` is the
    exception: q then carries over from the previous episode of the same env).
    """
    stage = on_stage or (lambda msg: logger.info("%s", msg))
    for kind, payload in iter_diagnose(config, suite, backbone, episodes):
        if kind == "stage":
            stage(payload)
        else:
            return payload
    raise RuntimeError("iter_diagnose ended without a result")


def diagnose_on(evaluator: Any, episodes: Sequence[EvalEpisode], *, on_stage: Callable[[str], None] | None = None,
                on_submit: Callable[[int], None] | None = None) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """:func:`diagnose_episodes` over the workers of a :class:`~t3vf_rl.eval.ray_backend.RayEvaluator`.

    Episode ``j`` goes to worker ``j % W``, which runs :func:`iter_diagnose` on
    its shard (:meth:`~t3vf_rl.eval.ray_backend.RayEvaluator.run_shards`) and
    returns the shard's rows and quality sums whole. Returns the rows in the order
    of ``episodes`` and the merged sums.
    """
    episodes = list(episodes)
    results = evaluator.run_shards(iter_diagnose, episodes, on_stage=on_stage, on_submit=on_submit,
                                   died="the diagnosis has no resume: rerun the command")
    order = {e.key: i for i, e in enumerate(episodes)}
    rows = sorted((r for part_rows, _ in results for r in part_rows), key=lambda r: order[r["key"]])
    if [r["key"] for r in rows] != [e.key for e in episodes]:  # each episode exactly once
        raise RuntimeError("Ray diagnosis: the workers' rows do not match the episodes (one missing or doubled)")
    return rows, merge_quality_sums([sums for _, sums in results])


def diagnose_ray(config: DiagnoseConfig, episodes: Sequence[EvalEpisode], *, backbone: nn.Module | None = None,
                 on_stage: Callable[[str], None] | None = None) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """:func:`diagnose_on` once (start the Ray workers, diagnose, shut down): ``(rows, sums)``."""
    from t3vf_rl.eval.ray_backend import RayEvaluator

    with RayEvaluator(config, backbone=backbone) as ev:
        return diagnose_on(ev, episodes, on_stage=on_stage)


def _cells(rows: Sequence[dict[str, Any]], ks: Sequence[int], quality: dict[str, Any]) -> dict[str, Any]:
    dims = list(dict.fromkeys(r["dimension"] for r in rows))
    per_dim, per_level = {}, {}
    for d in dims:
        sub = [r for r in rows if r["dimension"] == d]
        per_dim[d] = aggregate_cell(sub, ks, stratum=lambda r: r["level"])
        per_dim[d]["foresight_quality"] = quality["per_dimension"].get(d)
        per_level[d] = {str(lv): aggregate_cell([r for r in sub if r["level"] == lv], ks, stratum=lambda r: 0)
                        for lv in sorted({r["level"] for r in sub})}
    overall = aggregate_cell(rows, ks, stratum=lambda r: (r["dimension"], r["level"]))
    overall["foresight_quality"] = quality["overall"]
    return {"per_dimension": per_dim, "overall": overall, "per_level": per_level}


def _json_ready(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, float) and value != value:
        return None
    return value


def run_diagnose(config: DiagnoseConfig, on_stage: Callable[[str], None] | None = None) -> DiagnoseResult:
    """Run the whole diagnosis of ``config`` and write ``diagnose.json``, ``diagnose.md``, ``episodes.jsonl``, plots.

    Examples:
        >>> import sys, tempfile; sys.path.insert(0, "tests")
        >>> cfg = DiagnoseConfig(checkpoint="eval.fakes:tiny_backbone", suite="eval.fakes:FakeSuite",
        ...                      split="validation", episodes=1, num_envs=2, batch_size=2, updates=(1, 2),
        ...                      plots=False, output_dir=tempfile.mkdtemp()).validate()
        >>> res = run_diagnose(cfg)
        >>> sorted(res.data["per_dimension"]), res.data["overall"]["episodes"]
        (['camera', 'light', 'robot'], 3)
    """
    config.validate()
    start = time.perf_counter()
    config = resolve_split(config, load_suite(config.suite))  # --dimensions bias: the dynamics sets
    out_dir = Path(config.output_dir) if config.output_dir else default_output_dir(config)
    check_output_dir("--output-dir", out_dir)  # the default one too, before the suite and checkpoint load
    suite, backbone, episodes = _setup(config)
    out_dir.mkdir(parents=True, exist_ok=True)
    ks = list(config.updates)
    if config.backend == "ray":
        # the workers load the suite and the checkpoint themselves; this process checked them (_setup)
        rows, sums = diagnose_ray(config, episodes, on_stage=on_stage)
    else:
        rows, sums = diagnose_episodes(config, suite, backbone, episodes, on_stage)
    quality = summarize_quality_sums(sums)
    cells = _cells(rows, ks, quality)
    seconds = time.perf_counter() - start
    data = _json_ready({
        "checkpoint": config.checkpoint,
        "split": config.split,
        "per_dimension": cells["per_dimension"],
        "overall": cells["overall"],
        "per_level": cells["per_level"],
        "method": config.method,
        "config": config.to_dict(),
        "ttt_settings": resolve_ttt_settings(config),
        "seconds": seconds,
    })
    (out_dir / "diagnose.json").write_text(json.dumps(data, indent=2))
    with (out_dir / "episodes.jsonl").open("w") as f:
        for r in rows:
            f.write(json.dumps(_json_ready(r)) + "\n")
    table = quality_table(quality["per_dimension"], quality["overall"])
    md = markdown_report(data, table)
    (out_dir / "diagnose.md").write_text(md + f"\nWall time: {seconds:.0f} s.\n")
    if config.plots:
        write_plots(data, out_dir / "plots")
    return DiagnoseResult(out_dir, data, md, seconds)
