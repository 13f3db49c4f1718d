"""The one rule that sets every filter's x0, P0, Q and R (the daemon's and the reproduction's). Nothing here
is fitted to the paper's results.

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

Shapes: states ``[delta (rad), domega (pu), e'q (pu), e'd (pu)]`` (4,), measurements ``[Pt, Qt]`` (pu) (2,).
"""

from __future__ import annotations

import math

import numpy as np

from .model import MachineParams, equilibrium
from .noise import Cauchy, GaussianMixture, MeasurementNoise

QFRAC = 0.01
"""Size of the unmodelled torque, field and q-axis disturbance per frame, as a fraction of 1 pu."""
P0_FLOOR = np.array([1e-6, (0.005 / 60.0) ** 2, 1e-6, 1e-6])
"""Diagonal floor added to P0 (rad^2, pu^2, pu^2, pu^2)."""
PAPER_R = np.diag([1.9e-4, 1.9e-4])
"""R (pu^2) of the paper's mixture, 0.9 * 1e-4 + 0.1 * 1e-3 on each channel."""
_IQR_OF_STD_NORMAL = 1.3489795003921634
_FD_STEP = 1e-6  # pu, central-difference step of J = d x0 / d[P, Q]


def measurement_covariance(noise: MeasurementNoise) -> np.ndarray:
    """R (2, 2) in pu^2 by the rule above (before ``r_scale``)."""
    return np.diag([gaussian_equivalent_variance(c) for c in noise.channels])


def gaussian_equivalent_variance(dist) -> float:
    """One channel's variance (pu^2), or for a Cauchy the variance of the Gaussian with its IQR."""
    v = float(dist.variance)
    if math.isfinite(v) and v > 0:
        return v
    if isinstance(dist, Cauchy):
        return (2.0 * dist.scale / _IQR_OF_STD_NORMAL) ** 2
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
    """``(x0 (4,), P0 (4, 4))`` from a frame ``z0 = [P, Q]`` (pu) at ``vt0`` (pu), ``theta0`` (rad), whose
    noise covariance is ``R`` (2, 2), by the rule above."""
    z0 = np.asarray(z0, dtype=float)
    x0, _, _ = equilibrium(float(z0[0]), float(z0[1]), float(vt0), float(theta0), p)
    J = np.empty((4, 2))
    for j in range(2):
        dz = np.zeros(2)
        dz[j] = _FD_STEP
        xp, _, _ = equilibrium(*(z0 + dz), vt0, theta0, p)
        xm, _, _ = equilibrium(*(z0 - dz), vt0, theta0, p)
        J[:, j] = (xp - xm) / (2 * _FD_STEP)
    P0 = J @ R @ J.T + np.diag(P0_FLOOR)
    return x0, 0.5 * (P0 + P0.T)


def single_gaussian_noise(R: np.ndarray) -> MeasurementNoise:
    """One zero-mean Gaussian per channel with the variances on ``R``'s diagonal (2, 2), pu^2."""
    return MeasurementNoise(tuple(GaussianMixture([1.0], [0.0], [R[i, i]]) for i in range(2)))


def filter_mixture(noise: MeasurementNoise, r_scale: float) -> MeasurementNoise:
    """The measurement-noise model given to the mixture-aware filter (variances times ``r_scale``)."""
    if noise.is_mixture:
        chans = tuple(GaussianMixture(c.weights, c.means, c.variances * r_scale) for c in noise.channels)
        return MeasurementNoise(chans)
    return single_gaussian_noise(measurement_covariance(noise) * r_scale)
