"""What a suite's envs emit and take, declared without building one (checked against the checkpoint).

A suite (:class:`~t3vf_rl.eval.runner.TabletopSuite`,
:class:`~t3vf_rl.eval.suites.libero.LiberoSuite`, or a user's ``module:object``)
may carry a ``shapes`` attribute: the state and action sizes of its envs, the
image sides they can render and, for a suite that executes whole chunks, the
chunk length it needs. The evaluator compares them with the backbone's
contract members (``state_dim``, ``action_dim``, ``image_size``,
``chunk_size``) before any env is built
(:func:`~t3vf_rl.eval.fit.check_backbone_fits`), so a checkpoint trained for
another suite is refused in one line instead of failing inside the collector.

Torch-free: declaring it costs nothing.

Examples:
    >>> SuiteShapes(state_dim=8, action_dim=7, image_sizes=(16, None)).renders(64)
    True
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SuiteShapes"]


@dataclass(frozen=True)
class SuiteShapes:
    """The shapes of one suite's envs (``None``: anything goes).

    Attributes:
        state_dim: size of the float state at ``("observation", "state")``.
        action_dim: size of the action the env executes.
        image_sizes: ``(smallest, largest)`` square image side the envs render (``None``: no bound);
            the envs render at the backbone's ``image_size``.
        chunk_size: chunk length the suite executes (``None``: any; the evaluator executes the
            first step of each chunk and replans, so no suite here needs one).
        fits: what to pass instead when a checkpoint does not fit, e.g.
            ``"--checkpoint tabletop-perturbed"``.
    """

    state_dim: int | None = None
    action_dim: int | None = None
    image_sizes: tuple[int, int | None] = (1, None)
    chunk_size: int | None = None
    fits: str = ""

    def renders(self, side: int) -> bool:
        """Whether the envs can render square images of ``side`` pixels."""
        low, high = self.image_sizes
        return side >= low and (high is None or side <= high)
