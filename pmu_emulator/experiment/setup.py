"""The one rule that sets every filter's x0, P0, Q and R. Nothing here is fitted to the paper's results.

- **x0**: the steady state behind the first (noisy) frame, ``model.equilibrium(P_0, Q_0, Vt_0, theta_0)``:
  the estimator knows the system starts in steady state, nothing more.
- **P0**: the first frame's noise propagated through that map, ``J R J^T`` (``J`` = d x0 / d[P, Q] by
  central differences), plus a floor ``diag(1e-6 rad^2, (8.3e-5 pu)^2, 1e-6 pu^2, 1e-6 pu^2)``; the speed
  term is the C37.118.1 frequency-error limit 0.005 Hz over 60 Hz (the steady state has domega = 0).
- **R**: ``diag`` of each channel's noise variance (the paper's mixture: 0.9 * 1e-4 + 0.1 * 1e-3 = 1.9e-4
  pu^2). For a distribution without a variance (Cauchy) the Gaussian with the same interquartile range:
  ``(IQR / 1.349)^2``. ``r_scale`` multiplies it (the mis-specification study).
- **Q** (per frame): unmodelled disturbances of ``QFRAC`` = 1 % of 1 pu in the mechanical torque, the field
  voltage and (by symmetry) the q-axis voltage, each of that size over one frame ``dt``:
  ``sigma_domega = QFRAC dt / (2H)``, ``sigma_e'q = QFRAC dt / T'd0``, ``sigma_e'd = QFRAC dt / T'q0``.
  The torque disturbance is white within the frame, so it also moves delta (its integral):
  ``var(delta) = omega0^2 sigma_domega^2 dt^2 / 3``, ``cov(delta, domega) = omega0 sigma_domega^2 dt / 2``.
  ``q_scale`` multiplies it.
- The mixture-aware filter is given the noise's mixture itself (components, weights, means) with the same
  ``r_scale`` on every component variance; when the noise is not a Gaussian mixture (Laplace, Cauchy) it gets
  the one Gaussian R above, i.e. it is the UKF.
- The Huber UKF (robust update, threshold c = 1.345, the filter's default) gets the same R as the UKF.
- The EnKF has 100 members, no inflation and Gaussian perturbations from R (the textbook stochastic EnKF, as
  in the paper); its seed comes from the run's seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dse_stream.estimation.model import MachineParams, equilibrium
from dse_stream.estimation.noise import Cauchy, GaussianMixture, MeasurementNoise
from dse_stream.estimation.registry import make_filter

QFRAC = 0.01
P0_FLOOR = np.array([1e-6, (0.005 / 60.0) ** 2, 1e-6, 1e-6])
FILTERS = ("ukf", "enkf", "gsukf", "hukf")
FILTER_LABELS = {"ukf": "UKF", "enkf": "EnKF", "gsukf": "GS-UKF", "hukf": "Huber UKF"}


@dataclass(frozen=True)
class FilterSettings:
    """What may vary between cells of the study: R and Q scales, ensemble size, EnKF perturbations, and
    whether the filters use the paper's printed output equations (``paper_form``: e'd = 0, x'q = xq in h
    and f, a model mismatch against the two-axis simulator)."""

    r_scale: float = 1.0
    q_scale: float = 1.0
    members: int = 100
    perturbation: str = "gaussian"
    filters: tuple[str, ...] = FILTERS
    paper_form: bool = False


def measurement_covariance(noise: MeasurementNoise) -> np.ndarray:
    """R (2, 2) by the rule above (before ``r_scale``)."""
    return np.diag([_gaussian_equivalent_variance(c) for c in noise.channels])


def _gaussian_equivalent_variance(dist) -> float:
    v = float(dist.variance)
    if math.isfinite(v) and v > 0:
        return v
    if isinstance(dist, Cauchy):
        return (2.0 * dist.scale / 1.3489795003921634) ** 2
    raise ValueError(f"noise {dist!r} has no variance and no Gaussian equivalent known to this rule")


def process_covariance(p: MachineParams, dt: float, q_scale: float = 1.0) -> np.ndarray:
    """Q (4, 4) per frame of ``dt`` seconds by the rule above."""
    s_w2 = (QFRAC * dt / (2.0 * p.H)) ** 2
    Q = np.zeros((4, 4))
    Q[0, 0] = p.omega0**2 * s_w2 * dt**2 / 3.0
    Q[0, 1] = Q[1, 0] = p.omega0 * s_w2 * dt / 2.0
    Q[1, 1] = s_w2
    Q[2, 2] = (QFRAC * dt / p.Td01) ** 2
    Q[3, 3] = (QFRAC * dt / p.Tq01) ** 2
    return q_scale * Q


def initial_state(
    z0: np.ndarray, vt0: float, theta0: float, p: MachineParams, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(x0 (4,), P0 (4, 4))`` from the first noisy frame ``z0 = [P, Q]`` by the rule above."""
    x0, _, _ = equilibrium(float(z0[0]), float(z0[1]), float(vt0), float(theta0), p)
    J = np.empty((4, 2))
    for j in range(2):
        h = 1e-6
        dz = np.zeros(2)
        dz[j] = h
        xp, _, _ = equilibrium(*(z0 + dz), vt0, theta0, p)
        xm, _, _ = equilibrium(*(z0 - dz), vt0, theta0, p)
        J[:, j] = (xp - xm) / (2 * h)
    P0 = J @ R @ J.T + np.diag(P0_FLOOR)
    return x0, 0.5 * (P0 + P0.T)


def filter_mixture(noise: MeasurementNoise, r_scale: float) -> MeasurementNoise:
    """The measurement-noise model given to the mixture-aware filter (variances times ``r_scale``)."""
    if noise.is_mixture:
        chans = tuple(GaussianMixture(c.weights, c.means, c.variances * r_scale) for c in noise.channels)
    else:
        R = measurement_covariance(noise) * r_scale
        chans = tuple(GaussianMixture([1.0], [0.0], [R[i, i]]) for i in range(2))
    return MeasurementNoise(chans)


def make_filters(
    p: MachineParams,
    x0: np.ndarray,
    P0: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    noise: MeasurementNoise,
    settings: FilterSettings,
    seed: np.random.SeedSequence,
) -> dict:
    """Fresh filters ``{name: filter}`` for one run, all started from the same ``x0, P0``.

    ``R`` is already scaled by ``settings.r_scale``; ``noise`` is the true noise model of the run.
    """
    out = {}
    common = {"paper_form": settings.paper_form}
    for name in settings.filters:
        if name == "ukf":
            out[name] = make_filter("ukf", p, x0, P0, Q, R, **common)
        elif name == "enkf":
            mix = settings.perturbation == "mixture"
            out[name] = make_filter(
                "enkf",
                p,
                x0,
                P0,
                Q,
                R,
                members=settings.members,
                seed=np.random.default_rng(seed),
                perturbation=settings.perturbation,
                noise=filter_mixture(noise, settings.r_scale) if mix else None,
                **common,
            )
        elif name == "gsukf":
            out[name] = make_filter(
                "gsukf", p, x0, P0, Q, None, mixture=filter_mixture(noise, settings.r_scale), **common
            )
        elif name == "hukf":
            out[name] = make_filter("hukf", p, x0, P0, Q, R, **common)
        else:
            raise ValueError(f"unknown filter {name!r}; known: {FILTERS}")
    return out
