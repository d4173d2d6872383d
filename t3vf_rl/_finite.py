"""Non-finite values: the error and the one-reduction checks shared by the env transform and the backbones.

Private: :class:`t3vf_rl.transforms.FiniteCheck` (on the env: observations
after every step and reset, the action before the env steps it) and the
reference/HF backbones' forward (the inputs they read and the action samples
they write) both build their checks and their :class:`NonFiniteError` here, so
the two report the same way; it sits below both packages (as ``_variance``
does) so the transforms import nothing from ``modules``. ``t3vf_rl.eval.guard``
re-exports :class:`NonFiniteError` under its old name.

A check costs one ``isfinite`` reduction per checked float tensor and one host
sync for all of them together; the rows at fault are only located once the
sync has said there is one (the error path).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from t3vf_rl import keys as K
from t3vf_rl.validation import UserError

__all__ = ["NonFiniteError", "bad_rows", "first_bad", "episode_id_at", "magnitudes", "rows_text", "check_forward"]

#: At most this many row indices are listed in a message (the first one is the ``env`` attribute).
_MAX_LISTED = 8


class NonFiniteError(UserError, ValueError):
    """A NaN/inf observation, action or model output, refused before it reaches the env or the model.

    Attributes:
        env: index of the (first) env, i.e. batch row, at fault.
        episode_id: that env's episode id (``EPISODE_ID_KEY``), ``-1`` if it reports none.
        key: the first non-finite key of that env.
    """

    def __init__(self, message: str, *, env: int, episode_id: int = -1, key: NestedKey):
        super().__init__(message)
        self.env = env
        self.episode_id = episode_id
        self.key = key

    def __reduce__(self):  # keyword-only attributes: pickle (e.g. across processes) needs them spelled out
        return (_rebuild, (str(self), self.env, self.episode_id, self.key))


def _rebuild(message: str, env: int, episode_id: int, key: NestedKey) -> NonFiniteError:
    return NonFiniteError(message, env=env, episode_id=episode_id, key=key)


def bad_rows(value: object, n: int) -> torch.Tensor | None:
    """``bool [n]``: which of the ``n`` rows of a float tensor hold a NaN or inf; ``None`` if not a float tensor.

    Integer and bool tensors are finite by construction (no reduction is spent on them).

    Examples:
        >>> bad_rows(torch.tensor([[0.0, 1.0], [float("inf"), 0.0]]), 2).tolist()
        [False, True]
        >>> bad_rows(torch.zeros(2, 3, dtype=torch.uint8), 2) is None
        True
    """
    if not isinstance(value, torch.Tensor) or not value.is_floating_point():
        return None
    return ~torch.isfinite(value.reshape(n, -1)).all(-1)


def first_bad(checks: Sequence[tuple[NestedKey, torch.Tensor]]) -> tuple[torch.Tensor, NestedKey] | None:
    """``(rows at fault [R], the first key bad at the first of them)``, or ``None`` when all are finite.

    ``checks``: ``(key, bad_rows [n])`` pairs in report order. The one host sync of a check.

    Examples:
        >>> ok, bad = torch.tensor([False, False]), torch.tensor([False, True])
        >>> first_bad([("a", ok), ("b", ok)]) is None
        True
        >>> rows, key = first_bad([("a", ok), ("b", bad)]); rows.tolist(), key
        ([1], 'b')
    """
    if not checks:
        return None
    any_bad = torch.stack([b for _, b in checks]).any(0)
    if not bool(any_bad.any()):
        return None
    rows = any_bad.nonzero().reshape(-1)
    env = int(rows[0])
    key = next(k for k, b in checks if bool(b[env]))
    return rows, key


def episode_id_at(td: TensorDictBase, env: int, n: int, key: NestedKey = K.EPISODE_ID_KEY) -> int:
    """The episode id of row ``env`` of ``td`` (``-1`` when ``td`` has no ``key``)."""
    ids = td.get(key, None)
    if not isinstance(ids, torch.Tensor) or ids.numel() != n:
        return -1
    return int(ids.reshape(n)[env])


def magnitudes(values: Mapping[NestedKey, object], env: int, n: int) -> str:
    """``"k max |x| = 1e+30; ..."`` of row ``env`` of each float tensor in ``values`` (what overflowed?)."""
    parts = []
    for key, value in values.items():
        if isinstance(value, torch.Tensor) and value.is_floating_point() and value.numel():
            parts.append(f"{key} max |x| = {float(value.reshape(n, -1)[env].abs().max()):.3g}")
    return "; ".join(parts) or "no float input"


def rows_text(rows: torch.Tensor) -> str:
    """``"[1, 4]"`` (or the first few and a count)."""
    listed = rows[:_MAX_LISTED].tolist()
    more = f" and {rows.numel() - _MAX_LISTED} more" if rows.numel() > _MAX_LISTED else ""
    return f"{listed}{more}"


def check_forward(td: TensorDictBase, inputs: Mapping[NestedKey, torch.Tensor],
                  outputs: Mapping[NestedKey, torch.Tensor], *, n: int, who: str) -> None:
    """A backbone forward's check: raise :class:`NonFiniteError` for a non-finite input or output row.

    ``inputs``/``outputs``: the float tensors it read / wrote, flattened to ``n`` rows (non-float
    ones, e.g. a uint8 image, are skipped). An input is reported first (the cause); an output is
    reported only from finite inputs, with the inputs' magnitudes: a finite but huge input (a state
    of 1e30) overflows inside the model (e.g. in a LayerNorm's variance) and comes out as NaN.
    Finite rows are left untouched. The episode id is read from ``td`` when it carries one.

    Examples:
        >>> from tensordict import TensorDict
        >>> state = torch.tensor([[0.0], [1e30]])
        >>> td = TensorDict({K.STATE_KEY: state}, [2])
        >>> check_forward(td, {K.STATE_KEY: state}, {"out": state * state - state * state}, n=2, who="M")
        Traceback (most recent call last):
        ...
        t3vf_rl._finite.NonFiniteError: M: output 'out' is non-finite in batch rows [1] from finite inputs ...
    """
    if n == 0:  # an empty batch has nothing to refuse (and reshape(0, -1) is undefined)
        return
    ins = [(k, b) for k, v in inputs.items() if (b := bad_rows(v, n)) is not None]
    outs = [(k, b) for k, v in outputs.items() if (b := bad_rows(v, n)) is not None]
    if first_bad(ins + outs) is None:  # the one host sync
        return
    found = first_bad(ins)  # the error path: a bad input is the cause, report it before any output
    if found is not None:
        rows, key = found
        rows = next(b for k, b in ins if k == key).nonzero().reshape(-1)
        what = f"input {key!r} is non-finite (NaN or inf) in batch rows {rows_text(rows)}"
    else:
        rows, key = first_bad(outs)
        rows = next(b for k, b in outs if k == key).nonzero().reshape(-1)
        what = (f"output {key!r} is non-finite in batch rows {rows_text(rows)} from finite inputs "
                f"(row {int(rows[0])}: {magnitudes(inputs, int(rows[0]), n)}): an input out of range for the model?")
    env = int(rows[0])
    episode_id = episode_id_at(td, env, n)
    where = f" (env {env}, episode id {episode_id})" if episode_id >= 0 else ""
    raise NonFiniteError(f"{who}: {what}{where}; nothing was written", env=env, episode_id=episode_id, key=key)
