"""Newton-Raphson power flow (polar coordinates, full Jacobian) and the bus admittance matrix.

Per unit on the system base; angles in radians. Loads are constant power in the power flow.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pmu_emulator.grid.wscc9 import System


def admittance_matrix(system: System, in_service: np.ndarray | None = None) -> np.ndarray:
    """Bus admittance matrix ``Y`` (n_bus, n_bus) complex, pi-model branches, no loads.

    ``in_service`` is a boolean mask over ``system.lines`` (default: all lines in service).
    """
    n = len(system.buses)
    y = np.zeros((n, n), dtype=complex)
    for k, ln in enumerate(system.lines):
        if in_service is not None and not in_service[k]:
            continue
        i, j = system.bus_index(ln.from_bus), system.bus_index(ln.to_bus)
        ys = 1.0 / complex(ln.r, ln.x)
        ysh = 0.5j * ln.b
        y[i, i] += ys + ysh
        y[j, j] += ys + ysh
        y[i, j] -= ys
        y[j, i] -= ys
    return y


@dataclass(frozen=True)
class PowerFlowResult:
    """A converged power flow.

    ``v`` (n_bus,) complex bus voltages; ``s_gen`` (n_gen,) complex generator injections in the order of
    ``system.generators``; ``s_load`` (n_bus,) complex scheduled load; ``iterations``; ``mismatch``
    (max |dS| in pu at the solution).
    """

    v: np.ndarray
    s_gen: np.ndarray
    s_load: np.ndarray
    iterations: int
    mismatch: float

    @property
    def vm(self) -> np.ndarray:
        return np.abs(self.v)

    @property
    def va_deg(self) -> np.ndarray:
        return np.degrees(np.angle(self.v))


class PowerFlowError(RuntimeError):
    """The Newton iteration did not converge."""


def power_flow(system: System, tol: float = 1e-12, max_iter: int = 30) -> PowerFlowResult:
    """Solve the power flow of ``system`` by Newton's method from a flat start.

    Slack bus: fixed V and angle 0. PV buses: generator ``p_set`` and ``v_set``. PQ buses: scheduled loads.
    Converges when the largest power mismatch is below ``tol`` (pu); raises ``PowerFlowError`` otherwise.
    """
    n = len(system.buses)
    y = admittance_matrix(system)
    kinds = [b.kind for b in system.buses]
    slack = [i for i, k in enumerate(kinds) if k == "slack"]
    if len(slack) != 1:
        raise ValueError(f"power flow needs exactly one slack bus, got {len(slack)}")
    pv = [i for i, k in enumerate(kinds) if k == "pv"]
    pq = [i for i, k in enumerate(kinds) if k == "pq"]

    s_load = np.zeros(n, dtype=complex)
    for ld in system.loads:
        s_load[system.bus_index(ld.bus)] += complex(ld.p, ld.q)
    s_sched = -s_load.copy()
    vm = np.ones(n)
    va = np.zeros(n)
    for b in system.buses:
        if b.kind in ("slack", "pv"):
            vm[system.bus_index(b.number)] = b.v_set
    for g in system.generators:
        i = system.bus_index(g.bus)
        if kinds[i] == "pv":
            s_sched[i] += g.p_set
            vm[i] = g.v_set

    ang_idx = np.array(pv + pq, dtype=int)  # unknown angles
    mag_idx = np.array(pq, dtype=int)  # unknown magnitudes
    mismatch = np.inf
    for it in range(max_iter + 1):
        v = vm * np.exp(1j * va)
        current = y @ v
        ds = v * np.conj(current) - s_sched
        f = np.concatenate((ds.real[ang_idx], ds.imag[mag_idx]))
        mismatch = float(np.max(np.abs(f)))
        if mismatch < tol:
            break
        if it == max_iter:
            raise PowerFlowError(f"power flow did not converge in {max_iter} iterations "
                                 f"(mismatch {mismatch:.3g} pu)")
        # dS/dVa and dS/dVm (complex), then the real Jacobian rows [dP; dQ] for the unknowns.
        dva = 1j * np.diag(v) @ np.conj(np.diag(current) - y @ np.diag(v))
        vnorm = v / np.abs(v)
        dvm = np.diag(v) @ np.conj(y @ np.diag(vnorm)) + np.conj(np.diag(current)) @ np.diag(vnorm)
        jac = np.block([
            [dva.real[np.ix_(ang_idx, ang_idx)], dvm.real[np.ix_(ang_idx, mag_idx)]],
            [dva.imag[np.ix_(mag_idx, ang_idx)], dvm.imag[np.ix_(mag_idx, mag_idx)]],
        ])
        dx = np.linalg.solve(jac, -f)
        va[ang_idx] += dx[: len(ang_idx)]
        vm[mag_idx] += dx[len(ang_idx):]

    v = vm * np.exp(1j * va)
    s_bus = v * np.conj(y @ v) + s_load  # what the generators inject
    s_gen = np.array([s_bus[system.bus_index(g.bus)] for g in system.generators])
    return PowerFlowResult(v=v, s_gen=s_gen, s_load=s_load, iterations=it, mismatch=mismatch)
