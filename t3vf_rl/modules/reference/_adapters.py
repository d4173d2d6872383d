"""The per-slot adapters of the Mantis-shaped backbones: query-norm affine, encoder-norm affine, LoRA.

Moved out of ``_layers.py`` unchanged (``_layers`` re-exports them).

>>> SlotAffine(4, num_slots=2)(torch.ones(2, 3, 4), torch.tensor([0, 1])).shape
torch.Size([2, 3, 4])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from t3vf_rl.modules.queries import replicate_first_slot

__all__ = ["SlotAffine", "SlotChannelAffine", "SlotLoRA"]


class SlotAffine(nn.Module):
    """A per-slot elementwise affine ``x * weight[slot] + bias[slot]`` (identity at init).

    The "query_norm" parameter group: a small alternative to the queries for
    adaptation ablations. Its parameters have a leading slot dimension like
    :class:`~t3vf_rl.modules.queries.SlotQueries`.
    """

    def __init__(self, dim: int, num_slots: int = 1):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num_slots, 1, dim))
        self.bias = nn.Parameter(torch.zeros(num_slots, 1, dim))

    @property
    def num_slots(self) -> int:
        return self.weight.shape[0]

    def set_num_slots(self, num_slots: int) -> None:
        self.weight = replicate_first_slot(self.weight, num_slots)
        self.bias = replicate_first_slot(self.bias, num_slots)

    def forward(self, x: torch.Tensor, slot: torch.Tensor) -> torch.Tensor:
        return x * self.weight[slot] + self.bias[slot]


class SlotChannelAffine(nn.Module):
    """Per-slot channel affines ``x * w_i[slot] + b_i[slot]`` after the encoder's GroupNorms.

    The ``"encoder_norm"`` adapted group: the normalisation affine parameters of
    the image encoder, the group PAD / TENT-style adaptation updates, as a
    per-slot *residual* on top of the trained GroupNorm affine (identity at init,
    so a checkpoint without it loads unchanged). It sits in the prefix, so its
    image loss recomputes the prefix from the raw inputs (never the detached cache).

    Examples:
        >>> a = SlotChannelAffine([8, 16], num_slots=2)
        >>> x = torch.randn(3, 16, 4, 4)
        >>> torch.equal(a(1, x, torch.tensor([0, 1, 1])), x)
        True
    """

    def __init__(self, channels: Sequence[int], num_slots: int = 1):
        super().__init__()
        self.num_layers = len(channels)
        for i, c in enumerate(channels):
            self.register_parameter(f"weight{i}", nn.Parameter(torch.ones(num_slots, c)))
            self.register_parameter(f"bias{i}", nn.Parameter(torch.zeros(num_slots, c)))

    @property
    def num_slots(self) -> int:
        return self.weight0.shape[0]

    def set_num_slots(self, num_slots: int) -> None:
        for name, p in list(self.named_parameters()):
            setattr(self, name, replicate_first_slot(p, num_slots))

    def is_identity(self) -> bool:
        """True when every slot is exactly the identity (weights 1, biases 0), checked by value on CPU.

        Read by value, not cached: the per-slot optimizer writes through ``.data``,
        which bumps no version counter. On an accelerator it returns False (the
        check would be a device sync), so the affine always runs there.
        """
        params = [getattr(self, f"{n}{i}") for i in range(self.num_layers) for n in ("weight", "bias")]
        if any(p.device.type != "cpu" for p in params):
            return False
        return all(bool((p == (1.0 if i % 2 == 0 else 0.0)).all()) for i, p in enumerate(params))

    def forward(self, i: int, x: torch.Tensor, slot: torch.Tensor) -> torch.Tensor:
        w = getattr(self, f"weight{i}")[slot][:, :, None, None]
        b = getattr(self, f"bias{i}")[slot][:, :, None, None]
        return x * w + b


class SlotLoRA(nn.Module):
    """Per-slot low-rank adapters ``y += x A[slot]^T B[slot]^T`` on a list of linear layers.

    The ``"query_lora"`` adapted group (LoRA, Hu et al. 2022, per slot): target
    ``j`` maps ``in_j -> out_j``; ``A_j [S, r, in_j]`` starts at a fixed seeded
    random projection (the same on every load, so a checkpoint without the group
    loads unchanged) and ``B_j [S, out_j, r]`` at zero, so the adapter is exactly
    the identity until it is trained. The backbones apply it to the *query stage*
    only (the query tokens' projections), so the prefix and its cache stay exact.

    Examples:
        >>> lora = SlotLoRA([(8, 24), (8, 8)], rank=2, num_slots=2)
        >>> x = torch.randn(3, 5, 8)
        >>> lora.delta(0, x, torch.tensor([0, 1, 1])).abs().max().item()
        0.0
    """

    def __init__(self, shapes: Sequence[tuple[int, int]], rank: int = 4, num_slots: int = 1):
        super().__init__()
        if rank < 1:
            raise ValueError(f"rank={rank} must be >= 1")
        self.rank = rank
        self.num_targets = len(shapes)
        g = torch.Generator().manual_seed(0)
        for j, (d_in, d_out) in enumerate(shapes):
            a = torch.randn(1, rank, d_in, generator=g) / d_in**0.5
            self.register_parameter(f"a{j}", nn.Parameter(a.expand(num_slots, -1, -1).clone()))
            self.register_parameter(f"b{j}", nn.Parameter(torch.zeros(num_slots, d_out, rank)))

    @property
    def num_slots(self) -> int:
        return self.a0.shape[0]

    def set_num_slots(self, num_slots: int) -> None:
        for name, p in list(self.named_parameters()):
            setattr(self, name, replicate_first_slot(p, num_slots))

    def is_identity(self) -> bool:
        """True when every ``B`` is exactly zero (the adapter adds nothing), checked by value on CPU.

        Read by value, not cached (the per-slot optimizer writes through ``.data``);
        False on an accelerator, where the check would be a device sync.
        """
        bs = [getattr(self, f"b{j}") for j in range(self.num_targets)]
        if any(b.device.type != "cpu" for b in bs):
            return False
        return not any(bool(b.any()) for b in bs)

    def delta(self, j: int, x: torch.Tensor, slot: torch.Tensor) -> torch.Tensor:
        """The adapter's output for target ``j``: ``x [B, T, in]`` -> ``[B, T, out]``."""
        a = getattr(self, f"a{j}")[slot]  # [B, r, in]
        b = getattr(self, f"b{j}")[slot]  # [B, out, r]
        return (x @ a.transpose(1, 2)) @ b.transpose(1, 2)
