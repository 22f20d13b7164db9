"""H-infinity norms: AB13DD vs Hamiltonian bisection vs dense grid, and bad scaling."""

import control as ct
import numpy as np
import pytest

from servotune.models.hydraulic import ehs_plant, ehs_weights
from servotune.robust.hinf import (
    balance,
    freqresp,
    hinf_norm,
    hinf_norm_bisection,
    hinf_norm_grid,
    sigma,
)
from servotune.robust.ncf import four_block, ncfsyn


def _random_stable(rng, n, p, m, dt=0.0):
    A = rng.standard_normal((n, n))
    ev = np.linalg.eigvals(A)
    if dt:
        A = A * (0.95 / np.max(np.abs(ev)))
    else:
        A = A - (np.max(ev.real) + rng.uniform(0.05, 1.0)) * np.eye(n)
    return ct.ss(A, rng.standard_normal((n, m)), rng.standard_normal((p, n)),
                 rng.standard_normal((p, m)), dt)


def test_second_order_peak_closed_form():
    for zeta in (0.05, 0.2, 0.5):
        wn = 30.0
        G = ct.tf([wn**2], [1, 2 * zeta * wn, wn**2])
        peak = 1 / (2 * zeta * np.sqrt(1 - zeta**2))
        g, f = hinf_norm(G, return_frequency=True)
        assert g == pytest.approx(peak, rel=1e-9)
        assert f == pytest.approx(wn * np.sqrt(1 - 2 * zeta**2), rel=1e-6)
        assert hinf_norm_bisection(G) == pytest.approx(peak, rel=1e-8)


@pytest.mark.parametrize("seed", range(6))
def test_random_mimo_three_ways(seed):
    sys = _random_stable(np.random.default_rng(seed), 5, 3, 2)
    g = hinf_norm(sys)
    assert hinf_norm_bisection(sys) == pytest.approx(g, rel=1e-7)
    grid, _ = hinf_norm_grid(sys, np.logspace(-4, 4, 20000))
    assert grid <= g * (1 + 1e-9)
    assert grid == pytest.approx(g, rel=1e-3)


def test_discrete_against_grid():
    sys = _random_stable(np.random.default_rng(3), 4, 2, 2, dt=0.01)
    g = hinf_norm(sys)
    w = np.linspace(0, np.pi / 0.01, 40001)
    s = sigma(sys, w)[:, 0]
    assert s.max() <= g * (1 + 1e-9)
    assert s.max() == pytest.approx(g, rel=1e-4)


def test_freqresp_matches_python_control():
    sys = _random_stable(np.random.default_rng(1), 4, 2, 3)
    w = np.logspace(-2, 2, 7)
    ours = freqresp(sys, w)
    ref = np.asarray(sys(1j * w))  # (p, m, F)
    assert np.allclose(ours, np.moveaxis(ref, -1, 0), rtol=1e-10, atol=1e-12)


def test_unstable_is_infinite_and_static_gain():
    assert hinf_norm(ct.tf([1], [1, -1])) == np.inf
    assert hinf_norm_bisection(ct.tf([1], [1, -1])) == np.inf
    D = np.array([[3.0, 0.0], [0.0, 1.0]])
    assert hinf_norm(ct.ss([], [], [], D)) == pytest.approx(3.0)


def _ehs_tzw():
    G = ehs_plant()
    W1, W2 = ehs_weights()
    r = ncfsyn(G, W1, W2)
    return four_block(r.Gs, r.Kinf)


def test_badly_scaled_realization_same_norm():
    """The EHS loop in SI spans 1e-2..1e10; a further ill-conditioned similarity must not
    change the norm (issue #5: balance internally)."""
    T = _ehs_tzw()
    g = hinf_norm(T)
    n = T.nstates
    S = np.diag(np.logspace(-6, 6, n))
    Tbad = ct.ss(np.linalg.solve(S, T.A @ S), np.linalg.solve(S, T.B), T.C @ S, T.D)
    assert hinf_norm(Tbad) == pytest.approx(g, rel=1e-7)
    assert hinf_norm_bisection(Tbad) == pytest.approx(g, rel=1e-7)
    grid, _ = hinf_norm_grid(Tbad, np.logspace(-3, 6, 20000))
    assert grid == pytest.approx(g, rel=1e-4)


def test_balance_keeps_transfer_function():
    G = ehs_plant()
    A, B, C = (np.asarray(m) for m in (G.A, G.B, G.C))
    Ab, Bb, Cb, t = balance(A, B, C)
    assert np.allclose(Ab, (A * t[None, :]) / t[:, None])
    w = np.logspace(0, 4, 5)
    assert np.allclose(freqresp(ct.ss(Ab, Bb, Cb, G.D), w), freqresp(G, w), rtol=1e-9)
    assert np.max(np.abs(Ab)) < np.max(np.abs(A))


def test_errors():
    with pytest.raises(TypeError, match="sys"):
        hinf_norm(np.eye(2))
    with pytest.raises(ValueError, match="tol"):
        hinf_norm(ct.tf([1], [1, 1]), tol=2.0)
    with pytest.raises(ValueError, match="continuous"):
        hinf_norm_bisection(ct.tf([1], [1, 0.5], 0.1))


@pytest.mark.parametrize("zeta", [1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7])
def test_bisection_is_right_near_lightly_damped_modes(zeta):
    # 1/(s^2 + 2 zeta s + 1): the mirrored poles of the Hamiltonian (Re = +/- zeta) come
    # within any fixed "on the axis" tolerance; each candidate is confirmed by G(jw) now
    # (the old test was off by 5e-5 at 1e-5, 0.5 % at 1e-6 and +795 % at 1e-7)
    G = ct.tf([1.0], [1.0, 2 * zeta, 1.0])
    exact = 1 / (2 * zeta * np.sqrt(1 - zeta**2))
    g = hinf_norm(G)
    assert g == pytest.approx(exact, rel=1e-8)
    assert hinf_norm_bisection(G) == pytest.approx(g, rel=1e-8)


def test_bisection_lightly_damped_mode_inside_a_mimo_system():
    # a resonance at 10 rad/s, zeta 1e-6, added to a random MIMO system
    rng = np.random.default_rng(7)
    base = _random_stable(rng, 4, 2, 2)
    res = ct.ss(ct.tf([100.0], [1.0, 2e-6 * 10.0, 100.0]))
    sys = ct.append(res, ct.ss([[-1.0]], [[1.0]], [[1.0]], [[0.0]])) + base
    g = hinf_norm(sys)
    assert g > 1e5
    assert hinf_norm_bisection(sys) == pytest.approx(g, rel=1e-7)
