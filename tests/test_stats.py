"""experiments.stats against hand computations on samples small enough to enumerate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from experiments import stats


def test_the_exact_permutation_test_counts_the_splits_by_hand():
    """x = (1, 2), y = (3, 4): the 6 splits give x-group sums 3, 4, 5, 5, 6, 7, so
    mean(x) - mean(y) = sum - 5 takes -2, -1, 0, 0, 1, 2; the observed is -2."""
    two = stats.permutation_test([1, 2], [3, 4])
    assert two.exact and two.splits == 6 and two.p == pytest.approx(2 / 6)
    assert stats.permutation_test([1, 2], [3, 4], "less").p == pytest.approx(1 / 6)
    assert stats.permutation_test([1, 2], [3, 4], "greater").p == pytest.approx(1.0)
    # 3 vs 3, fully separated: the observed split and its mirror of the 20
    assert stats.permutation_test([1, 2, 3], [4, 5, 6]).p == pytest.approx(2 / 20)
    # equal samples: every split ties
    assert stats.permutation_test([1.0, 1.0], [1.0, 1.0]).p == 1.0
    # unequal sizes, x = (0,), y = (1, 2): differences 0 - 1.5, 1 - 1, 2 - 0.5
    # = -1.5, 0, 1.5: |T| >= 1.5 in 2 of 3
    assert stats.permutation_test([0], [1, 2]).p == pytest.approx(2 / 3)


def test_rounding_ties_count_as_ties():
    """0.1 + 0.2 != 0.3 in floats: a split equal to the observed up to rounding counts."""
    assert stats.permutation_test([0.1, 0.2], [0.3, 0.0]).p == pytest.approx(1.0)


def test_the_smallest_p_a_test_can_reach():
    assert stats.smallest_p(5, 5) == pytest.approx(2 / 252)
    assert stats.smallest_p(5, 5, "greater") == pytest.approx(1 / 252)
    assert stats.smallest_p(3, 3) == pytest.approx(0.1)  # never below 0.05
    assert stats.smallest_p(2, 3) == pytest.approx(1 / 10)
    assert stats.smallest_p(10, 10) == pytest.approx(1 / 100_001)  # Monte Carlo
    res = stats.permutation_test(np.arange(5.0), np.arange(5.0) + 10)
    assert res.p == pytest.approx(2 / 252) == res.smallest_p


def test_the_monte_carlo_test_is_seeded_and_near_the_exact_p():
    x, y = [0.3, 1.2, 2.2, 0.1, 1.7], [1.1, 2.9, 2.4, 3.3, 1.9]
    exact = stats.permutation_test(x, y)
    mc = stats.permutation_test(x, y, max_exact=100, mc_reps=20_000)
    assert exact.exact and not mc.exact and mc.splits == 20_000
    assert abs(mc.p - exact.p) < 4 * math.sqrt(exact.p * (1 - exact.p) / 20_000) + 1e-4
    assert mc == stats.permutation_test(x, y, max_exact=100, mc_reps=20_000)
    separated = stats.permutation_test(np.arange(10.0), np.arange(10.0) + 100)
    assert not separated.exact and separated.p >= 1 / 100_001
    assert separated.p < 1e-4


def test_the_interquartile_mean():
    assert stats.iqm(np.arange(1, 9)) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    assert stats.iqm([1, 2, 3, 4, 100]) == pytest.approx(3.0)  # one cut from each end
    assert stats.iqm([5, 7]) == pytest.approx(6.0)  # int(2 / 4) = 0 cut
    assert stats.iqm([4, 1, 3, 2]) == pytest.approx(2.5)


def test_the_bootstrap_ci_holds_the_estimate_shrinks_with_n_and_is_reproducible():
    rng = np.random.default_rng(1)
    widths = []
    for n in (5, 20, 80):
        x = rng.normal(10.0, 2.0, n)
        for est, value in (("mean", x.mean()), ("iqm", stats.iqm(x))):
            lo, hi = stats.bootstrap_ci(x, est)
            assert lo <= value <= hi
        lo, hi = stats.bootstrap_ci(x)
        widths.append(hi - lo)
        assert stats.bootstrap_ci(x) == (lo, hi)
    assert widths[0] > widths[1] > widths[2]
    # the half-width of a mean's CI is about 1.96 sigma / sqrt(n)
    assert widths[2] / 2 == pytest.approx(1.96 * 2.0 / math.sqrt(80), rel=0.25)
    assert stats.bootstrap_ci([3.0]) == (3.0, 3.0)
    cell = stats.cell_stats([1, 2, 3, 4, 100])
    assert cell["n"] == 5 and cell["mean"] == 22 and cell["iqm"] == 3
    assert cell["iqm_ci"][0] <= 3 <= cell["iqm_ci"][1]


def test_hedges_g_by_hand():
    """(1, 2, 3) vs (4, 5, 6): difference -3, pooled SD 1, correction 1 - 3/15 = 0.8."""
    assert stats.hedges_g([1, 2, 3], [4, 5, 6]) == pytest.approx(-2.4)
    assert stats.hedges_g([4, 5, 6], [1, 2, 3]) == pytest.approx(2.4)
    assert math.isnan(stats.hedges_g([1, 1], [2, 2]))  # no spread
    assert math.isnan(stats.hedges_g([1], [2]))


def test_the_probability_of_improvement_by_hand():
    # pairs (1,1) tie, (1,3) no, (2,1) yes, (2,3) no: (1 + 0.5) / 4
    assert stats.prob_improvement([1, 2], [1, 3]) == pytest.approx(0.375)
    assert stats.prob_improvement([5, 6], [1, 2]) == 1.0
    assert stats.prob_improvement([1, 2], [5, 6]) == 0.0
    assert stats.prob_improvement([2, 2], [2]) == 0.5


def test_compare_puts_the_figures_together():
    out = stats.compare([1, 2, 3], [4, 5, 6], margin=3.0)
    assert out["diff"] == -3 and out["hedges_g"] == pytest.approx(-2.4)
    assert out["p"] == pytest.approx(0.1) and out["p_improve"] == 0
    # x + 3 = (4, 5, 6) equals y: the one-sided test of x + 3 > y has every split >= 0
    # except those below: sums of 3 of (4, 5, 6, 4, 5, 6) >= 15 in 14 of 20 splits
    assert out["p_within"] == pytest.approx(14 / 20)
    far = stats.compare([10, 11, 12, 13, 14], [0, 1, 2, 3, 4], margin=1.0)
    assert far["p_within"] == pytest.approx(1 / 252)


@pytest.mark.parametrize("call, word", [
    (lambda: stats.iqm([]), "non-empty"),
    (lambda: stats.iqm([[1, 2]]), "1-d"),
    (lambda: stats.permutation_test([1, float("nan")], [2]), "non-finite"),
    (lambda: stats.permutation_test([1], [2], "bigger"), "valid: two-sided"),
    (lambda: stats.bootstrap_ci([1, 2], "median"), "valid: mean, iqm"),
    (lambda: stats.bootstrap_ci([1, 2], level=95), "level"),
    (lambda: stats.compare([1], [2], margin=-1), "margin"),
])
def test_bad_input_is_one_line(call, word):
    with pytest.raises(ValueError) as e:
        call()
    assert word in str(e.value) and "\n" not in str(e.value)
