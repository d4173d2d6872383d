"""Episodes shared by the envs of one process: whichever env resets next takes the next episode.

With a fixed list per env (episode ``j`` -> env ``j % N``), an env whose
episodes happen to be short finishes first and then steps idle, replaying its
last episode, while the others catch up: on 32 episodes over 8 envs a third of
all env steps were such idle steps (measured with ``benchmarks/bench_eval.py``).
An :class:`EpisodeQueue` hands the episodes out in order as envs reset, so no
env idles before the queue is empty.

Results do not change: the policy's noise is keyed by the episode, never by the
env slot (:mod:`t3vf_rl.eval.seeding`), and q is reset at every episode start;
the queue's index of an episode is its ``episode_id``. With q carried across
episodes (``--reset-policy never``) the assignment would matter, so the runner
keeps the fixed lists there.

Envs take a :class:`QueueView`: one consumer's handle that maps what it hands
out (e.g. an evaluation episode to the env's own spec) and counts how many
episodes its envs took, so a group of envs knows when it is done. The queue is
shared by reference: envs in one process (``SerialEnv``, threads), not across
``ParallelEnv`` workers.

Examples:
    >>> q = EpisodeQueue(["a", "b", "c"])
    >>> first, second = q.view(), q.view(str.upper)
    >>> first.pop(), second.pop(), first.pop(), first.pop()
    ((0, 'a'), (1, 'B'), (2, 'c'), None)
    >>> first.taken, second.taken, q.remaining, second.last()
    (2, 1, 0, 'C')
    >>> second.next_episode()  # empty: the last episode, id -1 (not counted)
    ('C', -1)
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Generic, TypeVar

__all__ = ["EpisodeQueue", "QueueView", "EpisodeSchedule"]

T = TypeVar("T")


class EpisodeQueue(Generic[T]):
    """An ordered, thread-safe queue of episodes; :meth:`pop` returns ``(index, episode)`` or ``None``."""

    def __init__(self, items: Sequence[T]) -> None:
        self._items = list(items)
        if not self._items:
            raise ValueError("an EpisodeQueue needs at least one episode")
        self._next = 0
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, index: int) -> T:
        return self._items[index]

    def __iter__(self) -> Iterator[T]:
        return iter(self._items)

    @property
    def remaining(self) -> int:
        """Episodes not handed out yet."""
        return len(self._items) - self._next

    def pop(self) -> tuple[int, T] | None:
        with self._lock:
            if self._next >= len(self._items):
                return None
            i = self._next
            self._next += 1
            return i, self._items[i]

    def view(self, fn: Callable[[T], Any] | None = None) -> QueueView:
        """A new consumer handle (its own ``taken`` count), mapping episodes through ``fn``."""
        return QueueView(self, fn or (lambda x: x), [0])


class QueueView:
    """One consumer's handle on an :class:`EpisodeQueue`: maps what it pops and counts it.

    :meth:`map` returns a handle with the same count (a suite maps evaluation
    episodes to its env's specs without losing track of who took what).
    """

    def __init__(self, queue: EpisodeQueue, fn: Callable[[Any], Any], counter: list[int]) -> None:
        self.queue = queue
        self._fn = fn
        self._counter = counter

    @property
    def taken(self) -> int:
        """Episodes this consumer (and its mapped handles) popped so far."""
        return self._counter[0]

    def __len__(self) -> int:
        return len(self.queue)

    def pop(self) -> tuple[int, Any] | None:
        got = self.queue.pop()
        if got is None:
            return None
        with self.queue._lock:
            self._counter[0] += 1
        return got[0], self._fn(got[1])

    def last(self) -> Any:
        """The queue's last episode, mapped: what an env with nothing left replays (uncounted)."""
        return self._fn(self.queue[len(self.queue) - 1])

    def next_episode(self) -> tuple[Any, int]:
        """``(episode, index)`` of the next episode; ``(last(), -1)`` once the queue is empty (what envs report)."""
        got = self.pop()
        return (self.last(), -1) if got is None else (got[1], got[0])

    def map(self, fn: Callable[[Any], Any]) -> QueueView:
        inner = self._fn
        return QueueView(self.queue, lambda x: fn(inner(x)), self._counter)


class EpisodeSchedule:
    """What one env runs at each reset: a shared queue's next episode, the next of its own list, or a free one.

    The episode bookkeeping of every env that takes ``episodes`` (the tabletop
    env, LIBERO's): a :class:`QueueView` hands out episodes as the envs reset; a
    list is run in order (``episode_id`` = index), then its last episode is
    replayed with id -1; with neither the env runs free episodes of its own (id -1).

    Examples:
        >>> s = EpisodeSchedule()
        >>> s.set(["a", "b"])
        >>> [s.next(lambda: "free") for _ in range(3)], s.scheduled
        ([('a', 0), ('b', 1), ('b', -1)], True)
        >>> s.set(EpisodeQueue(["q"]).view())
        >>> s.next(lambda: "free"), s.next(lambda: "free")
        (('q', 0), ('q', -1))
        >>> s.set(None)
        >>> s.next(lambda: "free"), s.scheduled
        (('free', -1), False)
    """

    def __init__(self) -> None:
        self.queue: QueueView | None = None
        self.episodes: list[Any] | None = None
        self._next = 0

    @property
    def scheduled(self) -> bool:
        """Whether the env runs given episodes (a queue or a list), so that id -1 means it has none left."""
        return self.queue is not None or self.episodes is not None

    def set(self, episodes: Sequence[Any] | QueueView | None) -> None:
        """Run ``episodes`` (already checked by the env) from the next reset on; ``None``: free-running."""
        if isinstance(episodes, QueueView):  # specs are checked as they are handed out
            self.queue, self.episodes = episodes, None
            return
        self.queue = None
        self.episodes = None if episodes is None else list(episodes)
        self._next = 0

    def next(self, free: Callable[[], Any], check: Callable[[Any], None] | None = None) -> tuple[Any, int]:
        """``(episode, episode_id)`` of the next reset; ``free()`` makes a free-running one, ``check`` vets a queue's."""
        if self.queue is not None:
            spec, i = self.queue.next_episode()
            if check is not None:
                check(spec)
            return spec, i
        if self.episodes is not None:
            i = self._next
            if i < len(self.episodes):
                self._next += 1
                return self.episodes[i], i
            return self.episodes[-1], -1
        return free(), -1
