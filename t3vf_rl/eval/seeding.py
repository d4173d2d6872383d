"""Per-episode seeding of the policy's action noise (the fair-comparison rule).

Why: with a batched env, the K action samples of all envs come from one
``torch.randn`` call, so the noise an episode sees depends on which other
episodes run beside it and on how long they last. Base and T3VF would then
draw different noise from the first episode that ends at a different step,
and a method difference would be confounded with luck.

How: :class:`EpisodeNoise` draws the noise of env ``i`` at step ``t`` of its
episode from a counter-based generator keyed by ``(episode seed, t)``: a
SplitMix64 hash of the counter, turned into Gaussians by Box-Muller, fully
vectorised over envs (no per-env generator state to carry). The same episode
therefore sees the same noise whatever the method, the number of envs, the
episode->env assignment or a resume, until the methods' trajectories diverge
(the noise is keyed by the step, not by the state, so it stays identical after
the divergence too). ``t`` comes from a :class:`torchrl.envs.StepCounter` on the
env, so the module keeps no state.

The noise is written at :data:`~t3vf_rl.keys.ACTION_NOISE_KEY` before the
backbone runs; a backbone that reads that key (``reads_action_noise = True``
in the :class:`~t3vf_rl.modules.contract.VFBackbone` contract, as the
reference and HF backbones do) samples from it instead of its own RNG.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase, interaction_type
from tensordict.utils import NestedKey
from torch import nn

from t3vf_rl import keys as K

__all__ = ["ACTION_NOISE_KEY", "EpisodeNoise", "SeededPolicy", "hash_normal", "noise_dim"]

ACTION_NOISE_KEY: NestedKey = K.ACTION_NOISE_KEY

_M64 = (1 << 64) - 1


def _to_i64(x: int) -> int:
    x &= _M64
    return x - (1 << 64) if x >= 1 << 63 else x


_GOLDEN = _to_i64(0x9E3779B97F4A7C15)
_MIX1 = _to_i64(0xBF58476D1CE4E5B9)
_MIX2 = _to_i64(0x94D049BB133111EB)
_STEP = _to_i64(0xD1B54A32D192ED03)


def _srl(x: torch.Tensor, s: int) -> torch.Tensor:
    """Logical right shift of int64 (torch's ``>>`` is arithmetic)."""
    return (x >> s) & ((1 << (64 - s)) - 1)


def _splitmix64(x: torch.Tensor) -> torch.Tensor:
    # int64 arithmetic wraps modulo 2**64 on CPU, which is what the hash needs.
    x = x + _GOLDEN
    x = (x ^ _srl(x, 30)) * _MIX1
    x = (x ^ _srl(x, 27)) * _MIX2
    return x ^ _srl(x, 31)


def hash_normal(seed: torch.Tensor, step: torch.Tensor, size: int) -> torch.Tensor:
    """Standard normals ``[*S, size]`` that depend only on ``(seed, step)`` of each row.

    Args:
        seed: int64 ``[*S]`` per-row seeds.
        step: int64 ``[*S]`` per-row counters.
        size: normals per row.

    Examples:
        >>> a = hash_normal(torch.tensor([7, 8]), torch.tensor([0, 0]), 4)
        >>> b = hash_normal(torch.tensor([8]), torch.tensor([0]), 4)
        >>> torch.equal(a[1], b[0]), a.shape
        (True, torch.Size([2, 4]))
    """
    seed = seed.long()
    step = step.long()
    base = _splitmix64(_splitmix64(seed) + step * _STEP)  # [*S]
    half = (size + 1) // 2
    idx = torch.arange(2 * half, dtype=torch.long, device=seed.device)
    bits = _splitmix64(base.unsqueeze(-1) + idx * _GOLDEN)  # [*S, 2 * half]
    # 24 random bits -> a float32 uniform in (0, 1), never 0 (log below).
    u = (_srl(bits, 40).to(torch.float32) + 0.5) / float(1 << 24)
    u1, u2 = u[..., :half], u[..., half:]
    r = torch.sqrt(-2.0 * torch.log(u1))
    theta = 2.0 * torch.pi * u2
    z = torch.cat([r * torch.cos(theta), r * torch.sin(theta)], dim=-1)
    return z[..., :size]


def noise_dim(backbone: nn.Module) -> tuple[int, int]:
    """``(K, chunk * action_dim)`` of a backbone's action noise: its contract member ``action_noise_shape``."""
    k, flat = backbone.action_noise_shape
    return int(k), int(flat)


class EpisodeNoise(TensorDictModuleBase):
    """Writes per-episode-seeded action noise: env ``i`` at step ``t`` of episode ``e`` gets ``N(seed[i, e], t)``.

    Stateless: ``t`` is the env's step counter (a :class:`torchrl.envs.StepCounter`
    on the env) and ``e`` the episode index the env reports, so extra policy
    calls (a collector probing the policy's outputs) never shift the noise.

    Args:
        seeds: int64 ``[N, E]``: policy seed of the e-th episode of env i's list; or ``[E]`` when the
            envs share one list (:class:`~t3vf_rl.envs.queue.EpisodeQueue`: the id indexes it for every env).
        num_samples: K.
        flat_dim: ``chunk * action_dim``.
        episode_id_key: the env's episode index (into its own list; -1 past the list's end).
        step_count_key: the env's step counter within the episode.
        noise_key: where the noise is written.

    Examples:
        >>> from tensordict import TensorDict
        >>> noise = EpisodeNoise(torch.tensor([[11], [12]]), num_samples=2, flat_dim=3)
        >>> td = TensorDict({("t3vf", "episode_id"): torch.zeros(2, 1, dtype=torch.long),
        ...                  "step_count": torch.zeros(2, 1, dtype=torch.long)}, [2])
        >>> noise(td)["t3vf", "action_noise"].shape
        torch.Size([2, 2, 3])
    """

    def __init__(
        self,
        seeds: torch.Tensor,
        *,
        num_samples: int,
        flat_dim: int,
        episode_id_key: NestedKey = K.EPISODE_ID_KEY,
        step_count_key: NestedKey = "step_count",
        noise_key: NestedKey = ACTION_NOISE_KEY,
    ):
        super().__init__()
        seeds = torch.as_tensor(seeds, dtype=torch.long)
        if seeds.dim() not in (1, 2) or seeds.shape[-1] == 0:
            raise ValueError(f"seeds must be [num_envs, episodes_per_env] or [episodes] (shared); got shape "
                             f"{tuple(seeds.shape)}")
        self.num_samples = num_samples
        self.flat_dim = flat_dim
        self.episode_id_key = episode_id_key
        self.step_count_key = step_count_key
        self.noise_key = noise_key
        self.in_keys = [episode_id_key, step_count_key]
        self.out_keys = [noise_key]
        self.register_buffer("seeds", seeds)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        ids = tensordict.get(self.episode_id_key).reshape(-1).long()
        n = ids.shape[0]
        step = tensordict.get(self.step_count_key).reshape(n).long()
        # id -1 (an env past its list replaying its last episode): any seed will do, it is not counted.
        if self.seeds.dim() == 1:
            seed = self.seeds[ids.clamp(min=0)]
        else:
            seed = self.seeds.gather(1, ids.clamp(min=0).unsqueeze(1)).squeeze(1)
        z = hash_normal(seed, step, self.num_samples * self.flat_dim)
        tensordict.set(self.noise_key, z.reshape(n, self.num_samples, self.flat_dim))
        return tensordict


class SeededPolicy(TensorDictModuleBase):
    """``EpisodeNoise`` then the T3VF policy, with the noise handed to the backbone's sampler.

    Under a deterministic interaction type no noise is used (the backbone's mode).

    Args:
        noise: the :class:`EpisodeNoise` module.
        policy: the T3VF policy (``make_policy(backbone)``).
        backbone: the backbone inside ``policy``.
    """

    def __init__(self, noise: EpisodeNoise, policy: TensorDictModuleBase, backbone: nn.Module):
        super().__init__()
        self.noise = noise
        self.policy = policy
        self.backbone = backbone
        self.in_keys = list(dict.fromkeys([*noise.in_keys, *policy.in_keys]))
        self.out_keys = list(dict.fromkeys([*noise.out_keys, *policy.out_keys]))
        if not getattr(backbone, "reads_action_noise", False):
            raise TypeError(
                f"{type(backbone).__name__} does not read {ACTION_NOISE_KEY!r} "
                "(reads_action_noise=False): its sampling cannot be seeded per episode"
            )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        it = interaction_type()
        if it not in (None, InteractionType.RANDOM):
            return self.policy(tensordict)
        return self.policy(self.noise(tensordict))
