"""Test-time training: the per-slot query optimizer, the TTT trainer and the collector loop."""

from t3vf_rl.ttt.loop import EpisodeRecord, EpisodeTracker, run_ttt
from t3vf_rl.ttt.query_optimizer import OPTIMIZERS, SlotQueryOptimizer
from t3vf_rl.ttt.trainer import RESET_POLICIES, TTTConfig, TTTTrainer, UpdateResult

__all__ = [
    "SlotQueryOptimizer",
    "OPTIMIZERS",
    "TTTConfig",
    "TTTTrainer",
    "UpdateResult",
    "RESET_POLICIES",
    "EpisodeRecord",
    "EpisodeTracker",
    "run_ttt",
]
