"""Test-time training: the per-slot query optimizer, the TTT trainer, the collector loop and their settings.

Names are imported on first use, so ``t3vf_rl.ttt.config`` (the torch-free
:class:`TTTConfig` and :class:`GateConfig` the command lines validate) loads
without torch; ``from t3vf_rl.ttt import TTTTrainer`` works as before.
"""

from t3vf_rl._lazy import lazy_getattr

#: Public name -> defining submodule (imported on first use: the settings stay torch-free for the CLI).
_EXPORTS = {
    "TTTConfig": "config", "GateConfig": "config", "OPTIMIZERS": "config", "RESET_POLICIES": "config",
    "SlotQueryOptimizer": "query_optimizer",
    "TTTTrainer": "trainer", "UpdateResult": "trainer",
    "EpisodeRecord": "loop", "EpisodeTracker": "loop", "run_ttt": "loop", "ttt_step": "loop",
}

__all__ = sorted(_EXPORTS)


__getattr__ = lazy_getattr(__name__, _EXPORTS, globals())
