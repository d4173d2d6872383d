"""Act-time inputs for a reference backbone, shared by the forward-path tests (fast forward, fused kernels)."""

import torch
from tensordict import TensorDict

from t3vf_rl import keys as K
from t3vf_rl.tokenizer import ByteTokenizer


def act_inputs(model, n: int, text: str, seed: int) -> TensorDict:
    """``n`` rows of random images, states and injected noise with one instruction, seeded."""
    c = model.config
    g = torch.Generator().manual_seed(seed)
    s = c.image_size
    return TensorDict({
        K.IMAGE_KEY: torch.randint(0, 256, (n, 3, s, s), dtype=torch.uint8, generator=g),
        K.STATE_KEY: torch.randn(n, c.state_dim, generator=g),
        K.INSTRUCTION_TOKENS_KEY: ByteTokenizer(c.max_instruction_length)([text] * n),
        K.SLOT_KEY: torch.arange(n) % model.num_slots,
        K.ACTION_NOISE_KEY: torch.randn(n, c.num_samples, c.chunk_size * c.action_dim, generator=g),
    }, batch_size=[n])
