"""An env built and stepped in one worker process: :class:`ProcessEnv`.

TorchRL's ``ParallelEnv`` runs one sub-env per process. To step a *group* of
simulations in one process (one :class:`~t3vf_rl.envs.BatchedTabletopEnv` of
batch ``[N]``) without reshaping ``ParallelEnv``'s ``[1, N]`` batch,
``ProcessEnv`` is a small EnvBase whose ``_reset`` / ``_step`` send their inputs
(the ``"_reset"`` mask, the action and state keys) to the worker over a pipe
and return the worker env's output, both as numpy arrays and lists. The specs are the worker env's, so the
EnvBase wrappers of this process (done handling, partial resets, transforms)
see the same env as in-process.

While this process waits for the worker (a blocking read of the pipe, the GIL
released), other threads run: with several ``ProcessEnv`` groups driven from
threads, one group's simulations step in its worker while another group's
forward runs here.
"""

from __future__ import annotations

import multiprocessing
import pickle
import traceback
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase, is_non_tensor
from torchrl.envs import EnvBase

__all__ = ["ProcessEnv", "WorkerError"]

#: Seconds ``close`` waits for the worker to exit before terminating it.
_JOIN_SECONDS = 10.0


class WorkerError(RuntimeError):
    """The env in the worker process raised (its traceback is in the message) or the worker died."""


def _send(conn: Connection, obj: Any) -> None:
    # plain pickle, not the multiprocessing pickler: the latter moves every tensor to shared memory
    # (a new segment per tensor per step), slower than copying a few small arrays
    conn.send_bytes(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))


def _pack(td: TensorDictBase | None) -> Any:
    """``td`` as numpy arrays and lists (pickled as raw buffers: a pickled tensor costs ~0.3 ms to load).

    Examples:
        >>> from tensordict import NonTensorStack, TensorDict
        >>> td = TensorDict({"a": torch.ones(2, 3), ("n", "b"): torch.zeros(2, 1, dtype=torch.bool)}, [2])
        >>> _ = td.set("s", NonTensorStack.from_list(["x", "y"]))
        >>> out = _unpack(pickle.loads(pickle.dumps(_pack(td))))
        >>> list(out.keys(True, True)), out["s"].tolist(), out.batch_size, (out == td).all()
        (['a', ('n', 'b')], ['x', 'y'], torch.Size([2]), True)
    """
    if td is None:
        return None
    leaves: list[tuple[Any, str, Any]] = []
    for key in td.keys(include_nested=True):
        value = td.get(key)
        if is_non_tensor(value):
            leaves.append((key, "list", value.tolist()))
        elif isinstance(value, torch.Tensor):
            try:
                leaves.append((key, "numpy", value.detach().cpu().numpy()))
            except (TypeError, RuntimeError):  # no numpy dtype (bfloat16): the tensor itself
                leaves.append((key, "tensor", value))
    return tuple(td.batch_size), td.device, leaves


def _unpack(packed: Any) -> TensorDictBase | None:
    if packed is None:
        return None
    batch_size, device, leaves = packed
    out = TensorDict({}, batch_size=batch_size, device=device)
    for key, kind, value in leaves:
        if kind == "list":
            out.set(key, NonTensorStack.from_list(value).to(device) if batch_size else NonTensorData(value))
        else:
            out.set(key, torch.from_numpy(value) if kind == "numpy" else value)
    return out


def _worker(conn: Connection, make: Callable[[], EnvBase]) -> None:
    """The worker's loop: build ``make()``, then answer ``(command, argument)`` messages until ``close``."""
    torch.set_num_threads(1)  # the simulations are numpy / MuJoCo; torch only wraps their arrays
    env = None
    try:
        env = make()
        _send(conn, ("ok", {"batch_size": env.batch_size, "device": env.device,
                            "observation": env.full_observation_spec.clone(),
                            "action": env.full_action_spec.clone(), "reward": env.full_reward_spec.clone(),
                            "done": env.full_done_spec.clone(), "state": env.full_state_spec.clone()}))
        while True:
            cmd, arg = pickle.loads(conn.recv_bytes())
            try:
                if cmd == "close":
                    break
                if cmd == "reset":
                    out: Any = _pack(env._reset(_unpack(arg)))
                elif cmd == "step":
                    out = _pack(env._step(_unpack(arg)))
                elif cmd == "seed":
                    out = env.set_seed(*arg)
                else:
                    raise ValueError(f"unknown command {cmd!r}")
            except Exception:
                _send(conn, ("error", traceback.format_exc()))
                continue
            _send(conn, ("ok", out))
    except Exception:
        try:
            _send(conn, ("error", traceback.format_exc()))
        except OSError:
            pass  # the parent is gone
    finally:
        if env is not None:
            env.close(raise_if_closed=False)
        conn.close()


class ProcessEnv(EnvBase):
    """``make()`` (a picklable callable returning an EnvBase) built and stepped in a worker process.

    Same batch size, device and specs as the env ``make()`` builds; ``_reset``,
    ``_step`` and ``set_seed`` run there. Inputs sent per call: the
    ``"_reset"`` mask and the state keys (reset), the action and state keys
    (step). An exception in the worker is raised here as :class:`WorkerError`
    with the worker's traceback, and the worker keeps serving.

    Args:
        make: builds the env in the worker (e.g. a ``functools.partial`` of a module-level function).
        start_method: the worker's multiprocessing start method. ``fork`` copies this process's
            state (an EGL display made before the fork hangs the renderers); a ``forkserver``
            that preloaded torch starts a worker in well under a second.

    Examples:
        >>> import functools
        >>> from t3vf_rl.envs import BatchedTabletopEnv, get_episode_set
        >>> eps = get_episode_set("eval")[:2]
        >>> env = ProcessEnv(functools.partial(BatchedTabletopEnv, 2, episodes=eps), start_method="forkserver")
        >>> td = env.rollout(3)
        >>> td["next", "observation", "image"].shape
        torch.Size([2, 3, 3, 64, 64])
        >>> env.close()
    """

    batch_locked = True

    def __init__(self, make: Callable[[], EnvBase], *, start_method: str = "spawn") -> None:
        ctx = multiprocessing.get_context(start_method)
        conn, child = ctx.Pipe()
        self._conn: Connection | None = None
        proc = ctx.Process(target=_worker, args=(child, make), daemon=True, name="t3vf-env-worker")
        proc.start()
        child.close()  # this process keeps its end only: the worker's exit then ends a read (EOFError)
        self._proc = proc
        self._conn = conn
        try:
            meta = self._call(None)
        except BaseException:
            self._shutdown()
            raise
        super().__init__(device=meta["device"], batch_size=meta["batch_size"])
        self.full_observation_spec = meta["observation"]
        self.full_action_spec = meta["action"]
        self.full_reward_spec = meta["reward"]
        self.full_done_spec = meta["done"]
        self.full_state_spec = meta["state"]

    def _call(self, message: tuple[str, Any] | None) -> Any:
        """Send ``message`` (``None``: only read the worker's first answer) and return its answer."""
        if self._conn is None:
            raise WorkerError("the env worker is closed")
        try:
            if message is not None:
                _send(self._conn, message)
            status, value = pickle.loads(self._conn.recv_bytes())
        except (EOFError, OSError) as err:
            code = self._proc.exitcode if self._proc is not None else None
            raise WorkerError(f"the env worker died (exit code {code}): {err!r}") from None
        if status == "error":
            raise WorkerError(f"in the env worker:\n{value}")
        return value

    def _inputs(self, tensordict: TensorDictBase | None, *extra: str) -> TensorDictBase | None:
        if tensordict is None:
            return None
        keys = [*extra, *self.full_state_spec.keys(True, True)]
        return _pack(tensordict.select(*keys, strict=False))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        return _unpack(self._call(("reset", self._inputs(tensordict, "_reset"))))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return _unpack(self._call(("step", self._inputs(tensordict, *self.full_action_spec.keys(True, True)))))

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        return self._call(("seed", (seed, static_seed)))

    def _set_seed(self, seed: int | None) -> None:
        self.set_seed(seed)

    def _shutdown(self) -> None:
        conn, proc = self._conn, getattr(self, "_proc", None)
        self._conn = None
        if conn is not None:
            try:
                _send(conn, ("close", None))
            except OSError:
                pass  # already gone
            conn.close()
        if proc is not None:
            proc.join(_JOIN_SECONDS)
            if proc.is_alive():
                proc.terminate()
                proc.join(_JOIN_SECONDS)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self._shutdown()
        super().close(raise_if_closed=raise_if_closed)
