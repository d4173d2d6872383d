"""t3vf_rl: test-time training for Visual-Foresight VLA models (T3VF) on TorchRL."""

from t3vf_rl import keys

__version__ = "0.1.0"
__all__ = ["keys", "__version__"]
