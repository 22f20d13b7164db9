"""PSO output-error identification (pneumatic thesis eq. (3.1), 5.4), fast-sampling robustness."""

from __future__ import annotations

import control as ct
import numpy as np
import pytest
import scipy.signal as sig
from scipy.optimize import linear_sum_assignment

from servotune.ident import ARX, OutputErrorPSO, fit_percent, oe_cost, sriv
from servotune.ident import oe as oe_mod
from servotune.ident.validate import simulate_ic
from servotune.models.catalog import seed001_rls_model
from servotune.signals import prbs

TS = 1e-3


def match(p_est, p_true):
    """Relative error of each true pole to its assigned estimate."""
    c = np.abs(p_est[:, None] - p_true[None, :])
    r, k = linear_sum_assignment(c)
    return np.abs(p_est[r] - p_true[k]) / np.abs(p_true[k]), p_true[k]


def noisy(y0, snr_db, seed):
    e = np.random.default_rng(seed).standard_normal(y0.size)
    return y0 + e * np.std(y0) / np.std(e) / 10 ** (snr_db / 20)


# ---- batched kernels against scipy


def test_poly_kernel_equals_lfilter_per_particle():
    rng = np.random.default_rng(0)
    u, y = rng.standard_normal(400), rng.standard_normal(400)
    F = np.array([[-1.5, 0.7], [-0.2, 0.01], [0.3, -0.1]])
    B = rng.standard_normal((3, 3))
    for nk in (0, 2):
        sse = oe_mod._sse_poly(F, B, u, y, nk)
        ref = [oe_cost(F[i], B[i], nk, u, y) ** 2 for i in range(3)]
        np.testing.assert_allclose(sse, ref, rtol=1e-10)


def test_variable_projection_kernel_equals_lstsq():
    rng = np.random.default_rng(1)
    u = rng.standard_normal(600)
    y = sig.lfilter([0, 0.1, 0.05], [1, -1.6, 0.8], u) + 0.01 * rng.standard_normal(600)
    F = np.array([[-1.6, 0.8], [-1.2, 0.5]])
    for nk, nb in ((1, 2), (0, 3)):
        sse = oe_mod._sse_vp(F, u, y, nk, nb)
        for i in range(2):
            b = oe_mod._vp_numerator(F[i], u, y, nk, nb)
            # the VP numerator is the least-squares one: any other numerator is worse
            assert sse[i] == pytest.approx(oe_cost(F[i], b, nk, u, y) ** 2, rel=1e-8)
            assert oe_cost(F[i], b * 1.01, nk, u, y) > oe_cost(F[i], b, nk, u, y)


def test_ct_parametrization_maps_poles_exactly():
    sc = np.array([-3 + 40j, -3 - 40j, -15.0, -200 + 10j, -200 - 10j])
    den = np.real(np.poly(np.exp(sc * TS)))
    x = oe_mod._den_to_ct(den[1:], TS)
    np.testing.assert_allclose(oe_mod._ct_to_den(x, 5, TS)[0], den[1:], atol=1e-12)
    # two real poles make one pair with zeta > 1
    den2 = np.real(np.poly(np.exp(np.array([-5.0, -50.0]) * TS)))
    x2 = oe_mod._den_to_ct(den2[1:], TS)
    assert x2[1] > 1
    np.testing.assert_allclose(oe_mod._ct_to_den(x2, 2, TS)[0], den2[1:], atol=1e-12)
    # a negative real pole has no real continuous-time image
    assert oe_mod._den_to_ct(np.array([0.5]), TS) is None


# ---- the seed's case: RLS model, output noise


def test_output_noise_arx_biased_oe_consistent():
    # the pneumatic thesis G1 with white output noise at SNR 20 dB (reference check (b) of issue 3)
    g = seed001_rls_model()
    num, den = g.num[0][0], g.den[0][0]
    n, n_est = 30000, 20000
    u = prbs(n, hold=1, order=15, seed=1)
    y0 = sig.lfilter(num, den, u)
    y = noisy(y0, 20, 101)
    arx = ARX(4, 4, 0, dt=TS).fit(u[:n_est], y[:n_est])
    oe = OutputErrorPSO(4, 4, 0, dt=TS, seed=1, n_particles=40, max_iter=15).fit(
        u[:n_est], y[:n_est])
    err_arx, _ = match(arx.model_.poles(), g.poles())
    err_oe, true = match(oe.model_.poles(), g.poles())
    # ARX is biased: its complex pair lands more than 100 % away
    assert err_arx.max() > 1.0
    # the two dominant poles (0.9682, 0.8193) within 2 %
    slow = np.abs(true) > 0.5
    assert np.all(err_oe[slow] < 0.02), err_oe
    # the fast pair 0.0976 +/- 0.3837i carries little output power; at 20 dB its
    # output-error (= maximum-likelihood) estimate scatters by several percent, so check
    # it loosely and check instead that the swarm found a cost below the true parameters'
    assert np.all(err_oe[~slow] < 0.15), err_oe
    assert oe.cost_ <= oe_cost(den[1:], num[:4], 0, u[:n_est], y[:n_est])
    fit_oe = fit_percent(y[n_est:], oe.simulate(u[n_est:]))
    fit_arx = fit_percent(y[n_est:], arx.simulate(u[n_est:]))
    assert fit_oe > fit_arx + 20
    assert fit_oe > 85
    assert oe.parametrization_ == "ct"
    assert [s.name for s in oe.stages_] == ["init", "swarm", "polish"]
    assert "swarm" in oe.summary() and oe.init_ == "sriv"


@pytest.mark.slow
def test_output_noise_all_poles_within_2_percent_on_a_long_record():
    # Reference check (b) of issue 3 as worded: every pole within 2 %. The fast pair
    # 0.0976 +/- 0.3837i carries little output power, so at 20 dB its output-error estimate
    # scatters by 4-16 % on 20,000 samples (the test above); the scatter falls as 1/sqrt(N),
    # and 2,000,000 samples (33 min of rig data at 1 kHz) bring it below 2 %. The SRIV start
    # does the work here, so a short swarm keeps this under a minute.
    g = seed001_rls_model()
    num, den = g.num[0][0], g.den[0][0]
    u = prbs(2_000_000, hold=1, order=16, seed=1)
    y = noisy(sig.lfilter(num, den, u), 20, 102)
    oe = OutputErrorPSO(4, 4, 0, dt=TS, seed=1, n_particles=10, max_iter=3).fit(u, y)
    err, _ = match(oe.model_.poles(), g.poles())
    assert np.all(err < 0.02), err


# ---- fast sampling: lightly damped third order at 1 kHz, 20 dB output noise


def third_order_case(seed=5):
    wn, zeta, a = 2 * np.pi * 8, 0.05, 15.0
    gc = ct.tf([wn**2 * a], np.polymul([1, 2 * zeta * wn, wn**2], [1, a]))
    gd = ct.c2d(gc, TS, "zoh")
    u = prbs(10000, hold=20, seed=2)
    y0 = simulate_ic(gd, u)  # python-control drops num's leading zero: not lfilter(num, den)
    return gc, u, noisy(y0, 20, seed)


def ct_errors(model, gc):
    s = np.log(model.poles().astype(complex)) / TS
    return match(s, gc.poles())[0]


def test_fast_sampling_lightly_damped_third_order():
    gc, u, y = third_order_case()
    oe = OutputErrorPSO(3, 3, 1, dt=TS, seed=0, n_particles=60, max_iter=20).fit(u, y)
    assert np.all(ct_errors(oe.model_, gc) < 0.03), ct_errors(oe.model_, gc)
    # what the issue warns about, on the same data: ARX and the seed's plain swarm fail
    arx = ARX(3, 3, 1, dt=TS).fit(u, y)
    assert ct_errors(arx.model_, gc).max() > 0.3
    plain = OutputErrorPSO(3, 3, 1, dt=TS, seed=0, n_particles=60, max_iter=20,
                           parametrization="poly", init=None, polish=False).fit(u, y)
    assert ct_errors(plain.model_, gc).max() > 0.3
    assert plain.cost_ > 2 * oe.cost_


def test_sriv_alone_is_consistent_on_fast_sampling():
    gc, u, y = third_order_case(seed=9)
    f, b, n_iter = sriv(u, y, 3, 3, 1)
    model = ct.tf(np.r_[0, b], np.r_[1, f], TS)
    assert np.all(ct_errors(model, gc) < 0.03)
    assert n_iter >= 1


def test_seed_poly_swarm_noise_free_first_order():
    # the seed's plain coding on an easy case: coefficients in [-5, 10], no start, no polish
    u = prbs(600, hold=3, seed=3)
    y = sig.lfilter([0, 0.4], [1, -0.6], u)
    m = OutputErrorPSO(1, 1, 1, parametrization="poly", init=None, polish=False,
                       n_particles=60, max_iter=60, seed=4).fit(u, y)
    np.testing.assert_allclose(m.params_, [-0.6, 0.4], atol=2e-3)
    assert m.result_.nfev == 60 * 61
    assert m.result_.fun == pytest.approx(m.cost_)


def test_polish_reaches_noise_free_optimum_and_model_form():
    u = prbs(2000, hold=2, seed=5)
    y = sig.lfilter([0, 0.05, 0.03], [1, -1.5, 0.6], u)
    m = OutputErrorPSO(2, 2, 1, dt=0.01, seed=0, n_particles=20, max_iter=5).fit(u, y)
    np.testing.assert_allclose(m.params_, [-1.5, 0.6, 0.05, 0.03], atol=1e-6)
    np.testing.assert_allclose(m.model_.den[0][0], [1, -1.5, 0.6], atol=1e-6)
    ref = ct.tf([0.05, 0.03], [1, -1.5, 0.6], 0.01)
    z = np.exp(1j * np.array([0.1, 1.0, 3.0]))
    np.testing.assert_allclose(m.model_(z), ref(z), rtol=1e-5)
    assert m.model_.dt == 0.01
    np.testing.assert_allclose(m.simulate(u), y, atol=1e-5)
    import matplotlib

    matplotlib.use("Agg")
    assert len(m.plot().axes[0].lines) == 1 + len(m.stages_)


def test_oe_errors():
    with pytest.raises(ValueError, match="parametrization"):
        OutputErrorPSO(2, 2, parametrization="zpk")
    with pytest.raises(ValueError, match="init"):
        OutputErrorPSO(2, 2, init="lucky")
    with pytest.raises(ValueError, match="nf"):
        OutputErrorPSO(0, 2)
    with pytest.raises(ValueError, match="too few samples"):
        OutputErrorPSO(4, 4).fit(np.ones(8), np.ones(8))
    with pytest.raises(ValueError, match="not persistently exciting"):
        OutputErrorPSO(2, 2).fit(np.ones(300), np.linspace(0, 1, 300))
    with pytest.raises(ValueError, match="bounds"):
        OutputErrorPSO(1, 1, parametrization="poly", bounds=[(1, 0)], init=None).fit(
            np.random.default_rng(0).standard_normal(50), np.ones(50))
    with pytest.raises(ValueError, match="fit"):
        _ = OutputErrorPSO(1, 1).model_


def test_sos_parametrization_roundtrip_and_stability():
    den = np.real(np.poly([0.9637, -0.2673 + 0.6528j, -0.2673 - 0.6528j, -0.6041, 0.5]))
    x = oe_mod._den_to_sos(den[1:])
    np.testing.assert_allclose(oe_mod._sos_to_den(x, 5)[0], den[1:], atol=1e-12)
    # every point is a stable denominator: each section's roots lie inside the unit circle
    # (checked per section: the roots of the expanded product near z = 1 are themselves
    # ill-conditioned, which is the point of not searching raw coefficients)
    X = np.random.default_rng(0).uniform(-6, 6, (200, 5))
    F = oe_mod._sos_to_den(X, 5)
    for x, f in zip(X, F, strict=True):
        poles = []
        for k in range(2):
            c2 = np.tanh(x[2 * k + 1])
            c1 = (1 + c2) * np.tanh(x[2 * k])
            poles += list(np.roots([1.0, c1, c2]))
        poles.append(np.tanh(x[4]))
        assert np.max(np.abs(poles)) < 1
        np.testing.assert_allclose(np.real(np.poly(poles))[1:], f, atol=1e-12)


def test_negative_real_pole_uses_sos():
    # the pneumatic thesis G2 (section 5.4, normalized) has a pole at -0.6041: no continuous-time
    # image
    from servotune.models.catalog import seed001_pso_model

    g = seed001_pso_model()
    num, den = g.num[0][0] / g.den[0][0][0], g.den[0][0] / g.den[0][0][0]
    u = prbs(8000, hold=1, order=13, seed=1)
    y = noisy(sig.lfilter(num, den, u), 20, 3)
    m = OutputErrorPSO(4, 4, 0, dt=TS, seed=0, n_particles=30, max_iter=10).fit(u, y)
    assert m.parametrization_ == "sos"
    err, _ = match(m.model_.poles(), g.poles())
    assert np.all(err < 0.02), err
    with pytest.raises(ValueError, match="'ct' needs a start"):
        OutputErrorPSO(4, 4, 0, parametrization="ct", n_particles=4, max_iter=1).fit(u, y)


def test_diverging_candidate_costs_inf_not_an_error():
    u = np.ones(3000)
    y = np.zeros(3000)
    assert oe_cost([-1.5], [1.0], 1, u, y) == np.inf
    assert OutputErrorPSO(1, 1)._fit_pct(np.array([-1.5]), np.array([1.0]), u,
                                         np.arange(3000.0)) == -np.inf


@pytest.mark.slow
def test_seed_budget_defaults_on_seed_case():
    # the defaults as shipped: 500 particles x 100 iterations (the pneumatic thesis' Table 5.1)
    g = seed001_rls_model()
    num, den = g.num[0][0], g.den[0][0]
    u = prbs(20000, hold=1, order=15, seed=2)
    y = noisy(sig.lfilter(num, den, u), 20, 102)
    oe = OutputErrorPSO(4, 4, 0, dt=TS, seed=2).fit(u, y)
    err, true = match(oe.model_.poles(), g.poles())
    assert np.all(err[np.abs(true) > 0.5] < 0.02)
    assert oe.cost_ <= oe_cost(den[1:], num[:4], 0, u, y)
    plain = OutputErrorPSO(4, 4, 0, dt=TS, seed=2, parametrization="poly", init=None,
                           polish=False).fit(u, y)
    assert plain.result_.nit == 100 and plain.result_.nfev == 500 * 101
    assert plain.cost_ > oe.cost_
