"""``--backend ray``: the evaluation sharded over Ray actors, records streamed to the driver.

Each worker is a Ray actor that loads the suite and the checkpoint once and
runs the library's own rollout layer (:func:`~t3vf_rl.eval.runner.iter_records`,
``--num-envs`` envs, methods interleaved) over its shard. The driver only
stores what arrives:

* **Deterministic assignment**: episode ``j`` of each method's selection goes
  to worker ``j % W`` (:func:`shard_episodes`), whatever the cluster's speed.
* **Streaming**: ``run`` is a Ray streaming generator
  (``num_returns="streaming"``); the driver ``ray.wait``\\ s on all workers'
  generators and appends every record to the run's ``episodes.jsonl`` (the
  same resumable :class:`~t3vf_rl.eval.runner.RecordStore` as the local
  backend) the moment it arrives. Videos are written by the driver.
* **Fault tolerance**: actors are created with ``max_restarts``; when one dies
  (killed, OOM, node lost) its generator raises ``RayActorError``, Ray
  restarts the actor (which reloads the checkpoint), and the driver resubmits
  the worker's shard minus the episodes already stored. Records are keyed by
  ``(method, episode)``, so none is lost or counted twice.

* **User errors cross unchanged**: what a worker raises that the local backend
  reports in one line with exit code 2 (``ConfigError``, ``CheckpointError``,
  ``NonFiniteError``, an ``OSError`` on a path) is re-raised on the driver as
  itself (:func:`user_error_of`), not as Ray's ``RayTaskError`` traceback; one
  raised while a worker loads the suite or checkpoint waits for its first task
  (an actor whose constructor raised would be restarted in vain).

Why results do not depend on the sharding: an episode's action noise is keyed
by the episode (:mod:`t3vf_rl.eval.seeding`), and q, its optimizer state and
the gate's window are reset at every episode start. ``--reset-policy never``
(q carried from episode to episode) would make results depend on which worker
ran what before, so it is refused (:meth:`EvalConfig.validate`).

``t3vf-rl diagnose --backend ray``
(:func:`~t3vf_rl.eval.diagnose.diagnose_ray`) uses the same workers through
the generic :meth:`RayEvaluator.run_shards` (the diagnosis plugs in its worker
function; this module knows no diagnosis): worker ``j % W`` runs the whole diagnosis
(:func:`~t3vf_rl.eval.diagnose.diagnose_episodes`: base, method, oracle,
replays) on its shard and returns the shard's per-episode rows and
foresight-quality sums at the end (stage messages stream meanwhile); the
driver merges the rows in episode order and adds the sums. A worker that dies
is restarted and its whole shard rerun (a shard is returned whole or not at
all, so no episode is lost or counted twice); the diagnosis has no resume.

Examples:
    >>> shard_episodes(list(range(5)), 2)
    [[0, 2, 4], [1, 3]]
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from t3vf_rl.eval.config import ConfigError, EvalConfig
from t3vf_rl.validation import is_user_error

__all__ = ["RayEvaluator", "evaluate_ray", "shard_episodes", "require_ray", "DEFAULT_MAX_RESTARTS",
           "DEFAULT_RESTART_TIMEOUT_S",
           "portable_user_error", "user_error_of"]

logger = logging.getLogger(__name__)

#: Restarts Ray grants each worker before the run gives up (the records so far stay stored: rerun to resume).
DEFAULT_MAX_RESTARTS: int = 3
DEFAULT_RESTART_TIMEOUT_S: float = 300.0  # a restart on a loaded 2-core machine takes tens of seconds


def require_ray():
    """Import :mod:`ray`, or raise a :class:`ConfigError` naming the extra to install."""
    try:
        import ray
    except ImportError:
        raise ConfigError('--backend ray: needs the optional extra ray (pip install -e ".[ray]")') from None
    return ray


def shard_episodes(episodes: Sequence[Any], workers: int) -> list[list[Any]]:
    """Episode ``j`` -> worker ``j % workers`` (order kept within a shard)."""
    return [list(episodes[w::workers]) for w in range(workers)]


def portable_user_error(err: BaseException) -> BaseException:
    """``err`` itself if it survives pickling (Ray ships it to the driver), else a :class:`ConfigError`
    with the same message: a user error must reach the CLI as one line and exit code 2, never as
    Ray's ``UnserializableException``.

    Examples:
        >>> portable_user_error(ConfigError("--lr: got 0")).args
        ('--lr: got 0',)
    """
    import pickle

    try:
        pickle.loads(pickle.dumps(err))
        return err
    except Exception:  # noqa: BLE001 - whatever breaks the round trip, the message still goes
        return ConfigError(str(err))


def _rc2(err: BaseException | None) -> bool:
    """What :func:`~t3vf_rl.cli._args.run_command` reports in one line with exit code 2: a user error
    (a :class:`~t3vf_rl.validation.UserError`) or an ``OSError`` on a named path."""
    return is_user_error(err) or (isinstance(err, OSError) and bool(getattr(err, "filename", None)))


def user_error_of(err: BaseException) -> BaseException | None:
    """The user error a Ray task error carries (one the CLI reports with exit code 2), else ``None``.

    Ray wraps what a task raises in a ``RayTaskError`` whose ``cause`` is the
    original exception (unpickled on the driver, its module imported with it).
    """
    cause = getattr(err, "cause", None)
    return cause if _rc2(cause) else None


class EvalWorker:
    """One Ray worker: the suite and the checkpoint, loaded once; runs shards and streams their records.

    Wrapped by ``ray.remote`` in :class:`RayEvaluator` (plain here, so importing this module needs no Ray).
    A user error while loading (a suite or checkpoint only the worker fails to load) is kept and raised
    by the first :meth:`run` / :meth:`stream`, so it reaches the driver as that task's error: an actor
    whose constructor raised would die and be restarted in vain.
    """

    def __init__(self, config: EvalConfig, backbone: Any = None, sys_path: Sequence[str] = ()) -> None:
        for p in reversed(list(sys_path)):  # the driver's import path (module:object suites/checkpoints)
            if p not in sys.path:
                sys.path.insert(0, p)
        import torch

        from t3vf_rl.eval.runner import load_backbone, load_suite

        if config.threads:
            torch.set_num_threads(config.threads)
        self.config = config
        self.error: BaseException | None = None
        try:
            self.suite = load_suite(config.suite)
            self.backbone = backbone if backbone is not None else load_backbone(config.checkpoint, config.device)
            self.backbone = self.backbone.to(config.device).eval()
        except Exception as err:
            if not _rc2(err):
                raise
            self.error = portable_user_error(err)

    def pid(self) -> int:
        return os.getpid()

    def run(self, episodes: Sequence[Any], method_episodes: dict[str, Sequence[Any]] | None,
            done: set[tuple[str, str]], fixed_threshold: float | None, video_keys: Sequence[str]):
        """Yield ``("record", record, frames)`` per finished episode, then ``("seconds", {method: s}, None)``."""
        from t3vf_rl.eval.runner import iter_records

        seconds: dict[str, float] = {}
        with self._user_errors():
            for record, frames in iter_records(self.config, episodes, suite=self.suite, backbone=self.backbone,
                                               done=done, fixed_threshold=fixed_threshold,
                                               method_episodes=method_episodes, video_keys=video_keys,
                                               seconds=seconds):
                yield "record", record, frames
        yield "seconds", seconds, None

    def stream(self, fn: Callable[[Any, Any, Any, Sequence[Any]], Iterator[Any]], episodes: Sequence[Any]):
        """Yield what the worker function ``fn(config, suite, backbone, episodes)`` yields.

        The plug-in point of :meth:`RayEvaluator.run_shards`: e.g. the diagnosis
        (:func:`~t3vf_rl.eval.diagnose.iter_diagnose`) yields ``("stage", message)``
        per stage, then ``("result", payload)``. ``fn`` must be importable by the
        workers (a module-level function; Ray pickles it by reference).
        """
        with self._user_errors():
            yield from fn(self.config, self.suite, self.backbone, episodes)

    @contextlib.contextmanager
    def _user_errors(self) -> Iterator[None]:
        """Raise the loading error, if any; make a user error raised inside portable (see :func:`portable_user_error`)."""
        if self.error is not None:
            raise self.error
        try:
            yield
        except Exception as err:
            if not _rc2(err):
                raise
            raise portable_user_error(err) from None


class RayEvaluator:
    """Ray workers for :func:`evaluate_ray`: joins (``config.address``) or starts a Ray cluster.

    Args:
        config: the run's config (``workers``, ``address``, ``gpus_per_worker``, ``device``, ...).
        backbone: ship this model to the workers (``None``: each loads ``config.checkpoint`` itself).
        max_restarts: restarts of a dead worker before the run fails.
        restart_timeout_s: how long a restarting worker may take to answer again (a new
            process importing torch and loading the checkpoint) before the run fails.

    Workers are created on first use (:meth:`start`), at most one per shard
    that has episodes. With GPUs in the cluster each worker reserves
    ``gpus_per_worker`` of one (default: the cluster's GPUs / workers, at most
    1) and runs its model on ``cuda``; the envs always stay on the CPU.

    Examples:
        >>> import sys; sys.path.insert(0, "tests")
        >>> import tempfile
        >>> from t3vf_rl.eval.runner import RecordStore
        >>> from eval.fakes import FakeSuite
        >>> cfg = EvalConfig(backend="ray", workers=2, num_envs=2, suite="eval.fakes:FakeSuite",
        ...                  checkpoint="eval.fakes:tiny_backbone", videos=0).validate()
        >>> tmp = tempfile.TemporaryDirectory()
        >>> store = RecordStore(tmp.name + "/episodes.jsonl")
        >>> with RayEvaluator(cfg) as ev:
        ...     _ = ev.evaluate(FakeSuite().episodes("eval")[:4], store=store)
        >>> len(store)
        8
        >>> tmp.cleanup()
    """

    def __init__(self, config: EvalConfig, *, backbone: Any = None,
                 max_restarts: int = DEFAULT_MAX_RESTARTS,
                 restart_timeout_s: float = DEFAULT_RESTART_TIMEOUT_S) -> None:
        ray = require_ray()
        self.ray = ray
        self.config = config
        self.max_restarts = int(max_restarts)
        self.restart_timeout_s = float(restart_timeout_s)
        self.started_ray = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                      "logging_level": logging.WARNING}
            if config.address:
                kwargs["address"] = config.address
            else:
                # a local cluster: workers import what the driver can (module:object suites in tests)
                path = os.pathsep.join(os.path.abspath(p or ".") for p in sys.path if os.path.isdir(p or "."))
                kwargs["runtime_env"] = {"env_vars": {"PYTHONPATH": path}}
            try:
                ray.init(**kwargs)
            except ConnectionError as err:
                raise ConfigError(f"--address: cannot join Ray cluster {config.address!r} ({err})") from None
            self.started_ray = True
        resources = ray.cluster_resources()
        self.cluster_cpus = float(resources.get("CPU", 1.0))
        self.cluster_gpus = float(resources.get("GPU", 0.0))
        default = int(self.cluster_gpus) if self.cluster_gpus >= 1 else int(self.cluster_cpus)
        self.workers = config.workers or max(1, default)
        self._backbone_ref = ray.put(backbone) if backbone is not None else None
        self.actors: list[Any] = []
        self.restarts = 0

    def _actor_options(self, workers: int) -> tuple[dict[str, Any], str]:
        gpus = self.config.gpus_per_worker
        if gpus is None:
            gpus = min(1.0, self.cluster_gpus / workers) if self.cluster_gpus > 0 else 0.0
        if gpus > 0 and self.cluster_gpus == 0:
            raise ConfigError(f"--gpus-per-worker: got {gpus} but the Ray cluster has no GPU")
        # one CPU each, or an even share when there are more workers than CPUs (else some never start)
        cpus = min(1.0, self.cluster_cpus / workers)
        device = "cuda" if gpus > 0 else self.config.device
        return {"num_cpus": cpus, "num_gpus": gpus, "max_restarts": self.max_restarts,
                "max_task_retries": 0}, device

    def start(self, workers: int | None = None) -> list[Any]:
        """Create the worker actors (``workers``, default ``self.workers``); returns their handles."""
        n = self.workers if workers is None else min(int(workers), self.workers)
        if len(self.actors) >= n:
            return self.actors
        options, device = self._actor_options(self.workers)
        config = dataclasses.replace(self.config, device=device)
        remote = self.ray.remote(EvalWorker).options(**options)
        path = [os.path.abspath(p or ".") for p in sys.path if os.path.isdir(p or ".")]
        while len(self.actors) < n:
            self.actors.append(remote.remote(config, self._backbone_ref, path))
        logger.info("Ray: %d workers (%.2g CPU, %.2g GPU each, model on %s)", n, options["num_cpus"],
                    options["num_gpus"], device)
        return self.actors

    def pids(self) -> list[int]:
        """The process id of every worker (blocks until each has loaded its checkpoint)."""
        return self.ray.get([a.pid.remote() for a in self.actors])

    def _await_restart(self, w: int, died: Callable[[], str]) -> None:
        """Block until Ray has restarted worker ``w`` (its checkpoint reloaded), or fail after ``restart_timeout_s``.

        Why: while Ray restarts an actor, every call to it answers
        ``ActorUnavailableError`` ("the actor is restarting") at once. Resubmitting
        the shard straight away would count each such answer as one more death and
        spend ``max_restarts`` in seconds on a loaded machine, where a restart (a
        new process importing torch and loading the checkpoint) takes longer. So
        one death is counted once, and the shard is resubmitted when the actor
        answers again.
        """
        ray = self.ray
        unavailable = getattr(ray.exceptions, "ActorUnavailableError", ())
        deadline = time.monotonic() + self.restart_timeout_s
        late = f"Ray worker {w} did not come back within {self.restart_timeout_s:.0f} s of its restart"
        while (left := deadline - time.monotonic()) > 0:
            try:
                ray.get(self.actors[w].pid.remote(), timeout=left)
                return
            except unavailable:
                time.sleep(min(1.0, left))  # still restarting: ask again
            except ray.exceptions.GetTimeoutError as err:
                raise RuntimeError(f"{late}; {died()}") from err
            except ray.exceptions.RayActorError as err:  # dead for good (restarts spent by Ray itself)
                raise RuntimeError(f"Ray worker {w} could not be restarted ({type(err).__name__}); "
                                   f"{died()}") from err
        raise RuntimeError(f"{late}; {died()}")

    def _stream(self, submit: Callable[[int], Any], workers: int,
                died: Callable[[], str]) -> Iterator[tuple[int, Any]]:
        """``(w, item)`` from every worker's streaming generator as items arrive; ``(w, None)`` when one ends.

        ``submit(w)`` starts worker ``w``'s shard and returns its generator (``None``:
        nothing left to run). A worker that dies (``RayActorError``) is restarted by
        Ray and resubmitted, at most ``max_restarts`` times; then a ``RuntimeError``
        ends the run, with ``died()`` saying what is kept. Generators still running
        when the stream is closed (stopped early, or failed) are cancelled.
        """
        ray = self.ray
        gens = {w: g for w in range(workers) if (g := submit(w)) is not None}
        failures = [0] * workers
        try:
            while gens:
                ready, _ = ray.wait(list(gens.values()), num_returns=1)
                for gen in ready:
                    w = next(k for k, v in gens.items() if v is gen)
                    try:
                        item = ray.get(next(gen))
                    except StopIteration:
                        del gens[w]
                        yield w, None
                        continue
                    except ray.exceptions.RayTaskError as err:
                        user = user_error_of(err)
                        if user is None:
                            raise
                        raise user from None  # what the local backend raises: one line, exit code 2
                    except ray.exceptions.RayActorError as err:
                        failures[w] += 1
                        self.restarts += 1
                        if failures[w] > self.max_restarts:
                            raise RuntimeError(f"Ray worker {w} died {failures[w]} times ({type(err).__name__}); "
                                               f"{died()}") from err
                        logger.warning("Ray worker %d died (%s); rerunning its unfinished shard",
                                       w, type(err).__name__)
                        self._await_restart(w, died)
                        g = submit(w)
                        if g is None:
                            del gens[w]
                        else:
                            gens[w] = g
                        continue
                    yield w, item
        finally:
            for gen in gens.values():  # stopped early or failed: the shards still running are abandoned
                try:
                    ray.cancel(gen)
                except Exception as err:  # cancelling is best effort; shutdown() kills the actors anyway
                    logger.debug("could not cancel a Ray generator: %s", err)

    def evaluate(
        self,
        episodes: Sequence[Any],
        *,
        store: Any,
        fixed_threshold: float | None = None,
        on_record: Callable[[dict[str, Any]], None] | None = None,
        on_video: Callable[[dict[str, Any], Any], None] | None = None,
        method_episodes: dict[str, Sequence[Any]] | None = None,
        stop_after: int | None = None,
    ) -> dict[str, float]:
        """Like :func:`~t3vf_rl.eval.runner.evaluate`, over the workers; returns method -> active seconds (summed)."""
        config = self.config
        selections = {m: list(method_episodes.get(m, episodes)) if method_episodes else list(episodes)
                      for m in config.methods}
        longest = max((len(v) for v in selections.values()), default=0)
        workers = min(self.workers, longest)
        if workers == 0:
            return {}
        shards = {m: shard_episodes(v, workers) for m, v in selections.items()}
        base_shards = shard_episodes(list(episodes), workers)
        video_keys = [e.key for e in list(episodes)[: config.videos]]
        self.start(workers)

        def submit(w: int):
            """Start (or restart) worker ``w`` on its shard minus what is stored; ``None`` if nothing is left."""
            keys = {(m, e.key) for m, s in shards.items() for e in s[w]}
            done = keys & store.done()
            if done == keys:
                return None
            own = {m: s[w] for m, s in shards.items()}
            return self.actors[w].run.options(num_returns="streaming").remote(
                base_shards[w], own, done, fixed_threshold, video_keys)

        from t3vf_rl.eval.records import append_records

        seconds: dict[str, float] = {}

        def died() -> str:
            return f"the {len(store)} records so far are stored: rerun the command to resume"

        def records(stream: Iterator[tuple[int, Any]]) -> Iterator[tuple[dict[str, Any], Any]]:
            for _, item in stream:
                if item is None:  # a worker's shard is done
                    continue
                kind, payload, frames = item
                if kind == "seconds":
                    for m, s in payload.items():
                        seconds[m] = seconds.get(m, 0.0) + s
                    continue
                yield payload, frames  # one re-sent after a restart is skipped: never counted twice

        with contextlib.closing(self._stream(submit, workers, died)) as stream:
            append_records(store, records(stream), on_record=on_record, on_video=on_video, stop_after=stop_after)
        return seconds

    def run_shards(self, fn: Callable[[Any, Any, Any, Sequence[Any]], Iterator[Any]], episodes: Sequence[Any], *,
                   on_stage: Callable[[str], None] | None = None, on_submit: Callable[[int], None] | None = None,
                   died: str = "the run has no resume: rerun the command") -> list[Any]:
        """The worker function ``fn`` over the workers, episode ``j`` on worker ``j % W``: each shard's result.

        ``fn(config, suite, backbone, shard)`` yields ``("stage", message)`` items
        (``on_stage`` gets ``"worker w: <message>"``) and one ``("result", payload)``;
        returns the payloads in worker order (``[]`` for no episodes). A shard is
        returned whole or not at all: a worker that dies is restarted and its whole
        shard rerun (``on_submit(w)`` is called each time worker ``w``'s shard is
        (re)submitted); ``died`` is what the error says once restarts are spent.
        """
        stage = on_stage or (lambda msg: logger.info("%s", msg))
        episodes = list(episodes)
        workers = min(self.workers, len(episodes))
        if workers == 0:
            return []
        shards = shard_episodes(episodes, workers)
        self.start(workers)
        results: dict[int, Any] = {}

        def submit(w: int):
            results.pop(w, None)  # a restarted shard is rerun whole
            gen = self.actors[w].stream.options(num_returns="streaming").remote(fn, shards[w])
            if on_submit is not None:
                on_submit(w)
            return gen

        with contextlib.closing(self._stream(submit, workers, lambda: died)) as stream:
            for w, item in stream:
                if item is None:
                    if w not in results:
                        raise RuntimeError(f"Ray worker {w} ended its shard without a result")
                    continue
                kind, payload = item
                if kind == "stage":
                    stage(f"worker {w}: {payload}")
                else:
                    results[w] = payload
        return [results[w] for w in range(workers)]

    def shutdown(self) -> None:
        """Kill the workers, and the local Ray instance if this evaluator started it."""
        for a in self.actors:
            self.ray.kill(a, no_restart=True)
        self.actors = []
        if self.started_ray:
            self.ray.shutdown()
            self.started_ray = False

    def __enter__(self) -> RayEvaluator:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.shutdown()


def evaluate_ray(config: EvalConfig, episodes: Sequence[Any], *, store: Any, backbone: Any = None,
                 **kwargs: Any) -> dict[str, float]:
    """Run :class:`RayEvaluator` once (start, evaluate, shut down); ``kwargs`` as :func:`~t3vf_rl.eval.runner.evaluate`."""
    with RayEvaluator(config, backbone=backbone) as ev:
        return ev.evaluate(episodes, store=store, **kwargs)
