"""Frequency-response estimation: H1 with coherence, periodic averaging, the FRF file."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal as sig

from servotune.ident import FRF, frf_periodic, frf_welch, read_frf
from servotune.signals import periodic_multisine, prbs

DT = 1e-3
B, A = sig.cont2discrete(([2500.0], [1.0, 30.0, 2500.0]), DT, "zoh")[:2]
B = np.ravel(B)


def truth(f):
    return np.polyval(B[::-1], np.exp(-2j * np.pi * f * DT)) / np.polyval(
        A[::-1], np.exp(-2j * np.pi * f * DT))


def test_periodic_noise_free_exact():
    ms = periodic_multisine(1.0, DT, f_min=1, f_max=150, n_periods=5)
    y = sig.lfilter(B, A, ms.signal)
    # two periods discarded: the transient (slowest decay 15 /s) is down to 1e-13
    F = frf_periodic(ms.signal, y, DT, ms.period_samples, lines=ms.lines, discard=2)
    np.testing.assert_allclose(F.f, ms.freqs)
    np.testing.assert_allclose(F.h, truth(F.f), rtol=1e-9)
    assert np.all(F.coherence > 1 - 1e-12) and np.all(F.var_h < 1e-20)
    assert F.n_averages == 3 and F.dt == DT
    # default line detection finds the same lines
    F2 = frf_periodic(ms.signal, y, DT, ms.period_samples, discard=2)
    np.testing.assert_array_equal(F2.f, F.f)


def test_periodic_noise_variance_per_line_is_calibrated():
    # the predicted variance of H must match the actual squared error on average
    ms = periodic_multisine(0.5, DT, f_min=2, f_max=100, n_periods=21)
    y0 = sig.lfilter(B, A, ms.signal)
    ratios = []
    for r in range(4):
        y = y0 + 0.05 * np.random.default_rng(r).standard_normal(y0.size)
        F = frf_periodic(ms.signal, y, DT, ms.period_samples)
        ratios.append(np.mean(np.abs(F.h - truth(F.f)) ** 2 / F.var_h))
    # E|H - G|^2 / var_h = 1; 4 x 50 lines averaged: within 25 %
    assert 0.75 < np.mean(ratios) < 1.25


def test_welch_noise_free_and_coherence_drops_with_noise():
    u = prbs(16000, seed=1, order=14)
    y = sig.lfilter(B, A, u)
    F = frf_welch(u, y, DT, segments=8)
    low = F.f < 50
    # leakage-limited (a random input is not periodic in a segment): a few percent with
    # the Hann window, coherence close to 1 in the passband
    np.testing.assert_allclose(F.h[low], truth(F.f[low]), rtol=0.05)
    assert np.all(F.coherence[low] > 0.95)
    yn = y + 0.2 * np.random.default_rng(0).standard_normal(y.size)
    Fn = frf_welch(u, yn, DT, segments=8)
    high = (Fn.f > 200)
    assert np.median(Fn.coherence[high]) < 0.5 < np.median(Fn.coherence[Fn.f < 10])
    # H1 is unbiased under output noise: passband error small, of the order of the noise
    good = Fn.coherence > 0.9
    err_db = np.abs(20 * np.log10(np.abs(Fn.h[good] / truth(Fn.f[good]))))
    assert np.median(err_db) < 0.5


def test_csv_round_trip_and_mag_phase_file(tmp_path):
    ms = periodic_multisine(1.0, DT, f_min=1, f_max=50, n_periods=3)
    y = sig.lfilter(B, A, ms.signal)
    F = frf_periodic(ms.signal, y, DT, ms.period_samples)
    p = F.to_csv(tmp_path / "frf.csv")
    assert p.read_text().startswith("# dt = 0.001\nf_hz,re,im,mag_db,phase_deg,coherence,var_h")
    R = read_frf(p)
    np.testing.assert_allclose(R.h, F.h, rtol=1e-10)
    assert R.dt == DT and R.var_h is not None
    q = tmp_path / "mp.csv"
    q.write_text("f_hz,mag_db,phase_deg\n1,0,0\n2,-6.0206,-90\n")
    R2 = read_frf(q)
    np.testing.assert_allclose(R2.h, [1.0, -0.5j], atol=1e-6)
    np.testing.assert_array_equal(R2.coherence, [1.0, 1.0])


@pytest.mark.parametrize("body, match", [
    ("f_hz,re,im\n1,1,0\n3,1,0\n2,1,0\n", "increase strictly: 3 then 2 Hz at rows 3-4"),
    ("f_hz,re,im\n-1,1,0\n2,1,0\n", "negative frequency -1 Hz at row 2"),
    ("f_hz,re,im\n1,1,0\n1,1,0\n", "increase strictly"),
    ("freq,re,im\n1,1,0\n", "no column 'f_hz'"),
    ("f_hz,re\n1,1\n", "need columns re, im"),
    ("f_hz,re,im\n1,x,0\n", "not a number"),
    ("f_hz,re,im,coherence\n1,1,0,1.5\n", "coherence must lie in"),
])
def test_bad_frf_files(tmp_path, body, match):
    p = tmp_path / "bad.csv"
    p.write_text(body)
    with pytest.raises(ValueError, match=match):
        read_frf(p)


def test_bad_arguments():
    u = prbs(1000, seed=1)
    with pytest.raises(ValueError, match="segments"):
        frf_welch(u, u, DT, segments=500)
    with pytest.raises(ValueError, match="window: unknown window"):
        frf_welch(u, u, DT, window="nope")
    with pytest.raises(ValueError, match="u: constant input"):
        frf_welch(np.ones(100), np.ones(100), DT)
    with pytest.raises(ValueError, match="whole periods"):
        frf_periodic(u, u, DT, 400)
    with pytest.raises(ValueError, match="lines"):
        frf_periodic(u, u, DT, 100, lines=[0, 1])


def test_summary_and_plot():
    f = np.array([1.0, 2.0, 3.0])
    F = FRF(f, np.array([1.0, 0.5j, -0.2]), np.array([0.95, 0.5, 0.99]))
    assert "coherence > 0.9 at 2 lines" in F.summary()
    fig = F.plot()
    assert len(fig.axes) == 3
