"""Per-episode noise: identical for an episode whatever runs beside it, and handed to the reference sampler."""

import torch
from tensordict import TensorDict

from t3vf_rl import keys as K
from t3vf_rl.eval.seeding import (
    ACTION_NOISE_KEY,
    EpisodeNoise,
    SeededPolicy,
    hash_normal,
    noise_dim,
)


def test_hash_normal_is_row_independent_and_standard():
    seeds = torch.arange(2000)
    z = hash_normal(seeds, torch.full_like(seeds, 3), 16)
    assert abs(float(z.mean())) < 0.02 and abs(float(z.std()) - 1) < 0.02
    alone = hash_normal(seeds[5:6], torch.tensor([3]), 16)
    # bitwise across batch sizes by construction: integer hashing, then element-wise float ops only (no
    # matmul or reduction), each element computed by the same function in any layout on every CPU
    assert torch.equal(alone[0], z[5])
    assert not torch.equal(hash_normal(seeds[5:6], torch.tensor([4]), 16), alone)


def _td(ids, steps):
    return TensorDict({K.EPISODE_ID_KEY: torch.tensor(ids).reshape(-1, 1),
                       "step_count": torch.tensor(steps).reshape(-1, 1)}, [len(ids)])


def test_episode_noise_depends_only_on_episode_and_step():
    # env 0 runs episodes with seeds (7, 8); env 1 runs (9, 7): seed 7 at step 2 must match
    noise = EpisodeNoise(torch.tensor([[7, 8], [9, 7]]), num_samples=3, flat_dim=4)
    out = noise(_td([0, 1], [2, 2])).get(ACTION_NOISE_KEY)
    assert out.shape == (2, 3, 4)
    assert torch.equal(out[0], out[1])  # element-wise (hash_normal): bitwise across rows, see above
    single = EpisodeNoise(torch.tensor([[7]]), num_samples=3, flat_dim=4)(_td([0], [2])).get(ACTION_NOISE_KEY)
    assert torch.equal(single[0], out[0])
    # past the list's end (id -1) it still produces noise
    assert noise(_td([-1, 0], [0, 0])).get(ACTION_NOISE_KEY).isfinite().all()


def test_seeded_policy_feeds_the_reference_action_head():
    from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig
    from t3vf_rl.ttt.recipe import make_policy

    torch.manual_seed(0)
    model = ReferenceVF(ReferenceVFConfig.tiny(num_slots=2)).eval()
    k, flat = noise_dim(model)
    assert (k, flat) == (model.num_samples, model.config.chunk_size * model.config.action_dim)
    policy = SeededPolicy(EpisodeNoise(torch.tensor([[5], [5]]), num_samples=k, flat_dim=flat),
                          make_policy(model), model)
    size = model.config.image_size
    obs = TensorDict({
        K.IMAGE_KEY: torch.randint(0, 255, (1, 3, size, size), dtype=torch.uint8).expand(2, -1, -1, -1).clone(),
        K.STATE_KEY: torch.zeros(2, model.config.state_dim),
        K.INSTRUCTION_TOKENS_KEY: torch.ones(2, model.config.max_instruction_length, dtype=torch.long),
        K.SLOT_KEY: torch.tensor([0, 1]),
        K.EPISODE_ID_KEY: torch.zeros(2, 1, dtype=torch.long),
        "step_count": torch.zeros(2, 1, dtype=torch.long),
    }, [2])
    a = policy(obs.clone()).get(K.ACTION_SAMPLES_KEY)
    torch.manual_seed(123)  # the global RNG no longer matters
    b = policy(obs.clone()).get(K.ACTION_SAMPLES_KEY)
    assert torch.equal(a, b)  # the same call on the same data twice: bitwise
    # same episode seed, same inputs -> same samples; but rows 0 and 1 of one batched matmul may round
    # differently on some CPUs (MKL's AVX2 kernels): torch's float32 tolerance (rtol 1.3e-6, atol 1e-5)
    torch.testing.assert_close(a[0], a[1])
    assert a[0].std(0).sum() > 0  # still K distinct samples
    assert not torch.equal(a, policy.policy(obs.clone()).get(K.ACTION_SAMPLES_KEY))  # noise is read from the key
