"""Statistics for Monte Carlo results: confidence intervals, paired tests, chi-square consistency bounds.

Pure functions over numpy arrays; every interval is two-sided at ``level`` (default 95 %).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import stats as _st


@dataclass(frozen=True)
class Interval:
    """A point estimate with a two-sided confidence interval ``[low, high]`` and how it was obtained."""

    estimate: float
    low: float
    high: float
    n: int
    method: str

    def as_dict(self) -> dict:
        return asdict(self)

    def contains(self, value: float) -> bool:
        return self.low <= value <= self.high


def mean_ci(samples: np.ndarray, level: float = 0.95) -> Interval:
    """Student-t interval for the mean of ``samples`` (shape ``(n,)``, n >= 2, finite).

    With n = 1 there is no spread to estimate: the interval is ``(-inf, inf)``.
    """
    x = _finite_1d(samples, "mean_ci")
    n = x.size
    m = float(x.mean())
    if n < 2:
        return Interval(m, -np.inf, np.inf, n, "student-t")
    half = float(_st.t.ppf(0.5 + level / 2.0, n - 1) * x.std(ddof=1) / np.sqrt(n))
    return Interval(m, m - half, m + half, n, "student-t")


def bootstrap_mean_ci(
    samples: np.ndarray, level: float = 0.95, resamples: int = 10_000, seed: int | np.random.SeedSequence = 0
) -> Interval:
    """Percentile-bootstrap interval for the mean of ``samples`` (shape ``(n,)``), seeded and reproducible."""
    x = _finite_1d(samples, "bootstrap_mean_ci")
    n = x.size
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, n, size=(resamples, n))].mean(axis=1)
    low, high = np.quantile(means, [0.5 - level / 2.0, 0.5 + level / 2.0])
    return Interval(float(x.mean()), float(low), float(high), n, f"percentile bootstrap ({resamples})")


@dataclass(frozen=True)
class PairedDifference:
    """Mean of the per-run differences ``a - b`` on the same noise, its t interval and paired tests."""

    diff: Interval
    bootstrap: Interval
    t_statistic: float
    p_value: float
    wilcoxon_p: float
    relative: float  # mean(a - b) / mean(b)

    def as_dict(self) -> dict:
        return {
            "mean_diff": self.diff.estimate,
            "ci_low": self.diff.low,
            "ci_high": self.diff.high,
            "bootstrap_low": self.bootstrap.low,
            "bootstrap_high": self.bootstrap.high,
            "t_statistic": self.t_statistic,
            "p_value": self.p_value,
            "wilcoxon_p": self.wilcoxon_p,
            "relative": self.relative,
            "n": self.diff.n,
        }


def paired_difference(
    a: np.ndarray, b: np.ndarray, level: float = 0.95, seed: int | np.random.SeedSequence = 0
) -> PairedDifference:
    """Compare two filters run on the same noise: ``a[r]`` and ``b[r]`` are run r's values (shape ``(n,)``).

    Returns the paired-t interval of ``mean(a - b)``, a percentile-bootstrap interval of the same, the paired
    t test's two-sided p-value and the Wilcoxon signed-rank p-value. Identical inputs give a zero difference
    and p = 1.
    """
    a = _finite_1d(a, "paired_difference(a)")
    b = _finite_1d(b, "paired_difference(b)")
    if a.shape != b.shape:
        raise ValueError(f"paired_difference needs the same runs for both: shapes {a.shape} and {b.shape}")
    d = a - b
    ci = mean_ci(d, level)
    boot = bootstrap_mean_ci(d, level, seed=seed)
    if d.size < 2 or np.all(d == d[0]):
        # No spread: a t statistic is undefined. Zero difference -> p = 1; a constant non-zero one -> p = 0.
        t_stat = 0.0 if d[0] == 0 else np.copysign(np.inf, d[0])
        p = 1.0 if d[0] == 0 else 0.0
        w = p
    else:
        t_stat, p = _st.ttest_rel(a, b)
        w = float(_st.wilcoxon(d, zero_method="zsplit").pvalue) if np.any(d != 0) else 1.0
    mean_b = float(b.mean())
    rel = float(d.mean() / mean_b) if mean_b != 0 else float("nan")
    return PairedDifference(ci, boot, float(t_stat), float(p), float(w), rel)


def holm(p_values: list[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values (same order as given), for a family of tests."""
    p = np.asarray(p_values, dtype=float)
    m = p.size
    order = np.argsort(p)
    adjusted = np.empty(m)
    running = 0.0
    for rank, idx in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[idx]))
        adjusted[idx] = running
    return adjusted.tolist()


def chi2_mean_bounds(dof: int, samples: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds for the average of ``samples`` independent chi-square(``dof``) values.

    ``samples`` * average ~ chi2(dof * samples), so the bounds are its quantiles divided by ``samples``.
    A consistent filter's average NEES (dof = state size) or NIS (dof = measurement size) lies inside.
    """
    if dof <= 0 or samples <= 0:
        raise ValueError(f"chi2_mean_bounds needs dof > 0 and samples > 0, got {dof}, {samples}")
    k = dof * samples
    low = _st.chi2.ppf(0.5 - level / 2.0, k) / samples
    high = _st.chi2.ppf(0.5 + level / 2.0, k) / samples
    return float(low), float(high)


def quantiles(values: np.ndarray, qs=(0.5, 0.99)) -> list[float]:
    """Quantiles of the finite values (e.g. median and p99 of step times)."""
    x = np.asarray(values, dtype=float).ravel()
    x = x[np.isfinite(x)]
    return [float(v) for v in np.quantile(x, qs)] if x.size else [float("nan")] * len(qs)


def _finite_1d(samples: np.ndarray, where: str) -> np.ndarray:
    x = np.asarray(samples, dtype=float)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"{where}: expected a non-empty 1-D array of per-run values, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{where}: {int(np.sum(~np.isfinite(x)))} non-finite value(s) among {x.size}")
    return x
