"""Pure numerics of the estimator: the generator model, the filters and the noise models (no I/O).

Filters share one interface (see :mod:`.base`): ``predict(u, dt, u_end=None)``, ``update(z, u)``,
``step(z, u, dt)``, ``.mean``, ``.cov``, ``.health``, ``.name``; one generator or a batch of ``G``.
"""

from .base import FilterBase, StateSpaceModel
from .enkf import EnsembleKalmanFilter
from .gsukf import GaussianSumUKF
from .health import FilterHealth
from .hukf import HuberUKF
from .model import (
    N_OUTPUTS,
    N_STATES,
    STATE_NAMES,
    STATE_UNITS,
    WSCC_GENERATORS,
    GeneratorModel,
    Inputs,
    MachineParams,
    derivatives,
    equilibrium,
    outputs,
    propagate,
    rk4_step,
)
from .noise import (
    PRESETS,
    Cauchy,
    GaussianMixture,
    Laplace,
    MeasurementNoise,
    NoiseError,
    noise_from_dict,
    noise_preset,
)
from .registry import FILTERS, make_filter, warm_up
from .ukf import UnscentedKalmanFilter

__all__ = [
    "FILTERS", "N_OUTPUTS", "N_STATES", "PRESETS", "STATE_NAMES", "STATE_UNITS", "WSCC_GENERATORS",
    "Cauchy", "EnsembleKalmanFilter", "FilterBase", "FilterHealth", "GaussianMixture", "GaussianSumUKF",
    "GeneratorModel", "HuberUKF", "Inputs", "Laplace", "MachineParams", "MeasurementNoise", "NoiseError",
    "StateSpaceModel", "UnscentedKalmanFilter", "derivatives", "equilibrium", "make_filter",
    "noise_from_dict", "noise_preset", "outputs", "propagate", "rk4_step", "warm_up",
]
