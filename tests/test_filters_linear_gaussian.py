"""On a linear-Gaussian problem the filters agree with the exact Kalman filter within their known error.

The UKF is exact for a linear model (up to rounding); the EnKF is a Monte Carlo approximation whose mean
error shrinks as 1/sqrt(N); the Gaussian-sum UKF with a one-component mixture is the UKF.
"""

import numpy as np
import pytest

from dse_stream.estimation import EnsembleKalmanFilter, GaussianMixture, GaussianSumUKF, UnscentedKalmanFilter
from dse_stream.estimation.linear import LinearModel
from dse_stream.estimation.noise import MeasurementNoise

F = np.array([[1.0, 0.1, 0.0, 0.0], [-0.2, 0.95, 0.0, 0.0], [0.0, 0.0, 0.98, 0.05], [0.0, 0.0, -0.05, 0.98]])
H = np.array([[1.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.5, 1.0]])
Q = np.diag([1e-3, 2e-3, 5e-4, 5e-4])
R = np.diag([1e-2, 2e-2])
X0 = np.array([1.0, 0.0, -0.5, 0.3])
P0 = np.diag([0.5, 0.5, 0.2, 0.2])


def simulate(T, seed):
    rng = np.random.default_rng(seed)
    x = X0 + rng.multivariate_normal(np.zeros(4), P0)
    zs = []
    for _ in range(T):
        x = F @ x + rng.multivariate_normal(np.zeros(4), Q)
        zs.append(H @ x + rng.multivariate_normal(np.zeros(2), R))
    return np.array(zs)


def kalman(zs):
    x, P = X0.copy(), P0.copy()
    means, covs = [], []
    for z in zs:
        x, P = F @ x, F @ P @ F.T + Q
        if np.isfinite(z).all():
            S = H @ P @ H.T + R
            K = P @ H.T @ np.linalg.inv(S)
            x, P = x + K @ (z - H @ x), (np.eye(4) - K @ H) @ P
        means.append(x)
        covs.append(P)
    return np.array(means), np.array(covs)


def run(f, zs):
    means, covs = [], []
    for z in zs:
        f.predict(None, 1 / 60)
        f.update(z, None)
        means.append(f.mean)
        covs.append(f.cov)
    return np.array(means), np.array(covs)


@pytest.mark.parametrize("alpha,kappa", [(1.0, 0.0), (0.5, 1.0), (1e-3, 0.0)])
def test_ukf_equals_exact_kalman_filter(alpha, kappa):
    zs = simulate(200, 1)
    zs[50:53] = np.nan  # missing frames: predict-only in both
    km, kc = kalman(zs)
    um, uc = run(UnscentedKalmanFilter(LinearModel(F, H), X0, P0, Q, R, alpha=alpha, kappa=kappa), zs)
    np.testing.assert_allclose(um, km, atol=1e-9)
    np.testing.assert_allclose(uc, kc, atol=1e-9)


def test_gsukf_with_one_component_equals_exact_kalman_filter():
    zs = simulate(100, 2)
    km, kc = kalman(zs)
    noise = MeasurementNoise((GaussianMixture([1.0], [0.0], [R[0, 0]]),
                              GaussianMixture([1.0], [0.0], [R[1, 1]])))
    gm, gc = run(GaussianSumUKF(LinearModel(F, H), X0, P0, Q, mixture=noise), zs)
    np.testing.assert_allclose(gm, km, atol=1e-9)
    np.testing.assert_allclose(gc, kc, atol=1e-9)


def test_gsukf_update_is_the_exact_moment_matched_mixture_posterior():
    # one update of a Gaussian prior with two-component noise, against the closed form
    mix = GaussianMixture([0.7, 0.3], [0.0, 0.2], [1e-2, 1e-1])
    noise = MeasurementNoise((mix, GaussianMixture([1.0], [0.0], [2e-2])))
    f = GaussianSumUKF(LinearModel(np.eye(4), H), X0, P0, np.zeros((4, 4)), mixture=noise)
    z = np.array([0.9, 0.1])
    f.update(z, None)
    post_w, post_x, post_P = [], [], []
    for w, mu, var in zip(mix.weights, mix.means, mix.variances, strict=True):
        Rk, muk = np.diag([var, 2e-2]), np.array([mu, 0.0])
        S = H @ P0 @ H.T + Rk
        K = P0 @ H.T @ np.linalg.inv(S)
        nu = z - H @ X0 - muk
        post_w.append(w * np.exp(-0.5 * nu @ np.linalg.solve(S, nu)) / np.sqrt(np.linalg.det(2 * np.pi * S)))
        post_x.append(X0 + K @ nu)
        post_P.append(P0 - K @ S @ K.T)
    a = np.array(post_w) / sum(post_w)
    xm = sum(ai * xi for ai, xi in zip(a, post_x, strict=True))
    Pm = sum(ai * (Pi + np.outer(xi - xm, xi - xm)) for ai, xi, Pi in zip(a, post_x, post_P, strict=True))
    np.testing.assert_allclose(f.mean, xm, atol=1e-12)
    np.testing.assert_allclose(f.cov, Pm, atol=1e-12)
    assert 0.05 < a[1] < 0.95  # both components matter in this case


def _enkf_mean_error(N, zs, km, runs):
    """RMS over time and runs of (EnKF mean - exact mean); runs are a batch with one seed each."""
    f = EnsembleKalmanFilter(LinearModel(F, H), np.tile(X0, (runs, 1)), P0, Q, R, members=N,
                             seed=list(range(1000 * N, 1000 * N + runs)))
    errs = []
    for z, k in zip(zs, km, strict=True):
        f.predict(None, 1 / 60)
        f.update(np.tile(z, (runs, 1)), None)
        errs.append(f.mean - k)
    return float(np.sqrt(np.mean(np.square(errs)))), f


def test_enkf_agrees_with_exact_kalman_filter_within_sampling_error():
    zs = simulate(100, 3)
    km, kc = kalman(zs)
    err, f = _enkf_mean_error(400, zs, km, runs=20)
    # sampling error of a mean of N draws from the posterior is sqrt(tr P / n / N); allow a factor 3
    scale = np.sqrt(np.mean(np.trace(kc, axis1=1, axis2=2)) / 4 / 400)
    assert err < 3 * scale
    # and the ensemble covariance is the Kalman covariance within sampling error
    np.testing.assert_allclose(f.cov.mean(axis=0), kc[-1], rtol=0.25, atol=2e-3)


def test_enkf_mean_error_shrinks_as_one_over_sqrt_n():
    zs = simulate(60, 4)
    km, _ = kalman(zs)
    Ns = [25, 100, 400, 1600]
    errs = [_enkf_mean_error(N, zs, km, runs=16)[0] for N in Ns]
    slope = np.polyfit(np.log(Ns), np.log(errs), 1)[0]
    assert -0.65 < slope < -0.35, (errs, slope)


def test_enkf_with_perturbations_drawn_from_the_noise_model_agrees_with_kalman():
    # a one-component "mixture" equal to R: the mixture path must give the Gaussian answer
    zs = simulate(100, 5)
    km, kc = kalman(zs)
    noise = MeasurementNoise((GaussianMixture([1.0], [0.0], [R[0, 0]]),
                              GaussianMixture([1.0], [0.0], [R[1, 1]])))
    runs, N = 20, 400
    f = EnsembleKalmanFilter(LinearModel(F, H), np.tile(X0, (runs, 1)), P0, Q, None, members=N,
                             perturbation="mixture", noise=noise, seed=9)
    errs = []
    for z, k in zip(zs, km, strict=True):
        f.predict(None, 1 / 60)
        f.update(np.tile(z, (runs, 1)), None)
        errs.append(f.mean - k)
    scale = np.sqrt(np.mean(np.trace(kc, axis1=1, axis2=2)) / 4 / N)
    assert np.sqrt(np.mean(np.square(errs))) < 3 * scale
    np.testing.assert_allclose(f.cov.mean(axis=0), kc[-1], rtol=0.25, atol=2e-3)


def test_enkf_inflation_widens_the_ensemble():
    zs = simulate(50, 6)
    spread = {}
    for infl in (1.0, 1.05):
        f = EnsembleKalmanFilter(LinearModel(F, H), X0, P0, Q, R, members=200, inflation=infl, seed=1)
        run(f, zs)
        spread[infl] = np.trace(f.cov)
    assert spread[1.05] > 1.2 * spread[1.0]
