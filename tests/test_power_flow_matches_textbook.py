"""The Newton power flow of the textbook WSCC 9-bus data reproduces the published solution
(../shared/reference/wscc9.md): voltages to 1e-3 pu, angles to 0.01 deg, generator P/Q to 0.01 pu."""

import math

import numpy as np
import pytest

from pmu_emulator.grid import PowerFlowError, Simulation, admittance_matrix, power_flow, wscc9_system

# Published solution (Anderson & Fouad; Sauer & Pai Example 7.1), bus: (V pu, angle deg)
PUBLISHED_BUS = {
    1: (1.040, 0.0), 2: (1.025, 9.28), 3: (1.025, 4.66), 4: (1.0258, -2.22), 5: (0.9956, -3.99),
    6: (1.0127, -3.69), 7: (1.0258, 3.72), 8: (1.0159, 0.73), 9: (1.0324, 1.97),
}
PUBLISHED_GEN = {1: (0.7164, 0.2705), 2: (1.63, 0.0665), 3: (0.85, -0.1086)}


@pytest.fixture(scope="module")
def solution():
    return power_flow(wscc9_system())


def test_bus_voltages_match_published_table(solution):
    system = wscc9_system()
    for bus, (vm, va) in PUBLISHED_BUS.items():
        v = solution.v[system.bus_index(bus)]
        assert abs(abs(v) - vm) <= 1e-3, f"bus {bus}: |V| = {abs(v):.5f}, published {vm}"
        angle = math.degrees(np.angle(v))
        assert abs(angle - va) <= 0.01, f"bus {bus}: angle {angle:.4f} deg, published {va}"


def test_generator_outputs_match_published_table(solution):
    for k, (p, q) in PUBLISHED_GEN.items():
        s = solution.s_gen[k - 1]
        assert abs(s.real - p) <= 0.01, f"gen {k}: P = {s.real:.4f}, published {p}"
        assert abs(s.imag - q) <= 0.01, f"gen {k}: Q = {s.imag:.4f}, published {q}"


def test_newton_converges_quadratically_to_machine_precision(solution):
    assert solution.mismatch < 1e-12
    assert solution.iterations <= 6


def test_admittance_matrix_is_symmetric_and_counts_line_charging():
    system = wscc9_system()
    y = admittance_matrix(system)
    assert np.allclose(y, y.T)
    # the row sums are the shunt elements: half the charging of every line at the bus
    for b in system.buses:
        i = system.bus_index(b.number)
        half_b = sum(0.5 * ln.b for ln in system.lines if b.number in (ln.from_bus, ln.to_bus))
        assert y[i].sum() == pytest.approx(1j * half_b, abs=1e-12)


def test_generator_2_initial_state_matches_published_values():
    snap = Simulation().snapshot()
    delta, _, eq1, ed1 = snap.states[1]
    assert math.degrees(delta) == pytest.approx(61.10, abs=0.01)
    assert eq1 == pytest.approx(0.7882, abs=1e-4)
    assert ed1 == pytest.approx(0.6222, abs=1e-4)
    assert snap.efd[1] == pytest.approx(1.7893, abs=1e-4)
    assert snap.tm[1] == pytest.approx(1.630, abs=1e-3)


def test_power_flow_reports_non_convergence():
    import dataclasses

    system = wscc9_system()
    loads = tuple(dataclasses.replace(ld, p=20 * ld.p) for ld in system.loads)
    heavy = dataclasses.replace(system, loads=loads)
    with pytest.raises(PowerFlowError, match="did not converge"):
        power_flow(heavy, max_iter=10)
