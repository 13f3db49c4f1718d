"""The simulated power system: WSCC 9-bus data, Newton power flow, multi-machine dynamics.

``from pmu_emulator.grid import wscc9_system, Simulation, Snapshot`` is the public entry point; see
``docs/emulator.md`` for the equations and the data.
"""

from pmu_emulator.grid.dynamics import Simulation, Snapshot
from pmu_emulator.grid.powerflow import PowerFlowError, PowerFlowResult, admittance_matrix, power_flow
from pmu_emulator.grid.wscc9 import (
    Bus,
    ExciterParams,
    Generator,
    GovernorParams,
    Line,
    Load,
    System,
    wscc9_system,
)

__all__ = [
    "Bus",
    "ExciterParams",
    "Generator",
    "GovernorParams",
    "Line",
    "Load",
    "PowerFlowError",
    "PowerFlowResult",
    "Simulation",
    "Snapshot",
    "System",
    "admittance_matrix",
    "power_flow",
    "wscc9_system",
]
