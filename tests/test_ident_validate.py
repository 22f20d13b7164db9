"""Validation measures and order selection against independent computations."""

from __future__ import annotations

import control as ct
import matplotlib
import numpy as np
import pytest
import scipy.signal as sig

from servotune.ident import (
    ARX,
    OutputErrorPSO,
    fit_percent,
    mse,
    order_scan,
    residual_test,
    validate,
)
from servotune.ident.selection import parse_orders
from servotune.ident.validate import simulate_ic
from servotune.models.catalog import seed001_rls_model
from servotune.signals import prbs

matplotlib.use("Agg")


def test_fit_percent_matches_nrmse_definition():
    rng = np.random.default_rng(0)
    y = rng.standard_normal(100) + 3
    yh = y + 0.1 * rng.standard_normal(100)
    ref = 100 * (1 - np.sqrt(np.sum((y - yh) ** 2)) / np.sqrt(np.sum((y - y.mean()) ** 2)))
    assert fit_percent(y, yh) == pytest.approx(ref)
    assert fit_percent(y, y) == 100
    assert fit_percent(y, np.full(100, y.mean())) == pytest.approx(0)
    assert mse(y, yh) == pytest.approx(np.mean((y - yh) ** 2))
    with pytest.raises(ValueError, match="constant"):
        fit_percent(np.ones(5), np.zeros(5))
    with pytest.raises(ValueError, match="samples like y"):
        fit_percent(np.ones(5), np.zeros(4))


def test_residual_test_white_and_coloured():
    rng = np.random.default_rng(1)
    n = 5000
    u = rng.standard_normal(n)
    white = residual_test(rng.standard_normal(n), u)
    # each of the 25 + 26 lags has a 1 % false-alarm chance at 99 % bounds
    assert np.sum(np.abs(white.acf[1:]) > white.bound) <= 2
    assert np.sum(np.abs(white.ccf) > white.bound) <= 2
    assert white.bound == pytest.approx(2.5758 / np.sqrt(n), rel=1e-4)
    assert white.acf[0] == pytest.approx(1)
    coloured = residual_test(sig.lfilter([1], [1, -0.8], rng.standard_normal(n)), u)
    assert not coloured.white
    assert coloured.acf[1] == pytest.approx(0.8, abs=0.05)
    leak = residual_test(np.r_[0, u[:-1]] + 0.1 * rng.standard_normal(n), u)
    assert not leak.independent and "correlated" in leak.summary()
    with pytest.raises(ValueError, match="confidence"):
        residual_test(u, u, confidence=1.5)


def test_simulate_ic_recovers_a_cut_record():
    g = seed001_rls_model()
    u = prbs(3000, hold=3, seed=2)
    y = sig.lfilter(g.num[0][0], g.den[0][0], u)
    # the tail of a running record does not start at rest
    u2, y2 = u[1000:], y[1000:]
    np.testing.assert_allclose(simulate_ic(g, u2, y2), y2, atol=1e-9)
    assert fit_percent(y2, simulate_ic(g, u2)) < 99.9


def test_validate_report_and_plot():
    g = seed001_rls_model()
    u = prbs(4000, hold=2, seed=3)
    # equation noise: the ARX structure, so its one-step residuals are white
    e = 0.0005 * np.random.default_rng(3).standard_normal(4000)
    y = sig.lfilter(g.num[0][0], g.den[0][0], u) + sig.lfilter([1], g.den[0][0], e)
    m = ARX(4, 4, 0, dt=1e-3).fit(u[:3000], y[:3000])
    rep = validate(m, u[3000:], y[3000:])
    assert rep.fit_pred > rep.fit_sim > 90
    assert rep.gm_db == pytest.approx(23.9, abs=1.0)
    assert rep.residuals.white
    assert "gain margin" in rep.summary() and "poles" in rep.summary()
    fig = rep.plot()
    assert len(fig.axes) >= 6
    rep_tf = validate(g, u[3000:], y[3000:], initial="zero")
    assert rep_tf.fit_sim == pytest.approx(rep_tf.fit_pred)
    with pytest.raises(ValueError, match="initial"):
        validate(g, u, y, initial="guess")


def test_order_scan_finds_the_true_order():
    rng = np.random.default_rng(4)
    gd = ct.c2d(ct.tf([400], [1, 8, 400]), 0.01, "zoh")  # second order
    u = prbs(3000, hold=2, seed=4)
    # equation noise (the ARX structure), so ARX(2, 2, 1) is the true model; python-control
    # drops num's leading zero, so simulate through simulate_ic, not lfilter(num, den)
    y = simulate_ic(gd, u) + sig.lfilter([1], gd.den[0][0], 0.01 * rng.standard_normal(3000))
    scan = order_scan(u, y, "1..5", nk=1, dt=0.01)
    assert scan.best_aic == 2 and scan.best_fpe == 2
    fits = {r["n"]: r["fit_val"] for r in scan.rows}
    assert fits[2] > fits[1] + 20
    assert "best by validation fit" in scan.summary()
    scan.plot()
    oe_scan = order_scan(u, y, [1, 2], nk=1, dt=0.01, method="oe",
                         oe_options={"n_particles": 10, "max_iter": 3, "seed": 0})
    assert oe_scan.best == 2
    with pytest.raises(ValueError, match="method"):
        order_scan(u, y, "1..2", method="nn")


def test_parse_orders():
    assert parse_orders("1..4") == [1, 2, 3, 4]
    assert parse_orders("4,2,2") == [2, 4]
    assert parse_orders(3) == [3]
    for bad in ("a..b", "0..3", ""):
        with pytest.raises(ValueError, match="orders"):
            parse_orders(bad)


def test_oe_model_validates_with_equal_sim_and_prediction():
    u = prbs(1500, hold=2, seed=6)
    y = sig.lfilter([0, 0.05, 0.03], [1, -1.5, 0.6], u)
    m = OutputErrorPSO(2, 2, 1, seed=0, n_particles=10, max_iter=3).fit(u, y)
    rep = validate(m, u, y)
    assert rep.fit_sim == pytest.approx(rep.fit_pred) and rep.fit_sim > 99.9


def test_model_fits_of_seed_models_on_a_step():
    # the pneumatic thesis Fig. 5.12: step responses of the RLS and PSO models against a
    # measured one
    from servotune.ident import model_fits, plot_model_fits
    from servotune.models.catalog import seed001_pso_model

    g1, g2 = seed001_rls_model(), seed001_pso_model()
    u = np.r_[np.zeros(50), np.ones(950)]
    y = simulate_ic(g1, u)
    fits = model_fits({"RLS": g1, "PSO": g2}, u, y, initial="zero")
    assert fits["RLS"] == pytest.approx(100)
    # independent: the PSO model's step response by python-control
    y2 = ct.forced_response(g2, U=u).outputs
    assert fits["PSO"] == pytest.approx(fit_percent(y, y2), abs=1e-9)
    fig = plot_model_fits({"RLS": g1, "PSO": g2}, u, y, initial="zero")
    assert len(fig.axes[0].lines) == 3
    assert fig.axes[0].lines[2].get_label() == f"PSO ({fits['PSO']:.1f} %)"
    for f in (model_fits, plot_model_fits):
        with pytest.raises(ValueError, match="models"):
            f({}, u, y)


def test_order_scan_refuses_an_order_the_record_cannot_determine_up_front():
    rng = np.random.default_rng(0)
    u = rng.standard_normal(300)
    y = np.convolve(u, [0, 0.5, 0.2])[:300]
    with pytest.raises(ValueError, match=r"orders: order 3000 needs at least 9000 estimation "
                                         r"samples, got 210; orders up to 70 fit"):
        order_scan(u, y, "1..3000", dt=0.01)
