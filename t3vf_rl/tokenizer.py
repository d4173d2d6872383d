"""Byte-level instruction tokenizer: handles any unseen word, needs no download.

Shared by the env side (:class:`~t3vf_rl.transforms.TokenizeInstruction`) and the
models (:mod:`t3vf_rl.modules`), so it lives outside both: transforms stay backbone-agnostic.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["ByteTokenizer"]


class ByteTokenizer:
    """UTF-8 bytes -> ids ``byte + 2``; 0 is padding, 1 is end-of-text.

    Args:
        max_length: fixed token length L (longer texts are truncated, keeping the end token).

    Examples:
        >>> tok = ByteTokenizer(max_length=8)
        >>> tok(["hi"]).tolist()
        [[106, 107, 1, 0, 0, 0, 0, 0]]
        >>> tok.decode(tok(["hi"]))
        ['hi']
    """

    PAD = 0
    EOS = 1
    vocab_size = 258

    def __init__(self, max_length: int = 64):
        if max_length < 2:
            raise ValueError(f"max_length={max_length} must be >= 2")
        self.max_length = max_length

    def __call__(self, texts: Sequence[str] | str) -> torch.Tensor:
        if isinstance(texts, str):
            texts = [texts]
        out = torch.zeros(len(texts), self.max_length, dtype=torch.long)
        for i, text in enumerate(texts):
            if not isinstance(text, str):
                raise TypeError(f"texts[{i}] must be str, got {type(text).__name__}")
            ids = list(text.lower().encode("utf-8"))[: self.max_length - 1]
            out[i, : len(ids)] = torch.tensor(ids, dtype=torch.long) + 2
            out[i, len(ids)] = self.EOS
        return out

    def decode(self, tokens: torch.Tensor) -> list[str]:
        texts = []
        for row in tokens.reshape(-1, tokens.shape[-1]).tolist():
            data = bytes(t - 2 for t in row if t >= 2)
            texts.append(data.decode("utf-8", errors="replace"))
        return texts
