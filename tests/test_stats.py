"""agent.stats against hand-checked small inputs: t quantiles, the t interval, the paired t test, Holm."""
import math

import pytest

from agent.stats import holm, paired_test, summarize, t_quantile


def test_t_quantiles_from_the_table():
    # Two-sided 95%: t_{0.975, df} from any t table.
    assert t_quantile(2) == pytest.approx(12.7062, abs=1e-4)  # df 1
    assert t_quantile(10) == pytest.approx(2.2622, abs=1e-4)  # df 9
    assert t_quantile(20) == pytest.approx(2.0930, abs=1e-4)  # df 19
    assert t_quantile(40) == pytest.approx(2.0227, abs=1e-4)  # df 39
    assert t_quantile(5, confidence=0.90) == pytest.approx(2.1318, abs=1e-4)  # df 4, 90%
    # df 2 has a closed form: t_{(1+c)/2, 2} = c sqrt(2 / (1 - c^2))
    assert t_quantile(3) == pytest.approx(0.95 * math.sqrt(2 / (1 - 0.95 ** 2)), rel=1e-12)
    with pytest.raises(ValueError):
        t_quantile(1)


def test_summary_is_the_t_interval_with_the_sample_sd():
    s = summarize([1.0, 2.0, 3.0, 4.0, 5.0])
    assert s.n == 5 and s.mean == 3.0
    assert s.sd == pytest.approx(math.sqrt(2.5), rel=1e-12)  # ddof = 1 (the population SD is sqrt(2))
    h = 2.776445105 * math.sqrt(2.5) / math.sqrt(5)  # t_{0.975, 4} = 2.7764
    assert (s.ci_low, s.ci_high) == (pytest.approx(3 - h, abs=1e-8), pytest.approx(3 + h, abs=1e-8))
    assert s.half_width == pytest.approx(h, abs=1e-8)
    one = summarize([0.9])
    assert one.n == 1 and one.mean == 0.9 and one.sd is None and one.ci_low is None
    assert summarize([0.9, None, 0.8]).n == 2  # missing values are left out
    with pytest.raises(ValueError):
        summarize([])


def test_paired_t_test_hand_worked():
    # Differences 1, 2, 3: mean 2, sample SD 1, t = 2 / (1 / sqrt 3) = 2 sqrt 3, df 2, where the
    # two-sided p has the closed form 1 - t / sqrt(t^2 + 2).
    a, b = [11.0, 22.0, 33.0], [10.0, 20.0, 30.0]
    r = paired_test(a, b)
    t = 2 * math.sqrt(3)
    assert r.n == 3 and r.diff == pytest.approx(2.0) and r.t == pytest.approx(t)
    assert r.p == pytest.approx(1 - t / math.sqrt(t * t + 2), rel=1e-9)  # 0.0742
    h = 0.95 * math.sqrt(2 / (1 - 0.95 ** 2)) / math.sqrt(3)  # t_{0.975, 2} * sd / sqrt(n)
    assert (r.diff_ci_low, r.diff_ci_high) == (pytest.approx(2 - h), pytest.approx(2 + h))
    assert r.verdict == "not shown"  # p = 0.074 is not below 0.05
    assert paired_test(b, a).t == pytest.approx(-t)


def test_paired_verdicts_and_the_degenerate_cases():
    base = [0.93, 0.95, 0.94, 0.96, 0.92, 0.95]
    better = [x + d for x, d in zip(base, [0.02, 0.03, 0.025, 0.02, 0.03, 0.028])]
    assert paired_test(better, base).verdict == "better" and paired_test(better, base).p < 0.001
    assert paired_test(base, better).verdict == "worse"
    same = paired_test(base, base)
    assert same.p == 1.0 and same.diff == 0.0 and same.verdict == "not shown"
    shifted = paired_test([2.0, 3.0, 5.0], [1.0, 2.0, 4.0])  # every difference 1: no spread, t undefined
    assert shifted.diff == 1.0 and shifted.p == 0.0 and shifted.verdict == "better"
    with pytest.raises(ValueError):
        paired_test([1.0, 2.0], [1.0])
    with pytest.raises(ValueError):
        paired_test([1.0], [2.0])


def test_holm_adjustment():
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5, 0.001]) == pytest.approx([0.5, 0.002])
    assert holm([0.6, 0.7]) == pytest.approx([1.0, 1.0])
