"""``step`` predicts from the previous frame's inputs to this frame's, then updates at this frame's."""

import math

import numpy as np
import pytest

from dse_stream.estimation import Inputs, make_filter
from dse_stream.estimation.model import WSCC_GENERATORS, equilibrium, outputs

GEN2 = WSCC_GENERATORS[2]
TH = math.radians(9.28)
X0, TM, EFD = equilibrium(1.63, 0.0665, 1.025, TH, GEN2)
P0, Q, R = np.diag([1e-3, 1e-6, 1e-4, 1e-4]), np.eye(4) * 1e-9, np.eye(2) * 1.9e-4


def frames(n=20):
    for k in range(n):
        th = TH + 0.002 * k
        u = Inputs(TM, EFD, 1.025 - 0.001 * k, th)
        yield outputs(X0 + [0.002 * k, 0, 0, 0], u.Vt, u.theta, GEN2), u


@pytest.mark.parametrize("mode", ["linear", "hold"])
def test_step_is_predict_from_previous_inputs_then_update(mode):
    a = make_filter("ukf", GEN2, X0, P0, Q, R)
    b = make_filter("ukf", GEN2, X0, P0, Q, R)
    prev = None
    for z, u in frames():
        a.step(z, u, 1 / 60, inputs=mode)
        u0 = prev if prev is not None else u
        b.predict(u0, 1 / 60, u_end=u if mode == "linear" else None)
        b.update(z, u)
        prev = u
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.cov, b.cov)


def test_linear_and_hold_differ_when_the_inputs_move():
    a = make_filter("ukf", GEN2, X0, P0, Q, R)
    b = make_filter("ukf", GEN2, X0, P0, Q, R)
    for z, u in frames():
        a.step(z, u, 1 / 60, inputs="linear")
        b.step(z, u, 1 / 60, inputs="hold")
    assert np.abs(a.mean - b.mean).max() > 1e-7
    with pytest.raises(ValueError, match="inputs must be 'linear' or 'hold'"):
        a.step(z, u, 1 / 60, inputs="cubic")


def test_wrapped_pmu_angles_give_the_same_estimates_as_unwrapped_ones():
    # with a frequency offset the PMU's theta wraps at +-pi every few seconds; delta does not
    a = make_filter("ukf", GEN2, X0, P0, Q, R)
    b = make_filter("ukf", GEN2, X0, P0, Q, R)
    for k in range(240):
        th = TH + 2 * math.pi * 0.5 * k / 60  # 0.5 Hz above nominal: one wrap every 2 s
        x = X0 + [th - TH, 0, 0, 0]
        z = outputs(x, 1.025, th, GEN2)
        a.step(z, Inputs(TM, EFD, 1.025, th), 1 / 60)
        b.step(z, Inputs(TM, EFD, 1.025, (th + math.pi) % (2 * math.pi) - math.pi), 1 / 60)
    assert a.health.ok and b.health.ok
    np.testing.assert_allclose(a.mean[1:], b.mean[1:], atol=1e-9)
    assert math.isclose(math.remainder(a.mean[0] - b.mean[0], 2 * math.pi), 0.0, abs_tol=1e-9)
