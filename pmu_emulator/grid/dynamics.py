"""Multi-machine dynamics of a power system: two-axis (or classical) machines, DC1 exciters, governors.

The machine equations are ``dse_stream.estimation.model.derivatives`` (the estimator's model), compiled
with numba together with the rest of the right-hand side; they are not written again here. Per unit on the
system base, angles in electrical radians in the nominal-frequency network frame, time in seconds.

Per machine ``i`` the state is ``x[i] = [delta, domega, e'q, e'd]`` (the model's order), the exciter state
``exc[i] = [Efd, VR, RF]`` and the governor output ``tm[i]``. The network (constant-impedance loads) is
Kron-reduced to the generator terminal buses once per topology/load change; at every evaluation of the
right-hand side the stator equations (linear in the terminal voltages for given ``delta``, exact for
``x'd != x'q``) and the reduced network are solved together as one real 6 x 6 linear system.
Integration: classical RK4 with a fixed step ``dt``. See ``docs/emulator.md``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from dse_stream.estimation import model
from pmu_emulator.grid.powerflow import PowerFlowResult, admittance_matrix, power_flow
from pmu_emulator.grid.wscc9 import System, wscc9_system

MACHINE_MODELS = ("two-axis", "classical")


# The machine equations: ``model._rates_row`` is the numba-jitable form of ``model.derivatives`` (same source,
# ``register_jitable``), taking one machine's scalars and its row of ``model.params_array``.
_machine_rates = model._rates_row
_XD1, _XQ1 = model.PARAM_FIELDS.index("xd1"), model.PARAM_FIELDS.index("xq1")


# Columns of the packed state ``y`` (n_gen, 8): machine [delta, domega, e'q, e'd], exciter [Efd, VR, RF], Tm.
_N_COLS = 8
_EFD, _VR, _RF, _TM = 4, 5, 6, 7


@numba.njit(cache=True)
def _solve_in_place(a, b):  # pragma: no cover - jitted
    """Solve ``a z = b`` by Gaussian elimination with partial pivoting, in place: ``b`` becomes ``z``."""
    n = b.shape[0]
    for k in range(n):
        piv = k
        big = abs(a[k, k])
        for r in range(k + 1, n):
            if abs(a[r, k]) > big:
                big = abs(a[r, k])
                piv = r
        if piv != k:
            for c in range(k, n):
                a[k, c], a[piv, c] = a[piv, c], a[k, c]
            b[k], b[piv] = b[piv], b[k]
        inv = 1.0 / a[k, k]
        for r in range(k + 1, n):
            f = a[r, k] * inv
            if f != 0.0:
                for c in range(k + 1, n):
                    a[r, c] -= f * a[k, c]
                b[r] -= f * b[k]
    for k in range(n - 1, -1, -1):
        acc = b[k]
        for c in range(k + 1, n):
            acc -= a[k, c] * b[c]
        b[k] = acc / a[k, k]


@numba.njit(cache=True)
def _terminal_voltages(y, a_const, prm, a, z):  # pragma: no cover - jitted
    """Generator terminal voltages into ``z`` (2n,) as ``[Re V..., Im V...]`` for the packed state ``y``.

    ``a_const`` (2n, 2n) is the real form of ``M = Y_red - j diag((1/x'd + 1/x'q)/2)``; the saliency term
    ``c_i conj(V_i)``, ``c_i = j (1/x'q - 1/x'd)/2 exp(2 j (delta_i - pi/2))``, is added on the diagonal
    blocks; ``a`` (2n, 2n) is work space.
    """
    n = y.shape[0]
    a[:, :] = a_const
    for i in range(n):
        phi = y[i, 0] - 0.5 * np.pi
        xd1, xq1 = prm[i, _XD1], prm[i, _XQ1]
        ydiff = 0.5 * (1.0 / xq1 - 1.0 / xd1)
        s2, c2 = np.sin(2.0 * phi), np.cos(2.0 * phi)
        cr = -ydiff * s2
        ci = ydiff * c2
        a[i, i] -= cr
        a[i, n + i] -= ci
        a[n + i, i] -= ci
        a[n + i, n + i] += cr
        # source current (e'q / x'd - j e'd / x'q) exp(j phi)
        sr = y[i, 2] / xd1
        si = -y[i, 3] / xq1
        c1, s1 = np.cos(phi), np.sin(phi)
        z[i] = sr * c1 - si * s1
        z[n + i] = sr * s1 + si * c1
    _solve_in_place(a, z)


@numba.njit(cache=True)
def _rhs(y, dy, a_const, prm, ex, vref, exciter_on, efd_const, gov, pref, governor_on, a, z):

    """Derivatives of the packed state ``y`` (n, 8) into ``dy`` (n, 8); ``a``, ``z`` are work space."""
    n = y.shape[0]
    _terminal_voltages(y, a_const, prm, a, z)
    for i in range(n):
        vr_, vi_ = z[i], z[n + i]
        vt = np.sqrt(vr_ * vr_ + vi_ * vi_)
        theta = np.arctan2(vi_, vr_)
        efd = y[i, _EFD] if exciter_on else efd_const[i]
        r = _machine_rates(y[i, 0], y[i, 1], y[i, 2], y[i, 3], y[i, _TM], efd, vt, theta, prm[i], False)
        dy[i, 0] = r[0]
        dy[i, 1] = r[1]
        dy[i, 2] = r[2]
        dy[i, 3] = r[3]
        if exciter_on:
            ka, ta, ke, te, kf, tf, ax, bx = ex[i, 0], ex[i, 1], ex[i, 2], ex[i, 3], ex[i, 4], ex[i, 5], \
                ex[i, 6], ex[i, 7]
            e, vr, rf = y[i, _EFD], y[i, _VR], y[i, _RF]
            dy[i, _EFD] = (-(ke + ax * np.exp(bx * e)) * e + vr) / te
            dy[i, _VR] = (-vr + ka * rf - ka * kf / tf * e + ka * (vref[i] - vt)) / ta
            dy[i, _RF] = (-rf + kf / tf * e) / tf
        else:
            dy[i, _EFD] = 0.0
            dy[i, _VR] = 0.0
            dy[i, _RF] = 0.0
        dy[i, _TM] = (pref[i] - y[i, _TM] - gov[i, 0] * y[i, 1]) / gov[i, 1] if governor_on else 0.0


@numba.njit(cache=True)
def _rk4(n_steps, dt, y, a_const, prm, ex, vref, exciter_on, efd_const, gov, pref, governor_on):
    """``n_steps`` classical RK4 steps of ``dt`` seconds on the packed state ``y`` (n, 8), in place."""
    n = y.shape[0]
    a = np.empty((2 * n, 2 * n))
    z = np.empty(2 * n)
    k1 = np.empty_like(y)
    k2 = np.empty_like(y)
    k3 = np.empty_like(y)
    k4 = np.empty_like(y)
    yt = np.empty_like(y)
    h = 0.5 * dt
    w = dt / 6.0
    for _ in range(n_steps):
        _rhs(y, k1, a_const, prm, ex, vref, exciter_on, efd_const, gov, pref, governor_on, a, z)
        for i in range(n):
            for j in range(_N_COLS):
                yt[i, j] = y[i, j] + h * k1[i, j]
        _rhs(yt, k2, a_const, prm, ex, vref, exciter_on, efd_const, gov, pref, governor_on, a, z)
        for i in range(n):
            for j in range(_N_COLS):
                yt[i, j] = y[i, j] + h * k2[i, j]
        _rhs(yt, k3, a_const, prm, ex, vref, exciter_on, efd_const, gov, pref, governor_on, a, z)
        for i in range(n):
            for j in range(_N_COLS):
                yt[i, j] = y[i, j] + dt * k3[i, j]
        _rhs(yt, k4, a_const, prm, ex, vref, exciter_on, efd_const, gov, pref, governor_on, a, z)
        for i in range(n):
            for j in range(_N_COLS):
                y[i, j] += w * (k1[i, j] + 2.0 * k2[i, j] + 2.0 * k3[i, j] + k4[i, j])


@dataclass(frozen=True)
class Snapshot:
    """The simulated system at one instant (per unit on the system base, angles in rad, nominal frame).

    ``t`` (s); ``bus_voltage`` (n_bus,) complex in the order of ``system.buses``; ``gen_voltage`` (n_gen,)
    complex at the generator terminals; ``gen_current`` (n_gen,) complex injected by each generator into the
    network; ``states`` (n_gen, 4) ``[delta, domega, e'q, e'd]``; ``exciter`` (n_gen, 3) ``[Efd, VR, RF]``;
    ``tm``, ``efd``, ``p``, ``q`` (n_gen,) mechanical torque, field voltage, terminal active / reactive power.
    """

    t: float
    bus_voltage: np.ndarray
    gen_voltage: np.ndarray
    gen_current: np.ndarray
    states: np.ndarray
    exciter: np.ndarray
    tm: np.ndarray
    efd: np.ndarray
    p: np.ndarray
    q: np.ndarray


class Derivatives(NamedTuple):
    """Time derivatives (1/s) of every state: machine (n_gen, 4), exciter (n_gen, 3), governor (n_gen,)."""

    machine: np.ndarray
    exciter: np.ndarray
    governor: np.ndarray

    def max_abs(self) -> float:
        return float(max(np.max(np.abs(a)) for a in self))


class Simulation:
    """Fixed-step time-domain simulation of ``system``, initialised in equilibrium from its power flow.

    ``machine_model``: ``"two-axis"`` (default) or ``"classical"`` (constant voltage e'q behind x'd, the
    two-axis equations with xd = xq = x'q = x'd, e'd = 0 and Efd held at e'q: so ``delta`` is the angle of
    that voltage, not of the q axis). ``exciter`` (default: on for two-axis; must be off for classical)
    switches the DC1 exciters; off holds Efd constant. ``governor`` switches the speed governors; off holds
    Tm constant. ``dt`` is the RK4 step in seconds.

    Loads are constant impedances; the initial loads draw their scheduled power at the power-flow voltage.
    """

    def __init__(self, system: System | None = None, machine_model: str = "two-axis", governor: bool = True,
                 exciter: bool | None = None, dt: float = 1.0 / 600.0, t0: float = 0.0) -> None:
        if machine_model not in MACHINE_MODELS:
            raise ValueError(f"machine_model must be one of {MACHINE_MODELS}, got {machine_model!r}")
        if exciter is None:
            exciter = machine_model == "two-axis"
        if machine_model == "classical" and exciter:
            raise ValueError("the classical model holds the voltage behind x'd constant: use exciter=False")
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        self.system = system if system is not None else wscc9_system()
        self.machine_model = machine_model
        self.exciter_on = bool(exciter)
        self.governor_on = bool(governor)
        self.dt = float(dt)
        sps = round(1.0 / self.dt)
        self._steps_per_second = sps if abs(sps * self.dt - 1.0) < 1e-12 else 0
        self.t0 = float(t0)
        self._n = 0
        sysm = self.system
        gens = sysm.generators
        self._gen_bus_idx = np.array([sysm.bus_index(g.bus) for g in gens])
        if len(set(self._gen_bus_idx.tolist())) != len(gens):
            raise ValueError("one generator per bus is supported")
        gen_set = set(self._gen_bus_idx.tolist())
        self._other_idx = np.array([i for i in range(len(sysm.buses)) if i not in gen_set])

        machines = [g.machine for g in gens]
        if machine_model == "classical":
            machines = [dataclasses.replace(m, xd=m.xd1, xq=m.xd1, xq1=m.xd1) for m in machines]
        self.machines = tuple(machines)
        self._p = model.params_array(machines)  # (n_gen, 9) in the order of model.PARAM_FIELDS
        self._xd1 = self._p[:, _XD1].copy()
        self._xq1 = self._p[:, _XQ1].copy()
        self._ex = np.array([[getattr(g.exciter, f) for f in ("KA", "TA", "KE", "TE", "KF", "TF", "AX", "BX")]
                             for g in gens], dtype=float)
        # governor gain on the system base (1/R on the machine rating) and time constant
        self._gov = np.array([[g.rating_mva / sysm.base_mva / g.governor.R, g.governor.T] for g in gens])

        # Equilibrium from the power flow.
        self.power_flow: PowerFlowResult = power_flow(sysm)
        pf = self.power_flow
        vg = pf.v[self._gen_bus_idx]
        x0, tm0, efd0 = [], [], []
        for k, m in enumerate(machines):
            sg = pf.s_gen[k]
            xk, tmk, efdk = model.equilibrium(sg.real, sg.imag, abs(vg[k]), np.angle(vg[k]), m)
            x0.append(xk)
            tm0.append(tmk)
            efd0.append(efdk)
        tm = np.array(tm0)
        self._pref = tm.copy()
        efd = np.array(efd0)
        self._efd_const = efd.copy()
        ka, _, ke, _, kf, tf, ax, bx = self._ex.T
        vr = (ke + ax * np.exp(bx * efd)) * efd
        self._vref = np.abs(vg) + vr / ka
        self._y = np.ascontiguousarray(np.column_stack((np.array(x0), efd, vr, kf / tf * efd, tm)))
        self._work = (np.empty((2 * len(gens), 2 * len(gens))), np.empty(2 * len(gens)))

        # Network: constant-impedance loads from the power-flow voltages; lines in service.
        self._y_load = np.zeros(len(sysm.buses), dtype=complex)
        vm2 = np.abs(pf.v) ** 2
        self._y_load = np.conj(pf.s_load) / vm2
        self._in_service = np.ones(len(sysm.lines), dtype=bool)
        self._rebuild_network()
        self._check_compiled_model()

    def _check_compiled_model(self) -> None:
        """Compare the compiled machine rates with ``model.derivatives`` at a perturbed state.

        Guards against a numba cache compiled from an older ``model.py`` (numba tracks only this file).
        """
        saved = self._y.copy()
        try:
            self._y[:, :4] += np.array([0.05, 1e-3, 0.02, -0.02])
            dx = self.derivatives().machine
            vg = self._gen_voltages()
            efd = self._y[:, _EFD] if self.exciter_on else self._efd_const
            ref = np.array([model.derivatives(self._y[k, :4], self._y[k, _TM], efd[k], abs(vg[k]),
                                              np.angle(vg[k]), m) for k, m in enumerate(self.machines)])
        finally:
            self._y[:] = saved
        if not np.allclose(dx, ref, rtol=1e-10, atol=1e-12):
            raise RuntimeError("the compiled machine equations differ from dse_stream.estimation.model."
                               "derivatives (stale numba cache?): delete the .nbi/.nbc files in "
                               "pmu_emulator/grid/__pycache__")

    # ----------------------------------------------------------------------------------------------- network
    def _rebuild_network(self) -> None:
        y = admittance_matrix(self.system, self._in_service) + np.diag(self._y_load)
        g, o = self._gen_bus_idx, self._other_idx
        y_oo = y[np.ix_(o, o)]
        try:
            recover = -np.linalg.solve(y_oo, y[np.ix_(o, g)])  # V_other = recover @ V_gen
        except np.linalg.LinAlgError:
            raise ValueError("the network has a bus with no path to any generator and no load") from None
        if not np.all(np.isfinite(recover)) or np.linalg.cond(y_oo) > 1e12:
            raise ValueError("the network has a bus with no path to any generator and no load")
        y_red = y[np.ix_(g, g)] + y[np.ix_(g, o)] @ recover
        m = y_red - 1j * np.diag(0.5 * (1.0 / self._xd1 + 1.0 / self._xq1))
        self._y_red = y_red
        self._recover = recover
        self._a_const = np.ascontiguousarray(np.block([[m.real, -m.imag], [m.imag, m.real]]))

    def set_load(self, bus: int, p: float, q: float) -> None:
        """Set the load at ``bus`` to the constant impedance drawing ``p + j q`` (pu) at 1 pu voltage.

        ``p = q = 0`` disconnects it. Unknown buses raise ``KeyError``.
        """
        i = self.system.bus_index(bus)
        if not (math.isfinite(p) and math.isfinite(q)):
            raise ValueError(f"load at bus {bus}: p and q must be finite, got {p!r}, {q!r}")
        self._y_load[i] = complex(p, -q)
        self._rebuild_network()

    def load(self, bus: int) -> complex:
        """The load at ``bus`` as ``p + j q`` (pu) drawn at 1 pu voltage (its admittance, conjugated)."""
        return complex(np.conj(self._y_load[self.system.bus_index(bus)]))

    def trip_line(self, from_bus: int, to_bus: int) -> None:
        """Take the line between the two buses out of service (``KeyError`` if there is none)."""
        self._set_line(from_bus, to_bus, False)

    def close_line(self, from_bus: int, to_bus: int) -> None:
        """Put the line between the two buses back in service."""
        self._set_line(from_bus, to_bus, True)

    def _set_line(self, from_bus: int, to_bus: int, status: bool) -> None:
        k = self.system.line_index(from_bus, to_bus)
        old = self._in_service[k]
        self._in_service[k] = status
        try:
            self._rebuild_network()
        except ValueError:
            self._in_service[k] = old
            self._rebuild_network()
            raise

    def line_in_service(self, from_bus: int, to_bus: int) -> bool:
        return bool(self._in_service[self.system.line_index(from_bus, to_bus)])

    # ----------------------------------------------------------------------------------------------- time
    @property
    def t(self) -> float:
        """Simulated time in seconds: ``t0 + steps * dt``, computed as ``steps / (1/dt)`` when ``1/dt`` is a
        whole number (so 3.5 s is 3.5 exactly); no accumulated rounding."""
        if self._steps_per_second:
            return self.t0 + self._n / self._steps_per_second  # exact at whole seconds and frame instants
        return self.t0 + self._n * self.dt

    @property
    def steps_taken(self) -> int:
        return self._n

    def step(self, n: int = 1) -> None:
        """Advance ``n`` RK4 steps of ``dt``."""
        if n < 0:
            raise ValueError(f"cannot step backwards ({n} steps)")
        if n == 0:
            return
        _rk4(int(n), self.dt, self._y, self._a_const, self._p, self._ex, self._vref, self.exciter_on,
             self._efd_const, self._gov, self._pref, self.governor_on)
        self._n += int(n)

    def advance(self, seconds: float) -> None:
        """Advance by ``seconds``, which must be a whole number of steps (to 1e-9 relative)."""
        n = round(seconds / self.dt)
        if n < 0 or abs(n * self.dt - seconds) > 1e-9 * max(1.0, abs(seconds)):
            raise ValueError(f"advance({seconds!r}) is not a whole number of steps of dt = {self.dt!r} s")
        self.step(n)

    def advance_to(self, t: float) -> None:
        """Advance to the step nearest to time ``t`` (never backwards)."""
        target = round((t - self.t0) * self._steps_per_second) if self._steps_per_second \
            else round((t - self.t0) / self.dt)
        self.step(max(0, target - self._n))

    # ----------------------------------------------------------------------------------------------- outputs
    def derivatives(self) -> Derivatives:
        """Time derivatives of all states at the current state."""
        dy = np.empty_like(self._y)
        _rhs(self._y, dy, self._a_const, self._p, self._ex, self._vref, self.exciter_on, self._efd_const,
             self._gov, self._pref, self.governor_on, *self._work)
        return Derivatives(dy[:, :4].copy(), dy[:, _EFD:_TM].copy(), dy[:, _TM].copy())

    def _gen_voltages(self) -> np.ndarray:
        a, z = self._work
        _terminal_voltages(self._y, self._a_const, self._p, a, z)
        n = len(self.machines)
        return z[:n] + 1j * z[n:]

    def gen_voltages(self) -> np.ndarray:
        """The present generator terminal voltages (n_gen,) complex pu: the cheap part of :meth:`snapshot`."""
        return self._gen_voltages().copy()

    def snapshot(self) -> Snapshot:
        """The present bus voltages, generator currents, states and inputs (copies)."""
        vg = self._gen_voltages()
        x = self._y[:, :4].copy()
        vbus = np.empty(len(self.system.buses), dtype=complex)
        vbus[self._gen_bus_idx] = vg
        vbus[self._other_idx] = self._recover @ vg
        efd = self._y[:, _EFD].copy() if self.exciter_on else self._efd_const.copy()
        current = self._y_red @ vg
        s = vg * np.conj(current)  # = model.outputs of the states to ~1e-13: the network solves the stator
        return Snapshot(
            t=self.t,
            bus_voltage=vbus,
            gen_voltage=vg.copy(),
            gen_current=current,
            states=x,
            exciter=self._y[:, _EFD:_TM].copy(),
            tm=self._y[:, _TM].copy(),
            efd=efd,
            p=s.real.copy(),
            q=s.imag.copy(),
        )

    @property
    def vref(self) -> np.ndarray:
        """Exciter voltage set points (pu), (n_gen,)."""
        return self._vref.copy()

    @property
    def pref(self) -> np.ndarray:
        """Governor power set points (pu), (n_gen,)."""
        return self._pref.copy()
