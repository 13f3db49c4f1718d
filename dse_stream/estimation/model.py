"""The decentralized two-axis generator model (Zhou et al. 2015; the paper's equations (2)-(3)).

One generator seen from the PMU at its terminal. All quantities are per unit on the system base
(100 MVA) unless a unit is named; angles are electrical radians against the nominal-frequency
rotating reference (the same reference a PMU's absolute phase angle uses).

State ``x = [delta, domega, e'q, e'd]`` on the **last** axis:

- ``(4,)``           one generator
- ``(N, 4)``         an ensemble or a set of sigma points of one generator
- ``(G, 4)``         a batch of generators
- ``(G, N, 4)``      a batch of ensembles

Inputs (``Tm``, ``Efd``, terminal voltage magnitude ``Vt`` and angle ``theta``) and the parameters
broadcast against ``x[..., 0]``: scalars for one generator, shape ``(G, 1)`` for a batch of ensembles.

With the stator resistance Ra = 0::

    vd = Vt sin(delta - theta)          vq = Vt cos(delta - theta)
    id = (e'q - vq) / x'd               iq = (vd - e'd) / x'q
    Pt = vd id + vq iq                  Qt = vq id - vd iq              Te = Pt
    d delta / dt  = omega0 domega
    d domega / dt = (Tm - Te - D domega) / (2 H)
    d e'q / dt    = (Efd - e'q - (xd - x'd) id) / T'd0
    d e'd / dt    = (-e'd + (xq - x'q) iq) / T'q0

The paper prints the output equations for the special case e'd = 0, x'q = xq (``paper_form=True``).
``docs/model.md`` derives both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

N_STATES = 4
N_OUTPUTS = 2
STATE_NAMES = ("delta", "omega", "eq1", "ed1")
STATE_UNITS = ("rad", "pu", "pu", "pu")


@dataclass(frozen=True)
class MachineParams:
    """Two-axis machine data, per unit on the system base; time constants in seconds.

    ``D`` is in pu torque per pu speed deviation. ``f0`` is the nominal frequency in Hz.
    """

    H: float
    D: float
    xd: float
    xd1: float
    xq: float
    xq1: float
    Td01: float
    Tq01: float
    f0: float = 60.0
    name: str = ""

    def __post_init__(self) -> None:
        for field in ("H", "xd", "xd1", "xq", "xq1", "Td01", "Tq01", "f0"):
            value = getattr(self, field)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"MachineParams.{field} must be a positive finite number, got {value!r}")
        if self.D < 0 or not math.isfinite(self.D):
            raise ValueError(f"MachineParams.D must be finite and >= 0, got {self.D!r}")

    @property
    def omega0(self) -> float:
        """Nominal synchronous speed in electrical rad/s."""
        return 2.0 * math.pi * self.f0


# The WSCC 9-bus machines (Anderson & Fouad; Sauer & Pai Example 7.1), see ../shared/reference/wscc9.md.
WSCC_GENERATORS: dict[int, MachineParams] = {
    1: MachineParams(H=23.64, D=0.0, xd=0.146, xd1=0.0608, xq=0.0969, xq1=0.0969, Td01=8.96, Tq01=0.31,
                     name="gen1"),
    2: MachineParams(H=6.40, D=0.0, xd=0.8958, xd1=0.1198, xq=0.8645, xq1=0.1969, Td01=6.00, Tq01=0.535,
                     name="gen2"),
    3: MachineParams(H=3.01, D=0.0, xd=1.3125, xd1=0.1813, xq=1.2578, xq1=0.25, Td01=5.89, Tq01=0.60,
                     name="gen3"),
}


def stator(x: np.ndarray, Vt, theta, p: MachineParams, paper_form: bool = False):
    """Terminal quantities in the machine's d-q frame.

    Returns ``(vd, vq, id, iq)``, each of the shape of ``x[..., 0]`` broadcast with the inputs.
    ``paper_form`` uses the paper's special case (e'd ignored, x'q replaced by xq).
    """
    angle = x[..., 0] - theta
    vd = Vt * np.sin(angle)
    vq = Vt * np.cos(angle)
    i_d = (x[..., 2] - vq) / p.xd1
    if paper_form:
        i_q = vd / p.xq
    else:
        i_q = (vd - x[..., 3]) / p.xq1
    return vd, vq, i_d, i_q


def outputs(x: np.ndarray, Vt, theta, p: MachineParams, paper_form: bool = False) -> np.ndarray:
    """Terminal active and reactive power ``[Pt, Qt]`` (pu), shape ``x.shape[:-1] + (2,)``."""
    vd, vq, i_d, i_q = stator(x, Vt, theta, p, paper_form)
    return np.stack((vd * i_d + vq * i_q, vq * i_d - vd * i_q), axis=-1)


def derivatives(x: np.ndarray, Tm, Efd, Vt, theta, p: MachineParams, paper_form: bool = False) -> np.ndarray:
    """Time derivative of the state (per second), same shape as ``x``."""
    vd, vq, i_d, i_q = stator(x, Vt, theta, p, paper_form)
    te = vd * i_d + vq * i_q
    domega = x[..., 1]
    return np.stack(
        (
            p.omega0 * domega,
            (Tm - te - p.D * domega) / (2.0 * p.H),
            (Efd - x[..., 2] - (p.xd - p.xd1) * i_d) / p.Td01,
            (-x[..., 3] + (p.xq - p.xq1) * i_q) / p.Tq01,
        ),
        axis=-1,
    )


def rk4_step(x: np.ndarray, Tm, Efd, Vt, theta, p: MachineParams, dt: float,
             paper_form: bool = False) -> np.ndarray:
    """One classical Runge-Kutta step of ``dt`` seconds with the inputs held constant."""
    k1 = derivatives(x, Tm, Efd, Vt, theta, p, paper_form)
    k2 = derivatives(x + 0.5 * dt * k1, Tm, Efd, Vt, theta, p, paper_form)
    k3 = derivatives(x + 0.5 * dt * k2, Tm, Efd, Vt, theta, p, paper_form)
    k4 = derivatives(x + dt * k3, Tm, Efd, Vt, theta, p, paper_form)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def equilibrium(P: float, Q: float, Vt: float, theta: float, p: MachineParams) -> tuple[np.ndarray, float, float]:
    """Steady state behind a terminal operating point.

    ``P, Q`` in pu injected by the generator, ``Vt`` in pu, ``theta`` in rad.
    Returns ``(x0, Tm, Efd)`` with ``x0`` of shape ``(4,)``, such that ``derivatives(x0, ...)`` is zero.
    """
    v = Vt * np.exp(1j * theta)
    current = np.conj((P + 1j * Q) / v)
    delta = float(np.angle(v + 1j * p.xq * current))
    dq = current * np.exp(-1j * (delta - np.pi / 2))  # id + j iq
    i_d, i_q = dq.real, dq.imag
    vq = Vt * math.cos(delta - theta)
    eq1 = vq + p.xd1 * i_d
    ed1 = (p.xq - p.xq1) * i_q
    efd = eq1 + (p.xd - p.xd1) * i_d
    tm = P
    return np.array([delta, 0.0, eq1, ed1]), float(tm), float(efd)
