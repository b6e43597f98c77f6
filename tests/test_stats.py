"""The reports' statistics are scipy.stats': each function against scipy computed here, on n = 2, 8 and 40
(a small sample, a typical study, one past the 30 where a hand table used to stop) and on n = 0 and 1."""

import math
import statistics

import numpy as np
import pytest
from scipy import stats

from lerobot_lift.experiments.reports import sign_test, t95, t_interval
from lerobot_lift.sim.necessity import wilson_interval

SIZES = (2, 8, 40)


@pytest.mark.parametrize("n", SIZES)
def test_t95_is_the_student_t_quantile(n):
    assert t95(n) == pytest.approx(stats.t.ppf(0.975, df=n - 1), rel=1e-12)


def test_t95_matches_published_values_and_is_not_the_normal_quantile_past_30():
    # Two-sided 95%: df 1 12.706, df 7 2.365, df 29 2.045, df 30 2.042, df 39 2.023 (the hand table had 1.96).
    assert [round(t95(n), 3) for n in (2, 8, 30, 31, 40)] == [12.706, 2.365, 2.045, 2.042, 2.023]
    assert t95(1000) > stats.norm.ppf(0.975)


@pytest.mark.parametrize("n", [0, 1])
def test_t95_is_nan_below_two(n):
    assert math.isnan(t95(n))


@pytest.mark.parametrize("n", SIZES)
def test_t_interval_is_scipys_interval_of_the_mean(n):
    diffs = list(np.random.default_rng(n).normal(0.1, 0.2, n))
    mean, sd, (lo, hi) = t_interval(diffs)
    want_lo, want_hi = stats.t.interval(0.95, df=n - 1, loc=np.mean(diffs), scale=stats.sem(diffs))
    assert mean == pytest.approx(np.mean(diffs), rel=1e-12)
    assert sd == pytest.approx(np.std(diffs, ddof=1), rel=1e-12)
    assert (lo, hi) == (pytest.approx(want_lo, rel=1e-12), pytest.approx(want_hi, rel=1e-12))


def test_t_interval_from_one_seed_has_a_mean_only_and_from_none_nothing():
    mean, sd, ci = t_interval([0.25])
    assert mean == 0.25 and math.isnan(sd) and all(math.isnan(x) for x in ci)
    mean, sd, ci = t_interval([])
    assert math.isnan(mean) and math.isnan(sd) and all(math.isnan(x) for x in ci)


@pytest.mark.parametrize("n", SIZES)
def test_sign_test_is_scipys_exact_two_sided_binomial_test(n):
    for wins in range(n + 1):
        assert sign_test(wins, n - wins) == pytest.approx(stats.binomtest(wins, n, 0.5).pvalue, rel=1e-12)


def test_sign_test_matches_hand_worked_cases():
    assert sign_test(2, 0) == pytest.approx(0.5)  # 2 * (1/2)^2
    assert sign_test(1, 7) == pytest.approx(2 * (1 + 8) / 256)  # 2 * (C(8,0) + C(8,1)) / 2^8
    assert sign_test(4, 4) == 1.0
    assert sign_test(20, 20) == pytest.approx(1.0)


@pytest.mark.parametrize(("wins", "losses"), [(0, 0), (1, 0), (0, 1)])
def test_sign_test_of_no_or_one_pair_is_one(wins, losses):
    assert sign_test(wins, losses) == 1.0


def _wilson_by_formula(k: int, n: int) -> tuple[float, float]:
    z = stats.norm.ppf(0.975)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


@pytest.mark.parametrize("n", [1, *SIZES])
def test_wilson_interval_is_scipys_wilson_interval(n):
    for k in range(n + 1):
        ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        lo, hi = wilson_interval(k, n)
        assert (lo, hi) == (pytest.approx(ci.low, abs=1e-12), pytest.approx(ci.high, abs=1e-12))
        assert (lo, hi) == pytest.approx(_wilson_by_formula(k, n), abs=1e-12)
        assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_wilson_interval_of_no_trial_is_everything():
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_wilson_interval_takes_another_confidence_level():
    ci = stats.binomtest(3, 8).proportion_ci(confidence_level=0.9, method="wilson")
    assert wilson_interval(3, 8, confidence_level=0.9) == (pytest.approx(ci.low), pytest.approx(ci.high))
    assert statistics.fmean(wilson_interval(4, 8)) == pytest.approx(0.5)  # symmetric at p = 1/2


def test_holm_matches_a_hand_worked_family():
    from lerobot_lift.experiments.reports import holm

    # Sorted 0.01, 0.02, 0.03, 0.5 of m = 4: 4 x 0.01 = 0.04, 3 x 0.02 = 0.06, 2 x 0.03 = 0.06, 1 x 0.5 = 0.5.
    got = holm({"a": 0.03, "b": 0.01, "c": 0.5, "d": 0.02})
    assert got == pytest.approx({"b": 0.04, "d": 0.06, "a": 0.06, "c": 0.5})
    # Monotone: a larger raw p never gets a smaller adjusted one (0.0101 x 3 = 0.0303 lifts 0.011 x 2 = 0.022
    # and 0.02 x 1 = 0.02).
    assert holm({"x": 0.02, "y": 0.011, "z": 0.0101}) == pytest.approx(
        {"z": 0.0303, "y": 0.0303, "x": 0.0303}
    )


def test_holm_refuses_a_claim_without_a_p():
    from lerobot_lift.experiments.reports import holm

    with pytest.raises(ValueError, match="none for a"):
        holm({"a": float("nan"), "b": 0.001})


def test_t_test_p_is_scipys_one_sample_test():
    from lerobot_lift.experiments.reports import t_test_p

    diffs = [0.18, 0.08, 0.13, 0.11, -0.04, 0.04, 0.14]
    assert t_test_p(diffs) == pytest.approx(stats.ttest_1samp(diffs, 0.0).pvalue)
    assert t_test_p([0.0, 0.0]) == 1.0 and math.isnan(t_test_p([0.3]))
