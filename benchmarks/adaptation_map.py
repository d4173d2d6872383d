"""The map of when test-time training helps: dimension x regime -> Δ success with its 95 % CI, oracle beside.

Each cell pairs a base run and a method run on the same episodes (``t3vf-rl eval`` run
directories; the base may come from the same directory as the method). Δ is the paired
success difference in points, its interval the normal approximation of a paired
difference of proportions, p the exact McNemar test (:mod:`t3vf_rl.eval.stats`). The
oracle ceiling (optional, per dimension) is read from a ``t3vf-rl diagnose`` run's
``diagnose.json`` or from an eval run with the ``oracle`` method (gained / lost outcomes
of the same schedule on the expert's action loss). A run directory holding several
dimensions gives each cell the episodes of the cell's dimension.

Run::

    python benchmarks/adaptation_map.py --results docs/results/continual --out docs/adaptation_map.png
    python benchmarks/adaptation_map.py --out docs/adaptation_map.png \\
        --cell camera continual runs/cont-camera-never runs/cont-camera-never \\
        --cell camera anchor runs/cont-camera-never runs/cont-camera-anchor \\
        --oracle rotation runs/diag-dyn-tabletop-perturbed \\
        --cell latency "per episode" runs/rep/dynamics/tabletop-onpolicy runs/rep/dynamics/tabletop-onpolicy \\
        --oracle latency runs/rep/dynamics/tabletop-onpolicy
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from pathlib import Path

from t3vf_rl.eval.stats import paired_test


def _successes(run: Path, method: str, dim: str | None = None) -> dict[str, bool]:
    """``key -> success`` of ``method``'s episodes in ``run``; only ``dim``'s when the run holds that dimension."""
    rows = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]
    if dim is not None and any(r["dimension"] == dim for r in rows):  # a run of several dimensions
        rows = [r for r in rows if r["dimension"] == dim]
    out = {r["key"]: bool(r["success"]) for r in rows if r["method"] == method}
    if not out:
        raise SystemExit(f"--cell: {run} has no episode of method {method!r}")
    return out


def paired_delta(base: dict[str, bool], method: dict[str, bool]) -> dict:
    """Δ (points), its 95 % interval (normal approximation of a paired difference), McNemar p, n.

    Examples:
        >>> d = paired_delta({"a": True, "b": False, "c": False}, {"a": True, "b": True, "c": False})
        >>> d["n"], round(d["delta"], 1), d["gained"], d["lost"]
        (3, 33.3, 1, 0)
    """
    t = paired_test(base, method)
    n, b, c = t.n, t.only_b, t.only_a  # b: gained (method only), c: lost (base only)
    d = (b - c) / n
    se = math.sqrt(max(0.0, (b + c) / n - d * d) / n)
    return {"n": n, "base": 100 * t.rate_a, "method": 100 * t.rate_b, "delta": 100 * d,
            "low": 100 * (d - 1.96 * se), "high": 100 * (d + 1.96 * se), "p": t.p_value, "gained": b, "lost": c}


def _oracle(run: Path, dim: str) -> dict:
    """The oracle's gained / lost of ``dim``: a ``diagnose`` run, or an eval run with the ``oracle`` method."""
    if not (run / "diagnose.json").exists():
        d = paired_delta(_successes(run, "base", dim), _successes(run, "oracle", dim))
        return {"gained": d["gained"], "lost": d["lost"], "p": d["p"], "n": d["n"]}
    data = json.loads((run / "diagnose.json").read_text())
    cell = data.get("dimensions", data).get(dim)
    if cell is None:
        raise SystemExit(f"--oracle: {run}/diagnose.json has no dimension {dim!r}")
    return {"gained": cell["oracle_gained"], "lost": cell["oracle_lost"], "p": cell.get("oracle_p"),
            "n": cell.get("episodes", cell.get("n"))}


def to_markdown(cells: list[dict], oracles: dict[str, dict]) -> str:
    lines = ["| dimension | regime | n | base % | method % | Δ [95 % CI] | gained / lost | p | oracle gained / lost |",
             "|---|---|---:|---:|---:|---|---|---:|---|"]
    for c in cells:
        o = oracles.get(c["dimension"])
        og = "-" if o is None else f"+{o['gained']} / −{o['lost']}" + ("" if o["p"] is None else f" (p={o['p']:.2g})")
        lines.append(f"| {c['dimension']} | {c['regime']} | {c['n']} | {c['base']:.1f} | {c['method']:.1f} | "
                     f"{c['delta']:+.1f} [{c['low']:+.1f}, {c['high']:+.1f}] | +{c['gained']} / −{c['lost']} | "
                     f"{c['p']:.2g} | {og} |")
    return "\n".join(lines)


def plot(cells: list[dict], oracles: dict[str, dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dims = list(dict.fromkeys(c["dimension"] for c in cells))
    regimes = list(dict.fromkeys(c["regime"] for c in cells))
    width = 0.8 / max(1, len(regimes))
    fig, ax = plt.subplots(figsize=(1.3 * len(dims) + 3, 3.8))
    for j, reg in enumerate(regimes):
        xs, ys, lo, hi = [], [], [], []
        for i, d in enumerate(dims):
            c = next((c for c in cells if c["dimension"] == d and c["regime"] == reg), None)
            if c is None:
                continue
            xs.append(i + (j - (len(regimes) - 1) / 2) * width)
            ys.append(c["delta"])
            lo.append(c["delta"] - c["low"])
            hi.append(c["high"] - c["delta"])
        ax.bar(xs, ys, width * 0.9, yerr=[lo, hi], capsize=3, label=reg)
    for i, d in enumerate(dims):
        o = oracles.get(d)
        if o is not None and o.get("n"):
            ax.plot(i, 100 * (o["gained"] - o["lost"]) / o["n"], "k*", ms=10,
                    label="oracle (net flips)" if i == next(k for k, dd in enumerate(dims) if dd in oracles) else None)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(range(len(dims)), dims)
    ax.set_ylabel("Δ success vs base (points)")
    ax.set_title("When does test-time training help?\n(paired episodes, 95 % CI; star: oracle net flips)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


#: Run-directory suffixes of ``--results`` (``<dim>-<tag>``) and the regime each one is.
REGIMES: dict[str, str] = {"ep": "per episode (paper)", "never": "continual: never (paper's rule)",
                           "a05": "continual: anchor 0.5", "a025": "continual: anchor 0.25",
                           "d025": "continual: deferred 0.25"}


def results_cells(root: Path, tags: Sequence[str]) -> tuple[list[tuple[str, str, str, str]], list[tuple[str, str]]]:
    """``--cell`` and ``--oracle`` arguments from a results folder of ``<dim>-<tag>`` runs.

    The base episodes of dimension ``dim`` come from ``<dim>-never`` (the run of ``--methods base t3vf``);
    ``<dim>-oracle`` (``--methods base oracle``), where present, gives the dimension's oracle star.
    """
    cells, oracles = [], []
    dims = sorted({d.name.rsplit("-", 1)[0] for d in root.iterdir() if (d / "episodes.jsonl").exists()})
    for dim in dims:
        if not (root / f"{dim}-never" / "episodes.jsonl").exists():
            raise SystemExit(f"--results: {root} has {dim}-* runs but no {dim}-never run (the base episodes)")
        for tag in tags:
            if (root / f"{dim}-{tag}" / "episodes.jsonl").exists():
                cells.append((dim, REGIMES.get(tag, tag), str(root / f"{dim}-never"), str(root / f"{dim}-{tag}")))
        if (root / f"{dim}-oracle" / "episodes.jsonl").exists():
            oracles.append((dim, str(root / f"{dim}-oracle")))
    return cells, oracles


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cell", nargs=4, action="append", default=[], metavar=("DIM", "REGIME", "BASE_RUN", "RUN"),
                   help="a cell: base from BASE_RUN's 'base' episodes, the method from RUN")
    p.add_argument("--method", default="t3vf", help="the method of every cell's RUN")
    p.add_argument("--oracle", nargs=2, action="append", default=[], metavar=("DIM", "DIAGNOSE_RUN"))
    p.add_argument("--results", default="", help="a folder of <dim>-<tag> runs (docs/results/continual): "
                   "one cell per --regimes tag found, the oracle from <dim>-oracle")
    p.add_argument("--regimes", nargs="*", default=["ep", "never", "a025", "d025"], choices=list(REGIMES),
                   help="--results: the run tags to draw, in order")
    p.add_argument("--out", default="", help="PNG of the map (and the table next to it as .md)")
    args = p.parse_args(argv)
    if args.results:
        if not Path(args.results).is_dir():
            p.error(f"--results: got {args.results!r}; expected a folder of <dim>-<tag> run directories")
        extra_cells, extra_oracles = results_cells(Path(args.results), args.regimes)
        args.cell += extra_cells
        args.oracle += extra_oracles
    if not args.cell:
        p.error("no cell: give --cell or --results")
    cells = []
    for dim, regime, base_run, run in args.cell:
        d = paired_delta(_successes(Path(base_run), "base", dim), _successes(Path(run), args.method, dim))
        cells.append({"dimension": dim, "regime": regime, **d})
    oracles = {dim: _oracle(Path(run), dim) for dim, run in args.oracle}
    md = to_markdown(cells, oracles)
    print(md)
    if args.out:
        plot(cells, oracles, Path(args.out))
        Path(args.out).with_suffix(".md").write_text(md + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
