"""One evaluation run end to end: run directory, resume check, calibration, progress, outputs.

Run directory layout::

    <output_dir>/
      .lock                held (flock) by the run writing here: its PID, host and start time
      config.json          the EvalConfig + resolved values (tau, rho, checkpoint sha256, episodes, and the
                           test-time settings with their sources: option, checkpoint or default)
      episodes.jsonl       one record per finished (method, episode), append-only (resume key)
      episodes.csv         the same records as CSV
      eval_info.json       LeRobot-style: per_episode + aggregated (per dimension, level, task)
      results.md           per-dimension success table (95% CI) and Δ vs base (exact McNemar)
      results.csv          the table in long format
      timing.json          active seconds per method, per session (interleaved)
      plots/               success_by_dimension.png, adaptation.png
      videos/<method>/     a few episodes: attained | foresight (adapted) | foresight (checkpoint)

One writer per run directory: :class:`RunLock` holds an exclusive ``flock`` on
``.lock`` for the whole run, so a second ``t3vf-rl eval`` on the same
directory is refused with the holder's PID and host. The kernel drops the lock
when its process dies (even by ``kill -9``), so a stale lock is simply taken
over; the PID and host it names are only reported.

Resuming compares what determines a result: the weights' sha256 (not the
checkpoint's path: a packaged name and its directory are the same run, new
weights behind the same path are not), and every result-relevant option with
its default made explicit (``--rho 0.3`` equals the rolling gate's default).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import socket
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from t3vf_rl.eval.config import NON_RESULT_FIELDS, ConfigError, EvalConfig, effective_rho
from t3vf_rl.eval.fit import check_backbone_fits
from t3vf_rl.eval.method_run import env_backend_of
from t3vf_rl.eval.report import eval_info, rows_to_csv, success_table, summary_rows
from t3vf_rl.eval.runner import (
    RECORD_FIELDS,
    EvalEpisode,
    RecordStore,
    calibrate_threshold,
    evaluate,
    load_backbone,
    load_suite,
    resolve_split,
    select_episodes,
)
from t3vf_rl.eval.ttt_settings import resolve_ttt_settings
from t3vf_rl.validation import check_device_available, check_memory, check_output_dir

__all__ = ["RunResult", "RunLock", "run_evaluation", "default_output_dir", "write_outputs", "estimate_memory",
           "backbone_fingerprint"]

logger = logging.getLogger(__name__)

#: Resident memory of one tabletop env with its renderer (measured: ~20 MB, image 64).
TABLETOP_ENV_MB: float = 20.0
#: Memory per (env, action sample) of one act step of the reference model (measured: ~16 KB).
SAMPLE_KB: float = 16.0


@dataclass
class RunResult:
    """What :func:`run_evaluation` produced."""

    run_dir: Path
    records: list[dict[str, Any]]
    summary: dict[str, Any]
    table: str
    seconds: dict[str, float] = field(default_factory=dict)
    new_records: int = 0
    split: str = ""  # the set that ran (``--dimensions bias`` runs the dynamics counterpart of --split)
    ttt_settings: dict[str, dict[str, Any]] = field(default_factory=dict)
    """The test-time settings used, each with its source (:func:`~t3vf_rl.eval.ttt_settings.resolve_ttt_settings`)."""


def default_output_dir(config: EvalConfig) -> Path:
    """``runs/eval-<checkpoint>-<UTC time>``."""
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(config.checkpoint).name or config.checkpoint).strip("_")
    return Path("runs") / f"eval-{name}-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}"


class RunLock:
    """Exclusive lock on a run directory (``<run_dir>/.lock``), naming its holder's PID and host.

    ``fcntl.flock`` is released by the kernel when the holder dies, so a lock
    left by a killed run is free and taken over (logged); a live holder makes
    :meth:`acquire` raise :class:`ConfigError`.

    Examples:
        >>> import tempfile
        >>> run_dir = tempfile.mkdtemp()
        >>> with RunLock(run_dir):
        ...     RunLock(run_dir).acquire()
        Traceback (most recent call last):
        ...
        t3vf_rl.validation.ConfigError: --output-dir: ... is in use by another run (pid ... on ...); ...
    """

    NAME = ".lock"

    def __init__(self, run_dir: str | os.PathLike):
        self.path = Path(run_dir) / self.NAME
        self.fd: int | None = None

    def _holder(self, fd: int) -> dict[str, Any]:
        os.lseek(fd, 0, os.SEEK_SET)
        try:
            return json.loads(os.read(fd, 4096).decode() or "{}")
        except (UnicodeDecodeError, json.JSONDecodeError):
            return {}

    def acquire(self) -> RunLock:
        import fcntl

        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self._holder(fd)
            os.close(fd)
            raise ConfigError(
                f"--output-dir: {self.path.parent} is in use by another run (pid {holder.get('pid', '?')} on "
                f"{holder.get('host', '?')}, since {holder.get('started', '?')}); wait for it to finish or "
                "use another --output-dir") from None
        except OSError as err:  # a filesystem without locks: refuse rather than risk two writers
            os.close(fd)
            raise ConfigError(f"--output-dir: cannot lock {self.path} ({err.strerror or err}); "
                              "use a directory on a local filesystem") from None
        previous = self._holder(fd)
        if previous.get("pid"):
            logger.info("%s: taking over the lock of pid %s on %s (that run is gone)", self.path.parent,
                        previous.get("pid"), previous.get("host"))
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                 "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}).encode())
        os.fsync(fd)
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is not None:
            os.ftruncate(self.fd, 0)  # an empty lock file: nobody to report
            os.close(self.fd)  # closing drops the flock
            self.fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


def backbone_fingerprint(checkpoint: str, backbone: torch.nn.Module) -> str:
    """``sha256:`` of the checkpoint's ``model.safetensors``; for ``module:function`` backbones, of the state dict."""
    if not (":" in checkpoint and not Path(checkpoint).exists()):
        from t3vf_rl.modules.checkpoint import CheckpointError, checkpoint_fingerprint

        try:
            return checkpoint_fingerprint(checkpoint)
        except CheckpointError as err:
            raise ConfigError(f"--checkpoint: {err}") from None
    digest = hashlib.sha256()
    for name, tensor in sorted(backbone.state_dict().items()):
        t = tensor.detach().cpu().contiguous()
        digest.update(f"{name}|{t.dtype}|{tuple(t.shape)}".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return "state-sha256:" + digest.hexdigest()


def _result_settings(cfg: dict[str, Any], resolved: dict[str, Any]) -> dict[str, Any]:
    """The result-relevant options with defaults made explicit (``rho=None`` -> 0.3 rolling)."""
    out = {k: _norm(v) for k, v in cfg.items() if k not in NON_RESULT_FIELDS}
    if "rho" in out:
        out["rho"] = effective_rho(out["rho"], out.get("gate_mode", "rolling"))
    if out.get("fixed_threshold") is None and resolved.get("fixed_threshold") is not None:
        out["fixed_threshold"] = resolved["fixed_threshold"]  # the calibrated tau the run used
    return out


def _check_resume(run_dir: Path, config: EvalConfig, fingerprint: str) -> dict[str, Any] | None:
    path = run_dir / "config.json"
    if not path.exists():
        return None
    try:
        saved = json.loads(path.read_text())
        old, old_resolved = saved["config"], saved.get("resolved", {})
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as err:
        raise ConfigError(f"--output-dir: {path} is not a run config ({err}); use another --output-dir") from None
    old_fp = old_resolved.get("checkpoint_sha256")
    if old_fp is not None and old_fp != fingerprint:
        raise ConfigError(
            f"--checkpoint: {run_dir} was run with other weights ({old.get('checkpoint')!r}, {old_fp[:19]}...); "
            f"{config.checkpoint!r} now holds {fingerprint[:19]}...; use another --output-dir")
    new = config.to_dict()
    old_s = _result_settings(old, old_resolved)
    new_s = _result_settings(new, old_resolved)
    if old_fp is not None:  # the weights are compared above; the path may differ
        old_s.pop("checkpoint", None)
        new_s.pop("checkpoint", None)
    diff = [k for k in new_s if k in old_s and old_s[k] != new_s[k]]
    if diff:
        parts = ", ".join(f"--{k.replace('_', '-')} (run has {old_s[k]!r}, got {new_s[k]!r})" for k in diff)
        raise ConfigError(f"--output-dir: {run_dir} holds a run with other settings: {parts}; "
                          "use another --output-dir or the same settings to resume it")
    return saved


def estimate_memory(config: EvalConfig, episodes: Sequence[EvalEpisode], suite: Any,
                    method_episodes: dict[str, Sequence[EvalEpisode]] | None = None) -> dict[str, float]:
    """GB the run's envs and action samples will hold, by part (checked against ``--max-memory-gb``).

    Every method builds its own batched env of ``min(num_envs, its episodes)``
    envs (plus one for the ``ttt-fixed`` calibration); each act step draws K
    samples per env. A suite may declare ``env_memory_mb``.

    Examples:
        >>> from t3vf_rl.eval.runner import EvalEpisode
        >>> eps = [EvalEpisode("t", "d", 1, s, s) for s in range(1120)]
        >>> round(sum(estimate_memory(EvalConfig(num_envs=10000), eps, None).values()), 1)
        43.8
    """
    env_mb = float(getattr(suite, "env_memory_mb", TABLETOP_ENV_MB))
    counts = [min(config.num_envs, len(method_episodes.get(m, episodes) if method_episodes else episodes))
              for m in config.methods]
    if "ttt-fixed" in config.methods and config.fixed_threshold is None:
        counts.append(min(config.num_envs, 8))
    envs = sum(counts)
    return {
        f"{envs} envs x {env_mb:g} MB": envs * env_mb / 1024,
        f"{config.num_samples} action samples x {max(counts)} envs x {SAMPLE_KB:g} KB":
            config.num_samples * max(counts) * SAMPLE_KB / 1024**2,
    }


def _prepare_run_dir(run_dir: Path) -> None:
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        probe = run_dir / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"--output-dir: cannot write {str(run_dir)!r} ({err.strerror or err})") from None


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
    config.validate()
    if config.threads:
        torch.set_num_threads(config.threads)
    check_device_available("--device", config.device)
    run_dir = Path(config.output_dir) if config.output_dir else default_output_dir(config)
    check_output_dir("--output-dir", run_dir)  # the default one too, before anything is loaded or written
    suite = load_suite(config.suite)
    if episodes is None:
        config = resolve_split(config, suite)  # --dimensions bias: the dynamics counterpart of --split
        episodes = select_episodes(suite.episodes(config.split), dimensions=config.dimensions,
                                   levels=config.levels, tasks=config.tasks, per_dimension=config.episodes)
    if not episodes:
        raise ConfigError("no episode matches --split/--dimensions/--levels/--tasks")
    # after resolve_split (a new config object): unset options from the checkpoint's ttt metadata, else the
    # paper's; the run's config.json records each value's source
    resolve_ttt_settings(config)
    estimate = check_memory("--max-memory-gb", estimate_memory(config, episodes, suite, method_episodes),
                            config.max_memory_gb)
    given_backbone = backbone
    if backbone is None:
        backbone = load_backbone(config.checkpoint, config.device)
    check_backbone_fits(suite, backbone, checkpoint=config.checkpoint)  # before any env or file is made
    if "oracle" in config.methods:
        from t3vf_rl.eval.oracle import check_oracle

        check_oracle(suite, backbone)
    _prepare_run_dir(run_dir)
    with RunLock(run_dir):
        return _run_locked(config, run_dir, suite, episodes, method_episodes, backbone, given_backbone,
                           stop_after, on_record, estimate)


def _run_locked(config: EvalConfig, run_dir: Path, suite: Any, episodes: Sequence[EvalEpisode],
                method_episodes: dict[str, Sequence[EvalEpisode]] | None, backbone: torch.nn.Module,
                given_backbone: torch.nn.Module | None, stop_after: int | None,
                on_record: Callable[[dict[str, Any]], None] | None, estimate: float) -> RunResult:
    if any(m != "base" for m in config.methods) and hasattr(backbone, "check_group"):
        try:
            backbone.check_group(config.group, loss="image_loss")  # a group the TTT loss moves
        except ValueError as err:
            raise ConfigError(f"--group: {err}") from None
    fingerprint = backbone_fingerprint(config.checkpoint, backbone)
    saved = _check_resume(run_dir, config, fingerprint)
    resolved = dict(saved.get("resolved", {})) if saved else {}
    tau = config.fixed_threshold if config.fixed_threshold is not None else resolved.get("fixed_threshold")
    if "ttt-fixed" in config.methods and tau is None:
        tau = calibrate_threshold(config, suite, backbone, quantile=config.rho or 0.3)
    resolved.update({
        "fixed_threshold": tau,
        "rho": effective_rho(config.rho, config.gate_mode),
        "suite": getattr(suite, "name", config.suite),
        "num_episodes": len(episodes),
        "backbone": type(backbone).__name__,
        "num_parameters": sum(p.numel() for p in backbone.parameters()),
        "checkpoint_sha256": fingerprint,
        "memory_estimate_gb": round(estimate, 3),
        "ttt_settings": resolve_ttt_settings(config),
        "env_backend": env_backend_of(config, suite),  # what --env-backend auto picked
    })
    meta = {"config": config.to_dict(), "resolved": resolved,
            "started": saved.get("started") if saved else time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    (run_dir / "config.json").write_text(json.dumps(meta, indent=1))

    try:
        store = RecordStore(run_dir / "episodes.jsonl")
    except ValueError as err:  # a garbage line in the middle: not ours to repair
        raise ConfigError(f"--output-dir: {err}; repair or remove that line, or use another --output-dir") from None
    wanted = {(m, e.key) for m in config.methods
              for e in (method_episodes.get(m, episodes) if method_episodes else episodes)}
    remaining = len(wanted - store.done())
    progress = _Progress(remaining, config.progress)
    videos_dir = run_dir / "videos"

    def on_video(record: dict[str, Any], frames: dict[str, torch.Tensor]) -> None:
        from t3vf_rl.eval.video import write_video

        path = videos_dir / record["method"] / record["key"].replace("/", "_")
        path.parent.mkdir(parents=True, exist_ok=True)
        write_video(path, frames, gap=config.gap, motion_scale=getattr(suite, "action_scale", None))

    def on_rec(record: dict[str, Any]) -> None:
        progress(record)
        if on_record is not None:
            on_record(record)

    before = len(store)
    start = time.perf_counter()
    try:
        if config.backend == "ray":
            from t3vf_rl.eval.ray_backend import evaluate_ray

            # workers load the checkpoint themselves, unless the caller handed in a model of its own
            seconds = evaluate_ray(config, episodes, store=store, backbone=given_backbone,
                                   fixed_threshold=tau, on_record=on_rec, on_video=on_video,
                                   method_episodes=method_episodes, stop_after=stop_after)
        else:
            seconds = evaluate(config, episodes, suite=suite, backbone=backbone, store=store,
                               fixed_threshold=tau, on_record=on_rec, on_video=on_video,
                               method_episodes=method_episodes, stop_after=stop_after)
    finally:
        progress.close()
    timing_path = run_dir / "timing.json"
    timing = json.loads(timing_path.read_text()) if timing_path.exists() else []
    timing.append({"wall_seconds": time.perf_counter() - start, "method_seconds": seconds,
                   "new_records": len(store) - before, "num_envs": config.num_envs,
                   "backend": config.backend, "workers": config.workers})
    timing_path.write_text(json.dumps(timing, indent=1))
    records = [r for r in store.all() if (r["method"], r["key"]) in wanted]
    records.sort(key=lambda r: (config.methods.index(r["method"]) if r["method"] in config.methods else 99,
                                r["index"]))
    summary, table = write_outputs(run_dir, records, meta, plots=config.plots)
    return RunResult(run_dir, records, summary, table, seconds, len(store) - before, config.split,
                     resolved["ttt_settings"])
