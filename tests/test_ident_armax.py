"""ARMAX by prediction error: exact on noise-free data, consistent with coloured noise."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal as sig

from servotune.ident import ARMAX, ARX, validate
from servotune.signals import prbs

A = np.array([1.0, -1.5, 0.7])
B = np.array([1.0, 0.5])
C = np.array([1.0, -1.0, 0.4])


def record(n, seed, sd=0.5, input_seed=1):
    u = prbs(n, seed=input_seed, hold=2)
    e = sd * np.random.default_rng(seed).standard_normal(n)
    y = sig.lfilter(np.r_[0.0, B], A, u) + sig.lfilter(C, A, e)
    return u, y, e


def test_noise_free_exact():
    u, _, _ = record(2000, 0)
    y = sig.lfilter(np.r_[0.0, B], A, u)
    m = ARMAX(2, 2, 1, 1).fit(u, y)
    np.testing.assert_allclose(m.a_, A, atol=1e-8)
    np.testing.assert_allclose(m.b_, B, atol=1e-8)


def test_known_noise_gives_the_true_predictor_errors():
    # at the true parameters the prediction errors are the innovations themselves
    u, y, e = record(3000, 1)
    m = ARMAX(2, 2, 2, 1)
    eps = m._eps(np.r_[A[1:], B, C[1:]], u, y)
    np.testing.assert_allclose(eps, e, atol=1e-9)


def test_coloured_noise_consistent_where_arx_is_biased():
    thetas, arx = [], []
    truth = np.r_[A[1:], B, C[1:]]
    for r in range(5):
        u, y, _ = record(4000, 10 + r)
        m = ARMAX(2, 2, 2, 1).fit(u, y)
        thetas.append(m.params_)
        arx.append(ARX(2, 2, 1).fit(u, y).params_)
        assert np.all(np.abs(np.roots(m.c_)) < 1)
    thetas, arx = np.array(thetas), np.array(arx)
    mean, sd = thetas.mean(axis=0), thetas.std(axis=0, ddof=1)
    assert np.all(np.abs(mean - truth) <= 4 * sd / np.sqrt(len(thetas)) + 2e-3)
    # ARX on the same data misses a_1 by far more than its own spread
    assert abs(arx[:, 0].mean() - A[1]) > 10 * arx[:, 0].std(ddof=1) / np.sqrt(len(arx))
    # noise variance estimate close to the true 0.25
    assert m.noise_variance_ == pytest.approx(0.25, rel=0.1)


@pytest.mark.slow
def test_coloured_noise_many_realisations():
    truth = np.r_[A[1:], B, C[1:]]
    thetas = np.array([ARMAX(2, 2, 2, 1).fit(*record(10000, 100 + r)[:2]).params_
                       for r in range(40)])
    mean, sd = thetas.mean(axis=0), thetas.std(axis=0, ddof=1)
    assert np.all(np.abs(mean - truth) <= 4 * sd / np.sqrt(len(thetas)))


def test_predict_validate_and_models():
    u, y, _ = record(4000, 3)
    m = ARMAX(2, 2, 2, 1, dt=0.01).fit(u[:3000], y[:3000])
    rep = validate(m, u[3000:], y[3000:])
    assert rep.fit_pred > rep.fit_sim  # the noise model predicts the coloured part
    assert rep.residuals.white
    np.testing.assert_allclose(np.sort(m.model_.poles()), np.sort(np.roots(A)), atol=0.02)
    assert m.noise_model_.dt == 0.01
    assert "ARMAX na=2" in m.summary()


def test_bad_input():
    with pytest.raises(ValueError, match="u: too few samples for na=2"):
        ARMAX(2, 2, 2).fit(np.arange(10.0), np.arange(10.0))
    with pytest.raises(ValueError, match="nc"):
        ARMAX(2, 2, -1)
    with pytest.raises(ValueError, match="not persistently exciting"):
        ARMAX(2, 2, 1).fit(np.ones(500), np.arange(500.0))
    with pytest.raises(ValueError, match="call fit"):
        _ = ARMAX(1, 1, 1).c_
