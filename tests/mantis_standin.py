"""A tiny stand-in with Mantis' shape (for the adapter tests and ``--checkpoint mantis_standin:tiny_mantis_backbone``).

Queries are extra rows of the token-embedding table, the foresight loss is flow
matching with one random timestep per pair, and the action sampler integrates a
flow from noise that Mantis draws internally and that is an argument here.
"""

import torch
from torch import nn

from t3vf_rl import keys as K
from t3vf_rl.modules.adapters import MantisAdapter

VOCAB, NQ, D, LOW = 258, 3, 16, 4  # byte vocabulary + 3 meta-query rows; 4x4 "latents"


class TinyMantis(nn.Module):
    """Prompt tokens + meta queries -> causal transformer; foresight by flow matching, actions by flow sampling."""

    chunk_size, action_dim, image_size = 2, 2, None

    def __init__(self, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.embed_tokens = nn.Embedding(VOCAB + NQ, D)  # the meta queries are its last NQ rows
        self.meta_query_ids = list(range(VOCAB, VOCAB + NQ))
        self.vision = nn.Linear(3 * LOW * LOW, D)
        self.layer = nn.TransformerEncoderLayer(D, 2, 32, dropout=0.0, batch_first=True)
        self.velocity = nn.Linear(3 * LOW * LOW + 1 + D, 3 * LOW * LOW)  # DiT stand-in
        self.action_flow = nn.Linear(self.chunk_size * self.action_dim + 1 + D, self.chunk_size * self.action_dim)

    def get_input_embeddings(self) -> nn.Embedding:
        return self.embed_tokens

    def prepare_inputs(self, td):
        tokens = td.get(K.INSTRUCTION_TOKENS_KEY)[:, :8]
        ids = torch.cat([tokens, torch.tensor(self.meta_query_ids).expand(tokens.shape[0], -1)], 1)
        image = nn.functional.adaptive_avg_pool2d(td.get(K.IMAGE_KEY).float() / 255, LOW).flatten(1)
        return {"input_ids": ids, "image": image}

    def _hidden(self, embeds, inputs):
        x = torch.cat([self.vision(inputs["image"])[:, None], embeds], 1)
        n = x.shape[1]
        mask = torch.triu(torch.ones(n, n, dtype=torch.bool), 1)
        return self.layer(x, src_mask=mask)[:, -NQ:].mean(1)  # pooled query states

    def sample_actions(self, inputs_embeds, inputs, noise):  # Mantis draws `noise` itself; here it is given
        h = self._hidden(inputs_embeds, inputs)
        b, k = noise.shape[:2]
        a = noise.reshape(b, k, -1)
        for step in range(4):  # Euler steps of the flow from noise to an action chunk
            t = torch.full((b, k, 1), step / 4)
            a = a + 0.25 * self.action_flow(torch.cat([a, t, h[:, None].expand(-1, k, -1)], -1))
        return torch.tanh(a).reshape(b, k, self.chunk_size, self.action_dim)

    def foresight_loss(self, inputs_embeds, inputs, target_image):
        h = self._hidden(inputs_embeds, inputs)
        x1 = nn.functional.adaptive_avg_pool2d(target_image.float() / 255, LOW).flatten(1)
        x0 = torch.randn_like(x1)
        t = torch.rand(x1.shape[0], 1)  # one random timestep per pair, as Mantis
        v = self.velocity(torch.cat([(1 - t) * x0 + t * x1, t, h], -1))
        return (v - (x1 - x0)).pow(2).mean(1)



def tiny_mantis_backbone() -> MantisAdapter:
    """``--checkpoint`` factory of the CLI test."""
    model = TinyMantis()
    return MantisAdapter(model, model.meta_query_ids, num_samples=4)
