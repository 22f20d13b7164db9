"""The EHS stand-in plant of the EHS paper's eq. (1)."""

import control as ct
import numpy as np
import pytest

from servotune.models.hydraulic import (
    SEED_DISTURBANCE,
    EHSParameters,
    ehs_plant,
    ehs_weights,
    perturbed_plants,
)


def test_matrices_match_issue_formulas():
    be, Ap, Af, Vp, Vf, Ct, M, Bf, Kq = 7e8, 2e-3, 1.5e-3, 4e-4, 3e-4, 3e-11, 50, 4000, 3e-3
    G = ehs_plant()
    A = np.array([[-4 * be * Ct / Vp, 0, 0, -4 * be * Ap / Vp],
                  [0, -4 * be * Ct / Vf, 0, 4 * be * Af / Vf],
                  [0, 0, 0, 1],
                  [Ap / M, -Af / M, 0, -Bf / M]])
    B = np.array([[4 * be * Kq / Vp, 0], [0, 4 * be * Kq / Vf], [0, 0], [0, 0]])
    C = np.array([[0, Af / 1000, 0, 0], [0, 0, 100, 0]])
    assert np.allclose(G.A, A, rtol=1e-14)
    assert np.allclose(G.B, B, rtol=1e-14)
    assert np.allclose(G.C, C, rtol=1e-14)
    assert not np.any(G.D)
    assert G.ninputs == 2 and G.noutputs == 2 and G.nstates == 4
    # the scaling problem of issue #5: entries from 1e-5 to 1e10
    nz = np.abs(np.asarray(G.A))[np.asarray(G.A) != 0]
    assert nz.max() / nz.min() > 1e14


def test_physics_sanity():
    G = ehs_plant()
    ev = np.linalg.eigvals(np.asarray(G.A))
    assert np.sum(np.abs(ev) < 1e-9) == 1          # position integrates velocity
    # hydraulic resonance: sqrt(4 be (Ap^2/Vp + Af^2/Vf) / M) ~ 990 rad/s
    wh = np.sqrt(4 * 7e8 * (2e-3**2 / 4e-4 + 1.5e-3**2 / 3e-4) / 50)
    assert np.max(np.abs(ev.imag)) == pytest.approx(wh, rel=0.05)
    assert np.all(ev.real <= 1e-9)


def test_overrides_and_perturbations():
    p = EHSParameters()
    assert ehs_plant(M=75.0).A[3, 0] == pytest.approx(p.Ap / 75.0)
    q = p.scaled(M=1.5, Kqp=0.8)
    assert q.M == pytest.approx(75.0) and q.Kqp == pytest.approx(2.4e-3)
    assert q.Kqf == p.Kqf
    cases = perturbed_plants()
    assert "nominal" in cases and len(cases) >= 8
    assert np.allclose(cases["nominal"].A, ehs_plant().A)
    assert cases["mass x1.5"].A[3, 3] == pytest.approx(-4000 / 75)
    assert SEED_DISTURBANCE == 0.3


def test_weights_eq13():
    W1, W2 = ehs_weights()
    s = 1j * np.array([0.1, 10.0, 1000.0])
    w = (0.53 * s + 62) / (s + 0.001)
    fr = np.moveaxis(np.asarray(W1(s)), -1, 0)
    assert np.allclose(fr[:, 0, 0], w) and np.allclose(fr[:, 1, 1], w)
    assert np.allclose(fr[:, 0, 1], 0)
    assert np.allclose(W2.D, np.eye(2)) and W2.nstates == 0
    assert isinstance(W1, ct.StateSpace)


def test_errors():
    with pytest.raises(ValueError, match="M"):
        EHSParameters(M=-1.0)
    with pytest.raises(ValueError, match="unknown parameter"):
        EHSParameters().scaled(mass=2.0)
    with pytest.raises(ValueError, match="Kqp"):
        EHSParameters().scaled(Kqp=0.0)
    with pytest.raises(ValueError, match="k"):
        ehs_weights(k=0.0)
