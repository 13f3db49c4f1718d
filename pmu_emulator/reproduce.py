"""`pmu-emulator reproduce`: the paper's Monte Carlo experiment (Table I, figures 5-8), offline, in-process.

This module owns only the command line; the experiment itself is in :mod:`pmu_emulator.experiment`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

DEFAULT_RUNS = 100
DEFAULT_SEED = 20190101
DEFAULT_DURATION = 10.0
QUICK_RUNS = 5


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``reproduce`` subcommand to the ``pmu-emulator`` parser."""
    parser = subparsers.add_parser(
        "reproduce",
        help="run the paper's experiment (UKF vs EnKF vs mixture-aware filter) offline and write a report",
        description=(
            "Simulate the WSCC 9-bus system with the bus-5 load trip at 3.5 s, take generator 2's PMU "
            "quantities at 60 frames/s, add the paper's bimodal Gaussian-mixture noise to P and Q in each "
            "Monte Carlo run, and run the UKF, the EnKF and the mixture-aware filter on the same noisy data. "
            "Writes DIR/results.json, DIR/report.md and the figures (PNG). No network is used."
        ),
    )
    add = parser.add_argument
    add(
        "--runs",
        type=_positive_int,
        default=None,
        metavar="N",
        help=f"Monte Carlo runs of the main experiment (default {DEFAULT_RUNS}; {QUICK_RUNS} with --quick)",
    )
    add(
        "--seed",
        type=int,
        default=DEFAULT_SEED,
        metavar="S",
        help=f"master seed; every run's noise and EnKF seeds are derived from it (default {DEFAULT_SEED})",
    )
    add(
        "--out",
        type=Path,
        default=Path("reproduction"),
        metavar="DIR",
        help="output directory for results.json, report.md and the PNG figures (default ./reproduction)",
    )
    add(
        "--duration",
        type=_positive_float,
        default=DEFAULT_DURATION,
        metavar="SECONDS",
        help=f"simulated seconds per run; the load trip is at 3.5 s (default {DEFAULT_DURATION:g})",
    )
    add(
        "--quick",
        action="store_true",
        help=f"smoke test: {QUICK_RUNS} runs (unless --runs is given) and no sensitivity study",
    )
    add(
        "--sensitivity-runs",
        type=_positive_int,
        default=None,
        metavar="N",
        help="Monte Carlo runs per sensitivity cell (default: the smaller of --runs and 20)",
    )
    add(
        "--no-sensitivity",
        action="store_true",
        help="skip the sensitivity study (ensemble size, R and Q scaling, noise presets, model mismatch)",
    )
    add(
        "--docs",
        type=Path,
        default=None,
        metavar="PATH",
        help="also write the report to PATH (e.g. docs/reproduction.md) with the figures copied to "
        "PATH's directory under figures/reproduction-*.png",
    )
    add("--no-progress", action="store_true", help="no progress bar, even on a terminal")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Entry point of the subcommand: run the experiment and write the outputs; returns the exit code."""
    from pmu_emulator.experiment.main import ExperimentConfig, run_experiment

    runs = args.runs if args.runs is not None else (QUICK_RUNS if args.quick else DEFAULT_RUNS)
    sensitivity = not (args.quick or args.no_sensitivity)
    config = ExperimentConfig(
        runs=runs,
        seed=args.seed,
        duration=args.duration,
        sensitivity=sensitivity,
        sensitivity_runs=args.sensitivity_runs if args.sensitivity_runs is not None else min(runs, 20),
        progress=None if not args.no_progress else False,
        invocation=_invocation(args, runs),
    )
    result = run_experiment(config, out_dir=args.out, docs_path=args.docs)
    print(
        f"wrote {result.out_dir / 'results.json'}, {result.out_dir / 'report.md'} "
        f"and {len(result.figures)} figures in {result.wall_time:.1f} s"
    )
    return 0


def _invocation(args: argparse.Namespace, runs: int) -> str:
    """The command line that reproduces this run exactly (every value spelled out)."""
    parts = [
        "pmu-emulator reproduce",
        f"--runs {runs}",
        f"--seed {args.seed}",
        f"--duration {args.duration:g}",
    ]
    if args.quick:
        parts.append("--quick")
    if args.no_sensitivity:
        parts.append("--no-sensitivity")
    if args.sensitivity_runs is not None:
        parts.append(f"--sensitivity-runs {args.sensitivity_runs}")
    parts.append(f"--out {args.out}")
    if args.docs is not None:
        parts.append(f"--docs {args.docs}")
    return " ".join(parts)


def _positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}")
    return value
