"""The noise-free truth of the experiment: the 9-bus simulation sampled as one generator's PMU.

The truth does not depend on the measurement noise, so it is simulated once per scenario and shared by
every Monte Carlo run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dse_stream.estimation.model import WSCC_GENERATORS, MachineParams

PAPER_GENERATOR = 2
PAPER_FRAME_RATE = 60.0
SIM_STEPS_PER_FRAME = 10


@dataclass(frozen=True)
class Truth:
    """One generator's PMU quantities and true states at the frame instants.

    ``t`` (K,) seconds; ``vt`` (K,) terminal voltage magnitude (pu); ``theta`` (K,) its angle (rad, network
    frame); ``p``, ``q`` (K,) terminal active/reactive power ``V conj(I)`` (pu, 100 MVA base); ``tm``, ``efd``
    (K,) mechanical torque and field voltage (pu), the estimator's inputs; ``x`` (K, 4) the true
    ``[delta (rad), domega (pu), e'q (pu), e'd (pu)]``. ``event_time`` (s) is the load trip.
    """

    t: np.ndarray
    vt: np.ndarray
    theta: np.ndarray
    p: np.ndarray
    q: np.ndarray
    tm: np.ndarray
    efd: np.ndarray
    x: np.ndarray
    generator: int
    machine: MachineParams
    frame_rate: float
    event_time: float
    event: str

    @property
    def frames(self) -> int:
        return int(self.t.size)

    @property
    def z(self) -> np.ndarray:
        """Noise-free measurements ``[Pt, Qt]``, shape (K, 2)."""
        return np.stack((self.p, self.q), axis=-1)

    @property
    def inputs(self) -> np.ndarray:
        """The model inputs ``[Tm, Efd, Vt, theta]`` per frame, shape (K, 4)."""
        return np.stack((self.tm, self.efd, self.vt, self.theta), axis=-1)


def simulate_truth(
    duration: float = 10.0,
    generator: int = PAPER_GENERATOR,
    frame_rate: float = PAPER_FRAME_RATE,
    scenario=None,
    steps_per_frame: int = SIM_STEPS_PER_FRAME,
) -> Truth:
    """Simulate the WSCC 9-bus system (two-axis machines, DC1 exciters, governors) through ``scenario``
    (default ``Scenario.paper()``: the load at bus 5 disconnected at 3.5 s) and sample ``generator``'s PMU
    every ``1 / frame_rate`` s.

    Frames are at ``t_k = k / frame_rate`` for ``0 <= t_k <= duration``; an event at a frame instant is
    applied before that frame is sampled (the frame at the trip already sees the tripped network). The
    integrator takes ``steps_per_frame`` RK4 steps per frame.
    """
    from pmu_emulator.grid import wscc9_system
    from pmu_emulator.grid.dynamics import Simulation
    from pmu_emulator.scenario import Scenario, ScenarioRunner

    if not duration > 0:
        raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")
    if generator not in WSCC_GENERATORS:
        raise ValueError(f"generator must be one of {sorted(WSCC_GENERATORS)}, got {generator!r}")
    scenario = Scenario.paper() if scenario is None else scenario
    frame_dt = 1.0 / frame_rate
    sim = Simulation(
        system=wscc9_system(),
        machine_model="two-axis",
        governor=True,
        exciter=True,
        dt=frame_dt / steps_per_frame,
    )
    runner = ScenarioRunner(scenario, sim)
    timeline = scenario.timeline()
    event_time = timeline[0].time if timeline else float("nan")
    n_frames = int(np.floor(duration * frame_rate + 1e-9)) + 1
    g = generator - 1
    rows = []
    runner.apply_due()
    for k in range(n_frames):
        if k > 0:
            runner.advance(frame_dt)
        s = sim.snapshot()
        v, i = complex(s.gen_voltage[g]), complex(s.gen_current[g])
        sv = v * np.conj(i)
        rows.append((s.t, abs(v), np.angle(v), sv.real, sv.imag, s.tm[g], s.efd[g], *s.states[g]))
    a = np.array(rows)
    return Truth(
        t=a[:, 0],
        vt=a[:, 1],
        theta=a[:, 2],
        p=a[:, 3],
        q=a[:, 4],
        tm=a[:, 5],
        efd=a[:, 6],
        x=a[:, 7:11].copy(),
        generator=generator,
        machine=WSCC_GENERATORS[generator],
        frame_rate=frame_rate,
        event_time=event_time,
        event=scenario.description or scenario.name,
    )
