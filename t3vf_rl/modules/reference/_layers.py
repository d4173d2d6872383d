"""Input encoders shared by the backbones: image tokens, pooled instruction, state (the per-slot adapters: ``_adapters``, re-exported here)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from t3vf_rl.modules._kernels import (
    ONEDNN_CONV,
    ONEDNN_LINEAR,
    ONEDNN_REORDER,
    cached_plan,
)
from t3vf_rl.modules.reference._adapters import SlotAffine, SlotChannelAffine, SlotLoRA

__all__ = [
    "ImageTokenizer",
    "InstructionPooler",
    "StateEncoder",
    "SlotAffine",
    "SlotChannelAffine",
    "SlotLoRA",
    "coord_channels",
]


def coord_channels(b: int, h: int, w: int, like: torch.Tensor) -> torch.Tensor:
    """CoordConv channels: x and y in [-1, 1], ``[B, 2, H, W]``."""
    ys = torch.linspace(-1, 1, h, device=like.device, dtype=like.dtype)
    xs = torch.linspace(-1, 1, w, device=like.device, dtype=like.dtype)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy]).expand(b, -1, -1, -1)


def _pack_conv(w: torch.Tensor, stride: int) -> torch.Tensor:
    """A conv weight reordered once into oneDNN's layout (no padding, the given stride)."""
    return torch.ops.mkldnn._reorder_convolution_weight(w.contiguous(), [0, 0], [stride, stride], [1, 1], 1)


def _conv(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    # GroupNorm normalises within one sample: slots and envs never mix (no BatchNorm).
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1),
        nn.GroupNorm(min(8, c_out), c_out),
        nn.GELU(),
    )


class ImageTokenizer(nn.Module):
    """Small strided CoordConv encoder -> patch tokens + spatial soft-argmax keypoint tokens.

    ``o_t`` (uint8 or float in [0, 1]) gets two coordinate channels; a 4x4
    space-to-depth + linear layer (a stride-4 conv, computed as one matmul:
    full-resolution convolutions dominate the CPU backward) and two 3x3 convs
    give a ``H/4 x W/4`` feature map, then:

    * **patch tokens**: a ``patch x patch`` strided conv, plus a learned 2-D position embedding;
    * **keypoint tokens**: a 1x1 conv to ``num_keypoints`` heat maps, spatial
      soft-argmax (expected x, y in [-1, 1]), groups of ``keypoints_per_token``
      coordinates linearly embedded into one token each. Explicit coordinates
      make "where is the object relative to the gripper" easy to read out,
      which the CPU probe (FACTS §7) lacked.

    Examples:
        >>> enc = ImageTokenizer(dim=32, image_size=32, channels=(8, 16, 16), patch=4, num_keypoints=8)
        >>> enc(torch.randint(0, 255, (2, 3, 32, 32), dtype=torch.uint8)).shape
        torch.Size([2, 6, 32])
    """

    def __init__(
        self,
        dim: int,
        image_size: int = 64,
        channels: Sequence[int] = (64, 64, 64),
        patch: int = 4,
        num_keypoints: int = 16,
        keypoints_per_token: int = 4,
    ):
        super().__init__()
        c1, c2, c3 = channels
        feat = image_size // 4
        if image_size % 4 or feat % patch:
            raise ValueError(f"image_size={image_size} must be divisible by 4 * patch={4 * patch}")
        if num_keypoints % keypoints_per_token:
            raise ValueError(
                f"num_keypoints={num_keypoints} must be a multiple of keypoints_per_token={keypoints_per_token}"
            )
        self.stem = nn.Sequential(
            nn.PixelUnshuffle(4),
            nn.Conv2d(5 * 16, c1, 1),
            nn.GroupNorm(min(8, c1), c1),
            nn.GELU(),
            _conv(c1, c2, 1),
            _conv(c2, c3, 1),
        )
        self.patch = nn.Conv2d(c3, dim, patch, stride=patch)
        self.num_patches = (feat // patch) ** 2
        self.patch_pos = nn.Parameter(torch.randn(self.num_patches, dim) * 0.02)
        self.num_keypoints = num_keypoints
        self.keypoints_per_token = keypoints_per_token
        self.num_kp_tokens = num_keypoints // keypoints_per_token if num_keypoints else 0
        if num_keypoints:
            self.heat = nn.Conv2d(c3, num_keypoints, 1)
            self.log_temp = nn.Parameter(torch.zeros(()))
            self.kp_embed = nn.Linear(2 * keypoints_per_token, dim)
            self.kp_id = nn.Parameter(torch.randn(self.num_kp_tokens, dim) * 0.02)
        self.norm = nn.LayerNorm(dim)

    @property
    def num_tokens(self) -> int:
        return self.num_patches + self.num_kp_tokens

    @property
    def norm_channels(self) -> list[int]:
        """Channels of the stem's GroupNorms, in order (what :class:`SlotChannelAffine` adapts)."""
        return [m.num_channels for m in self.stem.modules() if isinstance(m, nn.GroupNorm)]

    def _stem(self, x: torch.Tensor, norm: SlotChannelAffine | None, slot: torch.Tensor | None) -> torch.Tensor:
        if norm is None:
            return self.stem(x)
        i = 0
        for m in self.stem.modules():
            if len(m._modules):  # containers: their leaves come next in modules()
                continue
            x = m(x)
            if isinstance(m, nn.GroupNorm):
                x = norm(i, x, slot)
                i += 1
        return x

    def forward(
        self,
        image: torch.Tensor,
        norm: SlotChannelAffine | None = None,
        slot: torch.Tensor | None = None,
        fast: bool = False,
        packed: bool = False,
        image_float: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``image [B, 3, H, W]`` -> tokens ``[B, num_tokens, dim]``.

        ``norm``/``slot``: a per-slot affine applied after each GroupNorm of the
        stem (the ``"encoder_norm"`` adapted group); identity at its init.
        ``fast``: the act-time path (no autograd only; same result to float rounding),
        see :meth:`_fast_forward`; with ``packed`` on oneDNN's kernels (:meth:`_fused_forward`,
        the caller has checked :func:`~t3vf_rl.modules._kernels.onednn_usable`); ``image_float``:
        there, ``image.float()`` if the caller has it already (not rescaled).
        """
        if fast and not torch.is_grad_enabled():
            if packed:
                return self._fused_forward(image, norm, slot, image_float)
            return self._fast_forward(image, norm, slot)
        x = image.float() / 255.0 if image.dtype == torch.uint8 else image
        b, _, h, w = x.shape
        x = torch.cat([(x - 0.5) / 0.25, coord_channels(b, h, w, x)], dim=1)
        f = self._stem(x, norm, slot)
        tokens = self.patch(f).flatten(2).transpose(1, 2) + self.patch_pos
        if self.num_keypoints:
            heat = self.heat(f) * self.log_temp.exp()
            prob = heat.flatten(2).softmax(-1)  # [B, K, h*w]
            coords = coord_channels(1, f.shape[-2], f.shape[-1], f).flatten(2)[0]  # [2, h*w]
            kp = prob @ coords.T  # [B, K, 2]
            kp = kp.reshape(b, self.num_kp_tokens, 2 * self.keypoints_per_token)
            tokens = torch.cat([tokens, self.kp_embed(kp) + self.kp_id], dim=1)
        return self.norm(tokens)

    def _folded(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Weights of :meth:`_fast_forward`, rebuilt when a parameter changes (version-keyed).

        The input scaling ``(x / 255 - 0.5) / 0.25`` and the constant CoordConv channels
        are linear in the first 1x1 conv: fold them into its weight and a per-position
        bias map (the coordinate channels are never materialised).
        """
        conv = self.stem[1]
        h, w = image.shape[-2] // 4, image.shape[-1] // 4
        params = [*conv.parameters(), self.patch.weight]
        key = (tuple((id(p), p.data_ptr(), p._version) for p in params), image.dtype, image.device, h, w)
        cached = self.__dict__.get("_fold_cache")
        if cached is not None and cached[0] == key:
            return cached[1]
        c1 = conv.out_channels
        wgt = conv.weight.reshape(c1, 5, 16)  # unshuffled channel = c * 16 + (dy * 4 + dx)
        scale = 1 / (255 * 0.25) if image.dtype == torch.uint8 else 1 / 0.25
        coords = F.pixel_unshuffle(coord_channels(1, 4 * h, 4 * w, conv.weight), 4)[0]  # [32, h, w]
        bias = conv.bias[:, None] - 2.0 * wgt[:, :3].sum((1, 2))[:, None]
        bias = bias + wgt[:, 3:].reshape(c1, 32) @ coords.reshape(32, h * w)  # [c1, h*w]
        # the patch conv's weight with (y, x, c) rows, transposed for a plain matmul
        pw = self.patch.weight
        w_patch = pw.permute(2, 3, 1, 0).reshape(-1, pw.shape[0]).contiguous()
        out = ((wgt[:, :3] * scale).reshape(c1, 48).contiguous(), bias.contiguous(), w_patch)
        self.__dict__["_fold_cache"] = (key, out)
        return out

    def _fast_forward(
        self, image: torch.Tensor, norm: SlotChannelAffine | None, slot: torch.Tensor | None
    ) -> torch.Tensor:
        """The act-time :meth:`forward` (same result to float rounding, ~3e-6 after the LayerNorm).

        Why each step: the first layer is one matmul on space-to-depth rows with the input
        scaling and CoordConv channels folded in (:meth:`_folded`; no 5-channel float image,
        no pixel_unshuffle); the patch conv is a matmul. The 3x3 convs stay NCHW
        (channels-last made GroupNorm and GELU slower here) and the heat-map 1x1 conv a conv.
        """
        b, _, hh, ww = image.shape
        h, w = hh // 4, ww // 4
        w_img, bias, w_patch = self._folded(image)
        x = image.float() if image.dtype == torch.uint8 else image
        x = x.reshape(b, 3, h, 4, w, 4).permute(0, 1, 3, 5, 2, 4).reshape(b, 48, h * w)
        f = torch.matmul(w_img, x).add_(bias).view(b, -1, h, w)  # [B, c1, h, w], NCHW
        i = 0
        for m in list(self.stem)[2:]:
            for leaf in m if isinstance(m, nn.Sequential) else [m]:
                f = leaf(f)
                if isinstance(leaf, nn.GroupNorm):
                    if norm is not None:
                        f = norm(i, f, slot)
                    i += 1
        # why: the strided patch conv as one matmul over (y, x, c)-ordered patch rows (the
        # copy into that order is cheap, unlike the (c, y, x) order of im2col)
        c3, p = f.shape[1], self.patch.kernel_size[0]
        patches = f.view(b, c3, h // p, p, w // p, p).permute(0, 2, 4, 3, 5, 1)
        patches = patches.reshape(b * self.num_patches, p * p * c3)
        tokens = torch.addmm(self.patch.bias, patches, w_patch).view(b, self.num_patches, -1)
        tokens = tokens + self.patch_pos
        if self.num_keypoints:
            heat = self.heat(f) * self.log_temp.exp()
            prob = heat.flatten(2).softmax(-1)  # [B, K, h*w]
            coords = coord_channels(1, h, w, f).flatten(2)[0]  # [2, h*w]
            kp = prob @ coords.T  # [B, K, 2]
            kp = kp.reshape(b, self.num_kp_tokens, 2 * self.keypoints_per_token)
            tokens = torch.cat([tokens, self.kp_embed(kp) + self.kp_id], dim=1)
        return self.norm(tokens)

    def _fused_plan(self, image: torch.Tensor) -> tuple:
        """Everything :meth:`_fused_forward` reads from the weights, resolved once per weights
        (:func:`~t3vf_rl.modules._kernels.cached_plan`): the folded first layer packed as a
        stride-4 conv, its bias map channels-last, the stem's ops with their packed convs,
        the patch / heat-map matmuls packed, the keypoint coordinates and the norms."""
        h, w = image.shape[-2] // 4, image.shape[-1] // 4

        def make() -> tuple:
            w_img, bias, _ = self._folded(image)
            first = _pack_conv(w_img.view(-1, 3, 4, 4), stride=4)
            bias_cl = bias.t().contiguous().view(1, h, w, -1).permute(0, 3, 1, 2)
            stem = []
            for m in list(self.stem)[2:]:
                for leaf in m if isinstance(m, nn.Sequential) else [m]:
                    plain = isinstance(leaf, nn.Conv2d) and leaf.padding_mode == "zeros"
                    if plain and not isinstance(leaf.padding, str):
                        args = [list(leaf.padding), list(leaf.stride), list(leaf.dilation), leaf.groups]
                        packed = torch.ops.mkldnn._reorder_convolution_weight(leaf.weight.contiguous(), *args)
                        stem.append(("conv", (packed, leaf.bias, *args)))
                    elif isinstance(leaf, nn.GroupNorm):
                        stem.append(("gn", (leaf.num_groups, leaf.weight, leaf.bias, leaf.eps)))
                    elif isinstance(leaf, nn.GELU):
                        stem.append(("gelu", None))
                    else:
                        stem.append(("module", leaf))
            pw = self.patch.weight
            patch = ONEDNN_REORDER(pw.permute(0, 2, 3, 1).reshape(pw.shape[0], -1).contiguous())
            keypoints = None
            if self.num_keypoints:
                hw_ = self.heat.weight
                heat = ONEDNN_REORDER(hw_.view(hw_.shape[0], -1).contiguous())
                coords = coord_channels(1, h, w, bias)[0].flatten(1)  # [2, h*w]
                keypoints = (heat, self.heat.bias, self.log_temp.exp(), coords,
                             self.kp_embed.weight.t().contiguous(), self.kp_embed.bias, self.kp_id)
            n = self.norm
            return (first, bias_cl, stem, patch, self.patch.bias, self.patch_pos, keypoints,
                    (n.normalized_shape, n.weight, n.bias, n.eps))

        return cached_plan(self, ("fused", image.dtype, image.device, h, w), make)

    def _fused_forward(
        self,
        image: torch.Tensor,
        norm: SlotChannelAffine | None,
        slot: torch.Tensor | None,
        image_float: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """:meth:`_fast_forward` in channels-last on oneDNN's kernels (same result to float rounding).

        Why each step: the folded first layer (:meth:`_folded`) is one stride-4 conv on a
        packed weight (NCHW in, channels-last out: no space-to-depth copy); the 3x3 convs
        run on weights packed once, channels-last in and out (oneDNN's fastest layout here:
        GroupNorm loses less on it than the convs gain; GELU runs on the contiguous
        ``[B, h, w, C]`` view); the patch conv and the 1x1 heat-map conv are packed matmuls
        on the ``[B, h, w, C]`` rows the channels-last map already is; every weight is
        resolved once per weights (:meth:`_fused_plan`).
        """
        b, _, hh, ww = image.shape
        h, w = hh // 4, ww // 4
        first, bias_cl, stem, w_patch, b_patch, pos, keypoints, norm_out = self._fused_plan(image)
        x = (image_float if image_float is not None else image.float()).contiguous()
        f = ONEDNN_CONV(x, first, None, [0, 0], [4, 4], [1, 1], 1, "none", [], "").add_(bias_cl)
        i = 0
        for kind, arg in stem:
            if kind == "conv":
                f = ONEDNN_CONV(f, *arg, "none", [], "")
            elif kind == "gn":
                f = F.group_norm(f, *arg)
                if norm is not None:
                    f = norm(i, f, slot)
                i += 1
            elif kind == "gelu":  # why: on the [B, h, w, C] view, aten's contiguous kernel
                f = F.gelu(f.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
            else:
                f = arg(f)
        rows = f.permute(0, 2, 3, 1)  # [B, h, w, C]: a plain view of the channels-last map
        c3, p = f.shape[1], self.patch.kernel_size[0]
        patches = rows.reshape(b, h // p, p, w // p, p, c3).permute(0, 1, 3, 2, 4, 5)
        patches = patches.reshape(b * self.num_patches, p * p * c3)
        tokens = ONEDNN_LINEAR(patches, w_patch, b_patch, "none", [], "").view(b, self.num_patches, -1)
        tokens = tokens.add_(pos)
        if keypoints is not None:
            w_heat, b_heat, temp, coords, wt_kp, b_kp, kp_id = keypoints
            heat = ONEDNN_LINEAR(rows.reshape(b * h * w, c3), w_heat, b_heat, "none", [], "")
            prob = heat.view(b, h * w, -1).mul_(temp).softmax(1)  # [B, h*w, K]
            kp = (coords @ prob).transpose(1, 2)  # [2, h*w] @ [B, h*w, K] -> [B, K, 2]
            kp = kp.reshape(b * self.num_kp_tokens, 2 * self.keypoints_per_token)
            kp = torch.addmm(b_kp, kp, wt_kp).view(b, self.num_kp_tokens, -1).add_(kp_id)
            tokens = torch.cat([tokens, kp], dim=1)
        return F.layer_norm(tokens, *norm_out)


class InstructionPooler(nn.Module):
    """Byte tokens ``[B, L]`` -> ``num_tokens`` instruction tokens.

    Byte embedding + position, one residual 1-D conv (a few-byte receptive
    field: sub-word features, robust to unseen words), then attention pooling
    by ``num_tokens`` learned queries over the non-padding bytes.

    Examples:
        >>> pool = InstructionPooler(dim=16, max_length=8, num_tokens=2)
        >>> pool(torch.tensor([[106, 107, 1, 0, 0, 0, 0, 0]])).shape
        torch.Size([1, 2, 16])
    """

    def __init__(self, dim: int, max_length: int = 64, num_tokens: int = 4, vocab_size: int = 258):
        super().__init__()
        self.embed = nn.Embedding(vocab_size, dim, padding_idx=0)
        self.pos = nn.Parameter(torch.randn(max_length, dim) * 0.02)
        self.conv = nn.Conv1d(dim, dim, 5, padding=2)
        self.norm = nn.LayerNorm(dim)
        self.queries = nn.Parameter(torch.randn(num_tokens, dim) * 0.02)
        self.out = nn.Sequential(
            nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, dim), nn.LayerNorm(dim)
        )
        self.scale = dim**-0.5

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        pad = tokens == 0
        pad[:, 0] = False  # keep one key so an all-padding row cannot produce NaNs
        h = self.embed(tokens) + self.pos[: tokens.shape[1]]
        h = h + F.gelu(self.conv(h.transpose(1, 2)).transpose(1, 2))
        h = self.norm(h)
        scores = torch.einsum("md,bld->bml", self.queries, h) * self.scale
        scores = scores.masked_fill(pad[:, None, :], float("-inf"))
        return self.out(scores.softmax(-1) @ h)


class StateEncoder(nn.Module):
    """Proprioceptive state ``[B, state_dim]`` -> one token ``[B, 1, dim]``."""

    def __init__(self, state_dim: int, dim: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(state_dim, dim), nn.GELU(), nn.Linear(dim, dim), nn.LayerNorm(dim)
        )

    def forward(self, state: torch.Tensor, fast: bool = False) -> torch.Tensor:
        if fast and not torch.is_grad_enabled():  # why: no module-call overhead at act time (same result)
            fc1, _, fc2, ln = self.net
            h = F.linear(F.gelu(F.linear(state, fc1.weight, fc1.bias)), fc2.weight, fc2.bias)
            return F.layer_norm(h, ln.normalized_shape, ln.weight, ln.bias, ln.eps).unsqueeze(1)
        return self.net(state).unsqueeze(1)
