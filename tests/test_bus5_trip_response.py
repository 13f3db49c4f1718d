"""The paper's event (the bus-5 load disconnected at t = 3.5 s): gen 2 accelerates, the frequency rises,
and with the governors the system settles at the droop's new equilibrium."""

import numpy as np
import pytest

from pmu_emulator.grid import Simulation
from pmu_emulator.scenario import Scenario, ScenarioRunner


def _run(duration: float, **options):
    sim = Simulation(**options)
    runner = ScenarioRunner(Scenario.paper(), sim)
    frames = []
    while sim.t < duration - 1e-9:
        runner.advance(1 / 60)
        frames.append(sim.snapshot())
    return sim, frames


def _coi_speed(sim, snap):
    h = np.array([g.machine.H for g in sim.system.generators])
    return float(h @ snap.states[:, 1] / h.sum())


@pytest.fixture(scope="module")
def with_governor():
    return _run(40.0, governor=True)


def test_nothing_moves_before_the_event(with_governor):
    sim, frames = with_governor
    before = [f for f in frames if f.t < 3.5 - 1e-9]
    assert max(np.max(np.abs(f.states[:, 1])) for f in before) < 1e-12


def test_gen2_accelerates_and_the_frequency_rises(with_governor):
    sim, frames = with_governor
    just_after = next(f for f in frames if f.t > 3.5 + 0.05)
    at_event = next(f for f in frames if abs(f.t - 3.5) < 1e-9)
    assert at_event.p[1] < 1.63 - 0.2  # gen 2's electrical power drops at once: Tm > Pe
    assert just_after.states[1, 1] > 1e-4  # gen 2 speeds up
    assert _coi_speed(sim, just_after) > 0
    peak = max(_coi_speed(sim, f) for f in frames)
    assert peak * 60.0 > 0.3  # the frequency rises by a visible fraction of a hertz


def test_with_governors_the_system_settles_at_the_droop_equilibrium(with_governor):
    sim, frames = with_governor
    tail = [f for f in frames if f.t > 30.0]
    speeds = np.array([f.states[:, 1] for f in tail])
    assert np.ptp(speeds) < 1e-5  # no swing left: all machines at one steady speed
    final = tail[-1]
    domega = float(np.mean(final.states[:, 1]))
    assert domega > 0
    gain = np.array([g.rating_mva / sim.system.base_mva / g.governor.R for g in sim.system.generators])
    # steady state of T dTm/dt = Pref - Tm - gain domega, and Tm = Pe
    assert final.tm == pytest.approx(sim.pref - gain * domega, abs=1e-5)
    assert final.tm == pytest.approx(final.p, abs=1e-5)
    # and the deltas have stopped moving relative to each other
    rel = np.array([f.states[1:, 0] - f.states[0, 0] for f in tail])
    assert np.ptp(rel, axis=0).max() < 1e-4


def test_without_governors_the_speed_keeps_rising():
    sim, frames = _run(12.0, governor=False)
    coi = np.array([_coi_speed(sim, f) for f in frames if f.t > 5.0])
    assert np.all(np.diff(coi[::30]) > 0)  # no droop, D = 0: the surplus power keeps accelerating the rotors
    assert np.all(frames[-1].tm == pytest.approx(frames[0].tm, abs=0))


def test_classical_model_gives_the_same_direction_of_response():
    sim, frames = _run(6.0, machine_model="classical", governor=True)
    just_after = next(f for f in frames if f.t > 3.55)
    assert just_after.states[1, 1] > 1e-4
    assert _coi_speed(sim, just_after) > 0
