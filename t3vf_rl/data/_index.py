"""Fast row gather/scatter on tensordicts.

Advanced indexing of uint8 images on CPU runs per element and is ~6x slower
than ``index_select`` / an ``index_copy_`` on an int64 view of the same bytes
(measured: 136 us vs 7-22 us for 19 64x64 RGB rows). These helpers take and
put whole rows through the fast kernels.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase


def take(td: TensorDictBase, index: torch.Tensor) -> TensorDictBase:
    """``td[index]`` for a long ``index`` (any shape) along dim 0, via ``index_select``."""
    shape = index.shape
    flat = index.reshape(-1)
    if td.device is not None:
        flat = flat.to(td.device)
    return td.apply(lambda t: t.index_select(0, flat).reshape(*shape, *t.shape[1:]), batch_size=shape)


def _wide(t: torch.Tensor) -> torch.Tensor:
    """A ``[rows, -1]`` view of ``t`` with the widest integer dtype that divides a row's bytes."""
    flat = t.reshape(t.shape[0], -1) if t.dim() > 1 else t.reshape(t.shape[0], 1)
    row_bytes = flat.shape[1] * flat.element_size()
    for dtype, size in ((torch.int64, 8), (torch.int32, 4), (torch.int16, 2)):
        if row_bytes % size == 0 and flat.is_contiguous():
            return flat.view(torch.uint8).view(dtype) if flat.element_size() < size else flat.view(dtype)
    return flat


def put_(dst: TensorDictBase, index: torch.Tensor, src: TensorDictBase) -> None:
    """``dst[index] = src`` row-wise, in place, for every leaf of ``dst``."""
    for key in dst.keys(include_nested=True, leaves_only=True):
        d = dst.get(key)
        s = src.get(key)
        if s is None:
            raise KeyError(f"missing {key!r} in the rows to write")
        s = s.to(d.dtype).contiguous()
        wd, ws = _wide(d), _wide(s)
        if wd.dtype != ws.dtype or wd.shape[1:] != ws.shape[1:]:
            raise ValueError(f"{key!r}: rows of shape {tuple(s.shape[1:])} do not fit {tuple(d.shape[1:])}")
        wd.index_copy_(0, index.to(d.device), ws)


class RowStore:
    """Rows of a tensordict (e.g. a replay storage) with cached wide views for fast ``put_``."""

    def __init__(self, rows: TensorDictBase):
        self.rows = rows
        self._leaves = [
            (key, rows.get(key).dtype, _wide(rows.get(key)))
            for key in rows.keys(include_nested=True, leaves_only=True)
        ]

    def put_(self, index: torch.Tensor, src: TensorDictBase, select: torch.Tensor | None = None) -> None:
        """``rows[index] = src[select]`` (``select=None``: all of ``src``), in place."""
        for key, dtype, wd in self._leaves:
            s = src.get(key, None)
            if s is None:
                raise KeyError(f"missing {key!r} in the rows to write")
            ws = _wide(s.to(dtype).contiguous())
            if select is not None:
                ws = ws.index_select(0, select)
            if ws.shape[1:] != wd.shape[1:] or ws.dtype != wd.dtype:
                raise ValueError(f"{key!r}: rows of shape {tuple(s.shape[1:])} do not fit the storage")
            wd.index_copy_(0, index, ws)

    def take(self, index: torch.Tensor) -> TensorDictBase:
        """A copy of ``rows[index]``."""
        return take(self.rows, index)
