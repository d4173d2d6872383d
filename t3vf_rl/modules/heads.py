"""The two heads of a VF-VLA (paper Sec. 3.1): the image head ``I_h`` and the action head ``A_h``.

* :class:`ForesightImageHead` predicts ``o_{t+n}`` from the image-query states
  and a *low-resolution* view of ``o_t`` (no high-resolution skip, so it cannot
  copy the current frame: the detail has to come through the queries).
* :class:`FlowMatchingActionHead` is a conditional flow-matching model over an
  action chunk; K samples are integrated in one batched call.

Departures from Mantis (documented in ``docs/modules.md``): the image loss is a
pixel MSE (optionally weighted toward changing pixels) instead of a flow-matching
loss on VAE latents, which makes it deterministic per pair; the action head is
rectified flow with a few Euler steps instead of a 10-step DDIM diffusion head.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from t3vf_rl.modules._kernels import (
    ONEDNN_LINEAR,
    ONEDNN_LINEAR_ADD,
    cached_plan,
    fast_linear,
    onednn_usable,
    packed_weight,
)

__all__ = ["ForesightImageHead", "FlowMatchingActionHead", "low_res_context", "fast_linear"]

def low_res_context(image: torch.Tensor, size: int) -> torch.Tensor:
    """Average-pool a float image ``[B, 3, H, W]`` in [0, 1] down to ``[B, 3, size, size]``."""
    if image.shape[-1] % size or image.shape[-2] % size:
        raise ValueError(
            f"image size {tuple(image.shape[-2:])} is not a multiple of context size {size}"
        )
    return F.adaptive_avg_pool2d(image, size)


class ForesightImageHead(nn.Module):
    """Predicts the frame ``n`` steps ahead from query states and a low-res context.

    A grid of ``context_size**2`` learned position tokens cross-attends to the
    query states; the result is a ``context_size x context_size`` feature map,
    fused with the average-pooled current frame by a 3x3 conv, upsampled by
    ``len(channels) - 1`` nearest + 3x3-conv stages, and turned into pixels by
    a linear depth-to-space (pixel shuffle) layer: full-resolution convolutions
    dominate the CPU cost, so none are used. The output is a residual on the
    bilinearly upsampled context, so the head predicts the *change* and the
    detail, never a copy of the high-resolution ``o_t``.

    Args:
        dim: width of the query states.
        image_size: output resolution (square).
        context_size: resolution of the current-frame context (and of the latent grid).
        channels: channels at the grid resolution, then after each x2 upsampling stage.
        num_heads: heads of the cross-attention.

    Examples:
        >>> head = ForesightImageHead(dim=32, image_size=32, context_size=8, channels=(16, 8))
        >>> head(torch.randn(2, 4, 32), torch.rand(2, 3, 8, 8)).shape
        torch.Size([2, 3, 32, 32])
    """

    def __init__(
        self,
        dim: int,
        image_size: int = 64,
        context_size: int = 8,
        channels: Sequence[int] = (64, 32),
        num_heads: int = 4,
    ):
        super().__init__()
        last = context_size * 2 ** (len(channels) - 1)
        if not channels or image_size % last:
            raise ValueError(
                f"image_size={image_size} must be a multiple of context_size * 2**(len(channels) - 1) = {last} "
                f"(context_size={context_size}, channels={tuple(channels)})"
            )
        self.image_size = image_size
        self.context_size = context_size
        self.shuffle = image_size // last
        heads = num_heads if dim % num_heads == 0 else 1
        self.pos = nn.Parameter(torch.randn(context_size * context_size, dim) * 0.02)
        self.norm_mem = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.mlp = nn.Sequential(
            nn.LayerNorm(dim), nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, channels[0])
        )
        self.fuse = nn.Conv2d(channels[0] + 3, channels[0], 3, padding=1)
        self.stages = nn.Sequential(
            *[
                nn.Sequential(
                    nn.Upsample(scale_factor=2, mode="nearest"),
                    nn.Conv2d(c_in, c_out, 3, padding=1),
                    nn.GELU(),
                )
                for c_in, c_out in zip(channels[:-1], channels[1:], strict=True)
            ]
        )
        self.out = nn.Conv2d(channels[-1], 3 * self.shuffle**2, 1)
        # Start near "no change" (the blurred current frame) but not exactly: a zero
        # layer would cut every gradient to the queries of an untrained model.
        nn.init.normal_(self.out.weight, std=1e-2)
        nn.init.zeros_(self.out.bias)

    def forward(self, states: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """``states [B, Q, D]``, ``context [B, 3, g, g]`` in [0, 1] -> predicted image ``[B, 3, H, W]``."""
        b = states.shape[0]
        g = self.context_size
        mem = self.norm_mem(states)
        grid, _ = self.attn(self.pos.expand(b, -1, -1), mem, mem, need_weights=False)
        grid = self.mlp(grid + self.pos)  # [B, g*g, C0]
        feat = grid.transpose(1, 2).reshape(b, -1, g, g)
        feat = F.gelu(self.fuse(torch.cat([feat, context * 2 - 1], dim=1)))
        delta = F.pixel_shuffle(self.out(self.stages(feat)), self.shuffle)
        base = F.interpolate(context, size=self.image_size, mode="bilinear", align_corners=False)
        return base + delta


def _time_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=t.device, dtype=t.dtype) / half)
    ang = t[..., None] * freqs * 2 * math.pi
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


class _ResBlock(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(width), nn.Linear(width, width), nn.GELU(), nn.Linear(width, width)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(x)


class FlowMatchingActionHead(nn.Module):
    """Conditional rectified flow over an action chunk ``[chunk, action_dim]``.

    Training (``loss``): ``x_t = (1 - t) x_0 + t a`` with ``x_0 ~ N(0, I)``,
    ``t ~ U(0, 1)``; the network regresses the velocity ``a - x_0``. Sampling
    (``sample``): Euler integration from ``x_0`` to ``t = 1`` in ``num_steps``
    steps. K samples share one conditioning vector and are integrated in one
    batched call; ``noise=None`` with ``deterministic=True`` starts every sample
    at ``x_0 = 0`` and returns the first one K times, so all K are the same action
    bit for bit (K identical rows of one batched matmul may differ in the last
    bit on some CPUs, e.g. under MKL's AVX2 kernels).

    Args:
        cond_tokens: number of conditioning tokens (the action queries).
        dim: width of the conditioning tokens.
        chunk_size: actions per chunk.
        action_dim: action dimension.
        hidden: width of the velocity network.
        depth: residual blocks of the velocity network.
        num_steps: Euler steps at sampling time.
        repeats: (x_0, t) draws per training example (cheap variance reduction).

    Examples:
        >>> head = FlowMatchingActionHead(cond_tokens=2, dim=16, chunk_size=4, action_dim=4, hidden=32)
        >>> cond = torch.randn(3, 2, 16)
        >>> head.sample(cond, num_samples=5).shape
        torch.Size([3, 5, 4, 4])
        >>> head.loss(cond, torch.rand(3, 4, 4) * 2 - 1).shape
        torch.Size([3])
    """

    def __init__(
        self,
        cond_tokens: int,
        dim: int,
        chunk_size: int = 4,
        action_dim: int = 4,
        hidden: int = 256,
        depth: int = 3,
        num_steps: int = 10,
        repeats: int = 4,
    ):
        super().__init__()
        if num_steps < 1 or repeats < 1:
            raise ValueError(f"num_steps={num_steps} and repeats={repeats} must be >= 1")
        self.chunk_size = chunk_size
        self.action_dim = action_dim
        self.num_steps = num_steps
        self.repeats = repeats
        self.time_dim = 64
        flat = chunk_size * action_dim
        self.cond = nn.Sequential(
            nn.LayerNorm(cond_tokens * dim), nn.Linear(cond_tokens * dim, hidden)
        )
        self.inp = nn.Linear(flat, hidden)
        self.time = nn.Sequential(
            nn.Linear(self.time_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden)
        )
        self.blocks = nn.Sequential(*[_ResBlock(hidden) for _ in range(depth)])
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, flat))

    def _embed_cond(self, cond: torch.Tensor) -> torch.Tensor:
        return self.cond(cond.flatten(-2))

    def velocity(
        self, x: torch.Tensor, t: torch.Tensor, c: torch.Tensor, time_term: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Velocity at flat actions ``x [..., chunk*A]``, times ``t [...]``, embedded condition ``c [..., hidden]``.

        ``time_term``: the already embedded ``t`` (``self.time(...)``), e.g. from :meth:`_time_terms`.
        """
        if time_term is None:
            time_term = self.time(_time_embedding(t, self.time_dim))
        h = self.inp(x) + time_term + c
        return self.out(self.blocks(h))

    def _time_terms(self, like: torch.Tensor) -> list[torch.Tensor]:
        """The embedded sampling times ``i / num_steps``, computed once per weights (no-grad sampling only).

        The Euler times are the same at every call, so their embedding MLP runs
        once, with the same shapes as the per-step path (bit-identical). Keyed by
        the time MLP's parameter versions (an optimizer step or ``load_state_dict``
        invalidates it), ``num_steps``, dtype and device.
        """
        params = list(self.time.parameters())
        key = (tuple((id(p), p.data_ptr(), p._version) for p in params), self.num_steps, like.dtype, like.device)
        cached = self.__dict__.get("_time_cache")
        if cached is None or cached[0] != key:
            dt = 1.0 / self.num_steps
            terms = [self.time(_time_embedding(like.new_full((1, 1), i * dt), self.time_dim))
                     for i in range(self.num_steps)]
            cached = self.__dict__["_time_cache"] = (key, terms)
        return cached[1]

    def _fast_euler(self, x: torch.Tensor, c: torch.Tensor, dt: float) -> torch.Tensor:
        """The no-grad Euler loop of :meth:`sample` on ``x [B, K, flat]``, ``c [B, hidden]`` (bit-identical).

        Why: the per-step network is a dozen small ops on ``B * K`` rows, so the module
        calls and the broadcast copy of ``c`` cost as much as the matmuls; here every
        step is plain ``addmm`` (:func:`fast_linear`) / ``layer_norm`` / ``gelu`` calls on 2-D rows, the
        embedded times come from :meth:`_time_terms`, the condition is added by
        broadcasting (never expanded to ``K`` copies).
        """
        b, k, flat = x.shape
        hidden = c.shape[-1]
        terms = self._time_terms(x)
        x = x.reshape(b * k, flat)
        blocks = [(blk.net[0], blk.net[1], blk.net[3]) for blk in self.blocks]
        ln_out, lin_out = self.out
        for i in range(self.num_steps):
            h = fast_linear(x, self.inp)
            h = (h.view(b, k, hidden) + terms[i]).add_(c[:, None]).view(b * k, hidden)
            for ln, fc1, fc2 in blocks:
                r = F.layer_norm(h, (hidden,), ln.weight, ln.bias, ln.eps)
                r = F.gelu(fast_linear(r, fc1))
                h = fast_linear(r, fc2).add_(h)  # x + net(x), same sum
            r = F.layer_norm(h, (hidden,), ln_out.weight, ln_out.bias, ln_out.eps)
            x = x + dt * fast_linear(r, lin_out)
        return x

    def _fused_plan(self, like: torch.Tensor, dt: float) -> tuple:
        """Everything :meth:`_fused_euler` reads from the weights, resolved once per weights
        (:func:`~t3vf_rl.modules._kernels.cached_plan`): packed / transposed matrices, norm
        parameters, the embedded Euler times plus the first layer's bias, ``dt`` folded in."""

        def make() -> tuple:
            ln_c, lin_c = self.cond
            hidden = lin_c.out_features
            terms = torch.cat(self._time_terms(like)).view(self.num_steps, 1, 1, hidden)
            if self.inp.bias is not None:
                terms = terms + self.inp.bias
            blocks = tuple(
                ((blk.net[0].weight, blk.net[0].bias, blk.net[0].eps), packed_weight(blk.net[1]),
                 packed_weight(blk.net[3]))
                for blk in self.blocks
            )
            ln_out, lin_out = self.out
            wt_out = (lin_out.weight * dt).t().contiguous()
            b_out = None if lin_out.bias is None else lin_out.bias * dt
            return ((ln_c.normalized_shape, ln_c.weight, ln_c.bias, ln_c.eps), packed_weight(lin_c),
                    self.inp.weight.t().contiguous(), terms, blocks,
                    (ln_out.weight, ln_out.bias, ln_out.eps), wt_out, b_out)

        return cached_plan(self, (dt, self.num_steps, like.dtype, like.device), make)

    def _fused_euler(self, x: torch.Tensor, cond: torch.Tensor, dt: float) -> torch.Tensor:
        """The condition embedding and :meth:`_fast_euler` on oneDNN's packed kernels (same result to rounding).

        The ``"fused"`` act-time path, ``cond [B, Qa, D]`` the action-query states. Why:
        the 256-wide matmuls run on weights packed once (:func:`~t3vf_rl.modules._kernels.packed_weight`)
        with the GELU and the residual add fused in; the two 16-wide ones (in and out,
        a few microseconds of arithmetic) stay ``addmm``, whose fixed cost is a quarter of
        oneDNN's; every weight is resolved once per weights, not per call or step
        (:meth:`_fused_plan`); the ``time_i + condition + bias`` rows of all steps are built
        in one op and are the ``addmm`` input of each step's first layer; ``dt`` is folded
        into the last layer's weight, so its ``addmm`` onto ``x`` is the Euler update.
        """
        b, k, flat = x.shape
        lin, add = ONEDNN_LINEAR, ONEDNN_LINEAR_ADD
        norm_c, (w_c, b_c), wt_in, terms, blocks, norm_out, wt_out, b_out = self._fused_plan(x, dt)
        c = lin(F.layer_norm(cond.flatten(-2), *norm_c), w_c, b_c, "none", [], "")  # [B, hidden]
        hidden = c.shape[-1]
        tcb = (terms + c[None, :, None]).expand(-1, -1, k, -1).reshape(self.num_steps, b * k, hidden)
        shape = (hidden,)
        x = x.reshape(b * k, flat)
        for i in range(self.num_steps):
            h = torch.addmm(tcb[i], x, wt_in)
            for (ln_w, ln_b, eps), (w1, b1), (w2, b2) in blocks:
                r = F.layer_norm(h, shape, ln_w, ln_b, eps)
                r = lin(r, w1, b1, "gelu", [], "none")
                h = add(r, h, w2, b2, "add")  # x + net(x)
            r = F.layer_norm(h, shape, norm_out[0], norm_out[1], norm_out[2])
            x = torch.addmm(x, r, wt_out)  # x + dt * velocity
            if b_out is not None:
                x = x.add_(b_out)
        return x

    def loss(
        self, cond: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Per-example flow-matching loss ``[B]``.

        Args:
            cond: action-query states ``[B, Qa, D]``.
            actions: target chunk ``[B, chunk, A]`` in [-1, 1].
            mask: optional validity of each chunk step ``[B, chunk]`` (e.g. past the episode end).
        """
        b = actions.shape[0]
        c = self._embed_cond(cond).unsqueeze(1).expand(-1, self.repeats, -1)
        x1 = actions.reshape(b, 1, -1).expand(-1, self.repeats, -1)
        x0 = torch.randn_like(x1)
        t = torch.rand(b, self.repeats, device=actions.device, dtype=actions.dtype)
        xt = (1 - t[..., None]) * x0 + t[..., None] * x1
        err = (self.velocity(xt, t, c) - (x1 - x0)).pow(2)
        err = err.reshape(b, self.repeats, self.chunk_size, self.action_dim).mean(dim=(1, 3))
        if mask is None:
            return err.mean(-1)
        m = mask.to(err.dtype)
        return (err * m).sum(-1) / m.sum(-1).clamp_min(1.0)

    def sample(
        self,
        cond: torch.Tensor,
        num_samples: int,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
        cache_time: bool = False,
        packed: bool = False,
    ) -> torch.Tensor:
        """``num_samples`` action chunks per conditioning, ``[B, K, chunk, A]`` clipped to [-1, 1].

        ``cache_time``: reuse the embedded Euler times across calls (:meth:`_time_terms`;
        only without autograd, same result). ``packed``: with ``cache_time``, the oneDNN
        kernels of the ``"fused"`` act-time path (:meth:`_fused_euler`, where
        :func:`~t3vf_rl.modules._kernels.onednn_usable`; same result to float rounding).
        """
        b = cond.shape[0]
        flat = self.chunk_size * self.action_dim
        fast = cache_time and not torch.is_grad_enabled()
        fused = fast and packed and onednn_usable(cond)
        c = None if fused else self._embed_cond(cond).unsqueeze(1).expand(-1, num_samples, -1)
        if noise is not None:
            x = noise.reshape(b, num_samples, flat).to(cond)
        elif deterministic:
            x = cond.new_zeros(b, num_samples, flat)
        else:
            x = torch.randn(
                b, num_samples, flat, generator=generator, device=cond.device, dtype=cond.dtype
            )
        dt = 1.0 / self.num_steps
        if fused:
            x = self._fused_euler(x, cond, dt).reshape(b, num_samples, flat)
        elif fast:
            x = self._fast_euler(x, c[:, 0], dt).reshape(b, num_samples, flat)
        else:
            for i in range(self.num_steps):
                t = x.new_full((1, 1), i * dt)  # one time for all samples: embedded once, broadcast
                x = x + dt * self.velocity(x, t, c)
        if noise is None and deterministic:  # the mode, K times: sample 0 of the same batched pass
            x = x[:, :1].expand(-1, num_samples, -1)
        return x.clamp(-1, 1).reshape(b, num_samples, self.chunk_size, self.action_dim)
