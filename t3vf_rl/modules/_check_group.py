"""Per-group runs of :func:`t3vf_rl.modules.check_backbone`: pairs, image loss, slots, update and reset.

For one adaptable group, on the checker's batch of 6 rows over 3 slots (each
slot twice), with the slots first made distinct (a small random offset written
through ``.data``, as the query optimizer writes):

1. the forward's output holds every key the pairing stores (``pairing_keys``) and
   a spec (``pair_input_specs``) for each key the forward writes;
2. ``image_loss(pairs, target, group)`` is ``[P]``, finite, differentiable in the
   group, with a finite gradient; the loss of slot-1 pairs gives exactly zero
   gradient to the other slots (zero is exact: no tolerance);
3. batched rows equal separate rows (forward; and the loss when it is not random);
   the stored pair inputs give the loss of the raw inputs;
4. changing slot 1 leaves other slots' rows as they were and changes slot-1 actions
   (and the loss, when the group gets gradient);
5. a normalised gradient step on slot 1 moves no parameter or buffer outside the
   group; writing the initial values back through ``.data`` restores the forward
   and the loss bit for bit (the same call on the same data).
"""

from __future__ import annotations

import itertools
from typing import Any

import torch
from tensordict.nn import InteractionType
from torch import nn

from t3vf_rl.modules._check_common import _diff
from t3vf_rl.modules.contract import pairing_keys

__all__ = ["check_group"]

DET = InteractionType.DETERMINISTIC


def _offset(params: dict[str, nn.Parameter], rows: slice | int, scale: float, seed: int) -> None:
    """Add ``scale x`` a random offset (relative to each tensor's size, at least 0.1) to slot rows, via ``.data``."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in params.values():
            size = max(float(p.detach()[0].abs().mean()), 0.1)
            noise = torch.randn(p.data[rows].shape, generator=g).to(p.device, p.dtype)
            p.data[rows] = p.data[rows] + scale * size * noise


def _state(model: nn.Module, group_ids: set[int]) -> dict[str, torch.Tensor]:
    """Copies of every parameter and buffer outside the group."""
    named = itertools.chain(model.named_parameters(), model.named_buffers())
    return {n: t.detach().clone() for n, t in named if id(t) not in group_ids}


def check_group(ck: Any, group: str, params: dict[str, nn.Parameter]) -> None:
    """Every per-group check of the module docstring; failures recorded on ``ck`` (a ``Checker``)."""
    m = ck.model
    member = f"image_loss(group={group!r})"
    if not ck.call(f"prepare_group({group!r})", lambda: m.prepare_group(group), "no error")[0]:
        return
    _offset(params, slice(1, None), 0.1, seed=3)  # distinct slots: mixing them becomes visible
    initial = {n: p.detach().clone() for n, p in params.items()}
    frozen = _state(m, {id(p) for p in params.values()})
    ok, out = ck.call("forward", lambda: ck.forward(ck.batch), "K action samples")
    if not ok:
        return
    pairs = _pairs(ck, out)
    if pairs is None:
        return
    ok, loss = ck.call(member, lambda: ck.loss(pairs, ck.target, group), "one loss per pair")
    if not ok or not _loss_ok(ck, member, loss, group, params):
        return
    random = not torch.equal(loss.detach(), ck.loss(pairs, ck.target, group, seed=1).detach())
    if random:
        ck.notes.append(f"{member} is random (another seed, another value): batched-vs-separate and "
                        "stored-vs-raw losses not compared")
    else:
        _separate_pairs(ck, member, pairs, loss.detach(), group)
        _stored_vs_raw(ck, member, pairs, loss.detach(), group)
    _separate_rows(ck, group)
    _routing(ck, group, params, pairs)
    _update_and_reset(ck, group, params, pairs, initial, frozen)


def _pairs(ck: Any, out: Any) -> Any:
    """``out`` restricted to what the pairing stores; each policy-written key needs its spec."""
    m = ck.model
    keys = pairing_keys(m)
    written = set(out.keys(include_nested=True))
    missing = [k for k in keys if k not in written]
    if missing:
        ck.fail("pair_input_keys", f"{missing} neither inputs nor written by the forward",
                "keys the pairing can store")
        return None
    specs = m.pair_input_specs()
    for key in keys:
        if key in m.in_keys:
            continue  # the env's spec covers it
        value, spec = out.get(key), specs.get(key)
        if spec is None:
            ck.fail("pair_input_specs", f"has no spec for {key!r}, which the forward writes and the pairing stores",
                    "an unbatched spec for it (the pairing's ring buffer is sized from it)")
        elif tuple(spec.shape) != tuple(value.shape[1:]) or spec.dtype != value.dtype:
            ck.fail("pair_input_specs", f"{key!r}: spec {tuple(spec.shape)} {spec.dtype}, the forward writes "
                    f"{tuple(value.shape[1:])} {value.dtype} per row", "the spec of what is written")
    return out.select(*keys)


def _loss_ok(ck: Any, member: str, loss: Any, group: str, params: dict[str, nn.Parameter]) -> bool:
    """``[P]``, finite, differentiable in the group with a finite gradient; no gradient across slots."""
    n = len(ck.slots)
    if not isinstance(loss, torch.Tensor) or tuple(loss.shape) != (n,):
        shape = tuple(loss.shape) if isinstance(loss, torch.Tensor) else type(loss).__name__
        ck.fail(member, f"returned {shape} for {n} pairs", f"one loss per pair, shape ({n},)")
        return False
    if not torch.isfinite(loss).all():
        ck.fail(member, "is not finite", "a finite loss per pair")
        return False
    if not loss.requires_grad:
        ck.fail(member, "is not differentiable (no grad_fn)", f"a loss differentiable in adapted_parameters({group!r})")
        return False
    tensors = list(params.values())
    grads = torch.autograd.grad(loss.sum(), tensors, allow_unused=True, retain_graph=True)
    if all(g is None for g in grads):
        ck.fail(member, f"gives no gradient to adapted_parameters({group!r})", "the loss to depend on the group")
        return False
    if any(g is not None and not torch.isfinite(g).all() for g in grads):
        ck.fail(member, "has a non-finite gradient", "a finite gradient in the group")
        return False
    if all(g is None or not g.abs().max() > 0 for g in grads):
        ck.notes.append(f"group {group!r}: the image loss gives it zero gradient (an update cannot move it)")
    ids = {id(p) for p in tensors}
    others = [p for p in ck.model.parameters() if p.requires_grad and id(p) not in ids]
    if others:  # allowed (the optimizer steps only the group) but backward work spent on frozen weights
        reached = torch.autograd.grad(loss.sum(), others, allow_unused=True, retain_graph=True)
        n_other = sum(g is not None for g in reached)
        if n_other:
            ck.notes.append(f"{member} also sends gradient to {n_other} parameter(s) outside the group "
                            "(allowed: only the group is stepped; a backbone may skip that work)")
    ck.moving[group] = any(g is not None and bool(g.abs().max() > 0) for g in grads)
    one = ck.slots == 1
    per_slot = torch.autograd.grad(loss[one.to(loss.device)].sum(), tensors, allow_unused=True)
    reached = False  # zero is exact here: a slot that takes no part gets no gradient at all
    for (name, _), g in zip(params.items(), per_slot, strict=True):
        if g is None:
            continue
        reached = reached or bool(g[1].abs().max() > 0)
        leaked = [s for s in range(g.shape[0]) if s != 1 and bool(g[s].abs().max() > 0)]
        if leaked:
            ck.fail("slots", f"the loss of slot-1 pairs gives gradient to slot {leaked[0]} of {group!r}[{name!r}]",
                    "slots never to mix (each pair adapts its own slot)")
    if ck.moving[group] and not reached:
        ck.fail(member, "the loss of slot-1 pairs gives no gradient to slot 1", "each pair's loss to read its slot")
    return True


def _separate_pairs(ck: Any, member: str, pairs: Any, loss: torch.Tensor, group: str) -> None:
    """The batched loss equals the pairs' losses one at a time (within the dtype tolerance)."""
    ok, singles = ck.call(member, lambda: torch.cat([ck.loss(pairs[i:i + 1], ck.target[i:i + 1], group).detach()
                                                     for i in range(len(ck.slots))]), "one pair at a time")
    if ok and _diff(singles, loss) > ck.tol:
        ck.fail(member, f"differs between a batch of pairs and the same pairs one at a time "
                f"(by {_diff(singles, loss):.1e} > {ck.tol:g})", "pairs never to mix")


def _stored_vs_raw(ck: Any, member: str, pairs: Any, loss: torch.Tensor, group: str) -> None:
    """When the pairs hold more than the raw inputs (a cache), the raw inputs give the same loss."""
    m = ck.model
    if all(k in m.in_keys for k in pairing_keys(m)):
        return
    raw = ck.batch.select(*m.in_keys)
    try:
        raw_loss = ck.loss(raw, ck.target, group).detach()
    except (KeyError, ValueError) as err:
        ck.notes.append(f"{member} refuses the raw inputs ({type(err).__name__}); stored pairs not compared with them")
        return
    if _diff(raw_loss, loss) > ck.tol:
        ck.fail("pair_input_keys", f"the stored pair inputs give another loss than the raw inputs "
                f"(by {_diff(raw_loss, loss):.1e} > {ck.tol:g})", "the stored inputs to reproduce the forward's")


def _separate_rows(ck: Any, group: str) -> None:
    """With distinct slots, the batched forward equals its rows one at a time."""
    ok, batched = ck.call("forward", lambda: ck.samples(ck.batch, DET), "deterministic samples")
    if not ok:
        return
    singles = torch.cat([ck.samples(ck.batch[i:i + 1], DET) for i in range(len(ck.slots))])
    if _diff(singles, batched) > ck.tol:
        ck.fail("forward", f"a batch gives other actions than its rows one at a time ({group!r} slots distinct; "
                f"by {_diff(singles, batched):.1e} > {ck.tol:g})", "rows never to mix (no batch statistics)")


def _routing(ck: Any, group: str, params: dict[str, nn.Parameter], pairs: Any) -> None:
    """Changing slot 1 changes its rows' actions (and loss) and nothing of the other slots."""
    before_a = ck.samples(ck.batch, DET)
    before_l = ck.loss(pairs, ck.target, group).detach()
    saved = {n: p.detach()[1].clone() for n, p in params.items()}
    _offset(params, 1, 0.5, seed=4)
    after_a = ck.samples(ck.batch, DET)
    after_l = ck.loss(pairs, ck.target, group).detach()
    with torch.no_grad():
        for n, p in params.items():
            p.data[1] = saved[n]
    one = (ck.slots == 1).to(before_a.device)
    if _diff(after_a[~one], before_a[~one]) > ck.tol or _diff(after_l[~one], before_l[~one]) > ck.tol:
        ck.fail("slots", f"changing slot 1 of {group!r} changed the actions or losses of other slots' rows",
                "slots never to mix")
    # "moved at all": an unread parameter leaves the same kernels' output bit-identical, so any change counts
    # (a weak but real dependence, e.g. an untrained model's, passes; an unread slot or a stale cache does not)
    if torch.equal(after_a[one], before_a[one]):
        ck.fail(f"adapted_parameters({group!r})", "changing slot 1 left the actions of slot-1 rows unchanged",
                "the group to shape the action (paper Sec. 3.1) from each row's SLOT_KEY, and no forward "
                "cache that outlives in-place (.data) writes")


def _update_and_reset(ck: Any, group: str, params: dict[str, nn.Parameter], pairs: Any,
                      initial: dict[str, torch.Tensor], frozen: dict[str, torch.Tensor]) -> None:
    """A step on slot 1 moves only the group; writing ``initial`` back restores forward and loss exactly."""
    m = ck.model
    with torch.no_grad():
        for n, p in params.items():
            p.data[:] = initial[n]
    before_a = ck.samples(ck.batch, DET)
    before_l = ck.loss(pairs, ck.target, group).detach()
    loss = ck.loss(pairs, ck.target, group)
    one = (ck.slots == 1).to(loss.device)
    grads = torch.autograd.grad(loss[one].sum(), list(params.values()), allow_unused=True)
    with torch.no_grad():
        for p, g in zip(params.values(), grads, strict=True):
            if g is not None and g.abs().max() > 0:
                p.data -= 0.1 * g / g.abs().max()  # the optimizer writes through .data too
    ck.samples(ck.batch, DET)  # act with the updated group
    ck.loss(pairs, ck.target, group)
    now = _state(m, {id(p) for p in params.values()})
    moved = [n for n, t in frozen.items() if n not in now or not torch.equal(now[n], t)]
    if moved:
        ck.fail("update", f"the forward / image_loss / a step on {group!r} changed {moved[:3]}, outside "
                f"adapted_parameters({group!r})", "only the adapted group to move (eval mode: no running statistics, "
                "no state written by the forward or the loss)")
    with torch.no_grad():
        for n, p in params.items():
            p.data[:] = initial[n]  # the trainer's reset
    reset_a = ck.samples(ck.batch, DET)
    reset_l = ck.loss(pairs, ck.target, group).detach()
    if not torch.equal(reset_a, before_a) or not torch.equal(reset_l, before_l):
        ck.fail("reset", f"writing the initial values of {group!r} back through .data did not restore the "
                f"forward and the loss exactly (by {max(_diff(reset_a, before_a), _diff(reset_l, before_l)):.1e})",
                "the same actions and losses as before the update (no state beyond the parameters)")
