"""Classic rules: formulas, ultimate gain, relay experiment, FOPDT fit, comparison table."""

import math

import control as ct
import numpy as np
import pytest

from servotune.controllers import PID
from servotune.models.catalog import seed001_rls_model
from servotune.tune import criteria as cr
from servotune.tune import rules

DT = 0.001
G = seed001_rls_model()


def test_ultimate_gain_puts_loop_on_the_limit():
    ku, pu = rules.ultimate_gain(G)
    # the pneumatic thesis' Table 5.2 prints GM 23.9 dB for the RLS model: Ku = 10^(23.9/20)
    assert 20 * math.log10(ku) == pytest.approx(23.9, abs=0.1)
    for k, stable in ((0.99 * ku, True), (1.01 * ku, False)):
        poles = ct.feedback(k * G, 1).poles()
        assert (np.max(np.abs(poles)) < 1) == stable
    # oscillation at the limit: the critical poles have angle 2 pi dt / Pu
    poles = ct.feedback(ku * G, 1).poles()
    crit = poles[np.argmin(np.abs(np.abs(poles) - 1))]
    assert abs(np.angle(crit)) == pytest.approx(2 * math.pi * DT / pu, rel=1e-3)


def test_relay_experiment_estimates_ultimate_point():
    ku, pu = rules.ultimate_gain(G)
    rr = rules.relay_experiment(G, d=1.0)
    # describing-function estimates: within a few percent on this plant
    assert rr.ku == pytest.approx(ku, rel=0.05)
    assert rr.pu == pytest.approx(pu, rel=0.05)
    assert rr.periods > 10 and "Ku" in rr.summary()
    hyst = rules.relay_experiment(G, d=1.0, eps=0.03)
    assert hyst.pu > rr.pu      # hysteresis adds phase lag: slower oscillation


def test_fopdt_fit_recovers_a_known_model():
    K, T, L = 2.0, 0.05, 0.01
    plant = ct.c2d(ct.tf([K], [T, 1]), DT) * ct.tf([1], [1] + [0] * int(L / DT), DT)
    m = rules.fit_fopdt(plant)
    assert m.K == pytest.approx(K, rel=1e-3)
    assert m.T == pytest.approx(T, rel=0.03)
    # ZOH of a delay-free first order lags by one sample on top of L
    assert m.L == pytest.approx(L + DT, abs=1.5 * DT)
    assert m.ratio == pytest.approx(m.L / m.T)
    with pytest.raises(ValueError, match="stable"):
        rules.fit_fopdt(ct.tf([1], [1, -1.01], DT))


def test_rule_formulas():
    assert rules.zn_closed_loop(10.0, 0.02) == pytest.approx((6.0, 600.0, 0.015))
    m = rules.FOPDT(K=2.0, T=0.05, L=0.01, rms=0.0)
    kp, ki, kd = rules.zn_open_loop(m)
    assert kp == pytest.approx(1.2 * 0.05 / (2 * 0.01)) and ki == pytest.approx(kp / 0.02)
    assert kd == pytest.approx(kp * 0.005)
    kp, ki, kd = rules.cohen_coon(m)
    r = 0.2
    assert kp == pytest.approx((1 / 2) * (1 / r) * (4 / 3 + r / 4))
    assert kp / ki == pytest.approx(0.01 * (32 + 6 * r) / (13 + 8 * r))
    kp, ki, kd = rules.amigo(m)
    assert kp == pytest.approx((0.2 + 0.45 * 5) / 2)
    kp, ki, kd = rules.simc(m)
    assert kp == pytest.approx(0.05 / (2 * 0.02)) and kp / ki == pytest.approx(0.05)
    assert kd == 0.0


@pytest.fixture(scope="module")
def seed_table():
    """One comparison on the RLS model with the thesis' gains, shared by the tests below."""
    return rules.compare_rules(G, extra=rules.SEED001_GAINS)


def test_comparison_table_keeps_unstable_seed_zn_row(seed_table):
    table = seed_table
    names = [r.method for r in table.rows]
    for m in ("ZN closed loop (Ku, Pu)", "ZN closed loop (relay)", "ZN open loop",
              "Cohen-Coon", "AMIGO", "SIMC (PI)", "thesis PSO (Table 5.4)",
              "thesis ZN (Table 5.8)"):
        assert m in names
    zn = table.row("thesis ZN (Table 5.8)")
    assert not zn.stable and zn.ms == math.inf
    seed = table.row("thesis PSO (Table 5.4)")
    assert seed.stable and seed.ms == pytest.approx(1.23, abs=0.01)
    assert seed.settling_time == pytest.approx(1.1, abs=0.05)
    text = table.summary()
    assert "UNSTABLE" in text and text.count("\n") >= len(table.rows) + 2
    # every stable row's numbers are those of an independent evaluation
    row = table.row("AMIGO")
    rb = cr.robustness(PID(row.kp, row.ki, row.kd, dt=DT), G)
    assert row.ms == pytest.approx(rb.ms) and row.gm_db == pytest.approx(rb.gm_db)
    d = table.to_dict()
    assert d["rows"][-1]["ms"] is None     # inf -> null for JSON


def test_comparison_plot(seed_table):
    import matplotlib

    matplotlib.use("Agg")
    table = seed_table
    fig = table.plot()
    # one curve per stable row (its simulated step response), then the reference
    stable = [r.method for r in table.rows if r.stable and r.method in table.simulations]
    lines = fig.axes[0].get_lines()
    assert [ln.get_label() for ln in lines] == stable + ["reference"]
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == stable + ["reference"]
    for ln, m in zip(lines, stable, strict=False):
        np.testing.assert_array_equal(ln.get_ydata(), table.simulations[m].y)


def test_rules_that_do_not_apply_are_marked_not_applicable():
    integrating = ct.tf([20.0], [0.05, 1.0, 0.0])
    table = rules.compare_rules(integrating, dt=DT)
    for m in ("ZN open loop", "Cohen-Coon", "AMIGO", "SIMC (PI)"):
        row = table.row(m)
        assert not row.applicable and "FOPDT" in row.note
    assert table.row("ZN closed loop (Ku, Pu)").applicable
    assert "n/a" in table.summary()
