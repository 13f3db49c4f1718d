"""Filters by name: ``make_filter("ukf" | "enkf" | "gsukf", params, x0, P0, Q, R, **options)``."""

from __future__ import annotations

from typing import Any

from .base import FilterBase, ModelLike
from .enkf import EnsembleKalmanFilter
from .gsukf import GaussianSumUKF
from .ukf import UnscentedKalmanFilter

FILTERS: dict[str, type[FilterBase]] = {
    "ukf": UnscentedKalmanFilter,
    "enkf": EnsembleKalmanFilter,
    "gsukf": GaussianSumUKF,
}


def make_filter(name: str, params: ModelLike, x0: Any, P0: Any, Q: Any, R: Any, **options: Any) -> FilterBase:
    """Build the filter registered as ``name``; ``options`` go to its constructor.

    Common options: ``paper_form``, ``max_step``, ``dt_nominal``, ``max_gap``, ``gate``, ``outlier_p``,
    ``name``. UKF/GS-UKF: ``alpha``, ``beta``, ``kappa``; GS-UKF: ``mixture``; EnKF: ``members``, ``seed``,
    ``inflation``, ``perturbation``, ``noise``. An unknown name or option raises ``ValueError`` naming it.
    """
    try:
        cls = FILTERS[name]
    except KeyError:
        raise ValueError(f"unknown filter {name!r}; known: {', '.join(FILTERS)}") from None
    try:
        return cls(params, x0, P0, Q, R, **options)
    except TypeError as exc:
        if "unexpected keyword" in str(exc):
            raise ValueError(f"filter {name!r}: {exc}") from None
        raise
