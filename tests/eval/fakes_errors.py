"""Checkpoints that raise a user error (exit code 2) at load time or in the rollout (the Ray tests).

``actor_*`` variants raise only inside a Ray actor, so under ``--backend ray``
the error comes from a worker while the driver loads the checkpoint fine.
"""

from __future__ import annotations

from eval.fakes import tiny_backbone

#: The message every loader below raises.
MESSAGE = "fake checkpoint: weights for a 9-D state, this suite has 4 (use another --checkpoint)"


def _in_ray_actor() -> bool:
    import sys

    if "ray" not in sys.modules:
        return False
    import ray

    return ray.is_initialized() and ray.get_runtime_context().get_actor_id() is not None


def checkpoint_error_backbone():
    """Raises ``CheckpointError`` wherever it is loaded."""
    from t3vf_rl.modules.checkpoint import CheckpointError

    raise CheckpointError(MESSAGE)


def actor_checkpoint_error_backbone():
    """``tiny_backbone()`` in the driver; ``CheckpointError`` in a Ray worker."""
    if _in_ray_actor():
        checkpoint_error_backbone()
    return tiny_backbone()


class _FixedK(type(tiny_backbone())):
    def set_num_samples(self, num_samples: int) -> None:
        raise ValueError(f"K is fixed at {self.num_samples}")


def fixed_k_backbone():
    """A backbone that cannot change K: ``--num-samples 3`` is a ``ConfigError`` where the rollout starts."""
    return _FixedK(num_slots=1, num_samples=5, seed=0)
