"""The estimator's Pt/Qt equal the simulator's network solution for gen 2 (same state, same terminal voltage).

The network side is the emulator's: bus voltage and injected current from its algebraic network solution,
S = V conj(I). Skipped, saying so, only when the emulator's simulator cannot be imported.
"""

import numpy as np
import pytest

from dse_stream.estimation.model import WSCC_GENERATORS, outputs

grid = pytest.importorskip("pmu_emulator.grid", reason="pmu_emulator.grid (the emulator's simulator) "
                           "is not importable")


def _check(snap, k):
    v, i = snap.gen_voltage[k], snap.gen_current[k]
    s_network = v * np.conj(i)
    pq_model = outputs(snap.states[k], abs(v), np.angle(v), WSCC_GENERATORS[k + 1])
    np.testing.assert_allclose(pq_model, [s_network.real, s_network.imag], rtol=0, atol=1e-9)


def test_model_outputs_match_network_solution_at_equilibrium():
    sim = grid.Simulation()
    _check(sim.snapshot(), 1)


def test_model_outputs_match_network_solution_during_the_bus5_trip():
    sim = grid.Simulation()
    sim.advance(0.5)
    sim.set_load(5, 0.0, 0.0)
    seen = []
    for _ in range(6):
        sim.advance(0.25)
        snap = sim.snapshot()
        _check(snap, 1)
        seen.append(snap.states[1, 1])
    assert max(abs(w) for w in seen) > 1e-5  # the machine is really moving
