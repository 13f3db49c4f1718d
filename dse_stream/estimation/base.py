"""What every filter shares: shapes, inputs, time steps, health bookkeeping, and ``step``.

Input timing (the contract with the daemon and the reproduction): a frame at time ``t_k`` carries
``z_k = [Pt, Qt]`` and ``u_k = (Tm, Efd, Vt, theta)``.

- ``predict(u, dt, u_end=None)`` integrates the model over ``dt`` seconds (RK4, sub-stepped so no step is
  longer than ``max_step``); the inputs are held at ``u`` or, when ``u_end`` is given, move linearly from
  ``u`` to ``u_end`` (theta along the shorter arc).
- ``update(z, u)`` corrects with ``z_k``, evaluating ``h`` at the same frame's ``Vt, theta``.
- ``advance(u_from, u_to, dt, z, steps)`` is everything one frame asks, in one compiled call for the generator
  model: ``steps`` predictions of ``dt / steps`` seconds each with the inputs linear from ``u_from`` to
  ``u_to``, then (``z`` given) the update at ``u_to``. ``predict`` and ``update`` are its two halves.
- ``step(z, u, dt)`` is the usual pair: predict from the previous frame's inputs to this frame's
  (``inputs="linear"``, default) or holding the previous frame's (``inputs="hold"``), then update. ``dt``
  is the difference of the two frames' timestamps; when frames are lost it is simply longer.

A NaN anywhere in ``z`` of a generator makes its update predict-only (flag ``MISSING``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
from numba import njit
from scipy.stats import chi2

from . import health as hl
from .health import BAD_INPUT
from .model import DEFAULT_MAX_STEP, GeneratorModel, Inputs, MachineParams

DEFAULT_DT_NOMINAL = 1.0 / 60.0
"""The frame interval ``Q`` refers to (s): predicting over ``dt`` adds ``Q * dt / dt_nominal``."""

DEFAULT_MAX_GAP = 10.0
"""A ``dt`` longer than this (s) is not integrated: the mean is kept and the covariance reset to ``P0``."""


class StateSpaceModel(Protocol):
    """What a filter needs of a model (the generator model or, for tests, a linear one).

    ``X`` is ``(G, S, n)``; inputs ``U`` are ``(G, k)`` arrays (for the generator ``[Tm, Efd, Vt, theta]``).
    """

    n_states: int
    n_outputs: int
    n_inputs: int
    uses_inputs: bool

    @property
    def batch_size(self) -> int: ...

    def expand(self, G: int) -> StateSpaceModel: ...

    def propagate(self, X: np.ndarray, U0: np.ndarray, U1: np.ndarray, dt: float) -> np.ndarray: ...

    def measure(self, X: np.ndarray, U: np.ndarray) -> np.ndarray: ...


ModelLike = MachineParams | Sequence[MachineParams] | StateSpaceModel


def as_model(model: ModelLike, paper_form: bool = False,
             max_step: float = DEFAULT_MAX_STEP) -> StateSpaceModel:
    """A :class:`GeneratorModel` for machine data, or ``model`` itself when it already is a model."""
    if isinstance(model, MachineParams) or (
            isinstance(model, Sequence) and model and all(isinstance(p, MachineParams) for p in model)):
        return GeneratorModel(model, paper_form=paper_form, max_step=max_step)
    for attr in ("propagate", "measure", "n_states", "n_outputs"):
        if not hasattr(model, attr):
            raise TypeError(f"model must be MachineParams, a sequence of them, or a model with .{attr}")
    return model


def _batch_matrix(name: str, a: Any, G: int, n: int) -> np.ndarray:
    """``a`` as ``(G, n, n)``: accepts ``(n, n)``, ``(G, n, n)``, a diagonal ``(n,)`` or ``(G, n)``."""
    arr = np.asarray(a, dtype=float)
    if arr.ndim in (1, 2) and arr.shape[-1] == n and (arr.ndim == 1 or arr.shape != (n, n)):
        arr = arr[..., :, None] * np.eye(n)  # diagonal given
    if arr.shape[-2:] != (n, n) or arr.ndim > 3 or (arr.ndim == 3 and arr.shape[0] not in (1, G)):
        raise ValueError(f"{name} must have shape ({n}, {n}), ({G}, {n}, {n}) or a diagonal ({n},); "
                         f"got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} holds a non-finite value")
    if not np.allclose(arr, np.swapaxes(arr, -1, -2), rtol=1e-9, atol=1e-15):
        raise ValueError(f"{name} must be symmetric")
    out = np.ascontiguousarray(np.broadcast_to(arr, (G, n, n)), dtype=float).copy()
    if (np.linalg.eigvalsh(out).min(axis=-1) < -1e-12 * np.abs(out).max()).any():
        raise ValueError(f"{name} must be positive semi-definite")
    return out


@njit(cache=True, error_model="numpy")
def input_segment(U0, U1, s, steps, angle, Ua, Ub):  # pragma: no cover - jitted
    """Inputs at the ends of prediction step ``s`` of ``steps``: ``Ua``, ``Ub`` (G, k) on the line from ``U0``
    to ``U1`` (column ``angle``, when >= 0, along the shorter arc). One step copies ``U0`` and ``U1``."""
    G, k = U0.shape
    fa = s / steps
    fb = (s + 1.0) / steps
    for g in range(G):
        for j in range(k):
            d = U1[g, j] - U0[g, j]
            if j == angle:
                d = (d + np.pi) % (2.0 * np.pi) - np.pi
            if steps == 1:
                Ua[g, j] = U0[g, j]
                Ub[g, j] = U1[g, j]
            else:
                Ua[g, j] = U0[g, j] + fa * d
                Ub[g, j] = U0[g, j] + fb * d


@njit(cache=True, error_model="numpy")
def check_inputs(U, u_last, status, replace):  # pragma: no cover - jitted
    """``BAD_INPUT`` for each generator with a non-finite input in ``U`` (G, k); a finite row becomes the last
    finite ``u_last``. With ``replace`` (a prediction) the bad entries take the last finite values (zeros
    before any)."""
    G, k = U.shape
    for g in range(G):
        ok = True
        for j in range(k):
            if not np.isfinite(U[g, j]):
                ok = False
        if ok:
            for j in range(k):
                u_last[g, j] = U[g, j]
            continue
        status[g] |= BAD_INPUT
        if replace:
            for j in range(k):
                if not np.isfinite(U[g, j]):
                    U[g, j] = u_last[g, j]


@njit(cache=True, error_model="numpy")
def begin_predict(U0, U1, s, steps, angle, Ua, Ub, u_last, status):  # pragma: no cover - jitted
    """Status cleared, the step's inputs ``Ua``, ``Ub`` interpolated and checked (see the two above)."""
    status[:] = 0
    input_segment(U0, U1, s, steps, angle, Ua, Ub)
    check_inputs(Ua, u_last, status, True)
    check_inputs(Ub, u_last, status, True)


@njit(cache=True, error_model="numpy")
def begin_update(U, u_last, Z, status):  # pragma: no cover - jitted
    """Status cleared, ``U`` checked; a generator without finite inputs has no ``h``: its ``Z`` row becomes
    NaN (the update is then predict-only, ``MISSING``)."""
    status[:] = 0
    check_inputs(U, u_last, status, False)
    for g in range(Z.shape[0]):
        if status[g] & BAD_INPUT:
            Z[g, :] = np.nan


class FilterBase:
    """Shared machinery; subclasses implement ``_predict(U0, U1, dt, qscale)`` and ``_update(Z, U)``.

    Both OR ``health`` bits for what they did into the ``status`` array ``(G,)`` they are given.
    """

    name = "filter"

    def __init__(self, model: ModelLike, x0: Any, P0: Any, Q: Any, R: Any, *, paper_form: bool = False,
                 max_step: float = DEFAULT_MAX_STEP, dt_nominal: float = DEFAULT_DT_NOMINAL,
                 max_gap: float = DEFAULT_MAX_GAP, gate: float | None = None, outlier_p: float = 1e-4,
                 name: str | None = None) -> None:
        model = as_model(model, paper_form=paper_form, max_step=max_step)
        n, m = model.n_states, model.n_outputs
        x0 = np.asarray(x0, dtype=float)
        if x0.shape[-1:] != (n,) or x0.ndim > 2:
            raise ValueError(f"x0 must have shape ({n},) or (G, {n}); got {x0.shape}")
        if not np.isfinite(x0).all():
            raise ValueError("x0 holds a non-finite value")
        G = max(x0.shape[0] if x0.ndim == 2 else 1, model.batch_size)
        self.model = model.expand(G)
        self.single = x0.ndim == 1 and model.batch_size == 1
        self.n, self.m, self.G = n, m, G
        self._x0 = np.ascontiguousarray(np.broadcast_to(x0, (G, n)), dtype=float).copy()
        self._P0 = _batch_matrix("P0", P0, G, n)
        self._Q = _batch_matrix("Q", Q, G, n)
        self._R = _batch_matrix("R", R, G, m) if R is not None else None
        for label, value in (("dt_nominal", dt_nominal), ("max_gap", max_gap)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{label} must be a positive number of seconds, got {value!r}")
        if gate is not None and not gate > 0:
            raise ValueError(f"gate must be a positive NIS threshold or None, got {gate!r}")
        if not 0 < outlier_p < 1:
            raise ValueError(f"outlier_p must be in (0, 1), got {outlier_p!r}")
        self.dt_nominal = float(dt_nominal)
        self.max_gap = float(max_gap)
        self.gate = float(gate) if gate is not None else math.inf
        self.outlier_threshold = float(chi2.ppf(1.0 - outlier_p, m))
        if name is not None:
            self.name = name
        self._good = self._x0.copy()  # last finite mean, the target of a reset
        self._nis = np.full(G, np.nan)
        self._flags = np.zeros(G, dtype=np.int64)
        self._counts = np.zeros((G, len(hl.COUNT_NAMES)), dtype=np.int64)
        self._cycle = np.zeros(1, dtype=np.int64)  # 1 while a cycle (predict* update) is open
        self._status = np.zeros(G, dtype=np.int64)  # the bits of the call in progress
        k = getattr(self.model, "n_inputs", 4) if getattr(self.model, "uses_inputs", True) else 1
        self._angle = getattr(self.model, "angle_input", -1)  # the input interpolated on the shorter arc
        self._U0, self._U1 = np.zeros((G, k)), np.zeros((G, k))  # advance()'s inputs, as given
        self._Ua, self._Ub = np.zeros((G, k)), np.zeros((G, k))  # one prediction step's, checked
        self._u_last = np.zeros((G, k))  # last finite inputs per generator (replace non-finite ones)
        self._Z = np.full((G, m), np.nan)
        self._u_prev: Any = None  # the previous step()'s inputs

    # -- public interface ---------------------------------------------------------------------------
    @property
    def mean(self) -> np.ndarray:
        """State estimate, ``(n,)`` for one generator or ``(G, n)``."""
        raise NotImplementedError

    @property
    def cov(self) -> np.ndarray:
        """State covariance, ``(n, n)`` or ``(G, n, n)``."""
        raise NotImplementedError

    @property
    def variance(self) -> np.ndarray:
        """The covariance diagonal, ``(n,)`` or ``(G, n)`` (a copy)."""
        return self._out(np.diagonal(self._cov_batch(), axis1=-2, axis2=-1))

    @property
    def health(self) -> hl.FilterHealth:
        """A full snapshot (flags, counts, covariance trace; copies): for reports, not for every frame."""
        return hl.snapshot(self.name, self._nis, self.m, self._cov_batch(), self._flags, self._counts,
                           self.single)

    @property
    def last_nis(self) -> float | np.ndarray:
        """``health.nis`` without building the snapshot: the last update's NIS (NaN when it was skipped or
        none has happened in the current cycle); a float for one generator, a copy ``(G,)`` for a batch."""
        return float(self._nis[0]) if self.single else self._nis.copy()

    def predict(self, u: Inputs | Any, dt: float, u_end: Inputs | Any | None = None) -> None:
        """Propagate over ``dt`` seconds with inputs ``u`` held (or linear to ``u_end``)."""
        self.advance(u, u if u_end is None else u_end, dt)

    def update(self, z: Any, u: Inputs | Any) -> None:
        """Correct with ``z = [Pt, Qt]`` (``(m,)`` or ``(G, m)``, NaN = missing) at inputs ``u``."""
        self.advance(u, u, 0.0, z, steps=0)

    def advance(self, u_from: Inputs | Any, u_to: Inputs | Any, dt: float, z: Any | None = None,
                steps: int = 1) -> None:
        """One frame's work: ``steps`` predictions of ``dt / steps`` seconds each, the inputs moving linearly
        from ``u_from`` to ``u_to`` (theta along the shorter arc), then, when ``z`` is given, the update
        with ``z`` at ``u_to``. ``steps > 1`` predicts across missing frames; ``steps = 0`` only updates.

        With the generator model this is one compiled call (input checks and health bookkeeping
        included): a frame that arrives after an idle wait pays for every separate call and array it
        touches, far more than the arithmetic.
        """
        if steps != int(steps) or steps < 0:
            raise ValueError(f"steps must be an integer >= 0, got {steps!r}")
        steps = int(steps)
        self._load_inputs(self._U0, u_from)
        self._load_inputs(self._U1, u_to)
        if z is not None:
            self._load_z(z)
        h = float(dt) / steps if steps else 0.0
        if steps and not 0.0 < h <= self.max_gap:  # also NaN and inf
            self._skip_predictions(h, steps)
            steps = 0
        if steps or z is not None:
            self._run(h, steps, z is not None)

    def step(self, z: Any, u: Inputs | Any, dt: float, inputs: str = "linear") -> None:
        """``predict`` from the previous ``step``'s inputs to ``u`` over ``dt``, then ``update(z, u)``.

        The first call has no previous inputs and holds ``u``. ``inputs="hold"`` holds the previous
        frame's inputs over the interval instead of interpolating.
        """
        if inputs not in ("linear", "hold"):
            raise ValueError(f"inputs must be 'linear' or 'hold', got {inputs!r}")
        prev = self._u_prev if self._u_prev is not None else u
        if inputs == "linear":
            self.advance(prev, u, dt, z)
        else:
            self.predict(prev, dt)
            self.update(z, u)
        self._u_prev = u

    def prepare(self) -> None:
        """Work that can be done ahead of the next frame (a caller with idle time between frames calls it
        then); the EnKF draws its random numbers. Optional: ``advance`` does what was not done."""

    def reset(self, x0: Any | None = None, P0: Any | None = None) -> None:
        """Restart from ``x0``/``P0`` (default: the constructor's); counters are kept."""
        if x0 is not None:
            self._x0 = np.ascontiguousarray(np.broadcast_to(np.asarray(x0, float), (self.G, self.n))).copy()
        if P0 is not None:
            self._P0 = _batch_matrix("P0", P0, self.G, self.n)
        self._good = self._x0.copy()
        self._u_prev = None
        self._restart()

    # -- helpers for subclasses ---------------------------------------------------------------------
    def _out(self, a: np.ndarray) -> np.ndarray:
        return a[0].copy() if self.single else a.copy()

    def _load_inputs(self, buf: np.ndarray, u: Any) -> None:
        """Write ``u`` into ``buf`` (G, k); finiteness is checked later, per generator, in the kernels."""
        if not getattr(self.model, "uses_inputs", True):
            return  # buf stays zeros
        if u is None:
            raise ValueError("inputs u = (Tm, Efd, Vt, theta) are required")
        k = buf.shape[1]
        if self.G == 1 and len(u) == k:
            try:  # the usual case: k numbers for one generator
                buf[0] = u
                return
            except (ValueError, TypeError):
                pass
        try:
            if len(u) != k:
                raise ValueError
            try:  # all scalars, or all arrays of one shape
                arr = np.asarray(u, dtype=float)
            except ValueError:
                arr = np.stack(np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in u)))
            if arr.ndim > 2:
                raise ValueError
            buf[:] = np.broadcast_to(arr.T if arr.ndim == 2 else arr, (self.G, k))
        except (ValueError, TypeError):
            raise ValueError(f"inputs u must be {k} values (Tm, Efd, Vt, theta), each a scalar or of shape "
                             f"({self.G},)") from None

    def _load_z(self, z: Any) -> None:
        z = np.asarray(z, dtype=float)
        if z.shape[-1:] != (self.m,) or z.ndim > 2 or (z.ndim == 2 and z.shape[0] not in (1, self.G)):
            raise ValueError(f"z must have shape ({self.m},) or ({self.G}, {self.m}); got {z.shape}")
        self._Z[:] = z

    def _skip_predictions(self, h: float, steps: int) -> None:
        """``steps`` predictions of an unusable length ``h``: ``BAD_DT``; longer than ``max_gap``, the
        covariance restarts from ``P0`` (the mean is kept)."""
        if math.isfinite(h) and h > self.max_gap:
            self._reset_cov()
        status = self._status
        for _ in range(steps):
            hl.open_cycle(self._flags, self._nis, self._cycle)
            status[:] = hl.BAD_DT
            hl.tally(status, self._flags, self._counts, False)

    def _run(self, h: float, steps: int, do_update: bool) -> None:
        """``steps`` predictions of ``h`` seconds, then the update if ``do_update``, from the loaded inputs
        ``_U0``, ``_U1`` and measurement ``_Z``. This generic form composes ``_predict`` and ``_update``; the
        filters override it with one compiled call when the model is the generator model."""
        status, angle = self._status, self._angle
        hl.open_cycle(self._flags, self._nis, self._cycle)
        for s in range(steps):
            begin_predict(self._U0, self._U1, s, steps, angle, self._Ua, self._Ub, self._u_last, status)
            self._predict(self._Ua, self._Ub, h, h / self.dt_nominal, status)
            hl.tally(status, self._flags, self._counts, False)
        if do_update:
            begin_update(self._U1, self._u_last, self._Z, status)
            self._update(self._Z, self._U1, status)
            hl.tally(status, self._flags, self._counts, True)
            self._cycle[0] = 0

    def _cov_batch(self) -> np.ndarray:
        raise NotImplementedError

    def _reset_cov(self) -> None:
        raise NotImplementedError

    def _restart(self) -> None:
        raise NotImplementedError

    def _predict(self, U0: np.ndarray, U1: np.ndarray, dt: float, qscale: float, status: np.ndarray) -> None:
        raise NotImplementedError

    def _update(self, Z: np.ndarray, U: np.ndarray, status: np.ndarray) -> None:
        raise NotImplementedError
