"""The WSCC 3-machine 9-bus system: textbook data (Anderson & Fouad; Sauer & Pai Example 7.1).

Per unit on the 100 MVA system base, 60 Hz, Anderson & Fouad bus numbering (the 125 MW + j50 Mvar load at
bus 5). The source table is ``../shared/reference/wscc9.md``. The machine data is not retyped here: it is
``dse_stream.estimation.model.WSCC_GENERATORS`` (the estimator's model), so emulator and estimator cannot
drift apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from dse_stream.estimation.model import WSCC_GENERATORS, MachineParams


@dataclass(frozen=True)
class Bus:
    """A network bus. ``kind`` is ``"slack"``, ``"pv"`` or ``"pq"``; ``v_set`` (pu) for slack/PV buses."""

    number: int
    kind: str
    base_kv: float
    v_set: float = 1.0
    name: str = ""


@dataclass(frozen=True)
class Line:
    """A branch (line or transformer at nominal ratio): series R, X (pu) and total charging B (pu)."""

    from_bus: int
    to_bus: int
    r: float
    x: float
    b: float = 0.0


@dataclass(frozen=True)
class Load:
    """A scheduled load (pu on the system base): ``p + j q`` drawn by the bus in the power flow."""

    bus: int
    p: float
    q: float


@dataclass(frozen=True)
class ExciterParams:
    """IEEE type DC1 exciter in the form Sauer & Pai use in Example 7.1; gains pu, times in s.

    ``TE dEfd/dt = -(KE + SE(Efd)) Efd + VR``, ``TF dRF/dt = -RF + KF/TF Efd``,
    ``TA dVR/dt = -VR + KA RF - KA KF/TF Efd + KA (Vref - Vt)``, with the saturation function
    ``SE(Efd) = AX exp(BX Efd)``. ``AX = 0`` gives the unsaturated exciter. No limits on VR.
    """

    KA: float = 20.0
    TA: float = 0.2
    KE: float = 1.0
    TE: float = 0.314
    KF: float = 0.063
    TF: float = 0.35
    AX: float = 0.0039
    BX: float = 1.555

    def saturation(self, efd: float) -> float:
        """``SE(Efd)`` (dimensionless)."""
        return self.AX * math.exp(self.BX * efd)


@dataclass(frozen=True)
class GovernorParams:
    """A simple speed governor with a first-order turbine/governor lag (not part of the textbook data).

    ``T dTm/dt = -Tm + Pref - (rating / base) / R * domega``: droop ``R`` in pu speed per pu power on the
    machine's own rating, so the three machines share a load change in proportion to their ratings.
    """

    R: float = 0.05
    T: float = 0.5


@dataclass(frozen=True)
class Generator:
    """A synchronous generator at ``bus``: power-flow set points, rating (MVA) and dynamic data."""

    number: int
    bus: int
    p_set: float
    v_set: float
    rating_mva: float
    machine: MachineParams
    exciter: ExciterParams = field(default_factory=ExciterParams)
    governor: GovernorParams = field(default_factory=GovernorParams)


@dataclass(frozen=True)
class System:
    """A power system: buses, lines, loads, generators. ``base_mva`` and ``f0`` (Hz) as named."""

    buses: tuple[Bus, ...]
    lines: tuple[Line, ...]
    loads: tuple[Load, ...]
    generators: tuple[Generator, ...]
    base_mva: float = 100.0
    f0: float = 60.0
    name: str = ""

    @property
    def bus_numbers(self) -> tuple[int, ...]:
        return tuple(b.number for b in self.buses)

    def bus_index(self, number: int) -> int:
        """Position of bus ``number`` in ``buses``; ``KeyError`` naming the bus if unknown."""
        for i, b in enumerate(self.buses):
            if b.number == number:
                return i
        raise KeyError(f"unknown bus {number!r}; the buses are {list(self.bus_numbers)}")

    def line_index(self, from_bus: int, to_bus: int) -> int:
        """Position of the line between the two buses (either direction); ``KeyError`` if none."""
        for i, ln in enumerate(self.lines):
            if {ln.from_bus, ln.to_bus} == {from_bus, to_bus}:
                return i
        raise KeyError(f"no line between bus {from_bus!r} and bus {to_bus!r}; the lines are "
                       f"{[f'{ln.from_bus}-{ln.to_bus}' for ln in self.lines]}")


# Bus nominal voltages (line-to-line kV): generator terminals 16.5 / 18 / 13.8 kV, network 230 kV.
_BUSES = (
    Bus(1, "slack", 16.5, 1.040, "GEN1"),
    Bus(2, "pv", 18.0, 1.025, "GEN2"),
    Bus(3, "pv", 13.8, 1.025, "GEN3"),
    Bus(4, "pq", 230.0, name="BUS4"),
    Bus(5, "pq", 230.0, name="BUS5"),
    Bus(6, "pq", 230.0, name="BUS6"),
    Bus(7, "pq", 230.0, name="BUS7"),
    Bus(8, "pq", 230.0, name="BUS8"),
    Bus(9, "pq", 230.0, name="BUS9"),
)

_LINES = (
    Line(1, 4, 0.0, 0.0576, 0.0),
    Line(4, 5, 0.010, 0.085, 0.176),
    Line(5, 7, 0.032, 0.161, 0.306),
    Line(4, 6, 0.017, 0.092, 0.158),
    Line(6, 9, 0.039, 0.170, 0.358),
    Line(7, 8, 0.0085, 0.072, 0.149),
    Line(8, 9, 0.0119, 0.1008, 0.209),
    Line(2, 7, 0.0, 0.0625, 0.0),
    Line(3, 9, 0.0, 0.0586, 0.0),
)

_LOADS = (Load(5, 1.25, 0.50), Load(6, 0.90, 0.30), Load(8, 1.00, 0.35))

# Ratings from Anderson & Fouad (used only by the governor droop).
_RATINGS_MVA = {1: 247.5, 2: 192.0, 3: 128.0}
_P_SET = {1: 0.7164, 2: 1.63, 3: 0.85}  # gen 1 is the slack: its value is the published result, not an input


def wscc9_system() -> System:
    """The textbook WSCC 9-bus system with two-axis machines, DC1 exciters and the default governors."""
    gens = tuple(
        Generator(number=k, bus=k, p_set=_P_SET[k], v_set=_BUSES[k - 1].v_set, rating_mva=_RATINGS_MVA[k],
                  machine=WSCC_GENERATORS[k])
        for k in (1, 2, 3)
    )
    return System(buses=_BUSES, lines=_LINES, loads=_LOADS, generators=gens,
                  name="WSCC 9-bus (Anderson & Fouad)")
