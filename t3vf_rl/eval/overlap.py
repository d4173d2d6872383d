"""``--overlap G``: one method's envs in G groups stepped concurrently, so env steps overlap forwards.

With one :class:`~t3vf_rl.eval.runner.MethodRun` the loop is strictly serial:
the batched forward of all envs, then every env's MuJoCo step, then the next
forward. :class:`OverlappedRun` splits a method's env lists into ``G`` groups,
each a complete ``MethodRun`` (its own SerialEnv, T3VF transforms, collector,
backbone copy with one adaptation slot per env, trainer), and drives the
groups from ``G`` threads: while one group's envs step (MuJoCo's ``mj_step``
and the EGL render run outside the GIL), another group's forward runs (torch
kernels release it too).

Results are per episode and identical to the in-process run: with a shared
episode queue (``--assignment auto``, the default) every group's envs take the
next episode of one queue as they reset; with fixed lists episode ``j`` still
runs on global env ``j % N`` (group ``(j % N) % G``). Either way the noise is
keyed by the episode and q is reset per episode; only which episodes share a
batched forward changes, which moves the TTT loss by float rounding only
(tested in ``tests/eval/test_overlap.py``).

With ``--env-backend process`` each group's simulations live in one worker
process instead (one :class:`~t3vf_rl.envs.process_env.ProcessEnv` holding
the group's batched env): a group's thread then waits on its pipe with the GIL
released while the simulations step there, render included, so one group's
env steps truly run beside another group's forward. ``--overlap 0`` then
picks the groups from the cores (:meth:`~t3vf_rl.eval.config.EvalConfig.env_groups`).

Threads alone (the default backends): the envs step in threads of this
process, not in TorchRL ``ParallelEnv`` worker processes. On the 2-core
machine this was built on, a forked ``ParallelEnv`` of tabletop envs hangs
(an EGL display inherited across ``fork``) and a spawned one took minutes to
start under load; threads need neither, and the EGL context release of
:func:`t3vf_rl.envs.render.release_gl_context` lets an env built in the main
thread render in a group thread.

Examples:
    >>> import sys; sys.path.insert(0, "tests")
    >>> from eval.fakes import FakeSuite, tiny_backbone
    >>> from t3vf_rl.eval.config import EvalConfig
    >>> from t3vf_rl.eval.runner import assign_episodes, method_for
    >>> suite, cfg = FakeSuite(), EvalConfig(batch_size=2, num_envs=4, overlap=2)
    >>> eps = suite.episodes("eval")[:6]
    >>> run = OverlappedRun("t3vf", method_for("t3vf", cfg), assign_episodes(eps, 4), tiny_backbone(), suite, cfg)
    >>> out = run.take(6)
    >>> sorted(ep.key for ep, _, _ in out) == sorted(e.key for e in eps), run.done
    (True, True)
    >>> sorted({stats["env"] for _, stats, _ in out})  # global env indices, as in the serial run
    [0, 1, 2, 3]
    >>> run.close()
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from torch import nn

from t3vf_rl.eval.config import EvalConfig
from t3vf_rl.eval.method_run import MethodRun
from t3vf_rl.eval.suites import EvalEpisode, Suite

__all__ = ["OverlappedRun", "split_groups"]

logger = logging.getLogger(__name__)


def split_groups(num_envs: int, groups: int) -> list[list[int]]:
    """Global env indices of each group: env ``i`` -> group ``i % groups`` (order kept).

    Examples:
        >>> split_groups(8, 2)
        [[0, 2, 4, 6], [1, 3, 5, 7]]
    """
    return [list(range(g, num_envs, groups)) for g in range(groups)]


class OverlappedRun:
    """A :class:`~t3vf_rl.eval.runner.MethodRun` look-alike over ``config.overlap`` concurrently stepped groups.

    Same arguments and interface as ``MethodRun`` (``take``, ``done``,
    ``active_seconds``, ``close``); ``active_seconds`` is wall time (the groups overlap).
    """

    def __init__(self, name: str, method, lists: Sequence[Sequence[EvalEpisode]], backbone: nn.Module,
                 suite: Suite, config: EvalConfig, video_targets: Sequence[str] = (), **kwargs: Any):
        self.name = name
        lists = [list(lst) for lst in lists if lst]  # as MethodRun: envs without episodes are dropped
        self.runs: list[MethodRun] = []
        self.env_index: list[list[int]] = []  # group -> local env -> global env
        try:
            for envs in split_groups(len(lists), max(1, config.env_groups())):
                if envs:
                    self.runs.append(MethodRun(name, method, [lists[i] for i in envs], backbone, suite, config,
                                               video_targets=video_targets, **kwargs))
                    self.env_index.append(envs)
        except BaseException:
            self.close()
            raise
        queue = kwargs.get("queue")
        # a shared queue feeds every group: a group whose envs finish early takes more episodes
        self.total = len(queue) if queue is not None else sum(r.total for r in self.runs)
        self._pool = ThreadPoolExecutor(max_workers=len(self.runs), thread_name_prefix=f"t3vf-{name}")
        self.active_seconds = 0.0

    @property
    def finished(self) -> int:
        return sum(r.finished for r in self.runs)

    @property
    def done(self) -> bool:
        return all(r.done for r in self.runs)

    def take(self, count: int) -> list[tuple[EvalEpisode, dict[str, Any], Any]]:
        """Run every unfinished group concurrently until ``count`` more episodes finished in all (or all ran).

        Every group checks the shared count after each of its steps, so no group
        idles at the end of a call waiting for another to finish its episode; a
        group stopped mid-episode resumes there at the next call. Episodes come
        back in completion order.
        """
        live = [g for g, r in enumerate(self.runs) if not r.done]
        if not live:
            return []
        lock = threading.Lock()
        got: list[tuple[int, tuple[EvalEpisode, dict[str, Any], Any]]] = []

        def run_group(g: int) -> None:
            def add(item: tuple[EvalEpisode, dict[str, Any], Any]) -> None:
                with lock:
                    got.append((g, item))

            self.runs[g].take(count, stop=lambda: len(got) >= count, on_item=add)

        start = time.perf_counter()
        try:
            list(self._pool.map(run_group, live))
        finally:
            self.active_seconds += time.perf_counter() - start
        out = []
        for g, (ep, stats, frames) in got:
            stats = dict(stats)
            stats["env"] = self.env_index[g][stats["env"]]  # the env the serial run would name
            out.append((ep, stats, frames))
        return out

    def close(self) -> None:
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=True)
        for r in self.runs:
            r.close()
