"""The mixture-aware (Gaussian-sum) and robust (Huber) filters, and filters by name."""

import numpy as np
import pytest

from dse_stream.estimation import FILTERS, HuberUKF, UnscentedKalmanFilter, make_filter, noise_preset
from dse_stream.estimation.linear import LinearModel
from dse_stream.estimation.model import WSCC_GENERATORS

F = np.array([[1.0, 0.1, 0.0, 0.0], [-0.2, 0.95, 0.0, 0.0], [0.0, 0.0, 0.98, 0.05], [0.0, 0.0, -0.05, 0.98]])
H = np.array([[1.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.5, 1.0]])
Q = np.diag([1e-5, 2e-5, 5e-6, 5e-6])
X0 = np.array([1.0, 0.0, -0.5, 0.3])
P0 = np.diag([1e-3, 1e-3, 1e-3, 1e-3])
PAPER = noise_preset("paper")


def test_huber_ukf_with_a_large_threshold_is_the_ukf():
    rng = np.random.default_rng(0)
    a = UnscentedKalmanFilter(LinearModel(F, H), X0, P0, Q, PAPER.covariance)
    b = HuberUKF(LinearModel(F, H), X0, P0, Q, PAPER.covariance, huber_c=1e9)
    for _ in range(50):
        z = H @ X0 + 0.02 * rng.standard_normal(2)
        for f in (a, b):
            f.predict(None, 1 / 60)
            f.update(z, None)
    np.testing.assert_allclose(b.mean, a.mean, atol=1e-14)
    np.testing.assert_allclose(b.cov, a.cov, atol=1e-14)


def test_huber_ukf_bounds_the_pull_of_an_outlier():
    steps = {}
    for name in ("ukf", "hukf"):
        f = make_filter(name, LinearModel(np.eye(4), H), X0, P0, Q * 0.01, PAPER.covariance)
        for _ in range(200):  # settle: the prior shrinks until R dominates S
            f.predict(None, 1 / 60)
            f.update(H @ X0, None)
        f.predict(None, 1 / 60)
        before = f.mean
        f.update(H @ X0 + np.array([0.3, 0.0]), None)  # ~ 20 sigma on the first channel
        steps[name] = np.abs(f.mean - before).max()
        assert f.health.outlier
    assert steps["hukf"] < 0.5 * steps["ukf"]


def _mse(name, runs=40, steps=150):
    rng = np.random.default_rng(123)
    noise = noise_preset("paper", seed=7)
    G = runs
    x = np.tile(X0, (G, 1)) + rng.multivariate_normal(np.zeros(4), P0, G)
    f = make_filter(name, LinearModel(F, H), np.tile(X0, (G, 1)), P0, Q, PAPER.covariance,
                    **({"mixture": PAPER} if name == "gsukf" else {}))
    err = []
    for _ in range(steps):
        x = x @ F.T + rng.multivariate_normal(np.zeros(4), Q, G)
        z = noise.apply(x @ H.T)
        f.predict(None, 1 / 60)
        f.update(z, None)
        err.append((f.mean - x) ** 2)
    return np.mean(err[20:], axis=(0, 1))


def test_gaussian_sum_ukf_beats_the_ukf_under_mixture_noise():
    # same truth and the same noisy measurements for both; R of the UKF = the mixture's covariance
    ukf, gs = _mse("ukf"), _mse("gsukf")
    assert gs.sum() < 0.97 * ukf.sum(), (gs, ukf)


def test_make_filter_knows_its_names_and_rejects_unknown_ones():
    assert set(FILTERS) == {"ukf", "enkf", "gsukf", "hukf"}
    g2 = WSCC_GENERATORS[2]
    x0 = np.array([1.07, 0.0, 0.79, 0.62])
    for name in FILTERS:
        opts = {"mixture": PAPER} if name == "gsukf" else {}
        f = make_filter(name, g2, x0, np.eye(4) * 1e-4, np.eye(4) * 1e-9, PAPER.covariance, **opts)
        assert f.name == name and f.mean.shape == (4,)
    with pytest.raises(ValueError, match="unknown filter 'pf'; known: ukf, enkf, gsukf, hukf"):
        make_filter("pf", g2, x0, np.eye(4), np.eye(4), np.eye(2))
    with pytest.raises(ValueError, match="filter 'ukf'.*members"):
        make_filter("ukf", g2, x0, np.eye(4), np.eye(4), np.eye(2), members=10)
    with pytest.raises(ValueError, match="needs mixture"):
        make_filter("gsukf", g2, x0, np.eye(4), np.eye(4), np.eye(2))
    with pytest.raises(ValueError, match="perturbation='mixture' needs noise"):
        make_filter("enkf", g2, x0, np.eye(4), np.eye(4), np.eye(2), perturbation="mixture")
