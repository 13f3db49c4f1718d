"""One Monte Carlo run: noise on P and Q, every filter on the same noisy frames, errors and consistency.

The filters are fed exactly as the daemon feeds them: frame ``k`` gives ``z_k = [Pt, Qt]`` (noisy) and
``u_k = (Tm, Efd, Vt, theta)`` (noise-free, as in the paper); each frame after the first is one
``filter.step(z_k, u_k, dt)`` (predict with the inputs moving linearly from frame ``k-1`` to ``k``, then
update). Frame 0 only initialises the filters (see :mod:`.setup`), so the estimate at frame 0 is ``x0``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from pmu_emulator.experiment.truth import Truth

DIVERGENCE_DELTA = 0.2
"""rad: a run diverges when |delta error| exceeds this (11.5 degrees) at any frame after ``BURN_IN``."""
DIVERGENCE_EQ1 = 0.1
"""pu: ... or when |e'q error| exceeds this, or an estimate is not finite."""
BURN_IN = 1.0
"""s: divergence is judged after this initial convergence time."""


@dataclass(frozen=True)
class Windows:
    """The analysis windows, in seconds: before ``[0, event)``, during ``[event, event + span)``,
    after ``[event + span, end]``; ``all`` is every frame."""

    event: float
    span: float = 2.0

    def masks(self, t: np.ndarray) -> dict[str, np.ndarray]:
        return {
            "all": np.ones(t.shape, dtype=bool),
            "before": t < self.event - 1e-9,
            "during": (t >= self.event - 1e-9) & (t < self.event + self.span - 1e-9),
            "after": t >= self.event + self.span - 1e-9,
        }

    def describe(self) -> dict[str, str]:
        e, s = self.event, self.event + self.span
        return {
            "all": "every frame",
            "before": f"0 <= t < {e:g} s",
            "during": f"{e:g} <= t < {s:g} s",
            "after": f"t >= {s:g} s",
        }


@dataclass
class FilterRun:
    """What one filter did in one run. Arrays over the K frames of the run.

    ``estimate`` (K, 4) posterior means; ``variance`` (K, 4) their diagonal variances; ``sq_error`` (K, 4)
    squared errors against the truth; ``nees`` (K,) ``e^T P^-1 e`` (4 dof); ``nis`` (K,) from the filter's
    health (2 dof; NaN at frame 0 and where an update was skipped); ``step_ns`` (K-1,) wall time of each
    ``step`` call; ``counts`` the filter's health counters at the end; ``diverged`` per the module's rule.
    """

    estimate: np.ndarray
    variance: np.ndarray
    sq_error: np.ndarray
    nees: np.ndarray
    nis: np.ndarray
    step_ns: np.ndarray
    counts: dict[str, int]
    diverged: bool
    mse: dict[str, np.ndarray] = field(default_factory=dict)  # window -> (4,)


def add_noise(truth: Truth, sampler, rng: np.random.Generator) -> np.ndarray:
    """Noisy measurements ``z`` (K, 2): the truth's ``[Pt, Qt]`` plus one draw per channel per frame."""
    noise = np.asarray(sampler(rng, (truth.frames, 2)), dtype=float)
    if noise.shape != (truth.frames, 2):
        raise ValueError(f"noise sampler returned shape {noise.shape}, expected {(truth.frames, 2)}")
    return truth.z + noise


def run_filter(
    flt, truth: Truth, z: np.ndarray, windows: Windows, keep_trajectory: bool = False
) -> FilterRun:
    """Run one (freshly initialised) filter over all frames of ``truth`` with measurements ``z`` (K, 2)."""
    K = truth.frames
    est = np.empty((K, 4))
    var = np.empty((K, 4))
    nees = np.empty(K)
    nis = np.full(K, np.nan)
    step_ns = np.empty(K - 1, dtype=np.int64)
    u_all = truth.inputs
    dts = np.diff(truth.t)
    est[0] = flt.mean
    cov = flt.cov
    var[0] = np.diag(cov)
    nees[0] = _nees(est[0] - truth.x[0], cov)
    clock = time.perf_counter_ns
    for k in range(1, K):
        u = u_all[k]
        zk = z[k]
        t0 = clock()
        flt.step(zk, u, dts[k - 1])
        step_ns[k - 1] = clock() - t0
        est[k] = flt.mean
        cov = flt.cov
        var[k] = np.diag(cov)
        nees[k] = _nees(est[k] - truth.x[k], cov)
        nis[k] = flt.health.nis
    err = est - truth.x
    err[:, 0] = _wrap(err[:, 0])
    sq = err**2
    late = truth.t >= BURN_IN
    bad = ~np.isfinite(est).all(axis=1)
    diverged = bool(
        bad.any()
        or (np.abs(err[late, 0]) > DIVERGENCE_DELTA).any()
        or (np.abs(err[late, 2]) > DIVERGENCE_EQ1).any()
    )
    counts = {k_: int(v) for k_, v in flt.health.counts.items()}
    mse = {
        name: sq[m].mean(axis=0) if m.any() else np.full(4, np.nan)
        for name, m in windows.masks(truth.t).items()
    }
    run = FilterRun(
        estimate=est,
        variance=var,
        sq_error=sq,
        nees=nees,
        nis=nis,
        step_ns=step_ns,
        counts=counts,
        diverged=diverged,
        mse=mse,
    )
    if not keep_trajectory:
        run.estimate = run.estimate[:0]
        run.variance = run.variance[:0]
    return run


def _nees(e: np.ndarray, cov: np.ndarray) -> float:
    e = e.copy()
    e[0] = _wrap(e[0])
    try:
        return float(e @ np.linalg.solve(cov, e))
    except np.linalg.LinAlgError:
        return float("inf")


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi
