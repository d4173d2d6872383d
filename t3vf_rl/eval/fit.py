"""Does the checkpoint fit the suite? Checked before any env is built, refused in one line.

A checkpoint trained for one suite and evaluated on another (the tabletop
model's 4-D state on LIBERO's 8-D one) used to fail only at the collector's
first step, with a long traceback from inside the model. The suite declares
its shapes cheaply (:class:`~t3vf_rl.envs.shapes.SuiteShapes`, no env built);
:func:`check_backbone_fits` compares them with the backbone's contract members
and raises a :class:`ConfigError` naming both shapes and what to pass instead.
A suite without ``shapes`` (a user's own) is not checked.

Examples:
    >>> import sys; sys.path.insert(0, "tests")
    >>> from mocks import TinyBackbone
    >>> from t3vf_rl.envs.shapes import SuiteShapes
    >>> class Suite:
    ...     name = "wide"
    ...     shapes = SuiteShapes(action_dim=7, fits="--checkpoint wide-model")
    >>> check_backbone_fits(Suite(), TinyBackbone(action_dim=2), checkpoint="tiny")
    Traceback (most recent call last):
    ...
    t3vf_rl.validation.ConfigError: --checkpoint: 'tiny' does not fit suite 'wide': action 2-D, the suite's is 7-D; pass a backbone sized for it: --checkpoint wide-model
"""

from __future__ import annotations

from typing import Any

from t3vf_rl.validation import ConfigError

__all__ = ["check_backbone_fits", "mismatches", "DEFAULT_IMAGE_SIZE"]

#: Side the evaluator renders at for a backbone that reads any size (``image_size`` None).
DEFAULT_IMAGE_SIZE: int = 64


def mismatches(shapes: Any, backbone: Any) -> list[str]:
    """What of ``backbone`` (its contract members) does not fit ``shapes``, one phrase each."""
    out = []
    state = getattr(backbone, "state_dim", None)  # optional contract member (None: not declared)
    if shapes.state_dim is not None and state is not None and int(state) != shapes.state_dim:
        out.append(f"state {int(state)}-D, the suite's is {shapes.state_dim}-D")
    action = getattr(backbone, "action_dim", None)
    if shapes.action_dim is not None and action is not None and int(action) != shapes.action_dim:
        out.append(f"action {int(action)}-D, the suite's is {shapes.action_dim}-D")
    size = getattr(backbone, "image_size", None)
    side = DEFAULT_IMAGE_SIZE if size is None else int(size)
    if not shapes.renders(side):
        low, high = shapes.image_sizes
        bound = f"{low}..{high}" if high is not None else f">= {low}"
        out.append(f"image {side}x{side}, the suite renders sides {bound}")
    chunk = getattr(backbone, "chunk_size", None)
    if shapes.chunk_size is not None and chunk is not None and int(chunk) != shapes.chunk_size:
        out.append(f"action chunk {int(chunk)}, the suite executes chunks of {shapes.chunk_size}")
    return out


def check_backbone_fits(suite: Any, backbone: Any, *, checkpoint: str, arg: str = "--checkpoint") -> None:
    """Raise :class:`ConfigError` if ``backbone`` cannot drive ``suite``'s envs (``suite.shapes``, if declared)."""
    shapes = getattr(suite, "shapes", None)
    if shapes is None:
        return
    bad = mismatches(shapes, backbone)
    if bad:
        hint = (f"pass a backbone sized for it: {shapes.fits}" if shapes.fits
                else "pass a checkpoint with the suite's shapes")
        raise ConfigError(f"{arg}: {checkpoint!r} does not fit suite {getattr(suite, 'name', suite)!r}: "
                          f"{'; '.join(bad)}; {hint}")
