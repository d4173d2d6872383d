"""The runs of :func:`t3vf_rl.modules.check_backbone`: forward, sampling, noise, slots and each adaptable group.

Each run records failures as ``"member: found; expected ..."`` lines and goes on;
a run that cannot go on (e.g. the forward raised) skips what depends on it.
Comparisons across kernels (a batch against its rows, cached against recomputed)
use :func:`~t3vf_rl.modules.check.tolerance`; bit-equality only for the same call
on the same data (reset, the same injected noise).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type
from torch import nn

from t3vf_rl import keys as K
from t3vf_rl.modules._check_common import NUM_SLOTS, SLOTS, _diff, _raised, tolerance

__all__ = ["Checker"]

_BOGUS_GROUP = "__not_a_group__"


class Checker:
    """Runs the checks on ``model`` and collects ``failures``, ``passed`` check names and ``notes``."""

    def __init__(self, model: nn.Module, name: str):
        self.model, self.name = model, name
        self.failures: list[str] = []
        self.passed: list[str] = []
        self.notes: list[str] = []
        self.groups: dict[str, dict[str, nn.Parameter]] = {}
        self.moving: dict[str, bool] = {}  # group -> the image loss gives it a non-zero gradient
        self.slots = torch.tensor(SLOTS)

    # -- bookkeeping ------------------------------------------------------------------------------
    def fail(self, member: str, found: str, expected: str | None = None) -> None:
        self.failures.append(f"{member}: {found}" + (f"; expected {expected}" if expected else ""))

    @contextlib.contextmanager
    def section(self, name: str) -> Iterator[None]:
        """Marks ``name`` passed when no failure was added inside."""
        before = len(self.failures)
        yield
        if len(self.failures) == before:
            self.passed.append(name)

    def call(self, member: str, fn: Callable[[], Any], expected: str) -> tuple[bool, Any]:
        """``(True, fn())``, or ``(False, None)`` with the exception recorded against ``member``."""
        try:
            return True, fn()
        except Exception as err:  # noqa: BLE001 - any exception of the user's model is the finding
            self.fail(member, _raised(err), expected)
            return False, None

    # -- model calls ---------------------------------------------------------------------------------
    def forward(self, td: TensorDictBase, mode: InteractionType | None = InteractionType.RANDOM,
                noise: torch.Tensor | None = None) -> TensorDictBase:
        """The forward on ``td``'s ``in_keys`` only (plus the injected noise), without gradient."""
        x = td.select(*self.model.in_keys).clone()
        if noise is not None:
            x.set(K.ACTION_NOISE_KEY, noise)
        ctx = set_interaction_type(mode) if mode is not None else contextlib.nullcontext()
        with torch.no_grad(), ctx:
            return self.model(x)

    def samples(self, td: TensorDictBase, mode: InteractionType | None = InteractionType.RANDOM,
                noise: torch.Tensor | None = None) -> torch.Tensor:
        return self.forward(td, mode, noise).get(K.ACTION_SAMPLES_KEY)

    def loss(self, pairs: TensorDictBase, target: torch.Tensor, group: str, seed: int = 0) -> torch.Tensor:
        """``image_loss`` under a seeded RNG (a loss may draw timesteps or noise: the same seed, the same draws)."""
        torch.manual_seed(seed)
        if target.is_cuda:
            torch.cuda.manual_seed_all(seed)
        return self.model.image_loss(pairs, target, group=group)

    # -- the runs ---------------------------------------------------------------------------------------
    def run(self, batch: TensorDictBase) -> None:
        self.batch = batch
        side = batch.get(K.IMAGE_KEY).shape[-1] if K.IMAGE_KEY in batch.keys(True) else 64
        side = self.model.image_size or side
        gen = torch.Generator().manual_seed(1)
        self.target = torch.randint(0, 256, (len(SLOTS), 3, side, side), dtype=torch.uint8,
                                    generator=gen).to(batch.device)
        self.tol = tolerance(next(iter(self.model.parameters()), torch.zeros(())).dtype)
        with self.section("slots"):
            self.check_slots()
        with self.section("forward"):
            ok = self.check_forward()
        if not ok:
            self.notes.append("sampling, noise and image-loss checks skipped: the forward failed")
            return
        with self.section("sampling"):
            self.check_sampling()
        with self.section("noise"):
            self.check_noise()
        for group, params in self.groups.items():
            with self.section(f"group {group!r}"):
                self.check_group(group, params)

    def check_slots(self) -> None:
        """``set_num_slots(3)``: registered ``[3, ...]`` parameters per group, equal to slot 0; unknown group refused."""
        m = self.model
        ok, _ = self.call("set_num_slots", lambda: m.set_num_slots(NUM_SLOTS), f"{NUM_SLOTS} slots allocated")
        if not ok:
            return
        if m.num_slots != NUM_SLOTS:
            self.fail("num_slots", f"is {m.num_slots} after set_num_slots({NUM_SLOTS})", str(NUM_SLOTS))
        registered = {id(p) for p in m.parameters()}
        for group in m.adaptable_groups:
            member = f"adapted_parameters({group!r})"
            if not self.call(f"prepare_group({group!r})", lambda g=group: m.prepare_group(g), "no error")[0]:
                continue
            ok, params = self.call(member, lambda g=group: m.adapted_parameters(g), "the group's parameters")
            if not ok:
                continue
            if not isinstance(params, dict) or not params:
                self.fail(member, f"returned {params!r}", "a non-empty dict of name -> nn.Parameter")
                continue
            good = True
            for name, p in params.items():
                where = f"{member}[{name!r}]"
                if not isinstance(p, nn.Parameter):
                    self.fail(where, f"is a {type(p).__name__}", "an nn.Parameter")
                    good = False
                elif id(p) not in registered:
                    self.fail(where, "is not among the backbone's parameters()",
                              "a registered parameter (optimizers, checkpoints and the state-dict hash see it)")
                    good = False
                elif not p.requires_grad:
                    self.fail(where, "does not require grad", "a trainable per-slot parameter")
                    good = False
                elif p.ndim == 0 or p.shape[0] != NUM_SLOTS:
                    self.fail(where, f"has shape {tuple(p.shape)} after set_num_slots({NUM_SLOTS})",
                              f"a leading slot dimension of {NUM_SLOTS}")
                    good = False
                else:
                    differs = [s for s in range(1, NUM_SLOTS) if not torch.equal(p[s], p[0])]
                    if differs:  # a copy, so bit-equality is right
                        self.fail("set_num_slots", f"slot {differs[0]} of {where} differs from slot 0",
                                  "every slot a copy of slot 0 (the checkpoint's values)")
                        good = False
            if good:
                self.groups[group] = params
        try:
            m.adapted_parameters(_BOGUS_GROUP)
            self.fail(f"adapted_parameters({_BOGUS_GROUP!r})", "returned without error",
                      "ValueError naming the group (VFBackbone.check_group)")
        except ValueError:
            pass
        except Exception as err:  # noqa: BLE001
            self.fail(f"adapted_parameters({_BOGUS_GROUP!r})", _raised(err), "ValueError naming the group")

    def check_forward(self) -> bool:
        """Keys and shapes in and out, batched and unbatched; a detached prefix cache. False: nothing else can run."""
        m, n = self.model, len(SLOTS)
        ok, out = self.call("forward", lambda: self.forward(self.batch),
                            "K action samples from the in_keys alone")
        if not ok:
            return False
        if not isinstance(out, TensorDictBase):
            self.fail("forward", f"returned a {type(out).__name__}", "the tensordict it wrote to")
            return False
        written = set(out.keys(include_nested=True))
        for key in m.out_keys:
            if key not in written:
                self.fail("out_keys", f"declares {key!r} but the forward did not write it", "every out_key written")
        if K.ACTION_SAMPLES_KEY not in written:
            self.fail("forward", f"did not write {K.ACTION_SAMPLES_KEY!r}", "the K action samples")
            return False
        samples = out.get(K.ACTION_SAMPLES_KEY)
        want = (n, m.num_samples, m.chunk_size, m.action_dim)
        if tuple(samples.shape) != want:
            self.fail("forward", f"wrote samples of shape {tuple(samples.shape)} for a batch of {n}",
                      f"[*B, num_samples, chunk_size, action_dim] = {want}")
            return False
        if not samples.is_floating_point() or not torch.isfinite(samples).all():
            self.fail("forward", f"wrote {samples.dtype} samples, finite: {bool(torch.isfinite(samples).all())}",
                      "finite floating-point samples")
        if K.PREFIX_CACHE_KEY in written:
            ok, grad_out = self.call("forward", lambda: m(self.batch.select(*m.in_keys).clone()),
                                     "a forward with gradient enabled")
            if ok and grad_out.get(K.PREFIX_CACHE_KEY).requires_grad:
                self.fail("forward", f"writes {K.PREFIX_CACHE_KEY!r} with requires_grad=True",
                          "a detached prefix cache (pairs keep it for later updates)")
        ok, single = self.call("forward", lambda: self.samples(self.batch[0]), "an unbatched input to work")
        if ok and tuple(single.shape) != want[1:]:
            self.fail("forward", f"wrote samples of shape {tuple(single.shape)} for an unbatched input",
                      f"{want[1:]}")
        return True

    def check_sampling(self) -> None:
        """K distinct samples under RANDOM and with no mode set, equal ones under DETERMINISTIC; set_num_samples."""
        m, k = self.model, self.model.num_samples
        if k < 2:
            self.notes.append("num_samples is 1: distinct samples not checked")
        else:
            for mode, label in ((InteractionType.RANDOM, "RANDOM"), (None, "no interaction type set")):
                ok, s = self.call("forward", lambda md=mode: self.samples(self.batch, md), f"samples under {label}")
                if ok:
                    spread = float(s.double().std(1).flatten(1).amax(1).min())
                    if spread <= self.tol:
                        self.fail("forward", f"the {k} samples of a row are identical under {label} "
                                  f"(spread {spread:.1e})", "K distinct samples from one pass (the gate's variance)")
        ok, s = self.call("forward", lambda: self.samples(self.batch, InteractionType.DETERMINISTIC),
                          "samples under DETERMINISTIC")
        if ok and _diff(s, s[:, :1].expand_as(s)) > self.tol:
            self.fail("forward", f"the samples differ under DETERMINISTIC (by {_diff(s, s[:, :1].expand_as(s)):.1e})",
                      "K equal samples (the mode)")
        k2 = k + 1
        try:
            m.set_num_samples(k2)
        except ValueError as err:
            self.notes.append(f"set_num_samples({k2}) refused (ValueError: {err}); K stays {k}")
            return
        except Exception as err:  # noqa: BLE001
            self.fail("set_num_samples", _raised(err), "K to change, or ValueError when it cannot")
            return
        try:
            if m.num_samples != k2:
                self.fail(f"set_num_samples({k2})", f"left num_samples = {m.num_samples}", str(k2))
            elif tuple(m.action_noise_shape)[0] != k2:
                self.fail("action_noise_shape", f"is {m.action_noise_shape} after set_num_samples({k2})",
                          f"({k2}, chunk_size * action_dim)")
            else:
                ok, s = self.call("forward", lambda: self.samples(self.batch), f"{k2} samples")
                if ok and s.shape[1] != k2:
                    self.fail(f"set_num_samples({k2})", f"the forward still draws {s.shape[1]} samples", str(k2))
        finally:
            self.call("set_num_samples", lambda: m.set_num_samples(k), f"K back to {k}")

    def check_noise(self) -> None:
        """With ``reads_action_noise``: the same noise, the same samples (whatever the RNG); other noise, others."""
        m = self.model
        if not m.reads_action_noise:
            self.notes.append("reads_action_noise is False: the evaluator cannot seed its episodes' action noise")
            return
        g = torch.Generator().manual_seed(2)
        noise = torch.randn(len(SLOTS), *m.action_noise_shape, generator=g).to(self.batch.device)

        def draw(z: torch.Tensor, seed: int) -> torch.Tensor:
            torch.manual_seed(seed)
            return self.samples(self.batch, InteractionType.RANDOM, z)

        ok, a = self.call("forward", lambda: draw(noise, 1), f"samples from {K.ACTION_NOISE_KEY!r}")
        if not ok:
            return
        b, c = draw(noise, 2), draw(noise + 1.0, 1)
        if not torch.equal(a, b):  # the same call on the same data: bit-equality is right
            self.fail("reads_action_noise", "is True but the samples change with torch's RNG under the same "
                      f"{K.ACTION_NOISE_KEY!r}", "the injected noise to be the forward's only randomness")
        if torch.equal(c, a):
            self.fail("reads_action_noise", f"is True but another {K.ACTION_NOISE_KEY!r} gives the same samples",
                      "the forward to sample from it")
        row0 = noise.clone()
        row0[0] += 1.0
        d = draw(row0, 1)
        if _diff(d[1:], a[1:]) > self.tol:
            self.fail("reads_action_noise", "the noise of row 0 changed the samples of other rows",
                      "each row to read its own noise")

    def check_group(self, group: str, params: dict[str, nn.Parameter]) -> None:
        from t3vf_rl.modules._check_group import check_group

        check_group(self, group, params)
