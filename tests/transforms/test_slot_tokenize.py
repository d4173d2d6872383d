"""AdaptationSlot and TokenizeInstruction: contract tests."""

import pytest
import torch
from mocks import CountingVLAEnv
from tensordict import TensorDict
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from t3vf_rl import keys as K
from t3vf_rl.modules.tokenizer import ByteTokenizer
from t3vf_rl.transforms import AdaptationSlot, TokenizeInstruction


def test_slots_per_env_and_shared():
    env = TransformedEnv(SerialEnv(3, CountingVLAEnv), AdaptationSlot(3))
    check_env_specs(env)
    assert env.reset()[K.SLOT_KEY].tolist() == [0, 1, 2]
    shared = TransformedEnv(SerialEnv(3, CountingVLAEnv), AdaptationSlot(3, shared=True))
    assert shared.rollout(2)[K.SLOT_KEY].tolist() == [[0, 0]] * 3


def test_tokens_follow_the_episode_instruction_across_partial_resets():
    n = 2
    base = SerialEnv(n, [lambda: CountingVLAEnv(lengths=[2]), lambda: CountingVLAEnv(lengths=[3])])
    env = TransformedEnv(base, Compose(TokenizeInstruction(n), AdaptationSlot(n)))
    check_env_specs(env)
    roll = env.rollout(7, break_when_any_done=False)
    tok = ByteTokenizer()
    for i in range(n):
        for t in range(7):
            text = roll[i][t]["language_instruction"]
            assert tok.decode(roll[i][t][K.INSTRUCTION_TOKENS_KEY][None])[0] == text.lower()


def test_single_env_and_no_env_call():
    check_env_specs(TransformedEnv(CountingVLAEnv(), TokenizeInstruction()))
    from tensordict import NonTensorStack

    td = TensorDict({"language_instruction": NonTensorStack("ab", "c")}, [2])
    out = TokenizeInstruction(2, tokenizer=ByteTokenizer(4))(td)
    assert out[K.INSTRUCTION_TOKENS_KEY].tolist() == [[99, 100, 1, 0], [101, 1, 0, 0]]


def test_unseen_words_and_errors():
    tok = ByteTokenizer(8)
    assert tok.decode(tok(["zørk"]))[0] == "zørk"
    with pytest.raises(ValueError, match="max_length=1"):
        ByteTokenizer(1)
    with pytest.raises(ValueError, match="num_envs=0"):
        AdaptationSlot(0)
    with pytest.raises(ValueError, match="num_envs=3"):
        AdaptationSlot(3)(TensorDict({}, [2]))


def test_state_dict_round_trip():
    t = TokenizeInstruction(2)
    t.tokens.fill_(5)
    u = TokenizeInstruction(2)
    u.load_state_dict(t.state_dict())
    assert torch.equal(u.tokens, t.tokens)
