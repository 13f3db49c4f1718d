"""The Monte Carlo machinery: same noise for every filter of a run, reproducible seeds, the setup rule."""

import numpy as np
import pytest

from dse_stream.estimation.noise import noise_preset
from pmu_emulator.experiment import main as exp
from pmu_emulator.experiment import setup
from pmu_emulator.experiment.run import Windows
from pmu_emulator.experiment.stats import paired_difference
from pmu_emulator.experiment.truth import simulate_truth


@pytest.fixture(scope="module")
def truth():
    return simulate_truth(duration=4.0)


def test_truth_is_steady_before_the_trip_and_moves_after_it(truth):
    before = truth.t < truth.event_time
    assert np.ptp(truth.x[before], axis=0).max() < 1e-9
    assert np.ptp(truth.p[~before]) > 0.01
    assert truth.frames == 241 and truth.t[1] == pytest.approx(1 / 60)


def test_identical_filters_on_the_same_noise_give_exactly_zero_paired_difference(truth, monkeypatch):
    original = setup.make_filters

    def with_twins(p, x0, P0, Q, R, noise, settings, seed):
        out = original(p, x0, P0, Q, R, noise, settings, seed)
        twins = original(p, x0, P0, Q, R, noise, settings, seed)  # same rule, same seed
        out.update({f"{k}_twin": v for k, v in twins.items()})
        return out

    monkeypatch.setattr(setup, "make_filters", with_twins)
    cell = exp.run_cell(
        truth,
        "paper",
        setup.FilterSettings(members=20),
        exp.run_seeds(3, 3),
        Windows(truth.event_time),
        "twins",
    )
    for name in ("ukf", "enkf", "gsukf", "hukf"):
        a = np.array([r.mse["all"][2] for r in cell.runs[name]])
        b = np.array([r.mse["all"][2] for r in cell.runs[f"{name}_twin"]])
        d = paired_difference(a, b)
        assert d.diff.estimate == 0.0 and d.p_value == 1.0
    # and the filters of one run differ from each other (they are not trivially the same filter)
    ukf = np.array([r.mse["all"][2] for r in cell.runs["ukf"]])
    enkf = np.array([r.mse["all"][2] for r in cell.runs["enkf"]])
    assert not np.array_equal(ukf, enkf)


def test_runs_are_reproducible_from_the_master_seed_and_differ_between_seeds(truth):
    s = setup.FilterSettings(members=10, filters=("ukf", "enkf"))
    w = Windows(truth.event_time)
    a = exp.run_cell(truth, "paper", s, exp.run_seeds(5, 2), w, "a")
    b = exp.run_cell(truth, "paper", s, exp.run_seeds(5, 2), w, "b")
    c = exp.run_cell(truth, "paper", s, exp.run_seeds(6, 2), w, "c")
    for f in ("ukf", "enkf"):
        assert [r.mse["all"].tolist() for r in a.runs[f]] == [r.mse["all"].tolist() for r in b.runs[f]]
        assert a.runs[f][0].mse["all"][0] != c.runs[f][0].mse["all"][0]
    # run r's seeds do not depend on the number of runs (sensitivity cells reuse the first runs' noise)
    assert exp.run_seeds(5, 2)[1][0].entropy == exp.run_seeds(5, 9)[1][0].entropy
    assert exp.run_seeds(5, 2)[1][0].spawn_key == exp.run_seeds(5, 9)[1][0].spawn_key


def test_r_is_the_mixture_variance_and_cauchy_gets_its_iqr_equivalent():
    assert np.allclose(setup.measurement_covariance(noise_preset("paper")), np.diag([1.9e-4, 1.9e-4]))
    r = setup.measurement_covariance(noise_preset("cauchy"))
    # Cauchy(0, 0.01): quartiles at +-0.01, normal quartiles at +-0.6745 sigma
    assert r[0, 0] == pytest.approx((0.01 / 0.6744897501960817) ** 2)


def test_q_is_positive_definite_and_scales(truth):
    Q = setup.process_covariance(truth.machine, 1 / 60)
    assert np.linalg.eigvalsh(Q).min() > 0
    assert np.allclose(setup.process_covariance(truth.machine, 1 / 60, 10.0), 10 * Q)
    assert np.sqrt(Q[1, 1]) == pytest.approx(0.01 / 60 / (2 * truth.machine.H))


def test_initial_state_from_a_noise_free_frame_is_the_true_equilibrium(truth):
    R = setup.measurement_covariance(noise_preset("paper"))
    x0, P0 = setup.initial_state(truth.z[0], truth.vt[0], truth.theta[0], truth.machine, R)
    assert np.allclose(x0, truth.x[0], atol=1e-9)
    assert np.linalg.eigvalsh(P0).min() > 0
    # the initial error from one noisy frame is of the size P0 says (NEES ~ chi2(4), averaged over draws)
    rng = np.random.default_rng(0)
    nees = []
    for _ in range(400):
        z0 = truth.z[0] + rng.normal(0.0, np.sqrt(1.9e-4), 2)
        x, P = setup.initial_state(z0, truth.vt[0], truth.theta[0], truth.machine, R)
        e = x - truth.x[0]
        nees.append(e @ np.linalg.solve(P, e))
    assert 1.0 < np.mean(nees) < 4.0  # 2 of the 4 directions carry the noise, the floor the rest


class _Oracle:
    """A stand-in filter whose estimate is the truth plus a fixed offset, with a fixed covariance."""

    def __init__(self, truth, offset, var):
        self.truth, self.offset, self.k = truth, np.asarray(offset, float), 0
        self.cov = np.diag(var)

    @property
    def mean(self):
        return self.truth.x[self.k] + self.offset

    @property
    def health(self):
        from types import SimpleNamespace

        return SimpleNamespace(nis=2.0, counts={"updates": self.k})

    def step(self, z, u, dt):
        assert dt == pytest.approx(1 / 60)
        self.k += 1


def test_run_filter_scores_errors_nees_and_divergence_against_the_truth(truth):
    from pmu_emulator.experiment.run import run_filter

    w = Windows(truth.event_time)
    good = run_filter(_Oracle(truth, [0.01, 0, 0.002, 0], [1e-4, 1e-6, 1e-6, 1e-6]), truth, truth.z, w)
    assert good.mse["all"] == pytest.approx([1e-4, 0.0, 4e-6, 0.0])
    assert good.nees == pytest.approx(np.full(truth.frames, 1.0 + 4.0))
    assert not good.diverged and good.step_ns.size == truth.frames - 1
    bad = run_filter(_Oracle(truth, [0.3, 0, 0, 0], [1e-4, 1e-6, 1e-6, 1e-6]), truth, truth.z, w)
    assert bad.diverged


def test_the_event_windows_partition_the_frames(truth):
    m = Windows(truth.event_time, 2.0).masks(truth.t)
    total = m["before"].astype(int) + m["during"] + m["after"]
    assert (total == 1).all() and m["all"].all()
    assert truth.t[m["during"]].min() == pytest.approx(3.5)
