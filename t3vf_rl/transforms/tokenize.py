"""Instruction text -> fixed-length tokens, tokenised once per episode."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import Transform

from t3vf_rl import keys as K
from t3vf_rl.tokenizer import ByteTokenizer
from t3vf_rl.transforms._utils import check_positive_int, reset_mask

__all__ = ["TokenizeInstruction"]


def _texts(value, num: int) -> list[str]:
    if isinstance(value, str):
        return [value] * num
    texts = value.tolist() if hasattr(value, "tolist") else list(value)
    flat: list[str] = []
    stack = [texts]
    while stack:  # flatten nested lists (multi-dim batches) in order
        item = stack.pop(0)
        if isinstance(item, (list, tuple)):
            stack[:0] = list(item)
        else:
            flat.append(item)
    return flat


class TokenizeInstruction(Transform):
    """Tokenise ``"language_instruction"`` into ``int64 [L]`` tokens, cached per env.

    The instruction is constant within an episode, so the text is tokenised at
    reset only (a Python loop over the reset envs' strings), and every step
    copies the cached ``[N, L]`` buffer: nothing per env on the per-step path.
    Tensor tokens can be stored by the pairing and the pair buffer, text cannot.

    Args:
        num_envs: N, the number of envs of the batched env.
        tokenizer: a callable ``list[str] -> LongTensor[len, L]`` with ``max_length``
            and ``vocab_size`` attributes. Defaults to :class:`ByteTokenizer` (L=64).
        in_key: the instruction text.
        out_key: the tokens.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.custom import ToyVLAEnv
        >>> env = TransformedEnv(ToyVLAEnv(), TokenizeInstruction())
        >>> env.reset()["t3vf", "instruction_tokens"].shape
        torch.Size([64])
    """

    def __init__(
        self,
        num_envs: int = 1,
        *,
        tokenizer: ByteTokenizer | None = None,
        in_key: NestedKey = K.INSTRUCTION_KEY,
        out_key: NestedKey = K.INSTRUCTION_TOKENS_KEY,
    ):
        check_positive_int("num_envs", num_envs)
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.tokenizer = tokenizer or ByteTokenizer()
        self.num_envs = num_envs
        self.register_buffer("tokens", torch.zeros(num_envs, self.tokenizer.max_length, dtype=torch.long))

    def _refresh(self, td: TensorDictBase, mask: torch.Tensor) -> None:
        text = td.get(self.in_keys[0], None)
        if text is None:
            raise KeyError(f"TokenizeInstruction: missing instruction key {self.in_keys[0]!r}")
        if isinstance(text, torch.Tensor) and not hasattr(text, "tolist_non_tensor"):
            value = text
        else:
            value = td[self.in_keys[0]]
        texts = _texts(value, self.num_envs)
        if len(texts) != self.num_envs:
            raise ValueError(
                f"TokenizeInstruction: got {len(texts)} instructions for num_envs={self.num_envs}"
            )
        idx = mask.nonzero().squeeze(-1).tolist()
        if idx:
            self.tokens[idx] = self.tokenizer([texts[i] for i in idx]).to(self.tokens.device)

    def _write(self, td: TensorDictBase) -> TensorDictBase:
        td.set(self.out_keys[0], self.tokens.reshape((*td.batch_size, -1)).clone())
        return td

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._refresh(tensordict_reset, reset_mask(tensordict, self.num_envs))
        return self._write(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._refresh(tensordict, torch.ones(self.num_envs, dtype=torch.bool))
        return self._write(tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = (*observation_spec.shape, self.tokenizer.max_length)
        observation_spec[self.out_keys[0]] = Bounded(
            0, self.tokenizer.vocab_size - 1, shape=shape, dtype=torch.long, device=observation_spec.device
        )
        return observation_spec
