"""Wilson intervals and the exact McNemar test against hand-computed values."""

import math

import pytest

from t3vf_rl.eval.stats import aggregate, mcnemar_exact, paired_test, rate, wilson_interval


@pytest.mark.parametrize(
    "k, n, low, high",
    [
        # p = 0.5, n = 10, z = 1.96: centre 0.5, half = 1.96*sqrt(0.025 + 0.0096)/1.3842
        (5, 10, 0.2366, 0.7634),
        (0, 10, 0.0, 0.2775),  # upper = z^2/n / (1 + z^2/n) = 0.38415/1.38415
        (10, 10, 0.7225, 1.0),
        (1, 4, 0.0456, 0.6994),
        (30, 150, 0.1438, 0.2711),  # centre 0.20749, half 0.06365
    ],
)
def test_wilson_hand_values(k, n, low, high):
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=1e-4)
    assert hi == pytest.approx(high, abs=1e-4)
    assert lo <= k / n <= hi


def test_wilson_edges_and_errors():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(3, 2)


@pytest.mark.parametrize(
    "b, c, p",
    [
        (0, 0, 1.0),
        (0, 5, 2 / 32),  # 2 * C(5,0) / 2^5
        (1, 9, 2 * (1 + 10) / 1024),
        (2, 8, 2 * (1 + 10 + 45) / 1024),
        (8, 2, 2 * (1 + 10 + 45) / 1024),  # symmetric
        (3, 3, 1.0),  # 2 * 42/64 > 1 -> capped
        (0, 1, 1.0),
    ],
)
def test_mcnemar_exact_hand_values(b, c, p):
    assert mcnemar_exact(b, c) == pytest.approx(p, rel=1e-12)


def test_paired_test_counts_discordant_pairs_only():
    a = {i: i < 10 for i in range(20)}  # base: 10/20
    b = {i: (i < 10 and i != 0) or i in (10, 11, 12) for i in range(20)}  # loses 1, gains 3
    t = paired_test(a, b)
    assert (t.n, t.only_a, t.only_b) == (20, 1, 3)
    assert t.delta == pytest.approx(0.1)
    assert t.p_value == pytest.approx(2 * (1 + 4) / 16)
    # unpaired keys are ignored
    assert paired_test(a, {**b, 99: True}).n == 20


def test_rate_and_aggregate():
    r = rate([True, True, False, False, False])
    assert (r.successes, r.n, r.rate) == (2, 5, 0.4)
    recs = [{"dimension": d, "level": lv, "success": s, "steps": 10, "ttt_loss": None if s else 1.0}
            for d, lv, s in [("light", 1, True), ("light", 2, False), ("robot", 1, False)]]
    agg = aggregate(recs, "dimension")
    assert list(agg) == ["light", "robot"]
    assert agg["light"]["success"]["successes"] == 1 and agg["light"]["steps_mean"] == 10
    assert agg["light"]["ttt_loss_mean"] == 1.0  # None skipped
    assert math.isnan(rate([]).rate)
    assert list(aggregate(recs, ("dimension", "level"))) == [("light", 1), ("light", 2), ("robot", 1)]
