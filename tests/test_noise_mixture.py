"""Noise models: the mixture sampler's moments match its parameters; presets; loss; validation; dicts."""

import math

import numpy as np
import pytest
from scipy import integrate

from dse_stream.estimation.noise import (
    PRESETS,
    Cauchy,
    GaussianMixture,
    Laplace,
    MeasurementNoise,
    NoiseError,
    noise_from_dict,
    noise_preset,
)


@pytest.mark.parametrize("mix", [
    GaussianMixture([0.9, 0.1], [0.0, 0.0], [1e-4, 1e-3]),
    GaussianMixture([0.5, 0.3, 0.2], [-0.1, 0.05, 0.3], [1e-3, 4e-3, 1e-2]),
    GaussianMixture([1.0], [0.2], [0.5]),
])
def test_mixture_sample_moments_match_parameters(mix):
    n = 400_000
    x = mix.sample(np.random.default_rng(0), n)
    assert x.shape == (n,)
    se_mean = math.sqrt(mix.variance / n)
    assert abs(x.mean() - mix.mean) < 5 * se_mean
    # the variance of the sample variance needs the fourth central moment
    c = mix.means - mix.mean
    m4 = float(mix.weights @ (c ** 4 + 6 * c ** 2 * mix.variances + 3 * mix.variances ** 2))
    assert abs(x.var() - mix.variance) < 5 * math.sqrt((m4 - mix.variance ** 2) / n)
    # component frequencies: a draw within the narrow cluster
    if mix.n_components == 3:
        assert abs(np.mean(x > 0.2) - _mass_above(mix, 0.2)) < 0.005


def _mass_above(mix, t):
    from scipy.stats import norm
    return float(sum(w * norm.sf(t, m, math.sqrt(v)) for w, m, v in zip(mix.weights, mix.means, mix.variances,
                                                                        strict=True)))


def test_mixture_pdf_integrates_to_one_and_mean_variance_are_closed_form():
    mix = GaussianMixture([0.9, 0.1], [-0.005, 0.045], [1e-4, 1e-3])
    total, _ = integrate.quad(mix.pdf, -1, 1, points=[-0.005, 0.045], limit=200)
    assert total == pytest.approx(1.0, abs=1e-8)
    mean, _ = integrate.quad(lambda x: x * mix.pdf(x), -1, 1, points=[-0.005, 0.045], limit=200)
    var, _ = integrate.quad(lambda x: (x - mean) ** 2 * mix.pdf(x), -1, 1, points=[-0.005, 0.045], limit=200)
    assert mix.mean == pytest.approx(mean, abs=1e-12)
    assert mix.variance == pytest.approx(var, rel=1e-8)


def test_paper_preset_is_the_papers_mixture():
    noise = noise_preset("paper")
    for ch in noise.channels:
        np.testing.assert_array_equal(ch.weights, [0.9, 0.1])
        np.testing.assert_array_equal(ch.means, [0.0, 0.0])
        np.testing.assert_array_equal(ch.variances, [1e-4, 1e-3])
    np.testing.assert_allclose(noise.covariance, np.diag([1.9e-4, 1.9e-4]))


def test_every_preset_samples_with_the_stated_moments():
    for name in PRESETS:
        noise = noise_preset(name, seed=3)
        d = noise.sample(200_000)
        assert d.shape == (200_000, 2)
        if name in ("paper", "bimodal", "gaussian", "laplace"):
            expected = [ch.variance for ch in noise.channels]
            np.testing.assert_allclose(d.var(axis=0), expected, rtol=0.03)
            if name != "bimodal":
                np.testing.assert_allclose(expected, 1.9e-4, rtol=1e-12)  # the paper mixture's variance
            np.testing.assert_allclose(d.mean(axis=0), 0.0, atol=2e-4)
        elif name == "cauchy":
            assert np.median(np.abs(d)) == pytest.approx(0.01, rel=0.03)  # median |X| = scale
        else:
            assert not d.any()
    bimodal = noise_preset("bimodal").channels[0]
    assert bimodal.pdf(-0.012) > bimodal.pdf(0.012) < bimodal.pdf(0.028)  # two modes


def test_laplace_and_cauchy_parameters():
    lap = Laplace(0.1, 0.02)
    assert lap.variance == pytest.approx(8e-4)
    assert integrate.quad(lap.pdf, -1, 1, points=[0.1])[0] == pytest.approx(1.0, abs=1e-8)
    c = Cauchy(0.0, 0.5)
    assert math.isnan(c.mean) and math.isinf(c.variance)
    x = c.sample(np.random.default_rng(0), 100_000)
    assert np.quantile(x, 0.75) == pytest.approx(0.5, rel=0.03)


def test_noise_is_reproducible_from_its_seed():
    a = noise_preset("paper", seed=42).apply(np.ones((100, 2)))
    b = noise_preset("paper", seed=42).apply(np.ones((100, 2)))
    c = noise_preset("paper", seed=43).apply(np.ones((100, 2)))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_packet_loss_at_the_given_probability():
    noise = noise_preset("none", loss_probability=0.2, seed=0)
    z = noise.apply(np.ones((50_000, 2)))
    lost = np.isnan(z).all(axis=1)
    assert np.isnan(z).any(axis=1).sum() == lost.sum()  # a lost frame loses both channels
    assert lost.mean() == pytest.approx(0.2, abs=0.01)
    np.testing.assert_array_equal(z[~lost], 1.0)


@pytest.mark.parametrize("kwargs,match", [
    (dict(weights=[0.9, 0.2], means=[0, 0], variances=[1, 1]), r"weights: must be >= 0 and sum to 1"),
    (dict(weights=[1.1, -0.1], means=[0, 0], variances=[1, 1]), r"weights"),
    (dict(weights=[0.5, 0.5], means=[0, 0], variances=[1, 0]), r"variances: must be > 0"),
    (dict(weights=[0.5, 0.5], means=[0], variances=[1, 1]), r"same length"),
    (dict(weights=[0.5, 0.5], means=[0, np.nan], variances=[1, 1]), r"means: must be finite"),
])
def test_mixture_validation_errors_are_clear(kwargs, match):
    with pytest.raises(NoiseError, match=match):
        GaussianMixture(**kwargs)


def test_noise_from_dict_builds_per_channel_models():
    noise = noise_from_dict({"seed": 7, "loss_probability": 0.01,
                             "Pt": {"type": "mixture", "weights": [0.9, 0.1], "variances": [1e-4, 1e-3]},
                             "Qt": {"type": "laplace", "scale": 0.01}})
    assert isinstance(noise.channels[0], GaussianMixture) and isinstance(noise.channels[1], Laplace)
    assert noise.loss_probability == 0.01
    np.testing.assert_array_equal(noise.channels[0].means, [0.0, 0.0])
    only_p = noise_from_dict({"Pt": {"preset": "gaussian"}})
    assert only_p.channels[1].variance == 0.0
    assert noise_from_dict({"preset": "paper"}).is_mixture


@pytest.mark.parametrize("d,match", [
    ({"preset": "papr"}, r"noise\.preset: unknown noise preset 'papr'"),
    ({"Pt": {"type": "mixture", "weights": [0.5, 0.6], "variances": [1, 1]}}, r"noise\.Pt\.weights"),
    ({"Qt": {"type": "gaussian"}}, r"noise\.Qt\.variance: missing"),
    ({"Qt": {"type": "gaussian", "variance": -1}}, r"noise\.Qt\.variance: must be a positive"),
    ({"Pt": {"type": "uniform"}}, r"noise\.Pt\.type: unknown noise type 'uniform'"),
    ({"Pt": {"type": "laplace", "scale": 1, "mean": 0}}, r"noise\.Pt: unknown key\(s\) \['mean'\]"),
    ({"loss_probability": 1.5}, r"noise\.loss_probability"),
    ({"seed": "x"}, r"noise\.seed"),
    ({"channels": 2}, r"noise: unknown key\(s\) \['channels'\]"),
    ({"preset": "paper", "Pt": {"preset": "paper"}}, r"either 'preset' or per-channel"),
])
def test_noise_from_dict_errors_name_the_key(d, match):
    with pytest.raises(NoiseError, match=match):
        noise_from_dict(d)


def test_joint_components_of_independent_channels():
    noise = MeasurementNoise((GaussianMixture([0.9, 0.1], [0, 0], [1e-4, 1e-3]),
                              GaussianMixture([0.6, 0.4], [0.1, -0.1], [1e-2, 2e-2])))
    w, mu, cov = noise.joint_components()
    assert w.shape == (4,) and mu.shape == (4, 2) and cov.shape == (4, 2, 2)
    assert w.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(w @ mu, [0.0, 0.6 * 0.1 - 0.4 * 0.1])
    with pytest.raises(NoiseError, match="Gaussian-mixture channels"):
        noise_preset("laplace").joint_components()
