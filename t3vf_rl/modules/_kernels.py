"""Act-time CPU kernels: ``addmm`` on cached transposed weights, oneDNN matmuls / convs on packed weights.

Two kernel sets back the no-grad act-time forward (``act_time_path``):

* ``"prev"``: :func:`fast_linear` (``addmm`` on a cached ``weight.t()``, MKL's sgemm) and
  the plain ``conv2d``: the act-time path as it was before the fused kernels;
* ``"fused"`` (default): oneDNN's inner-product and convolution primitives
  (:data:`ONEDNN_LINEAR`, :data:`ONEDNN_LINEAR_ADD`, :data:`ONEDNN_CONV`) on weights
  reordered once into oneDNN's blocked layout (:func:`packed_weight`), the GELU or the
  residual add fused into the matmul (:func:`packed_linear`). Why: at the act-time
  shapes (40 to 304 rows, widths 128 to 1024) one thread of oneDNN's JIT kernels runs
  the matmuls 1.4-2x faster than MKL's sgemm on this AVX-512 CPU (an AMD EPYC, where
  MKL keeps to its AVX2 kernels), and a fused GELU / add saves a pass over the
  activations. A oneDNN call costs ~15 us of fixed overhead (primitive lookup, tensor
  wrapping) against ~4 us for ``addmm``, so matmuls under :data:`SMALL_MACS` stay
  ``addmm``. Results differ from ``addmm`` by float rounding only (a few 1e-7
  relative; another summation order).

The fused loops resolve their weights once per weights (:func:`cached_plan`, checked
against a :class:`Snapshot` of the module tree: a replaced submodule or parameter, an
optimizer step or ``load_state_dict`` rebuilds the plan). Packed weights and plans live
in a per-module :class:`PackedCache`, which ``copy.deepcopy`` and pickling drop (oneDNN's
opaque tensors have no storage to copy; a copy packs its own). Without oneDNN
(``torch.backends.mkldnn`` unavailable or disabled), off the CPU, for other dtypes or
under autograd (:func:`onednn_usable`) the callers use the ``"prev"`` kernels.

>>> lin = torch.nn.Linear(8, 4)
>>> x = torch.randn(3, 8)
>>> bool((packed_linear(x, lin, act="gelu") - torch.nn.functional.gelu(lin(x))).abs().max() < 1e-5)
True
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "fast_linear",
    "packed_linear",
    "packed_weight",
    "cached_plan",
    "Snapshot",
    "SMALL_MACS",
    "onednn_usable",
    "PackedCache",
    "ONEDNN_LINEAR",
    "ONEDNN_LINEAR_ADD",
    "ONEDNN_CONV",
    "ONEDNN_REORDER",
]


def fast_linear(x: torch.Tensor, lin: nn.Linear, rows: slice | None = None) -> torch.Tensor:
    """``lin(x)`` for no-grad act-time paths, as ``addmm`` with a cached ``weight.t()`` (same result).

    Why: on CPU ``addmm`` with a row-major ``[in, out]`` operand is up to 1.8x faster
    than ``F.linear``'s transposed view at the small row counts of the act-time
    forward, bit-identical. The transposed copy lives on ``lin`` and is rebuilt when
    the weight's identity, storage or version changes (an optimizer step,
    ``load_state_dict``). ``rows``: only output features ``rows`` (e.g. the K/V part
    of a fused QKV layer).
    """
    w = lin.weight
    key = (id(w), w.data_ptr(), w._version)
    hit = lin.__dict__.get("_wt_cache")
    if hit is None or hit[0] != key:
        hit = lin.__dict__["_wt_cache"] = (key, w.detach().t().contiguous())
    wt, bias = hit[1], lin.bias
    if rows is not None:
        wt, bias = wt[:, rows], bias[rows]
    out = torch.addmm(bias, x.reshape(-1, x.shape[-1]), wt)
    return out.view(*x.shape[:-1], out.shape[-1])


class PackedCache(dict):
    """A per-module dict of packed weights that ``copy.deepcopy`` and pickling leave behind (empty).

    oneDNN's packed tensors are opaque (no storage), so they cannot be copied; a copied
    module packs its own weights on its first act-time call.
    """

    def __deepcopy__(self, memo: dict[int, Any]) -> PackedCache:
        return PackedCache()

    def __reduce__(self) -> tuple[type, tuple]:
        return PackedCache, ()


try:  # resolved overloads: less dispatch per call
    ONEDNN_LINEAR = torch.ops.mkldnn._linear_pointwise.default
    ONEDNN_LINEAR_ADD = torch.ops.mkldnn._linear_pointwise.binary
    ONEDNN_CONV = torch.ops.mkldnn._convolution_pointwise.default
    ONEDNN_REORDER = torch.ops.mkldnn._reorder_linear_weight.default  # [out, in] -> packed
except (AttributeError, RuntimeError):  # a build without oneDNN's fused ops: the "prev" kernels only
    ONEDNN_LINEAR = ONEDNN_LINEAR_ADD = ONEDNN_CONV = ONEDNN_REORDER = None  # type: ignore[assignment]


def onednn_usable(x: torch.Tensor) -> bool:
    """oneDNN kernels apply to ``x``: a float32 CPU tensor, oneDNN built in and enabled, no autograd.

    Checked once per forward by the callers (not per matmul: a few microseconds each).
    """
    return (
        ONEDNN_LINEAR is not None
        and x.device.type == "cpu"
        and x.dtype == torch.float32
        and not torch.is_grad_enabled()
        and torch.backends.mkldnn.is_available()
        and torch.backends.mkldnn.enabled
    )


def _cache_of(module: nn.Module) -> PackedCache:
    cache = module.__dict__.get("_packed_cache")
    if not isinstance(cache, PackedCache):
        cache = module.__dict__["_packed_cache"] = PackedCache()
    return cache


def packed_weight(lin: nn.Linear, rows: slice | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(oneDNN-packed weight, bias) of ``lin`` [output features ``rows``], cached on ``lin``.

    Rebuilt when the weight or bias object, the weight's storage or its version changes
    (an optimizer step, ``load_state_dict``); the bias is kept as a view, so in-place
    updates of it are seen at once. Read through ``_parameters`` (no ``Module.__getattr__``:
    this runs once per matmul).
    """
    params = lin._parameters
    w, b = params["weight"], params["bias"]
    cache = _cache_of(lin)
    name = None if rows is None else (rows.start, rows.stop)
    hit = cache.get(name)
    if hit is None or hit[0] is not w or hit[1] is not b or hit[2] != (w.data_ptr(), w._version):
        sub = w.detach() if rows is None else w.detach()[rows]
        bias = None if b is None else (b.detach() if rows is None else b.detach()[rows])
        packed = torch.ops.mkldnn._reorder_linear_weight(sub.contiguous())
        hit = cache[name] = (w, b, (w.data_ptr(), w._version), packed, bias)
    return hit[3], hit[4]


class Snapshot:
    """The structure and parameter versions of a module tree, to validate a cached plan cheaply.

    Why: a fused loop looks up a few dozen weights per call; resolving them through
    ``Module.__getattr__`` and the caches costs ~1 us each, validating a snapshot (one
    identity check per submodule and parameter, one version read per parameter) a
    tenth of that. A replaced submodule or parameter, or an in-place update (an optimizer
    step, ``load_state_dict``), invalidates it.
    """

    def __init__(self, module: nn.Module):
        self.links: list[tuple[dict, str, Any]] = []
        self.versions: list[tuple[torch.Tensor, int, int]] = []
        for mod in module.modules():
            for name, child in mod._modules.items():
                self.links.append((mod._modules, name, child))
            for name, p in mod._parameters.items():
                self.links.append((mod._parameters, name, p))
                if p is not None:
                    self.versions.append((p, p._version, p.data_ptr()))

    def valid(self) -> bool:
        return all(d.get(k) is o for d, k, o in self.links) and all(
            p._version == v and p.data_ptr() == ptr for p, v, ptr in self.versions
        )


def cached_plan(owner: nn.Module, tag: Any, make: Callable[[], Any]) -> Any:
    """``make()`` (values derived from ``owner``'s weights), cached on ``owner`` while a
    :class:`Snapshot` of ``owner`` is valid and ``tag`` (e.g. dtype, step size) is unchanged."""
    cache = _cache_of(owner)
    hit = cache.get(("plan", tag))
    if hit is None or not hit[0].valid():
        with torch.no_grad():
            hit = cache[("plan", tag)] = (Snapshot(owner), make())
    return hit[1]


#: Below this many multiply-adds a oneDNN call costs more than it saves: its fixed cost
#: (~15 us a call, primitive lookup and tensor wrapping) exceeds ``addmm``'s (~4 us), and
#: the matmul itself is a few microseconds either way (measured at the act-time shapes).
SMALL_MACS = 768 * 1024


def packed_linear(
    x: torch.Tensor,
    lin: nn.Linear,
    rows: slice | None = None,
    act: str = "none",
    add: torch.Tensor | None = None,
    packed: bool = True,
) -> torch.Tensor:
    """``act(lin(x))`` (``act``: ``"none"`` or ``"gelu"``, exact erf GELU), plus ``add`` if given.

    ``packed``: oneDNN's inner product on the packed weight (:func:`packed_weight`), the
    GELU or the add (``add`` shaped like the output, e.g. the residual stream) fused
    into it; the caller has checked :func:`onednn_usable`. ``rows``: only output
    features ``rows``. ``packed=False``, and matmuls under :data:`SMALL_MACS`:
    :func:`fast_linear`, then ``F.gelu`` and the add (the ``"prev"`` kernels, bit for bit).
    Same result either way to float rounding.
    """
    if add is not None and act != "none":
        raise ValueError(f"act={act!r} with add: only a plain linear takes a fused add")
    if not packed:
        out = fast_linear(x, lin, rows)
        if act == "gelu":
            out = F.gelu(out)
        return out if add is None else out.add_(add)
    out_features = lin.out_features if rows is None else len(range(lin.out_features)[rows])
    if x.numel() * out_features < SMALL_MACS:  # a small matmul: addmm's lower fixed cost wins
        return packed_linear(x, lin, rows, act, add, packed=False)
    w, b = packed_weight(lin, rows)
    if add is not None:
        return ONEDNN_LINEAR_ADD(x, add, w, b, "add")
    return ONEDNN_LINEAR(x, w, b, act, [], "none" if act == "gelu" else "")
