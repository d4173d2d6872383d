"""Tables in the paper's layout (markdown, JSON, CSV) from per-episode records.

* :func:`success_table` — Table 1's layout: one row per method, one column per
  dimension plus ``Avg``, then a Δ row per method vs ``base`` with the exact
  McNemar p-value of the paired difference. Every rate carries its 95% Wilson
  interval. ``Avg`` pools all episodes (equal to the mean over dimensions when
  the cells are equally sized, as in the shipped eval set).
* :func:`ablation_table` — Table 2's layout (TTT / Var. filter / Adap. buffer).
* :func:`efficiency_table` — time per episode as a ratio to base.
* :func:`eval_info` — ``eval_info.json``: LeRobot's own keys (``per_episode``,
  ``aggregated``, ``per_task``, ``per_group``, ``overall``) beside ours
  (per method: overall, per dimension, level, task; paired tests).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from typing import Any

from t3vf_rl.eval.stats import aggregate, paired_test, rate, wilson_interval

__all__ = [
    "DIMENSION_ORDER",
    "summarize",
    "oracle_share",
    "success_table",
    "ablation_table",
    "efficiency",
    "efficiency_table",
    "eval_info",
    "LEROBOT_07_KEYS",
    "lerobot_view",
    "rows_to_csv",
]

#: Column order of Table 1 (the paper's), the dynamics table's, then anything else in order of appearance.
DIMENSION_ORDER: tuple[str, ...] = ("robot", "language", "noise", "layout", "background", "camera", "light",
                                    "bias", "rotation", "latency", "gain")
METHOD_LABELS: dict[str, str] = {"base": "Base", "ttt": "TTT", "ttt-fixed": "TTT + fixed filter",
                                 "t3vf": "T3VF", "oracle": "Oracle"}


def _dims(records: Sequence[Mapping[str, Any]]) -> list[str]:
    seen = list(dict.fromkeys(r["dimension"] for r in records))
    return [d for d in DIMENSION_ORDER if d in seen] + [d for d in seen if d not in DIMENSION_ORDER]


def _methods(records: Sequence[Mapping[str, Any]]) -> list[str]:
    seen = list(dict.fromkeys(r["method"] for r in records))
    order = [m for m in METHOD_LABELS if m in seen]
    return order + [m for m in seen if m not in order]


def _success(records, method: str, dim: str | None = None) -> dict[str, bool]:
    return {r["key"]: bool(r["success"]) for r in records
            if r["method"] == method and (dim is None or r["dimension"] == dim)}


def summarize(records: Sequence[Mapping[str, Any]], *, baseline: str = "base") -> dict[str, Any]:
    """Rates per method x dimension (+ ``avg``) and paired tests of every method vs ``baseline``.

    Returns:
        ``{"dimensions": [...], "methods": [...], "rates": {method: {dim|"avg": Rate dict}},
        "deltas": {method: {dim|"avg": PairedTest dict}}}``.

    Examples:
        >>> recs = [{"method": m, "key": str(i), "dimension": "light", "success": s}
        ...         for i in range(4) for m, s in (("base", i < 1), ("t3vf", i < 3))]
        >>> s = summarize(recs)
        >>> s["rates"]["t3vf"]["light"]["rate"], s["deltas"]["t3vf"]["avg"]["only_b"]
        (0.75, 2)
    """
    dims = _dims(records)
    methods = _methods(records)
    rates: dict[str, dict[str, Any]] = {}
    deltas: dict[str, dict[str, Any]] = {}
    for m in methods:
        rates[m] = {d: rate(_success(records, m, d).values()).to_dict() for d in dims}
        rates[m]["avg"] = rate(_success(records, m).values()).to_dict()
        if m != baseline and baseline in methods:
            deltas[m] = {d: paired_test(_success(records, baseline, d), _success(records, m, d)).to_dict()
                         for d in dims}
            deltas[m]["avg"] = paired_test(_success(records, baseline), _success(records, m)).to_dict()
    return {"dimensions": dims, "methods": methods, "rates": rates, "deltas": deltas, "baseline": baseline}


def oracle_share(summary: Mapping[str, Any], method: str = "t3vf") -> dict[str, float | None]:
    """``Δ method / Δ oracle`` (vs the baseline) per dimension and ``avg``; ``None`` where the oracle gains nothing.

    Examples:
        >>> recs = [{"method": m, "key": str(i), "dimension": "bias", "success": s}
        ...         for i in range(4) for m, s in (("base", i < 1), ("t3vf", i < 2), ("oracle", i < 3))]
        >>> oracle_share(summarize(recs))
        {'bias': 0.5, 'avg': 0.5}
    """
    deltas = summary["deltas"]
    if method not in deltas or "oracle" not in deltas:
        return {}
    out: dict[str, float | None] = {}
    for d, test in deltas["oracle"].items():
        gain = test["delta"] if test["n"] else 0.0
        out[d] = round(deltas[method][d]["delta"] / gain, 4) if gain > 0 else None
    return out


def _pct(r: Mapping[str, Any], ci: bool = True) -> str:
    if not r["n"]:
        return "–"
    s = f"{100 * r['rate']:.1f}"
    return f"{s} [{100 * r['low']:.1f}, {100 * r['high']:.1f}]" if ci else s


def _delta(t: Mapping[str, Any]) -> str:
    if not t["n"]:
        return "–"
    return f"**{100 * t['delta']:+.1f}** (p={t['p_value']:.2g})"


def _markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def success_table(summary: Mapping[str, Any], *, setting: str | None = None, ci: bool = True) -> str:
    """Markdown of Table 1's layout: methods x (dimensions + Avg), a Δ row per method vs base.

    Cells: success % with its 95% Wilson interval; Δ rows: percentage points and the
    exact McNemar p-value on the paired episodes.
    """
    dims = list(summary["dimensions"]) + ["avg"]
    header = (["Setting"] if setting else []) + ["Model"] + [d.capitalize() if d != "avg" else "Avg" for d in dims]
    rows = []
    for m in summary["methods"]:
        rows.append(([setting] if setting else []) + [METHOD_LABELS.get(m, m)]
                    + [_pct(summary["rates"][m][d], ci) for d in dims])
    for m, tests in summary["deltas"].items():
        label = "Δ" if len(summary["deltas"]) == 1 else f"Δ {METHOD_LABELS.get(m, m)}"
        rows.append(([setting] if setting else []) + [label] + [_delta(tests[d]) for d in dims])
    return _markdown(header, rows)


#: Table 2's rows: (method, TTT, Var. filter, Adap. buffer).
ABLATION_ROWS: tuple[tuple[str, bool, bool, bool], ...] = (
    ("base", False, False, False), ("ttt", True, False, False),
    ("ttt-fixed", True, True, False), ("t3vf", True, True, True),
)


def ablation_table(records: Sequence[Mapping[str, Any]], *, dimension: str = "robot") -> tuple[str, list[dict]]:
    """Markdown + rows of Table 2 on ``dimension``: success with CI and Δ vs base (McNemar)."""
    recs = [r for r in records if r["dimension"] == dimension]
    base = _success(recs, "base")
    rows, out = [], []
    mark = {True: "✓", False: "✗"}
    for m, ttt, filt, buf in ABLATION_ROWS:
        s = _success(recs, m)
        if not s:
            continue
        r = rate(s.values()).to_dict()
        t = paired_test(base, s).to_dict() if m != "base" and base else None
        rows.append([mark[ttt], mark[filt], mark[buf], _pct(r), _delta(t) if t else ""])
        out.append({"method": m, "ttt": ttt, "var_filter": filt, "adaptive_buffer": buf, "success": r,
                    "delta_vs_base": t})
    return _markdown(["TTT", "Var. Filter", "Adap. Buffer", "Success Rate", "Δ vs base"], rows), out


def efficiency(records: Sequence[Mapping[str, Any]], *, methods: Sequence[str] = ("base", "ttt", "t3vf"),
               dimension: str | None = "robot", baseline: str = "base") -> dict[str, dict[str, float]]:
    """Mean time per episode (and per step, and update share) of each method, and its ratio to ``baseline``.

    Only episodes every listed method ran are used (the same episodes).
    """
    recs = [r for r in records if dimension is None or r["dimension"] == dimension]
    present = [m for m in methods if any(r["method"] == m for r in recs)]
    keys = None
    for m in present:
        ks = {r["key"] for r in recs if r["method"] == m}
        keys = ks if keys is None else keys & ks
    out: dict[str, dict[str, float]] = {}
    for m in present:
        rs = [r for r in recs if r["method"] == m and r["key"] in keys]
        n = len(rs)
        wall = sum(r["wall_time"] for r in rs)
        steps = sum(r["steps"] for r in rs)
        upd = sum(r.get("update_time") or 0.0 for r in rs)
        out[m] = {"episodes": n, "time_per_episode": wall / n if n else math.nan,
                  "time_per_step": wall / steps if steps else math.nan,
                  "update_share": upd / wall if wall else math.nan,
                  "updates_per_episode": sum(r["updates"] for r in rs) / n if n else math.nan,
                  # updates refused as non-finite (q kept as before; absent in runs older than the field)
                  "skipped_per_episode": sum(r.get("skipped_updates") or 0 for r in rs) / n if n else math.nan}
    if baseline in out:
        for m in out:
            b = out[baseline]
            out[m]["ratio"] = out[m]["time_per_episode"] / b["time_per_episode"]
            out[m]["ratio_per_step"] = out[m]["time_per_step"] / b["time_per_step"]
    return out


def efficiency_table(eff: Mapping[str, Mapping[str, float]]) -> str:
    """Markdown of :func:`efficiency`."""
    rows = [[METHOD_LABELS.get(m, m), str(int(e["episodes"])), f"{e['time_per_episode']:.2f}",
             f"{1000 * e['time_per_step']:.1f}", f"{e.get('ratio', math.nan):.2f}×",
             f"{e.get('ratio_per_step', math.nan):.2f}×", f"{e['updates_per_episode']:.1f}",
             f"{e.get('skipped_per_episode', 0.0):.1f}"]
            for m, e in eff.items()]
    return _markdown(["Method", "Episodes", "s / episode", "ms / step", "× base (episode)", "× base (step)",
                      "Updates / episode", "Skipped / episode"], rows)


#: LeRobot 0.7's success summary, per group and overall (``lerobot.utils.eval_stats.success_summary``).
LEROBOT_07_KEYS: tuple[str, ...] = ("n_episodes", "n_success", "pc_success", "pc_success_ci95")


def _lerobot_block(rs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    n = len(rs)
    # our suites reward 1.0 on the success step only: sum and max reward both equal success
    rewards = [float(bool(r["success"])) for r in rs]
    eval_s = float(sum(r.get("wall_time") or 0.0 for r in rs))
    mean = sum(rewards) / n if n else math.nan
    wins = int(sum(rewards))
    # LeRobot 0.7: the 95% Wilson interval in percent, [nan, nan] without episodes (as its success_summary)
    ci95 = [100.0 * b for b in wilson_interval(wins, n)] if n else [math.nan, math.nan]
    return {"avg_sum_reward": mean, "avg_max_reward": mean, "pc_success": 100.0 * mean, "n_episodes": n,
            "n_success": wins, "pc_success_ci95": ci95,
            "eval_s": eval_s, "eval_ep_s": eval_s / n if n else math.nan, "video_paths": []}


def lerobot_view(records: Sequence[Mapping[str, Any]], method: str) -> dict[str, Any]:
    """``lerobot-eval``'s own keys for ``method``'s episodes (LeRobot 0.6 ``eval_info.json`` layout, plus 0.7's).

    ``per_episode`` entries ``{episode_ix, success, seed, sum_reward, max_reward}``,
    ``aggregated`` ``{pc_success, avg_sum_reward, avg_max_reward, eval_s, eval_ep_s}``
    (single-task layout) and the multi-task ``per_task`` (one entry per
    (dimension, task), LeRobot's ``task_group``/``task_id``), ``per_group`` (per
    dimension) and ``overall``. ``per_group`` and ``overall`` also carry LeRobot
    0.7's success summary (:data:`LEROBOT_07_KEYS`): ``n_episodes``, ``n_success``,
    ``pc_success`` and ``pc_success_ci95`` (the 95% Wilson interval in percent, as
    ``[low, high]``). Rewards: our suites give 1.0 on the success step
    only, so ``sum_reward == max_reward == success``. ``eval_s`` sums the
    episodes' wall time (methods run interleaved in one process).

    Examples:
        >>> recs = [{"method": "t3vf", "key": str(i), "task": "t", "dimension": "light", "seed": i,
        ...          "index": i, "success": i < 1, "wall_time": 2.0} for i in range(4)]
        >>> v = lerobot_view(recs, "t3vf")
        >>> v["aggregated"]["pc_success"], v["per_episode"][1]["episode_ix"], v["per_group"]["light"]["n_episodes"]
        (25.0, 1, 4)
        >>> v["overall"]["n_success"], [round(b, 1) for b in v["overall"]["pc_success_ci95"]]
        (1, [4.6, 69.9])
    """
    rs = sorted((r for r in records if r["method"] == method), key=lambda r: r.get("index", 0))
    block = _lerobot_block(rs)
    per_episode = [{"episode_ix": i, "success": bool(r["success"]), "seed": r.get("seed"),
                    "sum_reward": float(bool(r["success"])), "max_reward": float(bool(r["success"]))}
                   for i, r in enumerate(rs)]
    tasks = list(dict.fromkeys(r["task"] for r in rs))
    per_task = []
    for (dim, task) in dict.fromkeys((r["dimension"], r["task"]) for r in rs):
        sub = [r for r in rs if r["dimension"] == dim and r["task"] == task]
        wins = [float(bool(r["success"])) for r in sub]
        per_task.append({"task_group": dim, "task_id": tasks.index(task), "task": task,
                         "metrics": {"sum_rewards": wins, "max_rewards": wins,
                                     "successes": [bool(w) for w in wins], "video_paths": []}})
    per_group = {}
    for dim in dict.fromkeys(r["dimension"] for r in rs):
        g = _lerobot_block([r for r in rs if r["dimension"] == dim])
        per_group[dim] = {k: g[k] for k in ("avg_sum_reward", "avg_max_reward", *LEROBOT_07_KEYS, "video_paths")}
    return {"per_episode": per_episode,
            "aggregated": {k: block[k] for k in ("avg_sum_reward", "avg_max_reward", "pc_success", "eval_s",
                                                  "eval_ep_s")},
            "per_task": per_task, "per_group": per_group, "overall": block}


def eval_info(records: Sequence[Mapping[str, Any]], *, config: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """LeRobot-readable evaluation summary: ``lerobot-eval``'s keys and ours side by side.

    * ours: ``per_episode`` (every method's records, each with LeRobot's
      ``episode_ix``/``sum_reward``/``max_reward`` added), ``aggregated[method]``
      (overall, per dimension, level, task, dimension/level), ``summary``;
    * LeRobot's, for one method (``lerobot_method``: the last of the run's methods,
      the one under test): ``aggregated.{pc_success, avg_sum_reward, avg_max_reward,
      eval_s, eval_ep_s}``, ``per_task``, ``per_group``, ``overall``; the same
      views for every method under ``lerobot_per_method`` (see :func:`lerobot_view`).
    """
    aggregated: dict[str, Any] = {}
    for m in _methods(records):
        rs = [r for r in records if r["method"] == m]
        aggregated[m] = {
            "overall": aggregate(rs, lambda r: "all")["all"],
            "per_dimension": {str(k): v for k, v in aggregate(rs, "dimension").items()},
            "per_level": {str(k): v for k, v in aggregate(rs, "level").items()},
            "per_task": {str(k): v for k, v in aggregate(rs, "task").items()},
            "per_dimension_level": {f"{k[0]}/{k[1]}": v for k, v in aggregate(rs, ("dimension", "level")).items()},
        }
    methods = _methods(records)
    views = {m: lerobot_view(records, m) for m in methods}
    main = methods[-1] if methods else None
    ix = {(m, r["key"]): e["episode_ix"] for m in methods
          for r, e in zip(sorted((r for r in records if r["method"] == m), key=lambda r: r.get("index", 0)),
                          views[m]["per_episode"], strict=True)}
    per_episode = [{**r, "episode_ix": ix[(r["method"], r["key"])], "sum_reward": float(bool(r["success"])),
                    "max_reward": float(bool(r["success"]))} for r in records]
    info: dict[str, Any] = {"config": dict(config or {}), "per_episode": per_episode,
                            "aggregated": {**(views[main]["aggregated"] if main else {}), **aggregated},
                            "summary": summarize(records), "lerobot_method": main,
                            "lerobot_per_method": views}
    if main:
        info.update({k: views[main][k] for k in ("per_task", "per_group", "overall")})
    return info


def rows_to_csv(rows: Sequence[Mapping[str, Any]], fields: Sequence[str] | None = None) -> str:
    """CSV text of dict rows (columns: ``fields`` or the union of keys in order)."""
    if fields is None:
        fields = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(fields), extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow(r)
    return buf.getvalue()


def summary_rows(summary: Mapping[str, Any], **extra: Any) -> list[dict[str, Any]]:
    """Long-format CSV rows of :func:`summarize`: one row per (method, dimension), Δ and p-value included."""
    rows = []
    for m in summary["methods"]:
        for d in list(summary["dimensions"]) + ["avg"]:
            r = summary["rates"][m][d]
            t = summary["deltas"].get(m, {}).get(d)
            rows.append({**extra, "method": m, "dimension": d, "n": r["n"], "successes": r["successes"],
                         "rate": r["rate"], "ci_low": r["low"], "ci_high": r["high"],
                         "delta_vs_base": t["delta"] if t else "", "p_mcnemar": t["p_value"] if t else "",
                         "only_base": t["only_a"] if t else "", "only_method": t["only_b"] if t else ""})
    return rows
