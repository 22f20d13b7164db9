"""Periodic Schroeder multisine, chirp and crest factor."""

from __future__ import annotations

import numpy as np
import pytest

from servotune.signals import chirp, crest_factor, periodic_multisine, time_vector


def test_multisine_lines_band_period_and_crest_factor():
    m = periodic_multisine(2.0, 1e-3, f_min=0.5, f_max=100, n_periods=3, amplitude=0.5)
    assert m.period_samples == 2000 and m.signal.size == 6000 and m.period == 2.0
    assert m.freqs[0] == pytest.approx(0.5) and m.freqs[-1] == pytest.approx(100)
    np.testing.assert_allclose(np.diff(m.freqs), 0.5)
    # periodic, peak as asked, energy only on the excited DFT lines, flat amplitude
    np.testing.assert_allclose(m.signal[:2000], m.signal[4000:])
    assert np.max(np.abs(m.signal)) == pytest.approx(0.5)
    X = np.abs(np.fft.rfft(m.signal[:2000]))
    off = np.setdiff1d(np.arange(X.size), m.lines)
    assert X[off].max() < 1e-9 * X.max()
    np.testing.assert_allclose(X[m.lines], X[m.lines].mean(), rtol=1e-9)
    # Schroeder phases: crest factor well below that of equal phases (sqrt(2 K))
    assert m.crest_factor == pytest.approx(crest_factor(m.signal[:2000]))
    assert m.crest_factor < 2.0 < np.sqrt(2 * m.lines.size)
    assert "crest factor" in m.summary()


def test_multisine_log_spacing_and_bad_input():
    m = periodic_multisine(10.0, 1e-3, f_min=0.1, f_max=50, spacing="log", n_tones=20)
    assert 10 <= m.lines.size <= 20 and np.all(np.diff(m.lines) > 0)
    with pytest.raises(ValueError, match="f_max: expected below the Nyquist"):
        periodic_multisine(1.0, 1e-3, f_min=1, f_max=600)
    with pytest.raises(ValueError, match="f_min: no DFT line"):
        periodic_multisine(1.0, 1e-3, f_min=1.2, f_max=1.8)
    with pytest.raises(ValueError, match="spacing"):
        periodic_multisine(1.0, 1e-3, f_min=1, f_max=10, spacing="cubic")
    with pytest.raises(ValueError, match="f_max: expected > f_min"):
        periodic_multisine(1.0, 1e-3, f_min=10, f_max=1)


def test_chirp_sweeps_the_band():
    t = time_vector(10.0, 1e-3)
    x = chirp(t, f0=1.0, f1=100.0, amplitude=2.0)
    assert np.max(np.abs(x)) == pytest.approx(2.0, rel=1e-3)
    assert crest_factor(x) == pytest.approx(np.sqrt(2), rel=0.02)
    # instantaneous frequency from zero-crossing spacing: logarithmic, so sqrt(1 * 100) =
    # 10 Hz half way and 100 Hz at the end
    zc = t[np.flatnonzero(np.diff(np.signbit(x)))]
    mid = zc[(zc > 4.9) & (zc < 5.1)]
    assert 1 / (2 * np.mean(np.diff(mid))) == pytest.approx(10.0, rel=0.05)
    assert 1 / (2 * np.mean(np.diff(zc[-20:]))) == pytest.approx(100, rel=0.1)
    with pytest.raises(ValueError, match="method"):
        chirp(t, f0=1, f1=2, method="hyperbolic")
    with pytest.raises(ValueError, match="crest factor is undefined"):
        crest_factor(np.zeros(5))
