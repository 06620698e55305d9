"""Statistics over training seeds, from ``scipy.stats``: the mean with its 95% confidence interval,
the sample standard deviation, and the seed-paired test that decides whether one variant is better.

- **Confidence interval**: Student t over seeds (``scipy.stats.t``): mean +- t_{0.975, n-1} s / sqrt(n),
  s the sample SD (ddof = 1). Each seed's figure is itself a mean over 2000 test episodes, so the
  seeds' figures are close to normal and the t interval is the exact one for that case. It is
  deterministic and defined from n = 2; a bootstrap interval needs its own random stream and, at
  the 10-20 seeds of most rows, is too narrow (a percentile bootstrap ignores the n - 1).
- **Paired test**: two variants trained on the same seeds and scored on the same test starts are
  compared seed by seed with ``scipy.stats.ttest_rel`` (two-sided), the t test on the paired
  differences: it tests the mean difference, the very quantity the tables report, and gives its
  confidence interval from the same t distribution. (``wilcoxon`` tests a median shift, and with
  fewer than 6 pairs it cannot reach p < 0.05 at all.) A variant is called better (or worse) only
  when p < ``SIGNIFICANCE`` (0.05); otherwise the difference is "not shown".
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy import stats as _st

CONFIDENCE = 0.95
SIGNIFICANCE = 0.05


def t_quantile(n: int, confidence: float = CONFIDENCE) -> float:
    """The two-sided Student t quantile for a mean over n values: t_{(1 + confidence) / 2, n - 1}."""
    if n < 2:
        raise ValueError(f"a confidence interval needs at least 2 values, got {n}")
    return float(_st.t.ppf(0.5 + confidence / 2.0, n - 1))


@dataclass(frozen=True)
class Summary:
    """Mean over n values, the sample SD (ddof = 1) and the Student t confidence interval of the mean
    (sd, ci_low, ci_high are None for a single value)."""

    n: int
    mean: float
    sd: float | None
    ci_low: float | None
    ci_high: float | None
    confidence: float = CONFIDENCE

    @property
    def half_width(self) -> float | None:
        return None if self.ci_high is None else (self.ci_high - self.ci_low) / 2.0

    def to_dict(self) -> dict:
        return {"n": self.n, "mean": self.mean, "sd": self.sd, "ci_low": self.ci_low, "ci_high": self.ci_high,
                "confidence": self.confidence}


def summarize(values: Sequence[float], confidence: float = CONFIDENCE) -> Summary:
    x = np.asarray([v for v in values if v is not None], dtype=np.float64)
    if x.size == 0:
        raise ValueError("summarize: no values")
    mean = float(x.mean())
    if x.size < 2:
        return Summary(1, mean, None, None, None, confidence)
    sd = float(x.std(ddof=1))
    h = t_quantile(x.size, confidence) * sd / math.sqrt(x.size)
    return Summary(int(x.size), mean, sd, mean - h, mean + h, confidence)


@dataclass(frozen=True)
class Paired:
    """A seed-paired comparison of variant a against variant b (differences a - b)."""

    n: int
    mean_a: float
    mean_b: float
    diff: float  # mean of a - b
    diff_ci_low: float
    diff_ci_high: float
    t: float
    p: float  # two-sided, scipy.stats.ttest_rel
    significance: float = SIGNIFICANCE

    @property
    def verdict(self) -> str:
        """"better" / "worse" (a against b) when p < significance, else "not shown"."""
        if self.p < self.significance:
            return "better" if self.diff > 0 else "worse"
        return "not shown"

    def to_dict(self) -> dict:
        return {"n": self.n, "mean_a": self.mean_a, "mean_b": self.mean_b, "diff": self.diff,
                "diff_ci_low": self.diff_ci_low, "diff_ci_high": self.diff_ci_high, "t": self.t, "p": self.p,
                "significance": self.significance, "verdict": self.verdict}


def paired_test(a: Sequence[float], b: Sequence[float], significance: float = SIGNIFICANCE,
                confidence: float = CONFIDENCE) -> Paired:
    """Two-sided paired t test (``scipy.stats.ttest_rel``) of a against b, element i of each from the
    same seed (and the same test starts). Identical pairs (every difference 0) give p = 1."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"paired_test: need two equal-length sequences, got {x.shape} and {y.shape}")
    if x.size < 2:
        raise ValueError(f"paired_test: need at least 2 pairs, got {x.size}")
    d = x - y
    if np.all(d == d[0]):  # no spread in the differences: t is undefined (scipy returns nan)
        diff = float(d[0])
        return Paired(int(x.size), float(x.mean()), float(y.mean()), diff, diff, diff,
                      0.0 if diff == 0 else math.copysign(math.inf, diff), 1.0 if diff == 0 else 0.0,
                      significance)
    res = _st.ttest_rel(x, y)
    ci = res.confidence_interval(confidence_level=confidence)
    return Paired(int(x.size), float(x.mean()), float(y.mean()), float(d.mean()), float(ci.low), float(ci.high),
                  float(res.statistic), float(res.pvalue), significance)


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values (family-wise error over a set of comparisons): a result
    with adjusted p < 0.05 stays significant when all the comparisons are taken together."""
    p = np.asarray(pvalues, dtype=np.float64)
    m = p.size
    order = np.argsort(p, kind="stable")
    adj = np.empty(m)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        adj[i] = running
    return adj.tolist()


__all__ = ["CONFIDENCE", "SIGNIFICANCE", "Summary", "Paired", "summarize", "paired_test", "t_quantile", "holm"]
