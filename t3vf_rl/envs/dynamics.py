"""Dynamics shifts: per-episode actuation errors that no single frame shows.

The seven visual dimensions of :mod:`~t3vf_rl.envs.perturbations` change what
the camera sees, so the current frame already tells a policy what is
different. A *dynamics* shift changes what a command does instead: the first
frame of a shifted episode is pixel-identical to the clean episode of the
same seed, and only the episode's own pairs ``(o_t, a_t, o_{t+n})`` reveal the
shift once the robot moves. This is the setting where per-episode test-time
adaptation must help (issue 17).

Each shift acts on the xyz part of the commanded action (after the env's
``[-1, 1]`` clipping, before the mocap target is computed) as an affine map

    ``a' = g * R(theta) @ a + b``    (the gripper command ``a[3]`` is untouched)

and three dimensions each switch on one term:

========== ==================================================================
gain       ``g = (1 + 0.12 m) ** s``, ``s = +-1`` drawn per episode: the arm
           moves 1.12x / 0.89x (L1) to 1.6x / 0.63x (L5) of what it is told
           (a mis-scaled controller or a payload). Log-symmetric, so a slow
           arm is exactly as far off as a fast one and the expert can still
           reach every target within the horizon (``g = 1 - 0.12 m`` would
           leave 0.37x of the speed at L5, a shift about time, not control).
bias       ``b = 0.05 m * (cos phi, sin phi, 0)`` action units (1.25 mm of
           drift per 10 Hz step per unit of ``m``; L5: 6 mm per step), ``phi``
           uniform per episode: a constant xy drift (an offset in the
           velocity command) that moves the hand even when the policy holds
           still, so it slides off a block while the fingers close.
rotation   ``R`` rotates xy by ``theta = +-9 deg * m`` (L5: 45 deg) about z: a
           camera-robot calibration error, the arm moves where it is told
           but in a turned frame, so straight approaches become spirals.
========== ==================================================================

Why these three: each is invisible in any one frame, each is revealed by
one or two steps of motion (the attained displacement beside the command),
they cover the three ways a linear actuation error can go wrong (scale,
offset, direction), and each has an exact inverse, so the shift-aware expert
(:meth:`DynamicsShift.compensate`) keeps every task solvable. Latency and
friction/mass were left out: latency breaks the one-step relation the
expert's waypoints rely on, and a friction change only shows in contact, so
most pairs of an episode would not reveal it.

Magnitudes follow the suite's scheme: level ``L`` draws ``m ~ U(L - 0.25,
L + 0.25)`` in the eval pool and ``m ~ U(L - 0.75, L - 0.25)`` in the train
pool, from a generator of its own seeded by CRC32 of ``(seed, dimension,
"magnitude", level, pool)``; the choices (sign, direction) come from a
generator seeded by ``(seed, dimension, pool)``, so a higher level is the same
shift, only larger, and ``"camera+gain"`` gives each dimension the draw it
has alone. Signs and directions are drawn from the same ranges in both pools
(a model trained on the train pool must see both a fast and a slow arm);
train and eval differ by magnitude only.

Examples:
    >>> shift = sample_dynamics(7, ("gain",), 3, "eval")
    >>> round(shift.gain, 3), shift.bias, shift.rotation_deg
    (0.742, (0.0, 0.0, 0.0), 0.0)
    >>> import numpy as np
    >>> a = np.array([0.5, 0.0, 0.0, 1.0])
    >>> shift.apply(shift.compensate(a)).round(6).tolist()
    [0.5, 0.0, 0.0, 1.0]
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "DYNAMICS_DIMENSIONS",
    "DynamicsShift",
    "sample_dynamics",
    "GAIN_PER_LEVEL",
    "BIAS_PER_LEVEL",
    "ROTATION_DEG_PER_LEVEL",
]

#: The dynamics dimensions (a second family beside the seven visual ones).
DYNAMICS_DIMENSIONS: tuple[str, ...] = ("gain", "bias", "rotation")
#: Per unit of magnitude ``m``: gain factor step, bias (action units), rotation (degrees).
GAIN_PER_LEVEL: float = 0.12
BIAS_PER_LEVEL: float = 0.05
ROTATION_DEG_PER_LEVEL: float = 9.0


@dataclass(frozen=True)
class DynamicsShift:
    """The affine actuation map ``a'[:3] = gain * R(rotation) @ a[:3] + bias`` of one episode.

    Attributes:
        gain: scale of the commanded displacement (1: none).
        bias: constant drift added to every command, action units (xyz).
        rotation_deg: rotation of the commanded xy displacement about z, degrees.

    Examples:
        >>> import numpy as np
        >>> s = DynamicsShift(rotation_deg=90.0)
        >>> s.apply(np.array([1.0, 0.0, 0.0, -1.0])).round(6).tolist()
        [0.0, 1.0, 0.0, -1.0]
    """

    gain: float = 1.0
    bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_deg: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gain) and self.gain > 0):
            raise ValueError(f"gain must be a finite positive float, got {self.gain!r}.")
        if len(self.bias) != 3 or not all(math.isfinite(b) and abs(b) < 1.0 for b in self.bias):
            raise ValueError(f"bias must be 3 finite floats in (-1, 1), got {self.bias!r}.")
        if not math.isfinite(self.rotation_deg):
            raise ValueError(f"rotation_deg must be finite, got {self.rotation_deg!r}.")

    @property
    def matrix(self) -> np.ndarray:
        """The ``[3, 3]`` linear part ``gain * R_z(rotation)``."""
        t = math.radians(self.rotation_deg)
        c, s = math.cos(t), math.sin(t)
        return self.gain * np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def apply(self, action: np.ndarray) -> np.ndarray:
        """What the arm does with the command ``action`` (``[4]``, already clipped): a new array.

        The xyz result may leave ``[-1, 1]`` (a gain above 1 moves the arm
        further than any clean command can); the env's workspace box and
        lag limit still bound the mocap target.
        """
        a = np.asarray(action, dtype=np.float64)
        out = a.copy()
        out[:3] = self.matrix @ a[:3] + np.asarray(self.bias)
        return out

    def compensate(self, action: np.ndarray) -> np.ndarray:
        """The command in ``[-1, 1]`` whose shifted motion is ``action``'s, or the most of it a command can get.

        Solves ``apply(c)[:3] = t * action[:3]`` for the largest ``t`` in
        ``[0, 1]`` that keeps ``c`` in the box, so the attained motion keeps
        the intended *direction* when the exact inverse would need a command
        beyond ``[-1, 1]`` (a slow arm at full speed, a bias against the
        motion); per-axis clipping would turn it instead. The gripper
        command passes through. Returns float32 like the expert.

        Examples:
            >>> import numpy as np
            >>> s = DynamicsShift(gain=0.5)
            >>> s.compensate(np.array([1.0, 0.5, 0.0, 1.0])).tolist()  # half of the motion is reachable
            [1.0, 0.5, 0.0, 1.0]
        """
        a = np.asarray(action, dtype=np.float64)
        inv = np.linalg.inv(self.matrix)
        u, v = inv @ a[:3], inv @ np.asarray(self.bias)  # c(t) = t u - v
        # per axis -1 <= t u_i - v_i <= 1; t = 0 (hold still: c = -v) is feasible when |v_i| <= 1
        t = 1.0
        for ui, vi in zip(u, v, strict=True):
            if abs(ui) > 1e-12:
                t = min(t, (1.0 + math.copysign(1.0, ui) * vi) / abs(ui))
        t = max(t, 0.0)
        c = np.clip(t * u - v, -1.0, 1.0)  # exact already; clip only rounding
        return np.array([*c, a[3]], dtype=np.float32)


# ----------------------------------------------------------------------------- sampling
def _crc(s: str) -> int:
    return zlib.crc32(s.encode())


def _rng(seed: int, *parts: object) -> np.random.Generator:
    # the formula of perturbations._rng: (seed, CRC32 of each part), never Python's salted hash
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, *(_crc(str(p)) for p in parts)])


def _magnitude(level: int, pool: str, rng: np.random.Generator) -> float:
    lo = level - 0.25 if pool == "eval" else level - 0.75
    return float(rng.uniform(lo, lo + 0.5))


def sample_dynamics(
    seed: int, dimensions: Sequence[str], level: int, pool: str
) -> DynamicsShift | None:
    """The episode's shift for the dynamics dimensions among ``dimensions`` (``None`` if there are none).

    Args:
        seed: the episode seed.
        dimensions: the episode's dimensions (visual ones are ignored here).
        level: 1-5.
        pool: ``"train"`` or ``"eval"`` (magnitude interval, see the module doc).

    Examples:
        >>> sample_dynamics(0, ("camera",), 3, "eval") is None
        True
        >>> s = sample_dynamics(0, ("rotation", "bias"), 5, "eval")
        >>> round(abs(s.rotation_deg)), round(float(np.hypot(*s.bias[:2])), 3)
        (43, 0.243)
    """
    dyn = [d for d in dimensions if d in DYNAMICS_DIMENSIONS]
    if not dyn:
        return None
    gain, bias, rot = 1.0, (0.0, 0.0, 0.0), 0.0
    for dim in dyn:
        choice = _rng(seed, dim, pool)
        m = _magnitude(level, pool, _rng(seed, dim, "magnitude", level, pool))
        if dim == "gain":
            gain = (1.0 + GAIN_PER_LEVEL * m) ** (1.0 if choice.random() < 0.5 else -1.0)
        elif dim == "bias":
            phi = choice.uniform(0.0, 2 * math.pi)
            r = BIAS_PER_LEVEL * m
            bias = (r * math.cos(phi), r * math.sin(phi), 0.0)
        elif dim == "rotation":
            rot = (1.0 if choice.random() < 0.5 else -1.0) * ROTATION_DEG_PER_LEVEL * m
    return DynamicsShift(gain=gain, bias=bias, rotation_deg=rot)
