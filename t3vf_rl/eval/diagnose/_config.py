"""The diagnosis config: the evaluation's options (TTT hyperparameters included) plus what to measure."""

from __future__ import annotations

from dataclasses import dataclass

from t3vf_rl._fields import choice_field
from t3vf_rl.eval.config import ConfigError, EvalConfig, check_choice

__all__ = ["DiagnoseConfig", "DIAGNOSE_METHODS", "EXCLUDED_OPTIONS"]

#: Adapting methods the diagnosis can examine (ttt: unfiltered, t3vf: the gated one).
DIAGNOSE_METHODS: tuple[str, ...] = ("ttt", "t3vf")
#: EvalConfig fields that mean nothing here (no command-line option).
EXCLUDED_OPTIONS: tuple[str, ...] = ("methods", "fixed_threshold", "chunk", "videos", "overlap", "assignment",
                                     "env_processes")
#: Upper bound of ``--updates`` (versions kept per episode; bounded by the episode length anyway).
MAX_UPDATES = 200


@dataclass
class DiagnoseConfig(EvalConfig):
    """Adaptation diagnostics: held-out foresight gain, action shift, outcome flips, AUC, oracle ceiling."""

    split: str = "validation-perturbed"
    """Episode set (never an eval* split: the diagnosis is used to choose hyperparameters)."""
    method: str = choice_field(DIAGNOSE_METHODS, "ttt")
    """Adapting method examined: ttt (unfiltered) or t3vf (the gate of --gate-mode)."""
    updates: tuple[int, ...] = (1, 2, 5, 10)
    """k: held-out foresight gain and action shift after the k-th update of an episode."""
    early_steps: int = 12
    """Pairs (from the episode start) whose mean checkpoint L_img is the 'early foresight error' of the AUC."""
    shift_steps: int = 8
    """Steps after each examined update on which the action shift (and the noise shift) is measured."""
    change_threshold: float = 0.05
    """Foresight quality: a pixel changes when its channel-mean |o_{t+n} - o_t| (in [0, 1]) exceeds this."""
    oracle: bool = True
    """Run the oracle ceiling (needs a suite with expert_actions and a backbone with action_loss)."""
    output_dir: str = ""
    """Output directory (empty: runs/diagnose-<checkpoint>-<split>-<time>); existing files are overwritten."""

    def validate(self) -> DiagnoseConfig:
        """Every check of :meth:`EvalConfig.validate`, then the diagnosis' own; imports no torch."""
        super().validate()  # --backend ray: needs ray, refuses --reset-policy never (shard-dependent)
        if self.split.startswith("eval"):
            raise ConfigError(
                f"--split: got {self.split!r}; the diagnosis chooses hyperparameters, so it refuses the "
                "eval* splits (use a validation split, e.g. 'validation-perturbed')"
            )
        check_choice("--method", self.method, DIAGNOSE_METHODS)
        self.updates = tuple(sorted({int(k) for k in self.updates}))
        if not self.updates:
            raise ConfigError("--updates: needs at least one k")
        for k in self.updates:
            if not 1 <= k <= MAX_UPDATES:
                raise ConfigError(f"--updates: got {k}; expected integers in 1..{MAX_UPDATES}")
        for name in ("early_steps", "shift_steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')}: got {getattr(self, name)}; expected an integer >= 1")
        if not 0.0 < self.change_threshold < 1.0:
            raise ConfigError(f"--change-threshold: got {self.change_threshold}; expected a value in (0, 1)")
        return self
