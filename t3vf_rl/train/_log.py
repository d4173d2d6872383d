"""The scalar log of a training run: ``metrics.csv`` always, TensorBoard when installed.

Examples:
    >>> import tempfile
    >>> tmp = tempfile.TemporaryDirectory()
    >>> log = MetricsLogger(Path(tmp.name), start_step=0, tensorboard=False)
    >>> log.log({"step": 1, "loss": 0.5})
    >>> (Path(tmp.name) / "metrics.csv").read_text().splitlines()[1]
    '1,0.5,,,,,'
    >>> log.close(); tmp.cleanup()
"""

from __future__ import annotations

import csv
import logging
from pathlib import Path

__all__ = ["MetricsLogger", "update_ema"]

logger = logging.getLogger(__name__)

def update_ema(ema: dict[str, float], info: dict[str, object]) -> None:
    """Fold one step's losses into the running averages ``ema`` (decay 0.98, in place; a key's first value starts it).

    Examples:
        >>> ema = {}
        >>> update_ema(ema, {"loss": 1.0}); update_ema(ema, {"loss": 0.0}); ema
        {'loss': 0.98}
    """
    for k, v in info.items():
        ema[k] = float(v) if k not in ema else 0.98 * ema[k] + 0.02 * float(v)


class MetricsLogger:
    """CSV (always) + TensorBoard (optional) scalar logger; resuming truncates rows past the resumed step."""

    META_FIELDS = ["loss_inner_image", "loss_outer_image", "loss_outer_image_base", "loss_outer_action",
                   "loss_outer_action_base", "loss_oracle_action", "grad_cosine", "inner_lr"]

    def __init__(self, run_dir: Path, start_step: int, tensorboard: bool, meta: bool = False):
        self.path = run_dir / "metrics.csv"
        self.fields = ["step", "loss", "loss_image", "loss_action", "lr", "grad_norm", "elapsed_s"]
        if meta:
            self.fields[-1:-1] = self.META_FIELDS
        rows = []
        if self.path.exists() and start_step > 0:
            with open(self.path) as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= start_step]
        with open(self.path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields)
            w.writeheader()
            w.writerows(rows)
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(run_dir / "tensorboard"), purge_step=start_step or None)
            except ImportError:
                logger.info("tensorboard is not installed (pip install 't3vf-rl[logging]'); CSV only")

    def log(self, row: dict[str, float]) -> None:
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields).writerow({k: row.get(k, "") for k in self.fields})
        if self.tb is not None:
            for k, v in row.items():
                if k != "step":
                    self.tb.add_scalar(f"train/{k}", v, int(row["step"]))

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
