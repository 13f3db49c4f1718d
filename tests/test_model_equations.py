"""The generator model: equilibrium, the paper's special case, the compiled kernel against numpy."""

import math

import numpy as np
import pytest

from dse_stream.estimation import model as M
from dse_stream.estimation.model import (
    WSCC_GENERATORS,
    GeneratorModel,
    Inputs,
    MachineParams,
    derivatives,
    equilibrium,
    outputs,
    propagate,
    substeps,
)

GEN2 = WSCC_GENERATORS[2]
# gen 2's terminal operating point in the published power flow (../shared/reference/wscc9.md)
P2, Q2, V2, TH2 = 1.63, 0.0665, 1.025, math.radians(9.28)


def test_equilibrium_reproduces_the_textbook_initial_state_of_gen2():
    x0, tm, efd = equilibrium(P2, Q2, V2, TH2, GEN2)
    assert math.degrees(x0[0]) == pytest.approx(61.10, abs=0.01)
    assert x0[1] == 0.0
    assert x0[2] == pytest.approx(0.7882, abs=1e-4)
    assert x0[3] == pytest.approx(0.6222, abs=1e-4)
    assert efd == pytest.approx(1.7893, abs=1e-4)
    assert tm == pytest.approx(1.630, abs=1e-9)


@pytest.mark.parametrize("gen", [1, 2, 3])
def test_outputs_at_equilibrium_are_the_operating_point(gen):
    p = WSCC_GENERATORS[gen]
    P, Q, V, th = {1: (0.7164, 0.2705, 1.04, 0.0), 2: (P2, Q2, V2, TH2),
                   3: (0.85, -0.1086, 1.025, math.radians(4.66))}[gen]
    x0, tm, efd = equilibrium(P, Q, V, th, p)
    np.testing.assert_allclose(outputs(x0, V, th, p), [P, Q], atol=1e-12)
    np.testing.assert_allclose(derivatives(x0, tm, efd, V, th, p), 0.0, atol=1e-12)


@pytest.mark.parametrize("gen", [1, 2, 3])
def test_equilibrium_is_a_fixed_point_of_the_discrete_model(gen):
    p = WSCC_GENERATORS[gen]
    x0, tm, efd = equilibrium(0.8, 0.1, 1.02, 0.3, p)
    u = Inputs(tm, efd, 1.02, 0.3)
    x = x0.copy()
    for _ in range(600):  # 10 s at 60 frames/s, numpy reference
        x = propagate(x, u, p, 1 / 60)
    np.testing.assert_allclose(x, x0, atol=1e-11)
    gm = GeneratorModel(p)
    U = np.array([u])
    X = x0[None, None, :].copy()
    for _ in range(600):  # and the compiled kernel
        X = gm.propagate(X, U, U, 1 / 60)
    np.testing.assert_allclose(X[0, 0], x0, atol=1e-11)


def test_paper_form_equals_printed_equations_and_general_form_in_its_special_case():
    # the paper's (3) with delta measured from the terminal voltage angle
    p = MachineParams(H=6.4, D=0.0, xd=0.8958, xd1=0.1198, xq=0.8645, xq1=0.8645, Td01=6.0, Tq01=0.535)
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(-1, 2, 50), rng.normal(0, 0.01, 50), rng.uniform(0.6, 1.2, 50),
                         np.zeros(50)])
    vt, th = 1.01, 0.2
    d = x[:, 0] - th
    pt = vt / p.xd1 * x[:, 2] * np.sin(d) + vt ** 2 / 2 * (1 / p.xq - 1 / p.xd1) * np.sin(2 * d)
    qt = vt / p.xd1 * x[:, 2] * np.cos(d) - vt ** 2 * (np.sin(d) ** 2 / p.xq + np.cos(d) ** 2 / p.xd1)
    np.testing.assert_allclose(outputs(x, vt, th, p, paper_form=True), np.column_stack([pt, qt]), atol=1e-12)
    # with e'd = 0 and x'q = xq the general form is the paper's
    np.testing.assert_allclose(outputs(x, vt, th, p), outputs(x, vt, th, p, paper_form=True), atol=1e-12)
    # and for the real gen 2 (x'q != xq, e'd != 0) they differ
    assert np.abs(outputs(x + [0, 0, 0, 0.5], vt, th, GEN2)
                  - outputs(x + [0, 0, 0, 0.5], vt, th, GEN2, paper_form=True)).max() > 0.1


@pytest.mark.parametrize("paper_form", [False, True])
def test_compiled_kernel_agrees_with_numpy_reference(paper_form):
    rng = np.random.default_rng(1)
    params = [WSCC_GENERATORS[k] for k in (1, 2, 3)]
    gm = GeneratorModel(params, paper_form=paper_form)
    X = np.array([equilibrium(1.0, 0.1, 1.0, 0.1, p)[0] for p in params])[:, None, :] \
        + 0.05 * rng.standard_normal((3, 7, 4))
    U0 = np.column_stack([[1.0, 1.6, 0.8], [1.5, 1.8, 1.4], [1.0, 1.03, 0.98], [0.1, 3.1, -0.2]])
    U1 = U0 + np.column_stack([[0.1, 0, -0.1], [0, 0.05, 0], [0.02, -0.03, 0], [0.05, 0.2, -3.0]])
    for dt in (1 / 60, 0.05, 0.5):
        Y = gm.propagate(X, U0, U1, dt)
        Z = gm.measure(X, U0)
        for g, p in enumerate(params):
            ref = propagate(X[g], Inputs(*U0[g]), p, dt, paper_form=paper_form, u_end=Inputs(*U1[g]))
            np.testing.assert_allclose(Y[g], ref, rtol=0, atol=1e-12)
            np.testing.assert_allclose(Z[g], outputs(X[g], U0[g, 2], U0[g, 3], p, paper_form), atol=1e-12)


def test_substeps_cover_missing_frames():
    assert substeps(1 / 60) == 1
    assert substeps(2 / 60) == 2
    assert substeps(5 / 60) == 5
    assert substeps(0.02) == 1
    assert substeps(0.0201) == 2


def test_rk4_converges_at_fourth_order():
    x0, tm, efd = equilibrium(P2, Q2, V2, TH2, GEN2)
    x = x0 + [0.2, 0.002, 0.05, -0.05]
    u = Inputs(tm, efd, V2, TH2)
    exact = propagate(x, u, GEN2, 0.5, max_step=1e-4)
    errs = [np.abs(propagate(x, u, GEN2, 0.5, max_step=h) - exact).max() for h in (0.02, 0.01)]
    assert 12 < errs[0] / errs[1] < 20


def test_linear_input_interpolation_unwraps_theta():
    x0, tm, efd = equilibrium(P2, Q2, V2, math.pi - 0.01, GEN2)
    # theta crossing +-pi: interpolating along the short arc keeps the machine near equilibrium
    u0 = Inputs(tm, efd, V2, math.pi - 0.01)
    u1 = Inputs(tm, efd, V2, -math.pi + 0.01)
    x = propagate(x0, u0, GEN2, 1 / 60, u_end=u1)
    assert abs(x[1]) < 1e-3


def test_params_array_follows_param_fields_and_rejects_bad_data():
    a = M.params_array([GEN2, WSCC_GENERATORS[3]])
    assert a.shape == (2, 9)
    assert a[0, M.PARAM_FIELDS.index("omega0")] == pytest.approx(2 * math.pi * 60)
    with pytest.raises(TypeError, match=r"params\[1\]"):
        M.params_array([GEN2, "gen3"])
    with pytest.raises(ValueError, match="xd1"):
        MachineParams(H=1, D=0, xd=1, xd1=-0.1, xq=1, xq1=0.2, Td01=5, Tq01=0.5)
