"""Continuous-time estimation by SRIVC: exact on noise-free data, consistent under noise."""

from __future__ import annotations

import control as ct
import numpy as np
import pytest
import scipy.signal as sig
from scipy.optimize import linear_sum_assignment

from servotune.ident import FRF, TFEst, frf_periodic, tf_order_scan, validate
from servotune.ident.tfest import _expm_small, cutoff_from_data, delay_samples, zoh_tf
from servotune.signals import periodic_multisine, prbs

DT = 1e-3
WN2, Z2 = 2 * np.pi * 8, 0.3
NUM2, DEN2 = np.array([WN2**2]), np.array([1.0, 2 * Z2 * WN2, WN2**2])
# third order with a zero: 8 Hz at zeta 0.05 and a real pole at 15 rad/s
WN3, Z3, A3 = 2 * np.pi * 8, 0.05, 15.0
NUM3 = np.array([WN3**2 * A3 / 20, WN3**2 * A3])
DEN3 = np.polymul([1, 2 * Z3 * WN3, WN3**2], [1, A3])


def sampled(num, den, u, k=0):
    b, a = zoh_tf(num, den, DT)
    ud = np.r_[np.zeros(k), u[:u.size - k]] if k else u
    return sig.lfilter(b, a, ud)


def noisy(y0, snr_db, seed):
    e = np.random.default_rng(seed).standard_normal(y0.size)
    return y0 + e * np.std(y0) / np.std(e) / 10 ** (snr_db / 20)


def pole_errors(est, true):
    c = np.abs(est[:, None] - true[None, :])
    r, k = linear_sum_assignment(c)
    return est[r] - true[k], true[k]


def test_zoh_tf_matches_python_control():
    for num, den, h in (([2.0, 3.0], [1.0, 4.0, 5.0, 2.0], 0.01), ([1.0, 0.5, 2.0],
                                                                  [1.0, 3.0, 2.0], 0.1)):
        b, a = zoh_tf(np.array(num), np.array(den), h)
        g = ct.c2d(ct.tf(num, den), h, "zoh")
        gn = np.asarray(g.num[0][0], float)
        np.testing.assert_allclose(a, g.den[0][0], atol=1e-12)
        np.testing.assert_allclose(b, np.r_[np.zeros(a.size - gn.size), gn], atol=1e-12)


def test_small_expm_matches_scipy():
    import scipy.linalg as la

    rng = np.random.default_rng(0)
    for scale in (1e-3, 1.0, 50.0):
        M = rng.standard_normal((5, 5)) * scale
        np.testing.assert_allclose(_expm_small(M), la.expm(M), rtol=1e-11,
                                   atol=1e-13 * np.abs(la.expm(M)).max())


def test_noise_free_second_order_exact():
    u = prbs(6000, hold=5, seed=1, order=12)
    m = TFEst(2, 0, dt=DT).fit(u, sampled(NUM2, DEN2, u))
    np.testing.assert_allclose(m.den_, DEN2, rtol=1e-8)
    np.testing.assert_allclose(m.num_, NUM2, rtol=1e-8)
    assert m.stable_ and m.model_.dt == 0
    assert [s.name for s in m.stages_] == ["svf", "srivc", "refine"]
    assert 2 * np.pi * 1 < m.cutoff_ < 0.6 * np.pi / DT


def test_noise_free_third_order_with_zero_and_delay_exact():
    u = prbs(8000, hold=10, seed=2, order=12)
    m = TFEst(3, 1, delay=3 * DT, dt=DT).fit(u, sampled(NUM3, DEN3, u, k=3))
    np.testing.assert_allclose(m.den_, DEN3, rtol=1e-8)
    np.testing.assert_allclose(m.num_, NUM3, rtol=1e-8)
    # the sampled model carries the delay as z^-3
    g = m.sampled_model_
    assert np.sum(np.abs(g.poles()) < 1e-9) == 3
    np.testing.assert_allclose(m.simulate(u), sampled(NUM3, DEN3, u, k=3), atol=1e-9)


def test_noisy_realisations_unbiased_within_their_spread():
    # 20 dB output noise, 6 realisations of 5000 samples: the SRIVC (+ refinement) poles
    # scatter around the truth; the mean error must be within 4 standard errors
    u = prbs(5000, hold=5, seed=3, order=12)
    y0 = sampled(NUM2, DEN2, u)
    true = np.roots(DEN2)
    errs = []
    for r in range(6):
        m = TFEst(2, 0, dt=DT).fit(u, noisy(y0, 20, 100 + r))
        d, _ = pole_errors(m.poles_, true)
        errs.append(d[np.argsort(true.imag)])
    errs = np.array(errs)
    mean, sd = errs.mean(axis=0), errs.std(axis=0, ddof=1)
    for part in (np.real, np.imag):
        assert np.all(np.abs(part(mean)) <= 4 * part(sd) / np.sqrt(len(errs)) + 1e-3 * WN2)
        # and the spread itself is small: under 2 % of the natural frequency
        assert np.all(part(sd) < 0.02 * WN2)


@pytest.mark.slow
def test_noisy_realisations_many():
    u = prbs(20000, hold=5, seed=4, order=14)
    y0 = sampled(NUM3, DEN3, u)
    true = np.roots(DEN3)
    errs = []
    for r in range(40):
        m = TFEst(3, 1, dt=DT).fit(u, noisy(y0, 20, 300 + r))
        d, _ = pole_errors(m.poles_, true)
        errs.append(d[np.lexsort((true.imag, true.real))])
    errs = np.array(errs)
    # the bias of each part of each pole within 4 standard errors of that part (the spread
    # of a complex error is real, so each part gets its own)
    for part in (np.real, np.imag):
        p = part(errs)
        sd = p.std(axis=0, ddof=1)
        assert np.all(np.abs(p.mean(axis=0)) <= 4 * sd / np.sqrt(len(errs)) + 1e-9)


def test_validate_and_order_scan_on_a_continuous_estimate():
    u = prbs(6000, hold=5, seed=5, order=12)
    y = noisy(sampled(NUM2, DEN2, u), 30, 7)
    m = TFEst(2, 0, dt=DT).fit(u[:4000], y[:4000])
    rep = validate(m, u[4000:], y[4000:], t=np.arange(4000, 6000) * DT)
    assert rep.fit_sim > 90
    assert rep.model.dt == 0 and rep.poles.size == 2
    assert np.all(rep.poles.real < 0)
    scan = tf_order_scan(u[:4000], y[:4000], u[4000:], y[4000:], "1..2", dt=DT)
    assert {(r["np"], r["nz"]) for r in scan.rows} == {(1, 0), (2, 0), (2, 1)}
    assert scan.best[0] == 2 and "np" in scan.summary()


def test_frf_fit_noise_free_exact_with_and_without_hold():
    u = periodic_multisine(2.0, DT, f_min=0.5, f_max=100, n_periods=7).signal
    y = sampled(NUM3, DEN3, u, k=3)
    F = frf_periodic(u, y, DT, 2000, discard=4)
    m = TFEst(3, 1, delay=3 * DT).fit_frf(F)  # F.dt: the hold is modelled
    np.testing.assert_allclose(m.den_, DEN3, rtol=1e-8)
    np.testing.assert_allclose(m.num_, NUM3, rtol=1e-8)
    # a continuous-time response (no hold), coherence given
    f = np.geomspace(0.1, 100, 80)
    s = 2j * np.pi * f
    H = np.polyval(NUM2, s) / np.polyval(DEN2, s)
    m2 = TFEst(2, 0).fit_frf(FRF(f, H, np.full(f.size, 0.99)))
    np.testing.assert_allclose(m2.den_, DEN2, rtol=1e-8)


def test_frf_fit_ignores_lines_without_coherence():
    f = np.geomspace(0.1, 100, 80)
    s = 2j * np.pi * f
    H = np.polyval(NUM2, s) / np.polyval(DEN2, s)
    H[40:45] *= 10  # corrupted lines, flagged by zero coherence
    coh = np.ones(f.size)
    coh[40:45] = 0.0
    m = TFEst(2, 0).fit_frf(FRF(f, H, coh))
    np.testing.assert_allclose(m.den_, DEN2, rtol=1e-7)


def test_unstable_estimate_is_reported():
    # an unstable plant seen through a short record: the fit is flagged, not hidden
    u = prbs(600, hold=5, seed=6)
    y = sampled(np.array([1.0]), np.array([1.0, -2.0]), u)
    m = TFEst(1, 0, dt=DT, refine=False).fit(u, y)
    assert not m.stable_
    assert "NOT stable" in m.summary()


def test_cutoff_follows_the_bandwidth():
    u = prbs(8000, hold=2, seed=8, order=12)
    slow = cutoff_from_data(u, sampled(np.array([4.0]), np.array([1.0, 4.0]), u), DT)
    fast = cutoff_from_data(u, sampled(np.array([400.0]), np.array([1.0, 400.0]), u), DT)
    assert slow < fast


def test_bad_input():
    with pytest.raises(ValueError, match=r"n_zeros: expected < n_poles \(2\).*proper=True"):
        TFEst(2, 2)
    with pytest.raises(ValueError, match="n_zeros"):
        TFEst(2, 3, proper=True)
    assert TFEst(2, 2, proper=True).n_params == 5
    with pytest.raises(ValueError, match="u: too few samples"):
        TFEst(3, 1, dt=DT).fit(np.arange(8.0), np.arange(8.0))
    with pytest.raises(ValueError, match="delay: expected a whole number of samples"):
        TFEst(2, 0, delay=0.0015, dt=DT).fit(prbs(500, seed=1), np.zeros(500))
    with pytest.raises(ValueError, match="u: constant input"):
        TFEst(2, 0, dt=DT).fit(np.ones(500), np.ones(500))
    with pytest.raises(ValueError, match="y: expected 500 samples"):
        TFEst(2, 0, dt=DT).fit(np.ones(500), np.ones(400))
    with pytest.raises(ValueError, match="call fit"):
        TFEst(2, 0).simulate(np.ones(5))
    assert delay_samples(0.003, DT) == 3
