"""The study's filters: which of them a cell runs, and how each is built from the one rule of
:mod:`dse_stream.estimation.priors` (x0, P0, Q, R; documented there and shared with the daemon).

- The Huber UKF (robust update, threshold c = 1.345, the filter's default) gets the same R as the UKF.
- The EnKF has 100 members, no inflation and Gaussian perturbations from R (the textbook stochastic EnKF, as
  in the paper); its seed comes from the run's seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dse_stream.estimation import priors
from dse_stream.estimation.model import MachineParams
from dse_stream.estimation.noise import MeasurementNoise
from dse_stream.estimation.priors import (
    P0_FLOOR,
    QFRAC,
    filter_mixture,
    initial_state,
    measurement_covariance,
    process_covariance,
)
from dse_stream.estimation.registry import make_filter

__all__ = [
    "FILTERS", "FILTER_LABELS", "P0_FLOOR", "QFRAC", "RULE", "FilterSettings", "filter_mixture",
    "initial_state", "make_filters", "measurement_covariance", "process_covariance",
]

FILTERS = ("ukf", "enkf", "gsukf", "hukf")
FILTER_LABELS = {"ukf": "UKF", "enkf": "EnKF", "gsukf": "GS-UKF", "hukf": "Huber UKF"}
RULE = (
    (priors.__doc__ or "").split("\n\nShapes:")[0].strip()
    + "\n"
    + (__doc__ or "\n\n").split("\n\n", 1)[1].strip()
)
"""The whole rule of the study's filters as text (for the report): the priors' rule, then this module's."""


@dataclass(frozen=True)
class FilterSettings:
    """What may vary between cells of the study: R and Q scales, ensemble size, EnKF perturbations, and
    whether the filters use the paper's printed output equations (``paper_form``: e'd = 0, x'q = xq in h
    and f, a model mismatch against the two-axis simulator)."""

    r_scale: float = 1.0
    q_scale: float = 1.0
    members: int = 100
    perturbation: str = "gaussian"
    filters: tuple[str, ...] = FILTERS
    paper_form: bool = False


def make_filters(
    p: MachineParams,
    x0: np.ndarray,
    P0: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    noise: MeasurementNoise,
    settings: FilterSettings,
    seed: np.random.SeedSequence,
) -> dict:
    """Fresh filters ``{name: filter}`` for one run, all started from the same ``x0, P0``.

    ``R`` is already scaled by ``settings.r_scale``; ``noise`` is the true noise model of the run.
    """
    out = {}
    common = {"paper_form": settings.paper_form}
    for name in settings.filters:
        if name == "ukf":
            out[name] = make_filter("ukf", p, x0, P0, Q, R, **common)
        elif name == "enkf":
            mix = settings.perturbation == "mixture"
            out[name] = make_filter(
                "enkf",
                p,
                x0,
                P0,
                Q,
                R,
                members=settings.members,
                seed=np.random.default_rng(seed),
                perturbation=settings.perturbation,
                noise=filter_mixture(noise, settings.r_scale) if mix else None,
                **common,
            )
        elif name == "gsukf":
            out[name] = make_filter(
                "gsukf", p, x0, P0, Q, None, mixture=filter_mixture(noise, settings.r_scale), **common
            )
        elif name == "hukf":
            out[name] = make_filter("hukf", p, x0, P0, Q, R, **common)
        else:
            raise ValueError(f"unknown filter {name!r}; known: {FILTERS}")
    return out
