"""One method over its episodes (:class:`MethodRun`): envs -> T3VF transforms -> collector -> records.

Also the method presets (:func:`method_for`) and the ``ttt-fixed`` threshold
calibration (:func:`calibrate_threshold`), which runs the base method.
"""

from __future__ import annotations

import copy
import functools
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import torch
from torch import nn

from t3vf_rl import keys as K
from t3vf_rl.eval.config import EvalConfig
from t3vf_rl.eval.selection import assign_episodes, policy_seed, select_episodes
from t3vf_rl.eval.suites import EvalEpisode, Suite
from t3vf_rl.ttt.loop import EpisodeTracker, run_ttt
from t3vf_rl.validation import ConfigError

__all__ = ["method_for", "FORKSERVER_PRELOAD", "forkserver_start", "MethodRun", "calibrate_threshold"]

logger = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------ methods
def method_for(name: str, config: EvalConfig, fixed_threshold: float | None = None):
    """The :class:`~t3vf_rl.ttt.recipe.Method` of ``name`` under ``config`` (gate and adaptation).

    :func:`~t3vf_rl.ttt.recipe.method_preset` with the gate of ``config``
    (used by ``base``, which only reports it, and ``t3vf``), restricted to
    :data:`~t3vf_rl.eval.config.EVAL_METHODS`, its errors naming the option.

    ``oracle`` runs un-adapted and ungated: :func:`~t3vf_rl.eval.oracle.oracle_wrapper` adapts it.

    Examples:
        >>> method_for("ttt", EvalConfig()).gate.mode
        'off'
    """
    from t3vf_rl.eval.config import EVAL_METHODS
    from t3vf_rl.ttt.recipe import GateConfig, Method, method_preset

    if name not in EVAL_METHODS:
        raise ConfigError(f"--methods: invalid value {name!r}")
    if name == "ttt-fixed" and fixed_threshold is None:
        raise ConfigError("--fixed-threshold: method 'ttt-fixed' needs a threshold (none was calibrated)")
    if name == "oracle":  # the run adapts nothing itself: its ExpertOracle wrapper does (eval.oracle)
        return Method(name, adapt=False, gate=GateConfig(mode="off"))
    from t3vf_rl.eval.ttt_settings import resolve_ttt_settings

    resolve_ttt_settings(config)  # an unset --gate-mode: the checkpoint's, else the paper's (idempotent)
    gate = GateConfig(mode=config.gate_mode, window=config.window, rho=config.rho, warmup=config.warmup)
    return method_preset(name, gate=gate, fixed_threshold=fixed_threshold)


def _set_num_samples(backbone: nn.Module, k: int) -> None:
    if int(backbone.num_samples) == k:
        return
    try:
        backbone.set_num_samples(k)  # the contract's member (VFBackbone.set_num_samples)
    except (ValueError, NotImplementedError) as err:
        raise ConfigError(f"--num-samples: {type(backbone).__name__} cannot draw K={k} ({err})") from None


def _image_size(backbone: nn.Module, default: int = 64) -> int:
    size = backbone.image_size  # the contract's member: None when the backbone reads any size
    return default if size is None else int(size)


def _make_env(suite: Suite, image_size: int, episodes: Sequence[EvalEpisode]):
    return suite.make_env(episodes, image_size=image_size)


def _check_batched(suite: Suite, backend: str) -> None:
    if getattr(suite, "make_batched_env", None) is None:
        raise ConfigError(f"--env-backend: got {backend!r}, but suite {getattr(suite, 'name', suite)!r} has no "
                          "batched env (make_batched_env): use --env-backend serial")


def env_backend_of(config: Any, suite: Suite) -> str:
    """The env backend a run uses: ``--env-backend``, with ``auto`` resolved for ``suite``.

    ``auto`` is ``batched`` where the suite offers a batched env (the tabletop suite) and the envs do
    not step in ``--env-processes`` workers, else ``serial``: the same per-episode results either way
    (``tests/eval/test_env_backend.py``), and the batched env steps N simulations without SerialEnv's
    per-env bookkeeping (docs/scale.md: 2.23x one env against SerialEnv's 1.59x on 2 quiet cores).

    Examples:
        >>> class NoBatchedEnv: ...
        >>> env_backend_of(EvalConfig(), NoBatchedEnv()), env_backend_of(EvalConfig(env_backend="process"), None)
        ('serial', 'process')
    """
    backend = config.env_backend
    if backend != "auto":
        return backend
    offers = getattr(suite, "make_batched_env", None) is not None
    return "batched" if offers and not config.env_processes else "serial"


def familiarity_gate(suite: Suite, config: EvalConfig, num_envs: int, image_size: int):
    """``--familiarity Q``: the first-frame test calibrated on the suite's clean frames (``None`` when unset).

    Examples:
        >>> from t3vf_rl.eval.suites.tabletop import TabletopSuite
        >>> familiarity_gate(TabletopSuite(), EvalConfig(), num_envs=2, image_size=64) is None  # unset
        True
    """
    if config.familiarity is None:
        return None
    frames = getattr(suite, "familiarity_frames", None)
    if frames is None:
        raise ConfigError(f"--familiarity: suite {suite.name!r} offers no clean reference frames "
                          "(familiarity_frames); leave --familiarity unset")
    from t3vf_rl.transforms import FamiliarityGate

    reference, calibration = frames(image_size=image_size)
    return FamiliarityGate.calibrate(num_envs, reference, calibration, quantile=config.familiarity)


def _make_batched_env(suite: Suite, image_size: int, env_episodes: Sequence[Any]):
    """``suite.make_batched_env``: one env of batch size ``len(env_episodes)``, env ``i`` running ``env_episodes[i]``."""
    _check_batched(suite, "batched")
    return suite.make_batched_env(env_episodes, image_size=image_size)


def _make_process_env(suite: Suite, image_size: int, env_lists: Sequence[Sequence[EvalEpisode]]):
    """The batched env of :func:`_make_batched_env` built and stepped in one worker process (``--env-backend process``).

    The suite and the episode lists are pickled to the worker, which builds the
    env there (its renderers and EGL context never exist in this process).
    """
    from t3vf_rl.envs.process_env import ProcessEnv

    _check_batched(suite, "process")  # here, before a worker starts
    make = functools.partial(_make_batched_env, suite, image_size, [list(lst) for lst in env_lists])
    return ProcessEnv(make, start_method=forkserver_start())


#: Modules the forkserver imports once, before it forks env workers: each worker then starts in
#: ~0.5 s instead of importing torch itself (a spawned worker took ~7 s here, 29 s under load).
#: Importing mujoco makes no EGL display (the first renderer does); one made before a fork would hang.
FORKSERVER_PRELOAD: tuple[str, ...] = ("torch", "tensordict", "torchrl.envs", "mujoco", "t3vf_rl.envs")


def forkserver_start() -> str:
    """The start method of ``--env-processes`` workers: ``"forkserver"`` with :data:`FORKSERVER_PRELOAD`.

    ``fork`` would copy this process's EGL state (the renderers hang) and
    ``spawn`` re-imports torch in every worker; a forkserver is a clean
    process that has imported torch once. The preload is set before the
    server first starts (later calls cannot change it).

    Examples:
        >>> forkserver_start()  # pass as ParallelEnv(..., mp_start_method=forkserver_start())
        'forkserver'
    """
    import multiprocessing

    multiprocessing.set_forkserver_preload(list(FORKSERVER_PRELOAD))
    return "forkserver"


def _episode_seeds(queue: Any, lists: list[list[EvalEpisode]], run_seed: int
                   ) -> tuple[list[list[EvalEpisode]], torch.Tensor]:
    """Each env's episodes and their noise seeds (:func:`policy_seed`): ``[Q]`` for a queue, else ``[N, longest]``."""
    if queue is not None:  # episode ids index the queue, whichever env runs them
        seeds = torch.tensor([policy_seed(queue[j], run_seed) for j in range(len(queue))], dtype=torch.long)
        return [list(queue)] * len(lists), seeds
    seeds = torch.zeros(len(lists), max(len(lst) for lst in lists), dtype=torch.long)
    for i, lst in enumerate(lists):
        for j, ep in enumerate(lst):
            seeds[i, j] = policy_seed(ep, run_seed)
    return lists, seeds


class MethodRun:
    """One method over its episode lists: SerialEnv -> T3VF transforms -> Collector -> :func:`run_ttt`.

    Args:
        name: method name (``base``, ``ttt``, ``ttt-fixed``, ``t3vf``).
        method: its :class:`~t3vf_rl.ttt.recipe.Method`.
        lists: the episodes of each env, in order (from :func:`assign_episodes`).
        backbone: the checkpoint (deep-copied: each method adapts its own copy).
        suite: the env suite.
        config: the :class:`EvalConfig` (TTT hyperparameters, seed).
        video_targets: episode keys to record frames of.
        wrap_policy: optional ``wrap_policy(policy, backbone, env) -> policy`` applied last (diagnostics:
            per-step recorders, the expert oracle of ``t3vf-rl diagnose``).
        queue: episodes shared by the envs (:class:`~t3vf_rl.envs.queue.EpisodeQueue`, needs a suite with
            ``shares_episodes``): each env takes the next one when it resets, and ``lists`` only gives the
            number of envs. Several runs may share one queue (``--overlap`` groups). ``None``: env ``i``
            runs ``lists[i]`` in order.

    Examples:
        >>> import sys; sys.path.insert(0, "tests")
        >>> from eval.fakes import FakeSuite, tiny_backbone
        >>> suite, cfg = FakeSuite(), EvalConfig(batch_size=2)
        >>> eps = suite.episodes("eval")[:3]
        >>> run = MethodRun("t3vf", method_for("t3vf", cfg), assign_episodes(eps, 2), tiny_backbone(), suite, cfg)
        >>> sorted(ep.key for ep, stats, _ in run.take(3)) == sorted(e.key for e in eps), run.done
        (True, True)
        >>> run.close()
    """

    def __init__(self, name: str, method, lists: Sequence[Sequence[EvalEpisode]], backbone: nn.Module,
                 suite: Suite, config: EvalConfig, video_targets: Sequence[str] = (),
                 wrap_policy: Callable[[nn.Module, nn.Module, Any], nn.Module] | None = None,
                 queue: Any = None):
        threads = torch.get_num_threads()
        try:
            self._build(name, method, lists, backbone, suite, config, video_targets, wrap_policy, queue)
        except BaseException:
            # close the envs built so far now: left to the garbage collector, a renderer may be freed
            # at interpreter exit after its GL display is gone (robosuite: EGL_NOT_INITIALIZED tracebacks)
            env = getattr(self, "env", None)
            env = getattr(self, "_base_env", None) if env is None else env
            if env is not None and not env.is_closed:
                env.close(raise_if_closed=False)
            torch.set_num_threads(threads)
            raise

    def _build(self, name: str, method, lists: Sequence[Sequence[EvalEpisode]], backbone: nn.Module,
               suite: Suite, config: EvalConfig, video_targets: Sequence[str],
               wrap_policy: Callable[[nn.Module, nn.Module, Any], nn.Module] | None, queue: Any) -> None:
        from torchrl.collectors import Collector
        from torchrl.envs import ParallelEnv, SerialEnv, StepCounter

        from t3vf_rl.eval.oracle import ttt_config_of
        from t3vf_rl.eval.seeding import EpisodeNoise, SeededPolicy, noise_dim
        from t3vf_rl.eval.ttt_settings import resolve_ttt_settings
        from t3vf_rl.eval.video import FrameRecorder
        from t3vf_rl.ttt.recipe import make_policy, make_t3vf_env
        from t3vf_rl.ttt.trainer import TTTTrainer

        resolve_ttt_settings(config)  # unset options: the checkpoint's ttt metadata, else the paper's

        self.name = name
        self.lists = [list(lst) for lst in lists if lst]
        n = len(self.lists)
        self.num_envs = n
        self.queue = queue
        # with a shared queue, this run's envs take episodes through one counting handle
        self.view = queue.view() if queue is not None else None
        self.total = len(queue) if queue is not None else sum(len(lst) for lst in self.lists)
        self.finished = 0
        self.backbone = copy.deepcopy(backbone)
        _set_num_samples(self.backbone, config.num_samples)
        image_size = _image_size(self.backbone)
        # one factory + per-env kwargs: SerialEnv then builds a single extra env for its metadata
        # instead of one per worker (each tabletop env costs ~0.2 s to build).
        env_kwargs = ([{"episodes": self.view}] * n if self.view is not None
                      else [{"episodes": lst} for lst in self.lists])
        make = functools.partial(_make_env, suite, image_size)
        backend = env_backend_of(config, suite)
        if backend == "batched":  # one env of batch size n holding the n simulations
            base_env = _make_batched_env(suite, image_size, [kw["episodes"] for kw in env_kwargs])
        elif backend == "process":  # that env in one worker process (fixed lists: no queue here)
            if self.view is not None:
                raise ConfigError("--env-backend: got 'process' with a shared episode queue; the queue lives "
                                  "in this process: use --assignment static or auto")
            base_env = _make_process_env(suite, image_size, self.lists)
        elif config.env_processes:  # the envs step in worker processes, in parallel (TorchRL ParallelEnv)
            base_env = ParallelEnv(n, make, create_env_kwargs=env_kwargs, mp_start_method=forkserver_start(),
                                   num_threads=torch.get_num_threads())
        else:
            base_env = SerialEnv(n, make, create_env_kwargs=env_kwargs)
        self._base_env = base_env  # closed by __init__ if the rest of the build fails
        if method.adapt:  # e.g. a prefix group needs the raw inputs in each stored pair
            self.backbone.prepare_group(config.group)
        familiarity = familiarity_gate(suite, config, n, image_size) if method.adapt else None
        self.env = make_t3vf_env(base_env, self.backbone, num_envs=n, gap=config.gap, gate=method.gate,
                                 familiarity=familiarity)
        self.env.append_transform(StepCounter())  # the per-episode step t of the noise key
        env_lists, seeds = _episode_seeds(queue, self.lists, config.seed)
        longest = max(len(lst) for lst in env_lists)
        k, flat = noise_dim(self.backbone)
        policy = SeededPolicy(EpisodeNoise(seeds, num_samples=k, flat_dim=flat),
                              make_policy(self.backbone), self.backbone)
        self.recorder = None
        targets = {(i, j) for i, lst in enumerate(env_lists) for j, ep in enumerate(lst) if ep.key in video_targets}
        if targets:
            self.recorder = FrameRecorder(policy, self.backbone, n, longest, targets,
                                          reference=backbone if method.adapt else None)
            policy = self.recorder
        if wrap_policy is not None:
            policy = wrap_policy(policy, self.backbone, self.env)
        devices = {}
        if torch.device(config.device).type != "cpu":
            # the envs stay on CPU; the policy and the stored pairs (TTT data) live on the model's device
            devices = {"policy_device": config.device, "storing_device": config.device}
        # a NaN/inf observation or action: the env's FiniteCheck (make_t3vf_env) names it before the env
        # steps, never an env crash; the backbone refuses a NaN output from a finite but absurd input
        # return_same_td: the collector refills one batch in place instead of cloning it (images
        # included) every step; nothing keeps a batch past its step (the pair buffer and the frame
        # recorder copy what they keep, the tracker reads numbers)
        self.collector = Collector(self.env, policy, frames_per_batch=n, total_frames=-1, return_same_td=True,
                                   auto_register_policy_transforms=False, **devices)
        self.trainer = None
        if method.adapt:
            self.trainer = TTTTrainer(self.backbone, ttt_config_of(config))
        self.tracker = EpisodeTracker(n)
        self.tracker.pause()
        # envs past their episodes (id -1) hold still and adapt nothing: no update is spent on them
        self._records: Iterator = run_ttt(self.collector, self.trainer, num_envs=n, tracker=self.tracker,
                                          idle_key=K.EPISODE_ID_KEY, yield_steps=True)
        self.active_seconds = 0.0

    @property
    def done(self) -> bool:
        if self.view is not None:  # nothing left to take, and every episode this run's envs took finished
            return self.queue.remaining == 0 and self.finished >= self.view.taken
        return self.finished >= self.total

    def episode(self, env: int, episode_id: int) -> EvalEpisode | None:
        """The episode env ``env`` reports as ``episode_id`` (``None``: a replay past the end, not counted)."""
        if episode_id < 0:
            return None
        if self.queue is not None:
            return self.queue[episode_id] if episode_id < len(self.queue) else None
        lst = self.lists[env] if 0 <= env < len(self.lists) else []
        return lst[episode_id] if episode_id < len(lst) else None

    def take(self, count: int, stop: Callable[[], bool] | None = None,
             on_item: Callable[[tuple[EvalEpisode, dict[str, Any], Any]], None] | None = None,
             ) -> list[tuple[EvalEpisode, dict[str, Any], Any]]:
        """Run until ``count`` more real episodes finished (or all); returns (episode, stats, frames).

        ``stop``: checked after every step, ends the call early (mid-episode; the next call resumes
        there). ``on_item``: called with each finished episode as it comes.
        """
        out = []
        start = time.perf_counter()
        from t3vf_rl.transforms import NonFiniteError

        self.tracker.resume()
        try:
            while len(out) < count and not self.done and not (stop is not None and stop()):
                try:
                    rec = next(self._records)
                except NonFiniteError as err:
                    bad = self.episode(err.env, err.episode_id)
                    key = bad.key if bad is not None else "?"
                    raise NonFiniteError(f"method {self.name!r}, episode {key}: {err}", env=err.env,
                                         episode_id=err.episode_id, key=err.key) from None
                if rec is None:  # a step without a finished episode
                    continue
                ep = self.episode(rec.env, rec.episode_id)
                if ep is None:
                    continue  # an env past its list (or the queue's end) replays an episode: not counted
                frames = self.recorder.pop(rec.env, rec.episode_id) if self.recorder else None
                out.append((ep, rec.to_dict(), frames))
                self.finished += 1
                if on_item is not None:
                    on_item(out[-1])
        finally:
            self.tracker.pause()
            self.active_seconds += time.perf_counter() - start
        return out

    def close(self) -> None:
        threads = torch.get_num_threads()
        try:
            self.collector.shutdown()
        finally:
            if not self.env.is_closed:
                self.env.close()
            # closing a batched env resets torch's thread count (torchrl adds its workers back);
            # on a small CPU machine that silently slows every other method still running.
            torch.set_num_threads(threads)


def calibrate_threshold(config: EvalConfig, suite: Suite, backbone: nn.Module, *, episodes: int = 8,
                        quantile: float = 0.3) -> float:
    """tau of ``ttt-fixed``: the ``quantile`` of the base policy's sigma^2 on calibration episodes.

    The episodes come from ``suite.calibration_split`` (never the reported split),
    so the fixed threshold is chosen the way a user would choose it.
    """
    pool = select_episodes(suite.episodes(suite.calibration_split), per_dimension=0)
    step = max(1, len(pool) // episodes)
    chosen = pool[::step][:episodes]
    cfg = copy.copy(config)
    run = MethodRun("base", method_for("base", cfg), assign_episodes(chosen, min(config.num_envs, len(chosen))),
                    backbone, suite, cfg)
    variances = []
    try:
        run.tracker.resume()
        for batch in run.collector:
            v = batch.get(K.ACTION_VARIANCE_KEY, None)
            ids = batch.get(K.EPISODE_ID_KEY).reshape(-1)
            if v is not None:
                variances.append(v.reshape(-1)[ids >= 0])
            run.finished += int((batch.get(("next", "done")).reshape(-1) & (ids >= 0)).sum())
            if run.done or sum(x.numel() for x in variances) > 4000:
                break
    finally:
        run.close()
    values = torch.cat(variances).double()
    tau = float(torch.quantile(values, quantile))
    logger.info("ttt-fixed: tau = %.4g (%.2f-quantile of %d base sigma^2 on %s)", tau, quantile,
                values.numel(), suite.calibration_split)
    return tau
