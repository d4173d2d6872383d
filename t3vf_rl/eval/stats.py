"""Statistics of success rates: Wilson intervals, the exact McNemar test and per-cell aggregation.

Every success rate the evaluation reports carries a 95% Wilson score interval
(well behaved at 0% and 100%, unlike the normal approximation), and every
difference between two methods on the *same* episodes is tested with the exact
(binomial) McNemar test on the discordant pairs: with paired seeds the
concordant episodes carry no information about the difference.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

__all__ = [
    "Rate",
    "PairedTest",
    "wilson_interval",
    "rate",
    "mcnemar_exact",
    "paired_test",
    "aggregate",
]

#: z for a two-sided 95% interval.
Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion.

    Args:
        successes: number of successes k (0 <= k <= n).
        n: number of trials; ``n = 0`` gives the uninformative ``(0, 1)``.
        z: normal quantile (1.96 for 95%).

    Returns:
        ``(low, high)`` in [0, 1].

    Examples:
        >>> [round(x, 4) for x in wilson_interval(5, 10)]
        [0.2366, 0.7634]
        >>> wilson_interval(0, 0)
        (0.0, 1.0)
    """
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"need 0 <= successes <= n; got successes={successes}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    z2 = z * z
    denom = 1 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    # clamp: at k = 0 or k = n rounding can put the bound a hair past p
    return max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half))


@dataclass(frozen=True)
class Rate:
    """A success rate with its 95% Wilson interval.

    Examples:
        >>> r = rate([True, False, True, True])
        >>> r.successes, r.n, r.rate
        (3, 4, 0.75)
    """

    successes: int
    n: int
    rate: float
    low: float
    high: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def pct(self, digits: int = 1) -> str:
        """``"75.0 [30.1, 95.4]"`` (percent, with the interval)."""
        if self.n == 0:
            return "-"
        return f"{100 * self.rate:.{digits}f} [{100 * self.low:.{digits}f}, {100 * self.high:.{digits}f}]"


def rate(successes: Iterable[bool]) -> Rate:
    """The :class:`Rate` of a sequence of success flags."""
    flags = [bool(s) for s in successes]
    k, n = sum(flags), len(flags)
    low, high = wilson_interval(k, n)
    return Rate(k, n, k / n if n else float("nan"), low, high)


def _binom_cdf(k: int, n: int) -> float:
    """P[X <= k] for X ~ Binomial(n, 1/2), exactly (integers, then one division)."""
    return sum(math.comb(n, i) for i in range(k + 1)) / 2**n


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts.

    ``b``: pairs where only the first method succeeded, ``c``: only the second.
    Under H0 each discordant pair goes either way with probability 1/2, so
    ``p = min(1, 2 * P[Binomial(b + c, 1/2) <= min(b, c)])``.

    Examples:
        >>> mcnemar_exact(0, 0)
        1.0
        >>> round(mcnemar_exact(1, 9), 6)  # 2 * (1 + 10) / 1024
        0.021484
    """
    if b < 0 or c < 0:
        raise ValueError(f"discordant counts must be >= 0; got b={b}, c={c}")
    n = b + c
    if n == 0:
        return 1.0
    return min(1.0, 2 * _binom_cdf(min(b, c), n))


@dataclass(frozen=True)
class PairedTest:
    """Comparison of method B against method A on the same episodes.

    Attributes:
        n: paired episodes.
        rate_a, rate_b: success rates on those episodes.
        delta: ``rate_b - rate_a``.
        only_a, only_b: discordant counts (A succeeded and B failed, and vice versa).
        p_value: exact McNemar two-sided p-value.
    """

    n: int
    rate_a: float
    rate_b: float
    delta: float
    only_a: int
    only_b: int
    p_value: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def paired_test(a: Mapping[Hashable, bool], b: Mapping[Hashable, bool]) -> PairedTest:
    """Exact McNemar test of ``b`` vs ``a`` over the episode keys both have.

    Args:
        a, b: episode key -> success of the two methods.

    Examples:
        >>> t = paired_test({1: True, 2: False, 3: False}, {1: True, 2: True, 3: True})
        >>> t.n, t.only_a, t.only_b, round(t.delta, 3), t.p_value
        (3, 0, 2, 0.667, 0.5)
    """
    keys = sorted(set(a) & set(b), key=repr)
    n = len(keys)
    only_a = sum(1 for k in keys if a[k] and not b[k])
    only_b = sum(1 for k in keys if b[k] and not a[k])
    ra = sum(bool(a[k]) for k in keys) / n if n else float("nan")
    rb = sum(bool(b[k]) for k in keys) / n if n else float("nan")
    return PairedTest(n, ra, rb, rb - ra, only_a, only_b, mcnemar_exact(only_a, only_b))


def aggregate(
    records: Sequence[Mapping[str, Any]],
    by: str | Sequence[str] | Callable[[Mapping[str, Any]], Hashable],
    *,
    numeric: Sequence[str] = ("steps", "wall_time", "updates", "accept_rate", "ttt_loss"),
) -> dict[Hashable, dict[str, Any]]:
    """Group episode records and summarise each group: success :class:`Rate` plus means.

    Args:
        records: per-episode dicts with a ``success`` entry.
        by: a field name, a tuple of names, or a key function.
        numeric: fields averaged per group (NaNs ignored; missing fields skipped).

    Returns:
        group key -> ``{"n", "success": Rate.to_dict(), "<field>_mean": ...}``, sorted by key.

    Examples:
        >>> recs = [{"dimension": "light", "success": True}, {"dimension": "light", "success": False}]
        >>> aggregate(recs, "dimension")["light"]["success"]["rate"]
        0.5
    """
    if callable(by):
        keyfn = by
    elif isinstance(by, str):
        keyfn = lambda r: r[by]  # noqa: E731
    else:
        names = tuple(by)
        keyfn = lambda r: tuple(r[n] for n in names)  # noqa: E731
    groups: dict[Hashable, list[Mapping[str, Any]]] = defaultdict(list)
    for r in records:
        groups[keyfn(r)].append(r)
    out: dict[Hashable, dict[str, Any]] = {}
    for key in sorted(groups, key=repr):
        rs = groups[key]
        entry: dict[str, Any] = {"n": len(rs), "success": rate(r["success"] for r in rs).to_dict()}
        for name in numeric:
            vals = [float(r[name]) for r in rs if name in r and r[name] is not None]
            vals = [v for v in vals if not math.isnan(v)]
            entry[f"{name}_mean"] = sum(vals) / len(vals) if vals else None
        out[key] = entry
    return out
