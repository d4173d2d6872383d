"""Plots of an evaluation run (matplotlib, imported lazily: ``pip install 't3vf-rl[plots]'``)."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from t3vf_rl.eval.report import METHOD_LABELS, summarize

__all__ = ["plot_success_by_dimension", "plot_adaptation", "plot_efficiency", "write_plots"]

logger = logging.getLogger(__name__)


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")  # files only; never needs a display
        import matplotlib.pyplot as plt
    except ImportError:
        logger.warning("plots need matplotlib: pip install 't3vf-rl[plots]'")
        return None
    return plt


def plot_success_by_dimension(records: Sequence[Mapping[str, Any]], path: str | Path) -> Path | None:
    """Grouped bars: success % per dimension (+ Avg) and method, with 95% Wilson intervals."""
    plt = _pyplot()
    if plt is None:
        return None
    s = summarize(records)
    cols = list(s["dimensions"]) + ["avg"]
    methods = s["methods"]
    width = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(1.2 + 1.1 * len(cols), 3.6))
    for i, m in enumerate(methods):
        rates = [s["rates"][m][c] for c in cols]
        y = [100 * r["rate"] if r["n"] else 0 for r in rates]
        err = [[100 * (r["rate"] - r["low"]) if r["n"] else 0 for r in rates],
               [100 * (r["high"] - r["rate"]) if r["n"] else 0 for r in rates]]
        xs = [j + (i - (len(methods) - 1) / 2) * width for j in range(len(cols))]
        ax.bar(xs, y, width, yerr=err, capsize=2, label=METHOD_LABELS.get(m, m))
    ax.set_xticks(range(len(cols)), [c.capitalize() if c != "avg" else "Avg" for c in cols], rotation=20)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    ax.set_title("Success by dimension (95% Wilson CI)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_adaptation(records: Sequence[Mapping[str, Any]], path: str | Path) -> Path | None:
    """Per-episode gate accept rate and number of query updates, one panel each, per method."""
    plt = _pyplot()
    if plt is None:
        return None
    methods = list(dict.fromkeys(r["method"] for r in records))
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for m in methods:
        rs = sorted((r for r in records if r["method"] == m), key=lambda r: r["index"])
        xs = list(range(len(rs)))
        axes[0].plot(xs, [r["accept_rate"] for r in rs], ".", ms=3, label=METHOD_LABELS.get(m, m))
        axes[1].plot(xs, [r["updates"] for r in rs], ".", ms=3, label=METHOD_LABELS.get(m, m))
    axes[0].set(title="Gate accept rate per episode", xlabel="episode", ylabel="accepted steps / steps")
    axes[1].set(title="Query updates per episode", xlabel="episode", ylabel="updates")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_plots(records: Sequence[Mapping[str, Any]], directory: str | Path) -> list[Path]:
    """Both plots into ``directory``; returns the files written (none without matplotlib)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    out = [plot_success_by_dimension(records, directory / "success_by_dimension.png"),
           plot_adaptation(records, directory / "adaptation.png")]
    return [p for p in out if p is not None]


def plot_efficiency(eff: Mapping[str, Mapping[str, float]], path: str | Path) -> Path | None:
    """Bars of time per episode relative to base (the paper's efficiency figure)."""
    plt = _pyplot()
    if plt is None:
        return None
    methods = list(eff)
    ratios = [eff[m].get("ratio", float("nan")) for m in methods]
    fig, ax = plt.subplots(figsize=(1.5 + 1.1 * len(methods), 3.2))
    bars = ax.bar([METHOD_LABELS.get(m, m) for m in methods], ratios, color=["#888888", "#d98c3f", "#3f7fd9"][: len(methods)])
    for b, r, m in zip(bars, ratios, methods, strict=True):
        ax.text(b.get_x() + b.get_width() / 2, r, f"{r:.2f}×\n{eff[m]['time_per_episode']:.2f} s", ha="center",
                va="bottom", fontsize=8)
    ax.axhline(1.0, color="k", lw=0.5)
    ax.set_ylabel("time per episode / base")
    ax.set_ylim(0, max(r for r in ratios if r == r) * 1.3 if any(r == r for r in ratios) else 2)
    ax.set_title("Efficiency (interleaved, same episodes)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
