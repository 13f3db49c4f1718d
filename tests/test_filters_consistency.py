"""On the generator model with Gaussian noise of the configured R, the filters are consistent: the mean
NIS is the number of measurements, and the state error is within the reported covariance (mean NEES at most
about 4; below it because the filters carry a process noise Q that the noise-free truth does not have)."""

import math

import numpy as np
import pytest

from dse_stream.estimation import Inputs, make_filter, noise_preset
from dse_stream.estimation.model import WSCC_GENERATORS, equilibrium, outputs, propagate

GEN2 = WSCC_GENERATORS[2]
TH = math.radians(9.28)
DT = 1 / 60


def _truth(steps=400):
    x0, tm, efd = equilibrium(1.63, 0.0665, 1.025, TH, GEN2)
    xs, us = [], []
    x = x0.copy()
    for k in range(steps):
        u = Inputs(tm, efd, 1.025, TH + (0.03 if k * DT >= 2.0 else 0.0))  # a 0.03 rad angle step at 2 s
        if k:
            x = propagate(x, us[-1], GEN2, DT)
        xs.append(x)
        us.append(u)
    return x0, np.array(xs), us


@pytest.mark.parametrize("name", ["ukf", "enkf"])
def test_nis_and_nees_are_consistent_with_gaussian_noise(name):
    x0, xs, us = _truth()
    noise = noise_preset("gaussian", seed=3)
    R = noise.covariance
    P0 = np.diag([1e-4, 1e-8, 1e-5, 1e-5])
    rng = np.random.default_rng(4)
    f = make_filter(name, GEN2, x0 + rng.multivariate_normal(np.zeros(4), P0), P0,
                    np.diag([1e-10, 1e-12, 1e-10, 1e-10]), R, **({"members": 400} if name == "enkf" else {}))
    nis, nees = [], []
    for k in range(1, len(xs)):
        z = noise.apply(outputs(xs[k], us[k].Vt, us[k].theta, GEN2))
        f.predict(us[k - 1], DT)
        f.update(z, us[k])
        nis.append(f.health.nis)
        e = f.mean - xs[k]
        nees.append(e @ np.linalg.solve(f.cov, e))
    # chi-square means with 2 and 4 dof; the sample mean of ~400 correlated terms: generous bounds
    assert 1.6 < np.mean(nis) < 2.5, np.mean(nis)
    assert 1.0 < np.mean(nees) < 6.0, np.mean(nees)  # measured: about 2.4 (UKF) and 2.5 (EnKF)
