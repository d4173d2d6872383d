"""Re-export of :class:`t3vf_rl.tokenizer.ByteTokenizer` (its old home; kept importable)."""

from t3vf_rl.tokenizer import ByteTokenizer

__all__ = ["ByteTokenizer"]
