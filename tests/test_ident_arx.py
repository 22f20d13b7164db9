"""ARX by least squares and RLS (pneumatic thesis, 5.3): against closed forms and each other."""

from __future__ import annotations

import control as ct
import numpy as np
import pytest
import scipy.signal as sig

from servotune.ident import ARX, RLS
from servotune.ident.arx import regressors
from servotune.models.catalog import seed001_rls_model
from servotune.signals import prbs

G1 = seed001_rls_model()
NUM, DEN = G1.num[0][0], G1.den[0][0]
THETA = np.r_[DEN[1:], NUM[:4]]  # ARX(4, 4, 0): [a1..a4, b0..b3]


def record(n=3000, hold=2, seed=1):
    u = prbs(n, hold=hold, seed=seed)
    return u, sig.lfilter(NUM, DEN, u)


def test_arx_recovers_noise_free_coefficients_and_tf():
    u, y = record()
    m = ARX(4, 4, 0, dt=1e-3).fit(u, y)
    np.testing.assert_allclose(m.params_, THETA, rtol=0, atol=1e-10)
    np.testing.assert_allclose(m.model_.num[0][0], NUM, atol=1e-10)
    np.testing.assert_allclose(m.model_.den[0][0], DEN, atol=1e-10)
    assert m.model_.dt == 1e-3
    # one-step prediction and free-run simulation reproduce the record
    np.testing.assert_allclose(m.predict(u, y), y, atol=1e-9)
    np.testing.assert_allclose(m.simulate(u), y, atol=1e-9)


def test_arx_delay_and_tf_form_against_python_control():
    rng = np.random.default_rng(4)
    u = rng.standard_normal(800)
    # y(t) = 0.9 y(t-1) + 0.3 u(t-2) + 0.1 u(t-3)
    y = sig.lfilter([0, 0, 0.3, 0.1], [1, -0.9], u)
    m = ARX(1, 2, 2, dt=0.01).fit(u, y)
    np.testing.assert_allclose(m.params_, [-0.9, 0.3, 0.1], atol=1e-10)
    ref = ct.tf([0.3, 0.1], [1, -0.9, 0, 0], 0.01)  # z^-2 (0.3 + 0.1 z^-1) / (1 - 0.9 z^-1)
    w = np.array([0.3, 3.0, 30.0])
    np.testing.assert_allclose(m.model_(np.exp(1j * w * 0.01)), ref(np.exp(1j * w * 0.01)))


def test_arx_equals_normal_equations_on_noisy_data():
    u, y = record(2000)
    y = y + 0.05 * np.random.default_rng(0).standard_normal(y.size)
    m = ARX(4, 4, 0).fit(u, y)
    phi = regressors(u, y, 4, 4, 0)
    ref = np.linalg.solve(phi.T @ phi, phi.T @ y[4:])
    np.testing.assert_allclose(m.params_, ref, rtol=1e-7)
    e = y[4:] - phi @ ref
    assert m.loss_ == pytest.approx(e @ e / e.size) and m.n_samples_ == e.size


def test_rls_equals_batch_arx_on_noise_free_data():
    u, y = record()
    batch = ARX(4, 4, 0).fit(u, y)
    rls = RLS(4, 4, 0, p0=1e12).fit(u, y)
    np.testing.assert_allclose(rls.params_, batch.params_, rtol=0, atol=1e-8)


def test_rls_equals_regularized_least_squares_for_default_p0():
    # theta_N = (Phi'Phi + I/p0)^-1 Phi'Y exactly, whatever the data
    u, y = record(1500)
    y = y + 0.02 * np.random.default_rng(2).standard_normal(y.size)
    phi = regressors(u, y, 4, 4, 0)
    ref = np.linalg.solve(phi.T @ phi + np.eye(8) / 1e4, phi.T @ y[4:])
    rls = RLS(4, 4, 0).fit(u, y)
    np.testing.assert_allclose(rls.params_, ref, rtol=1e-6, atol=1e-9)
    P = np.linalg.inv(phi.T @ phi + np.eye(8) / 1e4)
    np.testing.assert_allclose(rls.P_, P, rtol=1e-5, atol=1e-12)
    # errors_ are the a-priori errors: sample 4 + j against the estimate from the j
    # samples before it (zero before the first regressor row)
    assert rls.n_samples_ == rls.n_updates_ == u.size - 4
    np.testing.assert_array_equal(rls.errors_[:4], 0.0)
    for j in (0, 1, 10, 200, phi.shape[0] - 1):
        th = np.linalg.solve(phi[:j].T @ phi[:j] + np.eye(8) / 1e4, phi[:j].T @ y[4:4 + j])
        assert rls.errors_[4 + j] == pytest.approx(y[4 + j] - phi[j] @ th, rel=1e-8, abs=1e-12)
    e = rls.errors_[4:]
    assert rls.loss_ == pytest.approx(e @ e / e.size)


def test_rls_update_continues_fit_and_returns_a_priori_error():
    u, y = record(1200)
    y = y + 0.01 * np.random.default_rng(3).standard_normal(y.size)
    full = RLS(4, 4, 0, forgetting=0.995).fit(u, y)
    part = RLS(4, 4, 0, forgetting=0.995).fit(u[:700], y[:700])
    for k in range(700, 1200):
        phi = np.r_[-y[k - 1:k - 5:-1], u[k:k - 4:-1]]
        expected = y[k] - phi @ part.params_
        assert part.update(u[k], y[k]) == pytest.approx(expected, abs=1e-12)
    np.testing.assert_allclose(part.params_, full.params_, atol=1e-12)
    assert part.n_updates_ == full.n_updates_


def test_rls_from_rest_online_matches_nk1_model():
    rng = np.random.default_rng(5)
    u = rng.standard_normal(3000)
    y = sig.lfilter([0, 0.2], [1, -0.95], u)
    r = RLS(1, 1, 1, dt=1e-3)
    for uk, yk in zip(u, y, strict=True):
        r.update(uk, yk)
    np.testing.assert_allclose(r.params_, [-0.95, 0.2], atol=1e-6)
    assert r.model_.dt == 1e-3


def test_forgetting_tracks_a_gain_change():
    rng = np.random.default_rng(6)
    u = rng.standard_normal(6000)
    y = np.r_[sig.lfilter([0, 0.2], [1, -0.9], u[:3000]),
              sig.lfilter([0, 0.4], [1, -0.9], u[3000:])]
    y = y + 0.01 * rng.standard_normal(y.size)
    track = RLS(1, 1, 1, forgetting=0.98).fit(u, y)
    memory = RLS(1, 1, 1, forgetting=1.0).fit(u, y)
    assert abs(track.params_[1] - 0.4) < 0.02
    assert abs(memory.params_[1] - 0.4) > 0.05


def test_equation_noise_arx_within_two_percent():
    # the pneumatic thesis RLS model, white equation noise e: A y = B u + e, the ARX model structure
    u = prbs(20000, hold=2, seed=7)
    e = 0.01 * np.random.default_rng(7).standard_normal(u.size)
    y = sig.lfilter(NUM, DEN, u) + sig.lfilter([1.0], DEN, e)
    m = ARX(4, 4, 0).fit(u, y)
    rel = np.abs(m.params_ - THETA) / np.abs(THETA)
    # every coefficient within 2 %, except b3 = 2.8e-4, which is below the noise floor
    # of a coefficient this small; its absolute error is checked instead
    assert np.all(rel[:7] < 0.02), rel
    assert abs(m.params_[7] - THETA[7]) < 2e-3


@pytest.mark.parametrize("kw, msg", [
    (dict(na=-1, nb=2), "na"), (dict(na=2, nb=0), "nb"), (dict(na=2, nb=2, nk=-1), "nk"),
    (dict(na=2.5, nb=2), "na"),
])
def test_bad_orders(kw, msg):
    with pytest.raises(ValueError, match=msg):
        ARX(**kw)


def test_too_few_samples_and_not_exciting_input():
    with pytest.raises(ValueError, match="too few samples"):
        ARX(4, 4).fit(np.ones(10), np.ones(10))
    u = np.ones(200)
    y = sig.lfilter([0, 0.5], [1, -0.5], u)
    with pytest.raises(ValueError, match="not persistently exciting"):
        ARX(2, 2).fit(u, y)
    with pytest.raises(ValueError, match="not persistently exciting"):
        RLS(2, 2).fit(np.zeros(200), y)
    with pytest.raises(ValueError, match="samples like u"):
        ARX(1, 1).fit(np.ones(20), np.ones(21))
    with pytest.raises(ValueError, match="non-finite"):
        ARX(1, 1).fit(np.r_[np.ones(20), np.nan], np.ones(21))


def test_rank_deficient_output_lags():
    # a first-order noise-free plant cannot determine a 3rd-order ARX uniquely
    u = np.random.default_rng(1).standard_normal(500)
    y = sig.lfilter([0, 0.5], [1, -0.5], u)
    with pytest.raises(ValueError, match="rank"):
        ARX(3, 3).fit(u, y)


def test_unfitted_and_bad_rls_options():
    with pytest.raises(ValueError, match="fit"):
        _ = ARX(1, 1).model_
    for lam in (0.0, 1.5, -0.1):
        with pytest.raises(ValueError, match="forgetting"):
            RLS(1, 1, forgetting=lam)
    with pytest.raises(ValueError, match="p0"):
        RLS(1, 1, p0=0)
    with pytest.raises(ValueError, match="dt"):
        ARX(1, 1, dt=0)


def test_fir_special_case_na_zero():
    u = np.random.default_rng(0).standard_normal(500)
    y = sig.lfilter([0, 0.5, 0.2], [1], u)
    np.testing.assert_allclose(ARX(0, 2, 1).fit(u, y).params_, [0.5, 0.2], atol=1e-12)
    np.testing.assert_allclose(RLS(0, 2, 1, p0=1e12).fit(u, y).params_, [0.5, 0.2], atol=1e-9)
    assert ARX(0, 2, 1).fit(u, y).model_.poles().size == 2  # two poles at z = 0


def test_rls_update_refuses_non_finite_samples_and_keeps_the_estimate():
    rls = RLS(2, 2, 1, dt=0.01)
    for k in range(20):
        rls.update(np.sin(k), np.cos(k))
    theta = rls.params_.copy()
    with pytest.raises(ValueError, match="u_k: expected a finite sample, got nan"):
        rls.update(float("nan"), 1.0)
    with pytest.raises(ValueError, match="y_k: expected a finite sample, got inf"):
        rls.update(1.0, float("inf"))
    np.testing.assert_array_equal(rls.params_, theta)
    assert np.all(np.isfinite(rls.P_))
