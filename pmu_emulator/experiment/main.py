"""The whole experiment: truth once, the Monte Carlo runs, the sensitivity cells, then report and figures."""

from __future__ import annotations

import platform
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from dse_stream.estimation.noise import MeasurementNoise, noise_preset
from pmu_emulator.experiment import setup
from pmu_emulator.experiment.run import FilterRun, Windows, run_filter
from pmu_emulator.experiment.truth import Truth, simulate_truth

MEMBER_SIZES = (10, 20, 50, 100, 200, 500)
R_SCALES = (0.5, 2.0)
Q_SCALES = (0.1, 10.0)
OTHER_PRESETS = ("gaussian", "bimodal", "laplace", "cauchy")
EVENT_SPAN = 2.0


@dataclass(frozen=True)
class ExperimentConfig:
    """The experiment's knobs (see ``pmu-emulator reproduce --help``)."""

    runs: int = 100
    seed: int = 20190101
    duration: float = 10.0
    sensitivity: bool = True
    sensitivity_runs: int = 20
    progress: bool | None = None  # None: a progress bar only on a terminal
    noise: str = "paper"
    invocation: str = ""


@dataclass
class CellResult:
    """The runs of one configuration: per filter the list of :class:`FilterRun` (one per Monte Carlo run)."""

    label: str
    settings: setup.FilterSettings
    noise: str
    runs: dict[str, list[FilterRun]] = field(default_factory=dict)


@dataclass
class ExperimentResult:
    config: ExperimentConfig
    truth: Truth
    windows: Windows
    main: CellResult
    sensitivity: dict[str, list[CellResult]]
    noise_model: MeasurementNoise
    R: np.ndarray
    Q: np.ndarray
    wall_time: float = 0.0
    cpu_time: float = 0.0
    phase_times: dict[str, float] = field(default_factory=dict)
    out_dir: Path = Path(".")
    figures: list[Path] = field(default_factory=list)
    environment: dict = field(default_factory=dict)


def run_seeds(seed: int, runs: int) -> list[tuple[np.random.SeedSequence, np.random.SeedSequence]]:
    """Per run ``(noise seed, filter seed)``, derived from the master ``seed``: run r's seeds do not
    depend on how many runs there are, so the first runs of a sensitivity cell see the same noise."""
    root = np.random.SeedSequence(seed)
    return [tuple(child.spawn(2)) for child in root.spawn(runs)]


def run_cell(
    truth: Truth,
    noise_name: str,
    settings: setup.FilterSettings,
    seeds,
    windows: Windows,
    label: str,
    keep_first: bool = False,
    tick=None,
) -> CellResult:
    """All Monte Carlo runs of one configuration; every filter of a run sees the same noisy frames."""
    noise = noise_preset(noise_name)
    R = setup.measurement_covariance(noise) * settings.r_scale
    Q = setup.process_covariance(truth.machine, 1.0 / truth.frame_rate, settings.q_scale)
    cell = CellResult(
        label=label, settings=settings, noise=noise_name, runs={name: [] for name in settings.filters}
    )
    for r, (noise_seed, filter_seed) in enumerate(seeds):
        z = truth.z + noise.sample(truth.frames, np.random.default_rng(noise_seed))
        x0, P0 = setup.initial_state(z[0], truth.vt[0], truth.theta[0], truth.machine, R)
        filters = setup.make_filters(truth.machine, x0, P0, Q, R, noise, settings, filter_seed)
        for name, flt in filters.items():
            cell.runs.setdefault(name, []).append(
                run_filter(flt, truth, z, windows, keep_trajectory=keep_first and r == 0)
            )
        if tick is not None:
            tick()
    return cell


def sensitivity_plan(runs: int) -> list[tuple[str, str, str, setup.FilterSettings]]:
    """``(group, label, noise preset, settings)`` of every sensitivity cell."""
    base = setup.FilterSettings()
    plan = [
        ("members", f"N = {n}", "paper", replace(base, members=n, filters=("enkf",))) for n in MEMBER_SIZES
    ]
    plan += [("r_scale", f"R x {s:g}", "paper", replace(base, r_scale=s)) for s in R_SCALES]
    plan += [("q_scale", f"Q x {s:g}", "paper", replace(base, q_scale=s)) for s in Q_SCALES]
    plan += [("noise", name, name, base) for name in OTHER_PRESETS]
    plan += [("model", "paper's printed h (e'd = 0, x'q = xq)", "paper", replace(base, paper_form=True))]
    plan += [
        (
            "perturbation",
            "EnKF, mixture perturbations",
            "paper",
            replace(base, perturbation="mixture", filters=("enkf",)),
        )
    ]
    return plan


def run_experiment(
    config: ExperimentConfig, out_dir: Path, docs_path: Path | None = None
) -> ExperimentResult:
    """Run everything and write ``out_dir/results.json``, ``out_dir/report.md`` and the figures."""
    from pmu_emulator.experiment import figures, report

    t_start = time.perf_counter()
    cpu_start = time.process_time()
    load_start = _load_average()
    phases: dict[str, float] = {}
    t0 = time.perf_counter()
    truth = simulate_truth(config.duration)
    phases["truth simulation"] = time.perf_counter() - t0
    windows = Windows(truth.event_time, EVENT_SPAN)
    noise = noise_preset(config.noise)
    base = setup.FilterSettings()

    plan = sensitivity_plan(config.sensitivity_runs) if config.sensitivity else []
    total = config.runs + len(plan) * config.sensitivity_runs
    bar = _progress(total, config.progress)

    t0 = time.perf_counter()
    _warm_up(truth, noise)
    phases["compile / warm-up"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    bar.set_description("main runs")
    main = run_cell(
        truth,
        config.noise,
        base,
        run_seeds(config.seed, config.runs),
        windows,
        "main",
        keep_first=True,
        tick=lambda: bar.update(1),
    )
    phases["main Monte Carlo runs"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    sens: dict[str, list[CellResult]] = {}
    seeds = run_seeds(config.seed, config.sensitivity_runs)
    for group, label, preset, settings in plan:
        bar.set_description(f"sensitivity: {label}")
        sens.setdefault(group, []).append(
            run_cell(truth, preset, settings, seeds, windows, label, tick=lambda: bar.update(1))
        )
    if plan:
        phases["sensitivity runs"] = time.perf_counter() - t0
    bar.close()

    result = ExperimentResult(
        config=config,
        truth=truth,
        windows=windows,
        main=main,
        sensitivity=sens,
        noise_model=noise,
        R=setup.measurement_covariance(noise),
        Q=setup.process_covariance(truth.machine, 1.0 / truth.frame_rate),
        out_dir=Path(out_dir),
        environment=_environment(),
    )
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result.figures = figures.write_all(result, out_dir)
    phases["figures"] = time.perf_counter() - t0
    result.phase_times = phases
    result.wall_time = time.perf_counter() - t_start
    result.cpu_time = time.process_time() - cpu_start
    result.environment["load_average_1min"] = {"start": load_start, "end": _load_average()}
    summary = report.summarise(result)
    report.write_json(summary, out_dir / "results.json")
    report.write_markdown(summary, out_dir / "report.md", figure_dir=Path("."))
    if docs_path is not None:
        report.write_docs(summary, result.figures, Path(docs_path))
    return result


def _warm_up(truth: Truth, noise: MeasurementNoise) -> None:
    """Compile (or load) the filters' numba kernels before anything is timed."""
    from dse_stream.estimation.model import warm_up

    warm_up()
    short = replace(
        truth,
        t=truth.t[:3],
        vt=truth.vt[:3],
        theta=truth.theta[:3],
        p=truth.p[:3],
        q=truth.q[:3],
        tm=truth.tm[:3],
        efd=truth.efd[:3],
        x=truth.x[:3],
    )
    run_cell(
        short, "paper", replace(setup.FilterSettings(), members=10), run_seeds(0, 1), Windows(1.0), "warm-up"
    )


def _environment() -> dict:
    import numba
    import scipy

    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "numba": numba.__version__,
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpus": _cpu_count(),
        "platform": platform.platform(),
    }


def _load_average() -> float | None:
    """The machine's 1-minute load average (other processes share the CPUs), or None where unknown."""
    import os

    try:
        return round(os.getloadavg()[0], 2)
    except (AttributeError, OSError):  # pragma: no cover - not on Unix
        return None


def _cpu_count() -> int:
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        return os.cpu_count() or 1


def _progress(total: int, enabled: bool | None):
    """A tqdm bar on stderr; ``enabled=None`` shows it only when stderr is a terminal."""
    import sys

    from tqdm import tqdm

    if enabled is None:
        enabled = sys.stderr.isatty()
    return tqdm(total=total, unit="run", disable=not enabled, leave=False, file=sys.stderr)


def settings_dict(s: setup.FilterSettings) -> dict:
    d = asdict(s)
    d["filters"] = list(s.filters)
    return d
