"""Episodes -> batched env assignment -> collector -> per-episode records (resumable).

Three layers, LeRobot-style: :class:`MethodRun` runs one method over its
episode lists through a :class:`torchrl.collectors.Collector` (the rollout),
:func:`evaluate` interleaves the methods and appends every finished episode to
an append-only JSONL (eval_policy), and ``t3vf_rl.cli.eval`` parses arguments
and writes the reports (main).

Fair comparison, by construction:

* every method gets the same episode list, in the same order: handed to
  whichever env resets next (a shared :class:`~t3vf_rl.envs.queue.EpisodeQueue`,
  ``--assignment auto``/``shared``), or split over the envs the same way
  (episode j -> env ``j % N``, ``--assignment static``, and always with
  ``--reset-policy never``, where the assignment would change results);
* every method executes the K-sample mean (``make_policy`` with ``select="mean"``);
* the policy's action noise is keyed by (episode, step) (:mod:`t3vf_rl.eval.seeding`),
  so the same episode draws the same noise under every method, any ``--num-envs``
  and after a resume;
* only the update differs (:func:`method_for`).

Resuming: records are keyed by ``(method, episode key)``; on restart the done
keys are skipped (the queue, or every env's list, keeps its order minus the done episodes).

The pieces live in their own modules and are re-exported here:
:mod:`t3vf_rl.eval.suites` (:class:`EvalEpisode`, :class:`Suite`, the suites,
:func:`load_suite`), :mod:`t3vf_rl.eval.selection` (which episodes, which env),
:mod:`t3vf_rl.eval.records` (:class:`RecordStore`), :mod:`t3vf_rl.eval.method_run`
(:class:`MethodRun`, :func:`method_for`, :func:`calibrate_threshold`) and
:mod:`t3vf_rl.eval.backbone` (:func:`load_backbone`). This module keeps the
top level: :func:`shares_episodes`, :func:`iter_records` and :func:`evaluate`.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from torch import nn

from t3vf_rl.eval.backbone import load_backbone
from t3vf_rl.eval.config import EvalConfig
from t3vf_rl.eval.method_run import (
    FORKSERVER_PRELOAD,
    MethodRun,
    calibrate_threshold,
    forkserver_start,
    method_for,
)
from t3vf_rl.eval.records import RECORD_FIELDS, RecordStore, append_records, episode_record
from t3vf_rl.eval.selection import assign_episodes, policy_seed, resolve_split, select_episodes
from t3vf_rl.eval.suites import EvalEpisode, Suite, TabletopSuite, load_suite
from t3vf_rl.validation import ConfigError

__all__ = [
    "EvalEpisode",
    "Suite",
    "TabletopSuite",
    "load_suite",
    "load_backbone",
    "select_episodes",
    "assign_episodes",
    "policy_seed",
    "RecordStore",
    "MethodRun",
    "method_for",
    "calibrate_threshold",
    "evaluate",
    "iter_records",
    "shares_episodes",
    "RECORD_FIELDS",
    "FORKSERVER_PRELOAD",
    "forkserver_start",
    "resolve_split",
]

logger = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------ the run
def shares_episodes(config: EvalConfig, suite: Suite) -> bool:
    """Whether ``config``'s runs hand episodes out from a shared queue (``--assignment``).

    ``auto``: yes when the result cannot depend on it (q reset at every episode,
    ``--reset-policy episode``) and the suite's envs accept a queue
    (``suite.shares_episodes``); ``static`` never; ``shared`` always (refused
    for a suite that cannot).

    Examples:
        >>> shares_episodes(EvalConfig(), TabletopSuite()), shares_episodes(EvalConfig(reset_policy="never"), TabletopSuite())
        (True, False)
    """
    able = bool(getattr(suite, "shares_episodes", False)) and not config.envs_in_workers
    if config.assignment == "shared" and not able:
        raise ConfigError(f"--assignment: got 'shared' but suite {getattr(suite, 'name', suite)!r} has no "
                          "shares_episodes (its make_env takes fixed lists only): use static or auto")
    if config.assignment == "auto":
        return able and config.reset_policy == "episode"
    return config.assignment == "shared"


def iter_records(
    config: EvalConfig,
    episodes: Sequence[EvalEpisode],
    *,
    suite: Suite,
    backbone: nn.Module,
    done: set[tuple[str, str]] = frozenset(),
    fixed_threshold: float | None = None,
    method_episodes: dict[str, Sequence[EvalEpisode]] | None = None,
    video_keys: Sequence[str] | None = None,
    seconds: dict[str, float] | None = None,
) -> Iterator[tuple[dict[str, Any], Any]]:
    """Yield ``(record, frames)`` for every finished episode not in ``done``, methods interleaved.

    The rollout layer shared by :func:`evaluate` (which stores the records) and
    the Ray workers of :mod:`t3vf_rl.eval.ray_backend` (which stream them to
    the driver). ``seconds`` (if given) receives each method's active seconds.
    ``video_keys`` defaults to the first ``config.videos`` episodes.
    """
    num_envs = config.num_envs
    chunk = config.chunk or num_envs
    runs: list[MethodRun] = []
    seconds = {} if seconds is None else seconds
    if video_keys is None:
        video_keys = [e.key for e in episodes[: config.videos]]
    try:
        shared = shares_episodes(config, suite)
        for name in config.methods:
            eps = list(method_episodes.get(name, episodes)) if method_episodes else list(episodes)
            queue, wrap = None, None
            if shared and name != "oracle":  # one queue per method: its envs take the next episode as they reset
                from t3vf_rl.envs.queue import EpisodeQueue

                todo = [e for e in eps if (name, e.key) not in done]
                if not todo:
                    continue
                queue = EpisodeQueue(todo)
                lists = assign_episodes(todo, min(num_envs, len(todo)))  # only the number of envs
            else:
                lists = [[e for e in lst if (name, e.key) not in done] for lst in assign_episodes(eps, num_envs)]
                if not any(lists):
                    continue
            run_cls = MethodRun
            if name == "oracle":  # fixed lists: its loss draws are seeded per (env, episode index)
                from t3vf_rl.eval.oracle import check_oracle, oracle_wrapper

                check_oracle(suite, backbone)
                wrap = oracle_wrapper(suite, config, lists)
            elif config.env_groups() >= 2:  # env groups stepped concurrently (env steps beside the forwards)
                from t3vf_rl.eval.overlap import OverlappedRun as run_cls
            kwargs = {"wrap_policy": wrap} if wrap is not None else {}
            runs.append(run_cls(name, method_for(name, config, fixed_threshold), lists, backbone, suite,
                                config, video_targets=video_keys, queue=queue, **kwargs))
        while runs:
            for run in list(runs):
                for ep, stats, frames in run.take(chunk):
                    yield episode_record(run.name, ep, stats), frames
                seconds[run.name] = run.active_seconds
                if run.done:
                    run.close()
                    runs.remove(run)
    finally:
        for run in runs:
            seconds[run.name] = run.active_seconds
            run.close()


def evaluate(
    config: EvalConfig,
    episodes: Sequence[EvalEpisode],
    *,
    suite: Suite,
    backbone: nn.Module,
    store: RecordStore,
    fixed_threshold: float | None = None,
    on_record: Callable[[dict[str, Any]], None] | None = None,
    on_video: Callable[[dict[str, Any], Any], None] | None = None,
    method_episodes: dict[str, Sequence[EvalEpisode]] | None = None,
    stop_after: int | None = None,
) -> dict[str, float]:
    """Run every method of ``config`` over ``episodes``, interleaved, appending records to ``store``.

    Methods take turns, ``config.chunk`` finished episodes each (default: one
    per env), so slow drifts of the machine's speed hit every method alike and
    the time-per-episode ratios are measured in the same run. Episodes already
    in ``store`` are skipped.

    Args:
        config: the run's config (methods, TTT hyperparameters, seed, num_envs).
        episodes: the ordered selection (same for every method).
        suite: the env suite.
        backbone: the checkpoint.
        store: the run's :class:`RecordStore`.
        fixed_threshold: tau of ``ttt-fixed``.
        on_record: called with every new record (progress bar).
        on_video: called with (record, frames) for recorded episodes.
        method_episodes: per-method episode lists overriding ``episodes`` (e.g. Table 2's Robot-only rows).
        stop_after: stop after this many new records (tests; ``None``: run everything).

    Returns:
        method -> active seconds spent in this call (its share of the interleaved run).
    """
    seconds: dict[str, float] = defaultdict(float)
    records = iter_records(config, episodes, suite=suite, backbone=backbone, done=store.done(),
                           fixed_threshold=fixed_threshold, method_episodes=method_episodes, seconds=seconds)
    try:
        append_records(store, records, on_record=on_record, on_video=on_video, stop_after=stop_after)
    finally:
        records.close()  # closes the still-running methods' collectors and envs
    return dict(seconds)
