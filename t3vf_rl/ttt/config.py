"""The test-time settings: the update rule (:class:`TTTConfig`) and the gate (:class:`GateConfig`), no torch.

Both are plain dataclasses; ``validate()`` checks every value and raises
:class:`~t3vf_rl.validation.ConfigError` naming the command-line option, the
value and what is expected, so ``t3vf-rl eval`` (whose
:class:`~t3vf_rl.eval.config.EvalConfig` takes its defaults, choices and range
checks from here) refuses a bad value before importing torch. The torch side
(:class:`~t3vf_rl.ttt.TTTTrainer`, :class:`~t3vf_rl.ttt.SlotQueryOptimizer`,
:func:`~t3vf_rl.ttt.recipe.make_t3vf_env`) reads the same classes and choices.

Examples:
    >>> TTTConfig(lr=0.5, optimizer="nsgd").validate().optimizer
    'nsgd'
    >>> TTTConfig(lr=50.0).validate()
    Traceback (most recent call last):
    ...
    t3vf_rl.validation.ConfigError: --lr: got 50.0; expected a finite number > 0 and <= 10 (a learning rate)
    >>> GateConfig(rho=1.5).validate()
    Traceback (most recent call last):
    ...
    t3vf_rl.validation.ConfigError: --rho: got 1.5; expected a quantile in the open interval (0, 1)
"""

from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import Literal

from t3vf_rl.validation import ConfigError, check_choice, check_float, check_int

__all__ = [
    "TTTConfig",
    "GateConfig",
    "OPTIMIZERS",
    "RESET_POLICIES",
    "CONTINUAL_POLICIES",
    "GATE_MODES",
    "INTERPOLATIONS",
    "DEFAULT_GROUP",
    "MAX_LR",
    "MAX_WEIGHT_DECAY",
]

#: Update rules of :class:`~t3vf_rl.ttt.SlotQueryOptimizer` (``nsgd``: normalised SGD, ttt-meta's inner step).
OptimizerName = Literal["adam", "adamw", "sgd", "nsgd"]
OPTIMIZERS: tuple[str, ...] = typing.get_args(OptimizerName)
#: ``episode``: the paper; ``never``: continual; ``anchor``: continual, pulled back toward q0 at every episode end;
#: ``deferred``: ``anchor`` whose carried offset waits for the next episode's first update (ours, both).
ResetPolicy = Literal["episode", "never", "anchor", "deferred"]
RESET_POLICIES: tuple[str, ...] = typing.get_args(ResetPolicy)
#: Reset policies that carry q from one episode into the next (continual adaptation).
CONTINUAL_POLICIES: tuple[str, ...] = ("never", "anchor", "deferred")
#: Modes of :class:`~t3vf_rl.transforms.RollingQuantileGate` and the quantile interpolations it accepts
#: (the transform sits below this layer and keeps its own copy; ``tests/test_hardening_cli.py`` ties them).
GATE_MODES: tuple[str, ...] = ("rolling", "history", "fixed", "off")
INTERPOLATIONS: tuple[str, ...] = ("linear", "lower", "higher", "midpoint", "nearest")
#: The group adapted by default: the paper's image queries (``t3vf_rl.modules.contract.DEFAULT_GROUP``,
#: which imports torch; the same test ties the two).
DEFAULT_GROUP: str = "image_queries"
#: Largest accepted learning rate / weight decay: beyond, one Adam step moves q by more than any
#: activation scale of the backbones and the next forward overflows.
MAX_LR: float = 10.0
MAX_WEIGHT_DECAY: float = 10.0


@dataclass
class TTTConfig:
    """Hyperparameters of the test-time update (defaults: the paper's B=4).

    Construction refuses what no update can run with (sizes below 1, an
    unknown reset policy, an anchor carry outside [0, 1)); :meth:`validate`
    adds the command line's bounds (a learning rate in (0, 10], a weight decay
    in [0, 10], a known optimizer), which a library caller may step outside
    of on purpose (e.g. to provoke an overflow).

    Examples:
        >>> TTTConfig(batch_size=0)
        Traceback (most recent call last):
        ...
        t3vf_rl.validation.ConfigError: --batch-size: got 0; expected an integer >= 1
    """

    batch_size: int = 4
    """B: accepted pairs per update (per slot)."""
    lr: float = 5e-2
    """Learning rate of the query optimizer."""
    optimizer: OptimizerName = "adam"
    """Query optimizer."""
    weight_decay: float = 0.0
    """Weight decay (AdamW: decoupled). The official code uses AdamW's default 1e-2 on all embeddings."""
    grad_steps: int = 1
    """Gradient steps per update on the same B pairs (the paper: 1)."""
    group: str = DEFAULT_GROUP
    """Adapted parameter group (the paper: the image queries)."""
    reset_policy: ResetPolicy = "episode"
    """``episode``: restore q and clear optimizer state at every episode end (the paper); ``never``: continual;
    ``anchor``: continual but bounded: at every episode end ``q <- q0 + anchor_carry (q - q0)`` (our addition);
    ``deferred``: the same carried offset, but each episode starts at q0 exactly and the offset joins q
    just before the episode's first update (our addition: an episode the gate never updates runs exactly
    as under ``episode``)."""
    anchor_carry: float = 0.25
    """``anchor``, ``deferred``: fraction of q's offset from the checkpoint's q0 carried into the next episode, in [0, 1).
    0.25 was chosen on validation dimensions (noise, robot: mean delta +1.0 points against 0.5's -1.0;
    ``docs/adaptation.md`` section 7); 0 is the paper's per-episode reset."""
    max_drift: float | None = None
    """Largest RMS per coordinate of ``q - q0`` a slot may reach in an episode (ours; ``None``: unbounded, the
    paper). After every step a slot further from the checkpoint's q0 is pulled back radially onto that ball
    (projected gradient descent). Why: a meta-trained checkpoint was trained for q within ``grad_steps`` inner
    steps of q0 (nsgd moves ``lr`` per coordinate per step, whatever the gradient's size); the paper's
    schedule makes several updates per episode, and past that region the coupling of q to the actions was
    never trained. ``docs/adaptation.md`` section 10 chooses it on validation."""
    max_updates: int | None = None
    """Most updates a slot takes per episode (ours; ``None``: no limit, the paper). Later ready batches are
    dropped and q stays as it is until the episode ends. Why: ttt-meta trains the inner step on an episode's
    *early* pairs only (B of them, ``grad_steps`` steps); an update from late pairs (a grasp, a hold) is a
    regime the coupling of q to the actions never saw. ``docs/adaptation.md`` section 10."""
    min_loss: float | None = None
    """A surprise test, once per episode (ours; ``None``: none, the paper): a slot whose *first* ready batch has
    L_TTT below this (under q0) takes no update until its episode ends; otherwise it adapts as without the
    test. Why: pairs the model predicts as well as on clean episodes carry no shift to adapt to, and an update
    on them only moves q; the threshold is a quantile of that first-batch loss on clean validation episodes
    (``docs/adaptation.md`` section 10)."""
    capacity: int = 16
    """Pairs a slot may hold before an update must drain it (the loop drains every step, so B + 1 suffice)."""

    def __post_init__(self) -> None:
        self._check_rule()

    def _check_rule(self) -> None:
        """What construction refuses (a ``ConfigError`` is a ``ValueError``, as before)."""
        for name in ("batch_size", "grad_steps", "capacity"):
            check_int(f"--{name.replace('_', '-')}", getattr(self, name), min=1)
        check_choice("--reset-policy", self.reset_policy, RESET_POLICIES)
        check_float("--anchor-carry", self.anchor_carry, min=0.0)
        if self.max_updates is not None:
            check_int("--max-updates", self.max_updates, min=1)
        if self.min_loss is not None:
            check_float("--min-loss", self.min_loss, min=0.0, what=" (an image loss L_TTT, which is >= 0)")
        if self.max_drift is not None:
            check_float("--max-drift", self.max_drift, min=0.0, min_open=True,
                        what=" (an RMS distance of q from the checkpoint's q0)")
        if self.anchor_carry >= 1.0:
            raise ConfigError(f"--anchor-carry: got {self.anchor_carry}; expected a fraction in [0, 1) "
                              "(1 is --reset-policy never)")

    def validate(self) -> TTTConfig:
        """Check every value; errors name the option (``--lr``, ``--batch-size``, ...). Imports no torch."""
        check_choice("--optimizer", self.optimizer, OPTIMIZERS)
        self._check_rule()
        check_float("--lr", self.lr, min=0.0, min_open=True, max=MAX_LR, what=" (a learning rate)")
        check_float("--weight-decay", self.weight_decay, min=0.0, max=MAX_WEIGHT_DECAY)
        if not isinstance(self.group, str) or not self.group:
            raise ConfigError(f"--group: got {self.group!r}; expected the name of a parameter group")
        return self


@dataclass
class GateConfig:
    """Arguments of :class:`~t3vf_rl.transforms.RollingQuantileGate` (paper defaults).

    Examples:
        >>> GateConfig(mode="history").validate().window
        10
    """

    mode: str = "rolling"
    """``rolling`` (paper), ``history`` (official code), ``fixed`` or ``off``."""
    window: int = 10
    """|V|."""
    rho: float | None = None
    """Quantile (None: 0.3 for rolling, 0.7 for history)."""
    warmup: int = 10
    """``history``: accept-all steps at episode start."""
    threshold: float | None = None
    """``fixed``: tau."""
    interpolation: str = "linear"

    def validate(self) -> GateConfig:
        """Check every value; errors name the ``t3vf-rl eval`` option (``threshold`` is ``--fixed-threshold``).

        Imports no torch.
        """
        check_choice("--gate-mode", self.mode, GATE_MODES)
        check_int("--window", self.window, min=1)
        check_int("--warmup", self.warmup, min=0)
        rho = self.rho
        if rho is not None and (isinstance(rho, bool) or not isinstance(rho, (int, float)) or not 0.0 < rho < 1.0):
            raise ConfigError(f"--rho: got {rho!r}; expected a quantile in the open interval (0, 1)")
        if self.threshold is not None:
            check_float("--fixed-threshold", self.threshold, min=0.0,
                        what=" (a threshold on the action variance sigma^2, which is >= 0)")
        elif self.mode == "fixed":
            raise ConfigError("--fixed-threshold: the fixed gate needs a threshold tau; got none")
        check_choice("interpolation", self.interpolation, INTERPOLATIONS)
        return self
