"""Criteria and robustness figures against closed forms, numpy and python-control."""

import math

import control as ct
import numpy as np
import pytest

from servotune.controllers import PID, CascadePID
from servotune.models.catalog import seed001_rls_model
from servotune.tune import criteria as cr

DT = 0.001
G = seed001_rls_model()


def test_integral_criteria_closed_form():
    t = np.arange(20001) * 1e-4
    e = np.exp(-10 * t)
    # rectangle sums of exp(-a t): geometric series
    q = math.exp(-10 * 1e-4)
    assert cr.iae(t, e) == pytest.approx(1e-4 * (1 - q**20001) / (1 - q), rel=1e-12)
    assert cr.ise(t, e) == pytest.approx(1e-4 * (1 - q**40002) / (1 - q * q), rel=1e-12)
    # the time-weighted sums tend to the integrals (1/a^2, 1/(4 a^2)) as dt -> 0
    assert cr.itae(t, e) == pytest.approx(1 / 100, rel=1e-3)
    assert cr.itse(t, e) == pytest.approx(1 / 400, rel=1e-3)
    assert cr.effort(t, 2 * np.ones_like(t)) == pytest.approx(4 * 20001 * 1e-4)


def test_step_figures():
    t = np.arange(1001) * 0.001
    wn, z = 30.0, 0.3
    y = np.asarray(ct.step_response(ct.tf([wn**2], [1, 2 * z * wn, wn**2]), t).outputs)
    os_exact = 100 * math.exp(-math.pi * z / math.sqrt(1 - z * z))
    assert cr.overshoot(y, 1.0) == pytest.approx(os_exact, rel=1e-3)
    ts = cr.settling_time(t, y, 1.0)
    assert np.all(np.abs(y[t >= ts] - 1) <= 0.02) and abs(y[np.searchsorted(t, ts) - 1] - 1) > 0.02
    assert cr.settling_time(t, np.ones_like(t), 1.0) == 0.0
    assert cr.settling_time(t, t, 1.0) == pytest.approx(0.981)
    assert cr.settling_time(t, 2 * t, 1.0) == math.inf
    tr = cr.rise_time(t, y, 1.0)
    assert 0 < tr < 0.1
    assert cr.overshoot(-y, -1.0) == pytest.approx(os_exact, rel=1e-3)


def test_parse_criterion():
    assert cr.parse_criterion("itae") == {"itae": 1.0}
    assert cr.parse_criterion("itae + 1e-4*effort") == {"itae": 1.0, "effort": 1e-4}
    assert cr.parse_criterion({"ISE": 2}) == {"ise": 2.0}
    for bad in ("foo", "x*itae", "itae+", {"ise": -1}, 3):
        with pytest.raises(ValueError, match="criterion"):
            cr.parse_criterion(bad)


def test_reference_case_seed_gains_robustness():
    # the pneumatic thesis' Table 5.4 on the RLS model: Ms about 1.23 (issue's reference case)
    rb = cr.robustness(PID(1.5, 4.7568, 0.00062219, dt=DT), G)
    assert rb.stable
    assert rb.ms == pytest.approx(1.232, abs=0.002)
    L = PID(1.5, 4.7568, 0.00062219, dt=DT).tf() * G
    gm, pm, _, _ = ct.margin(L)
    assert rb.gm_db == pytest.approx(20 * math.log10(gm), abs=1e-6)
    assert rb.pm_deg == pytest.approx(pm, abs=1e-6)
    # independent Ms: dense frequency response of S = 1/(1+L)
    w = np.linspace(1e-3, math.pi / DT, 200000)
    s = np.abs(1 / (1 + L(np.exp(1j * w * DT))))
    assert rb.ms == pytest.approx(s.max(), rel=1e-5)
    zn = cr.robustness(PID(14, 6, 0.2, dt=DT), G)
    assert not zn.stable and zn.ms == math.inf and zn.spectral_radius > 1


def test_schur_test_matches_roots():
    rng = np.random.default_rng(5)
    polys = rng.normal(size=(400, 7))
    polys[:, 0] = 1 + rng.random(400)
    polys[:50, 1:] *= 0.2   # more stable ones
    got = cr.schur_stable(polys)
    exp = np.array([np.max(np.abs(np.roots(p))) < 1 for p in polys])
    assert np.array_equal(got, exp) and got.sum() > 20
    assert cr.schur_stable(np.array([[0.0, 1.0, -0.5]]))[0]       # leading zero stripped
    assert not cr.schur_stable(np.array([[1.0, -1.0]]))[0]          # root on the circle


@pytest.mark.parametrize("n", [None, 300.0])
def test_batched_pid_screens_match_python_control(n):
    rng = np.random.default_rng(2)
    gains = rng.uniform([0, 0, 0], [20, 300, 0.02], (40, 3))
    gains[:5, 1] = 0.0
    nums, den = cr.plant_polys(G, DT)
    stable = cr.schur_stable(cr.pid_char_polys(gains, DT, n, nums[0], den))
    assert 0 < (~stable).sum() and stable.sum() > 20  # both branches below are exercised
    w = cr.grid(DT, 400)
    z = np.exp(1j * w * DT)
    gz = G(z)
    ms_grid = cr.pid_ms_batch(gains, cr.pid_basis(gz, z, DT, n))
    cn, cd = cr.pid_polys(gains, DT, n)
    np.testing.assert_allclose(cr.ms_batch(cn, cd, gz, z), ms_grid, rtol=1e-10)
    for g, st, m in zip(gains, stable, ms_grid, strict=True):
        rb = cr.robustness(PID(*g, dt=DT, n=n), G)
        assert rb.stable == st
        if st:
            # the grid never overestimates; near the constraint (broad peaks) it is close
            assert m <= rb.ms * (1 + 1e-9)
            if rb.ms < 3:
                assert m >= rb.ms * 0.995


def test_cascade_polys_and_loop():
    nums, den = cr.plant_polys(G, DT)
    g = np.array([[20.0, 5.0, 0.01, 0.03, 1.0, 1e-4], [10.0, 0.0, 0.0, 0.5, 0.0, 0.0]])
    ch = cr.cascade_char_polys(g, DT, None, None, 100.0, nums, den, False)
    for row, gg in zip(ch, g, strict=True):
        cas = CascadePID(PID(*gg[:3], dt=DT), PID(*gg[3:], dt=DT), nv=100.0)
        poles = ct.feedback(cr.loop_tf(cas, G), 1).poles()
        mine = np.sort(np.abs(np.roots(row)))
        theirs = np.sort(np.abs(poles))
        # same non-zero roots (realizations differ in roots at the origin)
        np.testing.assert_allclose(mine[mine > 1e-6], theirs[theirs > 1e-6], atol=1e-6)


def test_plant_polys_common_denominator():
    nums, den = cr.plant_polys(G, DT)
    z = np.exp(1j * np.linspace(0.01, 3.0, 50))
    np.testing.assert_allclose(np.polyval(nums[0], z) / np.polyval(den, z), G(z), rtol=1e-9)
