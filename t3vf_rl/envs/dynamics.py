"""Dynamics shifts: per-episode actuation errors that no single frame shows.

The seven visual dimensions of :mod:`~t3vf_rl.envs.perturbations` change what
the camera sees, so the current frame already tells a policy what is
different. A *dynamics* shift changes what a command does instead: the first
frame of a shifted episode is pixel-identical to the clean episode of the
same seed, and only the episode's own pairs ``(o_t, a_t, o_{t+n})`` reveal the
shift once the robot moves. This is the setting where per-episode test-time
adaptation must help (issue 17).

A shift acts on the xyz part of the commanded action in ``TabletopSim.step``
(after the env's ``[-1, 1]`` clipping, before the mocap target is computed):
the affine map ``a' = g * R(theta) @ a + b``, then a delay line
(:class:`DelayLine`); the gripper command ``a[3]`` is untouched. Four
dimensions each switch on one term (``m`` ~ level):

========== ==================================================================
bias       ``b = 0.05 m * (cos phi, sin phi, 0)`` action units (1.25 mm of
           drift per 10 Hz step per unit of ``m``; L5: 6 mm per step), ``phi``
           uniform per episode: a constant xy drift (an offset in the
           velocity command) that moves the hand even when the policy holds
           still, so it slides off a block while the fingers close.
rotation   ``R`` rotates xy by ``theta = +-9 deg * m`` (L5: 45 deg) about z: a
           camera-robot calibration error, the arm moves where it is told
           but in a turned frame, so straight approaches become spirals.
latency    the motion of a command comes ``0.5 m`` control steps late (L5:
           2.5 steps, 250 ms at 10 Hz; a fractional delay splits the motion
           over two steps): a slow controller or a network hop, under which
           a policy that re-plans from the current frame overshoots.
gain       the commanded xyz displacement is scaled by ``g = 1 + 0.6 m`` (L1:
           1.6x, L5: 4.0x): an arm whose controller has the wrong units or
           velocity scale. A closed-loop controller that closes a fraction
           ``k`` of the remaining distance per step overshoots once
           ``g k > 1`` and oscillates without converging once ``g k > 2``.
========== ==================================================================

Why these four: each is invisible in any one frame, each is revealed by
one or two steps of motion (the attained displacement beside the command),
they are four different ways an actuation can go wrong (offset, direction,
timing, scale), and each has an exact remedy the scripted expert can apply
(:func:`t3vf_rl.envs.experts.shift_aware_expert_action`: invert the affine map, plan from the
hand's position once the commands in flight have acted), so every task stays
solvable. **Only latency and gain defeat a closed loop that does not know
them**: the scripted expert sending its intended, uncompensated command
still succeeds under every bias and every rotation of the sets (it
re-plans from the state it reaches), while under latency (levels 3-5) and a
gain of 3x or more it overshoots and fails (``docs/envs.md``). ``gain``
was added for that reason (issue 17: a shift where adaptation must matter,
beside ``bias``, whose room the oracle did not show). A first gain design
(``(1 + 0.12 m)^{+-1}``, then ``(1 + 0.3 m)^{+-1}``, up to 2.4x / 0.42x at
L5) was dropped, because the closed-loop policies absorb a slow arm and a
gain up to ~2.5x (``tabletop-perturbed`` lost 6 points at L5): only gains
above 1, and large, are kept. Friction/mass change only contact, so most of
an episode's pairs would not reveal them.

Magnitudes follow the suite's scheme: level ``L`` draws ``m ~ U(L - 0.25,
L + 0.25)`` in the eval pool and ``m ~ U(L - 0.75, L - 0.25)`` in the train
pool, from a generator of its own seeded by CRC32 of ``(seed, dimension,
"magnitude", level, pool)``; the choices (sign, direction) come from a
generator seeded by ``(seed, dimension, pool)``, so a higher level is the same
shift, only larger, and ``"camera+bias"`` gives each dimension the draw it
has alone. Signs and directions are drawn from the same ranges in both pools
(a model trained on the train pool must see both turns); train and eval
differ by magnitude only.

Examples:
    >>> shift = sample_dynamics(7, ("rotation",), 3, "eval")
    >>> round(shift.rotation_deg, 1), shift.bias, shift.delay
    (29.2, (0.0, 0.0, 0.0), 0.0)
    >>> import numpy as np
    >>> a = np.array([0.5, 0.0, 0.0, 1.0])
    >>> (shift.apply(shift.compensate(a)).round(6) + 0.0).tolist()  # + 0.0: no -0.0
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
    "BIAS_PER_LEVEL",
    "ROTATION_DEG_PER_LEVEL",
    "LATENCY_STEPS_PER_LEVEL",
    "GAIN_PER_LEVEL",
    "DelayLine",
    "delay_line",
]

#: The dynamics dimensions (a second family beside the seven visual ones).
DYNAMICS_DIMENSIONS: tuple[str, ...] = ("bias", "rotation", "latency", "gain")
#: Per unit of magnitude ``m``: bias (action units), rotation (degrees), latency (control steps),
#: gain (``g = 1 + GAIN_PER_LEVEL m``).
BIAS_PER_LEVEL: float = 0.05
ROTATION_DEG_PER_LEVEL: float = 9.0
LATENCY_STEPS_PER_LEVEL: float = 0.5
GAIN_PER_LEVEL: float = 0.6
#: Longest accepted delay, control steps (the delay line's buffer length follows from it).
MAX_DELAY: float = 10.0


@dataclass(frozen=True)
class DynamicsShift:
    """One episode's actuation: the affine map ``gain * R(rotation) @ a[:3] + bias``, acting ``delay`` steps late.

    Attributes:
        gain: scale of the commanded displacement (1: none).
        bias: constant drift added to every command, action units (xyz).
        rotation_deg: rotation of the commanded xy displacement about z, degrees.
        delay: control steps between a command and its motion; a fractional
            delay splits the motion over two steps (:class:`DelayLine`). The
            gripper command is never delayed.

    Examples:
        >>> import numpy as np
        >>> s = DynamicsShift(rotation_deg=90.0)
        >>> s.apply(np.array([1.0, 0.0, 0.0, -1.0])).round(6).tolist()
        [0.0, 1.0, 0.0, -1.0]
    """

    gain: float = 1.0
    bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_deg: float = 0.0
    delay: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gain) and self.gain > 0):
            raise ValueError(f"gain must be a finite positive float, got {self.gain!r}.")
        if len(self.bias) != 3 or not all(math.isfinite(b) and abs(b) < 1.0 for b in self.bias):
            raise ValueError(f"bias must be 3 finite floats in (-1, 1), got {self.bias!r}.")
        if not math.isfinite(self.rotation_deg):
            raise ValueError(f"rotation_deg must be finite, got {self.rotation_deg!r}.")
        if not (math.isfinite(self.delay) and 0.0 <= self.delay <= MAX_DELAY):
            raise ValueError(f"delay must be in [0, {MAX_DELAY}] control steps, got {self.delay!r}.")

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


class DelayLine:
    """The motion commands wait ``delay`` control steps: ``k = floor(delay)`` whole steps, then a split.

    With ``delay = k + f`` the displacement executed at step ``t`` is
    ``(1 - f) c_{t-k} + f c_{t-k-1}`` (commands before the episode are 0), so
    the whole of every command is executed, ``delay`` steps late on average.

    Examples:
        >>> import numpy as np
        >>> line = DelayLine(1.5)
        >>> [float(line.push(np.array([1.0, 0, 0]))[0]) for _ in range(4)]
        [0.0, 0.5, 1.0, 1.0]
        >>> float(line.pending()[0])  # the last command and half of the one before are on the way
        1.5
    """

    def __init__(self, delay: float) -> None:
        if not (math.isfinite(delay) and 0.0 <= delay <= MAX_DELAY):
            raise ValueError(f"delay must be in [0, {MAX_DELAY}] control steps, got {delay!r}.")
        self.k = int(math.floor(delay))
        self.f = float(delay) - self.k
        self._buf = [np.zeros(3) for _ in range(self.k + 2)]  # oldest first; the last is the newest command

    def push(self, command: np.ndarray) -> np.ndarray:
        """Queue this step's (mapped) xyz command; returns the displacement executed this step."""
        self._buf = [*self._buf[1:], np.asarray(command, dtype=np.float64).copy()]
        k, f = self.k, self.f
        return (1.0 - f) * self._buf[-1 - k] + f * self._buf[-2 - k]

    def pending(self) -> np.ndarray:
        """The displacement already commanded but not executed yet (what the shift-aware expert looks ahead by)."""
        out = sum((self._buf[-1 - j] for j in range(self.k)), np.zeros(3))
        return out + self.f * self._buf[-1 - self.k]


def delay_line(shift: DynamicsShift | None) -> DelayLine | None:
    """A fresh :class:`DelayLine` for an episode with a delay, else ``None`` (the env's reset calls it)."""
    return DelayLine(shift.delay) if shift is not None and shift.delay > 0 else None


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
    bias, rot, delay, gain = (0.0, 0.0, 0.0), 0.0, 0.0, 1.0
    for dim in dyn:
        choice = _rng(seed, dim, pool)
        m = _magnitude(level, pool, _rng(seed, dim, "magnitude", level, pool))
        if dim == "bias":
            phi = choice.uniform(0.0, 2 * math.pi)
            r = BIAS_PER_LEVEL * m
            bias = (r * math.cos(phi), r * math.sin(phi), 0.0)
        elif dim == "rotation":
            rot = (1.0 if choice.random() < 0.5 else -1.0) * ROTATION_DEG_PER_LEVEL * m
        elif dim == "latency":
            delay = LATENCY_STEPS_PER_LEVEL * m  # nothing to choose: only the magnitude
        elif dim == "gain":
            gain = 1.0 + GAIN_PER_LEVEL * m  # only above 1: a slow arm is absorbed by re-planning
    return DynamicsShift(gain=gain, bias=bias, rotation_deg=rot, delay=delay)
