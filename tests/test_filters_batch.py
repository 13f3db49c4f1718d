"""A batch of G generators in one filter equals G single filters (same vectorised code)."""

import math

import numpy as np
import pytest

from dse_stream.estimation import Inputs, make_filter, noise_preset
from dse_stream.estimation.model import WSCC_GENERATORS, equilibrium, outputs

OPS = [(1.63, 0.0665, 1.025, math.radians(9.28)), (0.85, -0.1086, 1.025, math.radians(4.66)),
       (0.7164, 0.2705, 1.04, 0.0)]
GENS = [WSCC_GENERATORS[k] for k in (2, 3, 1)]
P0 = np.diag([1e-3, 1e-6, 1e-4, 1e-4])
Q = np.diag([1e-8, 1e-10, 1e-8, 1e-8])
R = np.diag([1.9e-4, 1.9e-4])


def _setup():
    eq = [equilibrium(*op, p) for op, p in zip(OPS, GENS, strict=True)]
    x0 = np.array([e[0] for e in eq]) + [0.01, 0.0, 0.005, -0.005]
    u = Inputs(np.array([e[1] for e in eq]), np.array([e[2] for e in eq]), np.array([op[2] for op in OPS]),
               np.array([op[3] for op in OPS]))
    z = np.array([outputs(e[0], op[2], op[3], p) for e, op, p in zip(eq, OPS, GENS, strict=True)])
    return x0, u, z


@pytest.mark.parametrize("name", ["ukf", "gsukf", "hukf", "enkf"])
def test_batch_equals_single_filters(name):
    x0, u, z = _setup()
    opts = {"mixture": noise_preset("paper")} if name == "gsukf" else {}
    seeds = [11, 12, 13]
    batch_opts = dict(opts, seed=seeds) if name == "enkf" else opts
    batch = make_filter(name, GENS, x0, P0, Q, R, **batch_opts)
    singles = [make_filter(name, p, x0[g], P0, Q, R,
                           **(dict(opts, seed=seeds[g]) if name == "enkf" else opts))
               for g, p in enumerate(GENS)]
    nz = noise_preset("paper", seed=1)
    for k in range(120):
        zk = nz.apply(z)
        if k == 40:
            zk[1] = np.nan  # one generator's frame missing
        batch.step(zk, u, 1 / 60)
        for g, f in enumerate(singles):
            f.step(zk[g], Inputs(*(a[g] for a in u)), 1 / 60)
        if k == 40:
            assert batch.health.missing.tolist() == [False, True, False]
    assert batch.mean.shape == (3, 4) and batch.cov.shape == (3, 4, 4)
    for g, f in enumerate(singles):
        np.testing.assert_allclose(batch.mean[g], f.mean, rtol=0, atol=1e-12)
        np.testing.assert_allclose(batch.cov[g], f.cov, rtol=0, atol=1e-14)
        assert batch.health.nis[g] == pytest.approx(f.health.nis, rel=1e-9)
        assert batch.health.counts["missing"][g] == f.health.counts["missing"]


def test_one_machine_broadcasts_over_a_batch_of_states():
    x0, u, z = _setup()
    gen2 = GENS[0]
    f = make_filter("ukf", gen2, np.tile(x0[0], (5, 1)), P0, Q, R)
    f.step(np.tile(z[0], (5, 1)), Inputs(u.Tm[0], u.Efd[0], u.Vt[0], u.theta[0]), 1 / 60)
    assert f.mean.shape == (5, 4)
    np.testing.assert_allclose(f.mean - f.mean[0], 0.0, atol=1e-15)
