"""Physics of the virtual servo-pneumatic rig (servotune.models.pneumatic)."""

from __future__ import annotations

import dataclasses
import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servotune.models.pneumatic import (
    RIG_CALIBRATION,
    SAFE_VOLTS,
    FrictionParams,
    PneumaticRig,
    RigParams,
    ValveParams,
    _iso6358,
    sensor_volts_to_cm,
)

DT = 0.001
P0 = RigParams()
PS = P0.gas.p_supply
PATM = P0.gas.p_atm
L = P0.cylinder.stroke


def run(rig: PneumaticRig, u) -> dict[str, np.ndarray]:
    """Step ``rig`` through the commands ``u``; return arrays of the physical states."""
    out = {k: np.empty(len(u)) for k in ("x", "v", "pa", "pb", "y", "f", "stuck")}
    for k, uk in enumerate(u):
        out["y"][k] = rig.step(float(uk), DT)
        s = rig.state
        out["x"][k], out["v"][k], out["pa"][k], out["pb"][k] = (s.position, s.velocity, s.p_a,
                                                                s.p_b)
        out["f"][k] = rig.pneumatic_force()
        out["stuck"][k] = s.stuck
    return out


def no_friction() -> RigParams:
    return dataclasses.replace(P0, friction=FrictionParams(static=0.0, coulomb=0.0,
                                                           viscous=40.0))


def test_defaults_construct_and_pickle_repeats_the_run():
    rig = PneumaticRig(seed=3)
    assert PneumaticRig().state.position == pytest.approx(L / 2)
    u = 5.0 + 0.8 * np.sin(np.arange(300) / 20)
    a = run(rig, u[:100])
    clone = pickle.loads(pickle.dumps(rig))
    b = run(rig, u[100:])
    c = run(clone, u[100:])
    np.testing.assert_array_equal(b["y"], c["y"])
    np.testing.assert_array_equal(b["x"], c["x"])
    # reset restarts the noise generator: the same run again, bit for bit
    rig.reset()
    a2 = run(rig, u[:100])
    np.testing.assert_array_equal(a["y"], a2["y"])
    other = PneumaticRig(P0, seed=4)
    assert not np.array_equal(run(other, u[:100])["y"], a["y"])


def test_pressures_between_atmosphere_and_supply_and_piston_in_stroke():
    rng = np.random.default_rng(0)
    # random full-range valve steps: fast strokes into both end stops
    u = np.repeat(rng.uniform(0.0, 10.0, 60), 50)
    r = run(PneumaticRig(seed=0), u)
    assert r["x"].min() >= 0.0 and r["x"].max() <= L
    assert r["x"].min() == 0.0 and r["x"].max() == L  # it did reach both stops
    # chambers are fed from supply and vented to atmosphere; compression by the piston
    # could in principle exceed that range, stays within 0.5 % here
    for p in (r["pa"], r["pb"]):
        assert p.min() >= PATM * 0.995
        assert p.max() <= PS * 1.005


def test_closed_valve_holds_position():
    rig = PneumaticRig(seed=0)
    u = np.r_[np.full(60, 6.0), np.full(3000, SAFE_VOLTS)]
    r = run(rig, u)
    moved = r["x"][59] - L / 2
    assert moved > 0.002  # the 6 V pulse really moved it
    # after 0.3 s of settling with the valve closed: drift bound 0.01 mm over 2.7 s
    x_settled = r["x"][60 + 300:]
    assert np.ptp(x_settled) < 1e-5
    assert r["stuck"][-1]


def test_full_open_step_speed_and_end_stop():
    for u_full, stop in ((10.0, L), (0.0, 0.0)):
        r = run(PneumaticRig(seed=0), np.full(400, u_full))
        vmax = np.max(np.abs(r["v"]))
        assert 0.1 <= vmax <= 2.0
        k_stop = int(np.argmax(r["x"] == stop))
        assert r["x"][k_stop] == stop and 0.02 < k_stop * DT < 0.3
        assert np.all(r["x"][k_stop:] == stop) and np.all(r["v"][k_stop:] == 0.0)
    # the sensor then reads the stroke end through the calibration (0.01 cm noise/LSB)
    assert sensor_volts_to_cm(r["y"][-1]) == pytest.approx(0.0, abs=0.02)


def test_stiction_no_motion_until_breakaway_force():
    fs = P0.friction.static
    # inside the lap: only leakage, the force never reaches breakaway: no motion at all
    r = run(PneumaticRig(seed=0), np.full(2000, SAFE_VOLTS + 0.04))
    assert np.all(r["x"] == L / 2)
    # a small opening builds pressure slowly; the piston breaks away exactly when the
    # net gas force passes static friction
    r = run(PneumaticRig(seed=0), np.full(2000, 4.85))
    k = int(np.argmax(r["x"] != L / 2))
    assert k > 5
    assert np.all(np.abs(r["f"][:k - 1]) <= fs)
    assert abs(r["f"][k - 1]) == pytest.approx(fs, abs=3.0)
    assert r["x"][-1] < L / 2


def test_iso6358_flow_function_against_closed_form():
    crho, b, prl = 1e-8 * 1.185, 0.3, 0.995
    p1 = 7e5
    # choked: independent of downstream pressure
    assert _iso6358(crho, p1, 1e5, b, prl) == pytest.approx(crho * p1)
    assert _iso6358(crho, p1, 0.2 * p1, b, prl) == pytest.approx(crho * p1)
    pr = 0.7
    expected = crho * p1 * math.sqrt(1 - ((pr - b) / (1 - b)) ** 2)
    assert _iso6358(crho, p1, pr * p1, b, prl) == pytest.approx(expected, rel=1e-12)
    # continuous at the laminar joint, zero at equal pressures
    lo = _iso6358(crho, p1, prl * p1 * (1 - 1e-9), b, prl)
    hi = _iso6358(crho, p1, prl * p1 * (1 + 1e-9), b, prl)
    assert lo == pytest.approx(hi, rel=1e-5)
    assert _iso6358(crho, p1, p1, b, prl) == 0.0


def test_mass_flow_signs():
    rig = PneumaticRig(seed=0)
    pa, pb = 3e5, 4e5
    ma, mb = rig.mass_flows(pa, pb, 0.5)  # spool towards "extend": P->A, B->R
    assert ma > 0 and mb < 0
    ma, mb = rig.mass_flows(pa, pb, -0.5)
    assert ma < 0 and mb > 0
    # closed centre at the leakage equilibrium pressure: no net flow
    p_eq = rig.state.p_a
    ma, mb = rig.mass_flows(p_eq, p_eq, 0.0)
    assert abs(ma) < 1e-9 and abs(mb) < 1e-9
    # a full-open extend stroke raises p_a and lowers p_b at first
    r = run(PneumaticRig(seed=0), np.full(5, 10.0))
    assert r["pa"][-1] > p_eq and r["pb"][-1] < p_eq


def test_sealed_chamber_follows_polytropic_law():
    # no valve flow at all (spool inside the lap, no leakage): p V^n is constant while an
    # external load pushes the piston in
    params = dataclasses.replace(
        P0, valve=dataclasses.replace(P0.valve, leak_fraction=0.0, overlap=0.5),
        cylinder=dataclasses.replace(P0.cylinder, piston_leak=0.0))
    rig = PneumaticRig(params, seed=0)
    c, n = params.cylinder, params.gas.polytropic_n

    def invariants():
        s = rig.state
        va = c.dead_volume_a + c.area_a * s.position
        vb = c.dead_volume_b + c.area_b * (c.stroke - s.position)
        return s.p_a * va**n, s.p_b * vb**n

    before = invariants()
    rig.load_force = 120.0
    for _ in range(300):
        rig.step(SAFE_VOLTS, DT)
    assert rig.state.position < L / 2 - 0.005  # it was compressed noticeably
    after = invariants()
    assert after[0] == pytest.approx(before[0], rel=2e-3)
    assert after[1] == pytest.approx(before[1], rel=2e-3)


def test_energy_balance_of_the_sealed_air_spring():
    # sealed chambers, viscous friction only: kinetic + gas energy p V / (n - 1) + work
    # against the atmosphere on the rod area decreases exactly by the viscous dissipation
    b = 2.0
    params = dataclasses.replace(
        P0, valve=dataclasses.replace(P0.valve, leak_fraction=0.0, overlap=0.5),
        cylinder=dataclasses.replace(P0.cylinder, piston_leak=0.0),
        friction=FrictionParams(static=0.0, coulomb=0.0, viscous=b))
    c, n, patm = params.cylinder, params.gas.polytropic_n, params.gas.p_atm
    rig = PneumaticRig(params, seed=0)
    rig.reset(pressures=(6e5, 4e5))

    def energy():
        s = rig.state
        va = c.dead_volume_a + c.area_a * s.position
        vb = c.dead_volume_b + c.area_b * (c.stroke - s.position)
        return (0.5 * c.mass * s.velocity**2 + (s.p_a * va + s.p_b * vb) / (n - 1)
                + patm * (c.area_a - c.area_b) * s.position)

    e0 = energy()
    dissipated = 0.0
    v_prev = 0.0
    speeds = []
    h = 1e-4  # fine periods: the dissipation integral is taken from sampled velocity
    for _ in range(4000):
        rig.step(SAFE_VOLTS, h)
        v = rig.state.velocity
        dissipated += b * 0.5 * (v_prev**2 + v**2) * h  # trapezoid over the period
        v_prev = v
        speeds.append(abs(v))
    assert max(speeds) > 0.1  # it really oscillates (air-spring mode)
    assert 0 < rig.state.position < c.stroke  # and stays off the stops
    # with the default 100 us sub-step the balance closes to 1 % of the dissipated energy
    # (0.1 % measured; 173 J of gas energy in total)
    assert abs(energy() + dissipated - e0) < 0.01 * dissipated
    assert dissipated > 0.3


def test_substep_convergence():
    # the default 100 us sub-step against a 10 us reference on a smooth full-speed stroke
    fine = dataclasses.replace(no_friction(), sim=dataclasses.replace(P0.sim, max_substep=1e-5))
    u = np.r_[np.full(25, 8.0), np.full(100, 4.0)]
    a = run(PneumaticRig(no_friction(), seed=0), u)
    b = run(PneumaticRig(fine, seed=0), u)
    assert np.max(np.abs(a["x"] - b["x"])) < 2e-4
    assert np.max(np.abs(a["pa"] - b["pa"])) < 0.02 * PS


def test_transport_delay_and_dac_quantization():
    rig = PneumaticRig(seed=0)
    nd = round(P0.valve.transport_delay / DT)
    applied = []
    for _ in range(nd + 2):
        rig.step(7.0, DT)
        applied.append(rig.state.valve_volts)
    assert applied[:nd] == [SAFE_VOLTS] * nd
    lsb = 20.0 / 2**16
    assert applied[nd] == pytest.approx(round(7.0 / lsb) * lsb, abs=1e-12)
    # commands outside the valve's 0-10 V input are clipped
    rig.reset()
    for _ in range(nd + 1):
        rig.step(12.0, DT)
    assert rig.state.valve_volts <= 10.0


def test_sensor_quantized_noisy_and_calibrated():
    rig = PneumaticRig(seed=1)
    y = np.array([rig.step(SAFE_VOLTS, DT) for _ in range(4000)])
    lsb = 20.0 / 2**16
    np.testing.assert_allclose(y / lsb, np.round(y / lsb), atol=1e-9)
    assert np.std(y) == pytest.approx(P0.sensor.noise_volts, rel=0.1)
    # potentiometer 2..12 kOhm of a 12 kOhm track on 10 V: 1.667 V .. 10 V over 10 cm
    assert RIG_CALIBRATION.gain == pytest.approx(1.2)
    assert RIG_CALIBRATION.offset == pytest.approx(-2.0)
    assert RIG_CALIBRATION.unit == "cm"
    assert sensor_volts_to_cm(np.mean(y)) == pytest.approx(5.0, abs=1e-3)
    assert RIG_CALIBRATION.in_range(np.mean(y))
    assert not RIG_CALIBRATION.in_range(0.5)


def test_linearization_matches_nonlinear_velocity_and_is_documented():
    params = no_friction()
    rig = PneumaticRig(params, seed=0)
    lin = rig.linearize(dt=DT)
    assert 4.8 < lin.u_eq < 5.0  # the annulus/cap area difference needs a small offset
    # from the rest point, a small valve step (away from the lap edge) moves the nonlinear
    # rig as the linear model predicts
    import control as ct

    rig.reset(pressures=(lin.p_a, lin.p_b))
    du, n = -0.05, 300
    x_nl = np.array([(rig.step(lin.u_eq + du, DT), rig.state.position)[1] for _ in range(n)])
    resp = ct.forced_response(lin.discrete, T=np.arange(n + 1) * DT, U=np.full(n + 1, du))
    y_lin = np.squeeze(resp.outputs)[1:]  # sensor volts deviation
    x_lin = L / 2 + y_lin * RIG_CALIBRATION.gain / 100.0
    moved = x_nl[-1] - L / 2
    assert moved < -0.002
    assert np.max(np.abs(x_nl - x_lin)) < 0.02 * abs(moved)
    # and the integrator's gain agrees with the slope of the linear response
    v_end = (x_lin[-1] - x_lin[-101]) / (100 * DT)
    assert lin.velocity_gain() * du * RIG_CALIBRATION.gain / 100.0 == pytest.approx(
        v_end, rel=0.01)
    # dominant dynamics: integrator, slow leakage pole, air-spring resonance, spool
    modes = lin.modes()
    freqs = [f for f, _ in modes]
    assert freqs[0] < 1e-3
    spring = [(f, z) for f, z in modes if 5 < f < 60]
    assert len(spring) == 1 and 0.05 < spring[0][1] < 0.6
    assert any(abs(f - P0.valve.bandwidth_hz) < 1 for f in freqs)
    # discrete model: ZOH at 1 ms plus two samples of transport delay
    assert lin.discrete.nstates == 6 + 2 and lin.discrete.dt == DT
    text = lin.summary()
    assert "the pneumatic thesis G1 pole z = 0.9682" in text


def test_linearization_plot():
    import matplotlib

    matplotlib.use("Agg")
    fig = PneumaticRig(seed=0).linearize(dt=DT).plot()
    assert len(fig.axes) == 2 and len(fig.axes[0].lines) == 3


def test_params_json_roundtrip_and_describe(tmp_path):
    p = dataclasses.replace(P0, valve=ValveParams(transport_delay=0.003))
    f = tmp_path / "rig.json"
    p.save(f)
    assert RigParams.load(f) == p
    assert RigParams.from_dict({"friction": {"static": 25.0}}).friction.static == 25.0
    text = P0.describe()
    assert "cylinder.bore" in text and "the pneumatic thesis sec. 5.2" in text and "m^3" in text


@pytest.mark.parametrize("d, match", [
    ({"cylinder": {"colour": 1}}, "unknown parameter 'colour'"),
    ({"pump": {}}, "unknown group 'pump'"),
    ({"cylinder": {"rod": 0.03}}, "cylinder.rod"),
    ({"cylinder": {"stroke": -1.0}}, "cylinder.stroke"),
    ({"friction": {"coulomb": 50.0}}, "friction.coulomb"),
    ({"valve": {"critical_ratio": 0.999}}, "critical_ratio"),
    ({"sensor": {"adc_bits": 0}}, "sensor.adc_bits"),
    ({"gas": {"temperature": float("nan")}}, "gas.temperature"),
])
def test_param_errors_name_the_parameter(d, match):
    with pytest.raises(ValueError, match=match):
        RigParams.from_dict(d)


def test_step_and_constructor_errors():
    rig = PneumaticRig(seed=0)
    with pytest.raises(ValueError, match="u_volts"):
        rig.step(float("nan"), DT)
    with pytest.raises(ValueError, match="dt"):
        rig.step(5.0, 0.0)
    with pytest.raises(TypeError, match="params"):
        PneumaticRig({"cylinder": {}})
    with pytest.raises(ValueError, match="position"):
        PneumaticRig(position=0.2)
    with pytest.raises(ValueError, match="position"):
        rig.linearize(0.0)
    with pytest.raises(TypeError, match="JSON object"):
        RigParams.from_dict([1, 2])


@settings(max_examples=25, deadline=None)
@given(levels=st.lists(st.floats(0.0, 10.0), min_size=1, max_size=12),
       hold=st.integers(1, 80), dt=st.sampled_from([2.5e-4, 1e-3, 2e-3]),
       load=st.one_of(st.just(0.0), st.floats(-150.0, 150.0)))
def test_invariants_hold_for_any_command_sequence(levels, hold, dt, load):
    rig = PneumaticRig(seed=0)
    rig.load_force = load
    # not a strict physical range: the cap side at supply can press the annulus side to
    # A_a / A_b = 1.096 times supply (intensification); the static load adds load / area,
    # and the energy the load and the piston's motion can put into the smallest chamber
    # (kinetic 1/2 M v^2 at most 2 m/s, plus load times stroke) raises p V by (n - 1) E:
    # the dynamic overpressure of an uncushioned stroke
    c = P0.cylinder
    energy = 0.5 * c.mass * 2.0**2 + abs(load) * c.stroke
    dp = abs(load) / c.area_b + (P0.gas.polytropic_n - 1) * energy / c.dead_volume_a
    lo, hi = PATM * 0.99 - dp, PS * c.area_a / c.area_b * 1.01 + dp
    for level in levels:
        for _ in range(hold):
            y = rig.step(level, dt)
            s = rig.state
            assert 0.0 <= s.position <= L
            assert lo <= s.p_a <= hi and lo <= s.p_b <= hi
            assert math.isfinite(s.velocity) and abs(s.velocity) < 5.0
            assert -10.0 <= y <= 10.0 and 0.0 <= s.valve_volts <= 10.0


def test_warm_up_leaves_the_rig_untouched():
    warmed, fresh = PneumaticRig(seed=3), PneumaticRig(seed=3)
    warmed.step(6.0, 0.001)
    fresh.step(6.0, 0.001)
    before = warmed.state
    warmed.warm_up(0.001)
    assert warmed.state == before
    # the same state and noise stream: the next samples are the ones of an unwarmed rig
    assert [warmed.step(6.5, 0.001) for _ in range(20)] == \
        [fresh.step(6.5, 0.001) for _ in range(20)]
