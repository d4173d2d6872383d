"""Aggregation of per-episode diagnostics into the diagnose.json cells, the markdown report and plots."""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Mapping, Sequence
from pathlib import Path
from typing import Any

from t3vf_rl.eval.stats import Z95, mcnemar_exact, rate

__all__ = ["mean_ci", "auc_within", "aggregate_cell", "markdown_report", "write_plots"]


def mean_ci(values: Sequence[float | None]) -> dict[str, Any]:
    """Mean, normal-approximation 95% interval (mean ± 1.96 s/√n) and count of the non-missing values.

    Examples:
        >>> r = mean_ci([1.0, 2.0, 3.0, None])
        >>> r["mean"], r["n"], [round(x, 3) for x in r["ci"]]
        (2.0, 3, [0.868, 3.132])
    """
    xs = [float(v) for v in values if v is not None and math.isfinite(v)]
    n = len(xs)
    if n == 0:
        return {"mean": None, "ci": None, "n": 0}
    m = sum(xs) / n
    if n < 2:
        return {"mean": m, "ci": None, "n": 1}
    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / (n - 1))
    half = Z95 * sd / math.sqrt(n)
    return {"mean": m, "ci": [m - half, m + half], "n": n}


def auc_within(items: Sequence[tuple[Hashable, float | None, bool]]) -> dict[str, Any]:
    """AUC of a score for failure, counting only (failed, succeeded) pairs of the same stratum.

    ``items``: ``(stratum, score, failed)``. A failed episode scoring higher than a
    succeeded one of the same stratum is concordant (ties count 1/2). The 95%
    interval is Hanley & McNeil's with the failures and successes of the strata used.

    Examples:
        >>> auc_within([(1, 0.9, True), (1, 0.1, False), (2, 0.2, True), (2, 0.5, False)])["auc"]
        0.5
    """
    strata: dict[Hashable, tuple[list[float], list[float]]] = {}
    for key, score, failed in items:
        if score is None or not math.isfinite(score):
            continue
        pos, neg = strata.setdefault(key, ([], []))
        (pos if failed else neg).append(score)
    concordant = pairs = 0.0
    n1 = n2 = 0
    for pos, neg in strata.values():
        if not pos or not neg:
            continue
        n1 += len(pos)
        n2 += len(neg)
        for p in pos:
            for q in neg:
                concordant += 1.0 if p > q else 0.5 if p == q else 0.0
        pairs += len(pos) * len(neg)
    if pairs == 0:
        return {"auc": None, "ci": None, "failed": n1, "succeeded": n2, "pairs": 0}
    a = concordant / pairs
    q1, q2 = a / (2 - a), 2 * a * a / (1 + a)
    var = (a * (1 - a) + (n1 - 1) * (q1 - a * a) + (n2 - 1) * (q2 - a * a)) / (n1 * n2)
    half = Z95 * math.sqrt(max(var, 0.0))
    return {"auc": a, "ci": [max(0.0, a - half), min(1.0, a + half)], "failed": n1, "succeeded": n2,
            "pairs": int(pairs)}


def _flips(rows: Sequence[Mapping[str, Any]], field: str) -> tuple[int | None, int | None, float | None]:
    paired = [(r["base_success"], r[field]) for r in rows if r.get(field) is not None]
    if not paired:
        return None, None, None
    gained = sum(1 for b, m in paired if m and not b)
    lost = sum(1 for b, m in paired if b and not m)
    return gained, lost, mcnemar_exact(gained, lost)


def aggregate_cell(rows: Sequence[Mapping[str, Any]], ks: Sequence[int],
                   stratum: Callable[[Mapping[str, Any]], Hashable]) -> dict[str, Any]:
    """One diagnose.json cell (a dimension, a level or overall) from its per-episode rows.

    The issue's schema fields come first, as scalars; intervals and counts follow under ``*_ci`` /
    ``*_n`` / extra keys.
    """
    gain = {str(k): mean_ci([r["gain_replay"].get(k) for r in rows]) for k in ks}
    closed = {str(k): mean_ci([r["gain_closed"].get(k) for r in rows]) for k in ks}
    shift = mean_ci([r["action_shift"] for r in rows])
    noise = mean_ci([r["noise_shift"] for r in rows])
    gained, lost, p = _flips(rows, "method_success")
    o_gained, o_lost, o_p = _flips(rows, "oracle_success")
    auc = auc_within([(stratum(r), r["early_error"], not r["base_success"]) for r in rows])
    fraction = None
    if o_gained is not None and gained is not None and o_gained - o_lost > 0:
        fraction = (gained - lost) / (o_gained - o_lost)
    cell: dict[str, Any] = {
        "heldout_gain": {k: v["mean"] for k, v in gain.items()},
        "episodes": len(rows),
        "action_shift": shift["mean"],
        "noise_shift": noise["mean"],
        "gained": gained,
        "lost": lost,
        "auc_within_level": auc["auc"],
        "oracle_gained": o_gained,
        "oracle_lost": o_lost,
        # --- intervals, counts and the rest
        "heldout_gain_ci": {k: v["ci"] for k, v in gain.items()},
        "heldout_gain_n": {k: v["n"] for k, v in gain.items()},
        "heldout_gain_closed_loop": {k: v["mean"] for k, v in closed.items()},
        "heldout_gain_closed_loop_ci": {k: v["ci"] for k, v in closed.items()},
        "heldout_gain_closed_loop_n": {k: v["n"] for k, v in closed.items()},
        "action_shift_ci": shift["ci"],
        "noise_shift_ci": noise["ci"],
        "shift_episodes": shift["n"],
        "flips_p": p,
        "base_success": rate([r["base_success"] for r in rows]).to_dict(),
        "method_success": rate([r["method_success"] for r in rows]).to_dict(),
        "auc_within_level_ci": auc["ci"],
        "auc_failed": auc["failed"],
        "auc_succeeded": auc["succeeded"],
        "oracle_p": o_p,
        "oracle_success": (rate([r["oracle_success"] for r in rows]).to_dict()
                           if o_gained is not None else None),
        "limg_fraction_of_oracle": fraction,
    }
    return cell


def _pct(x: float | None, signed: bool = True) -> str:
    if x is None:
        return "n/a"
    return f"{100 * x:+.1f}%" if signed else f"{100 * x:.1f}%"


def _ci_pct(ci: Sequence[float] | None) -> str:
    return "" if not ci else f" [{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}]"


def _num(x: float | None, spec: str = ".3f") -> str:
    return "n/a" if x is None else format(x, spec)


def _p(p: float | None) -> str:
    return "" if p is None else f" (p={p:.2g})"


def _sources(table: Mapping[str, Any]) -> str:
    from t3vf_rl.eval.ttt_settings import describe_ttt_settings

    return describe_ttt_settings(dict(table))


def markdown_report(result: Mapping[str, Any], quality_table: str) -> str:
    """``diagnose.md``: the per-dimension tables of a diagnose.json dict."""
    ks = list(result["overall"]["heldout_gain"])
    cells = list(result["per_dimension"].items()) + [("overall", result["overall"])]
    cfg = result.get("config", {})
    lines = [
        f"# Adaptation diagnosis: `{result['checkpoint']}` on `{result['split']}`",
        "",
        f"Method `{result['method']}` (group `{cfg.get('group')}`, optimizer `{cfg.get('optimizer')}`, "
        f"B={cfg.get('batch_size')}, lr={cfg.get('lr')}, "
        f"n={cfg.get('gap')}); {result['overall']['episodes']} episodes, paired with the base policy "
        "(same episodes, same per-episode action noise). 95% intervals in brackets."
        + (f" Test-time settings and their sources: {_sources(result['ttt_settings'])}." if result.get("ttt_settings")
           else ""),
        "",
        "## Held-out foresight gain 1 − L_adapted / L_checkpoint",
        "",
        "On the pairs after the k-th update (input step ≥ the step the update is first used). "
        "*Replay*: test-time training re-run on the base trajectory; *closed loop*: the method's own run.",
        "",
        "| dimension | episodes | " + " | ".join(f"k={k} replay" for k in ks) + " | "
        + " | ".join(f"k={k} closed loop" for k in ks) + " |",
        "|" + "---|" * (2 + 2 * len(ks)),
    ]
    for name, c in cells:
        rep = [f"{_pct(c['heldout_gain'][k])}{_ci_pct(c['heldout_gain_ci'][k])} (n={c['heldout_gain_n'][k]})"
               for k in ks]
        clo = [f"{_pct(c['heldout_gain_closed_loop'][k])} (n={c['heldout_gain_closed_loop_n'][k]})" for k in ks]
        lines.append(f"| {name} | {c['episodes']} | " + " | ".join(rep) + " | " + " | ".join(clo) + " |")
    lines += [
        "",
        "## Actions and outcomes",
        "",
        "Action shift: mean ‖Δā‖₂ of the executed action on the "
        f"{cfg.get('shift_steps')} steps after update k (k = {', '.join(ks)}), replayed on the base trajectory; noise shift: "
        "the same actions under another noise seed. Flips: the method vs base (exact McNemar p). "
        "Oracle: the same group and schedule adapted with the expert's action labels. AUC: early checkpoint "
        "foresight error vs failure, within a level.",
        "",
        "| dimension | base success | action shift | noise shift | gained / lost | oracle gained / lost "
        "| L_img ÷ oracle | AUC within level |",
        "|" + "---|" * 8,
    ]
    for name, c in cells:
        b = c["base_success"]
        auc = c["auc_within_level"]
        auc_s = "n/a" if auc is None else f"{auc:.2f} [{c['auc_within_level_ci'][0]:.2f}, " \
                                          f"{c['auc_within_level_ci'][1]:.2f}]"
        og = "n/a" if c["oracle_gained"] is None else f"+{c['oracle_gained']} / −{c['oracle_lost']}{_p(c['oracle_p'])}"
        lines.append(
            f"| {name} | {_pct(b['rate'], False)} ({b['successes']}/{b['n']}) | {_num(c['action_shift'])} "
            f"| {_num(c['noise_shift'])} | +{c['gained']} / −{c['lost']}{_p(c['flips_p'])} | {og} | "
            f"{_num(c['limg_fraction_of_oracle'], '.2f')} | {auc_s} |"
        )
    per_level = result.get("per_level") or {}
    if per_level:
        lines += ["", "## Per level", "",
                  "| dimension | level | episodes | base success | " + " | ".join(f"gain k={k}" for k in ks)
                  + " | gained / lost | oracle gained / lost |",
                  "|" + "---|" * (6 + len(ks))]
        for dim, levels in per_level.items():
            for level, c in levels.items():
                b = c["base_success"]
                og = "n/a" if c["oracle_gained"] is None else f"+{c['oracle_gained']} / −{c['oracle_lost']}"
                gains = [f"{_pct(c['heldout_gain'][k])} (n={c['heldout_gain_n'][k]})" for k in ks]
                lines.append(f"| {dim} | {level} | {c['episodes']} | {b['successes']}/{b['n']} | "
                             + " | ".join(gains) + f" | +{c['gained']} / −{c['lost']} | {og} |")
    lines += ["", "## Foresight quality on changing pixels (checkpoint, base trajectories)", "",
              "MSE per pixel and channel on the pixels that change between o_t and o_{t+n} "
              f"(channel-mean change > {cfg.get('change_threshold')}); ratios > 1: the foresight beats the baseline.",
              "", quality_table, ""]
    return "\n".join(lines)


def write_plots(result: Mapping[str, Any], directory: str | Path) -> list[Path]:
    """``heldout_gain.png`` (gain vs k per dimension) and ``flips.png`` (gained/lost, method and oracle)."""
    from t3vf_rl.eval.plots import _pyplot

    plt = _pyplot()
    if plt is None:
        return []
    out_dir = Path(directory)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    ks = list(result["overall"]["heldout_gain"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, field, title in ((axes[0], "heldout_gain", "replayed on base trajectory"),
                             (axes[1], "heldout_gain_closed_loop", "closed loop")):
        for name, c in list(result["per_dimension"].items()) + [("overall", result["overall"])]:
            ys = [c[field][k] for k in ks]
            xs = [int(k) for k, y in zip(ks, ys, strict=True) if y is not None]
            ys = [100 * y for y in ys if y is not None]
            ax.plot(xs, ys, marker="o", label=name, linewidth=2.5 if name == "overall" else 1.2)
            if name == "overall":  # later k: fewer (longer) episodes reach it
                counts = c[field + "_n"]
                for x, y in zip(xs, ys, strict=True):
                    ax.annotate(f"n={counts[str(x)]}", (x, y), textcoords="offset points", xytext=(4, -10),
                                fontsize=7)
        ax.axhline(0, color="black", linewidth=0.8)
        ax.set_xticks([int(k) for k in ks], [str(k) for k in ks])
        ax.set_xlabel("update k")
        ax.set_title(title)
    axes[0].set_ylabel("held-out gain 1 - L_adapted/L_checkpoint (%)")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    paths.append(out_dir / "heldout_gain.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    names = list(result["per_dimension"]) + ["overall"]
    cells = [result["per_dimension"][n] if n != "overall" else result["overall"] for n in names]
    fig, ax = plt.subplots(figsize=(max(6, len(names) * 1.1), 3.6))
    x = list(range(len(names)))
    w = 0.2
    series = [("gained", "method gained", "tab:green"), ("lost", "method lost", "tab:red"),
              ("oracle_gained", "oracle gained", "darkgreen"), ("oracle_lost", "oracle lost", "darkred")]
    for i, (field, label, color) in enumerate(series):
        ax.bar([xi + (i - 1.5) * w for xi in x], [c[field] or 0 for c in cells], w, label=label, color=color)
    ax.set_xticks(x, names, rotation=20)
    ax.set_ylabel("episodes flipped vs base")
    ax.legend(fontsize=7)
    fig.tight_layout()
    paths.append(out_dir / "flips.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
