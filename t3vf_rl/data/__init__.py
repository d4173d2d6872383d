"""Replay data of T3VF: the predicted-attained pair buffer."""

from t3vf_rl.data.pair_buffer import PairBuffer

__all__ = ["PairBuffer"]
