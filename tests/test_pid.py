"""PID and CascadePID against closed forms and python-control."""

import math

import control as ct
import numpy as np
import pytest

from servotune.controllers import (
    PID,
    CascadePID,
    controller_from_dict,
    load_controller,
    save_controller,
)

DT = 0.001


def _run(ctrl, r, y):
    ctrl.reset()
    return np.array([ctrl.step(ri, yi) for ri, yi in zip(r, y, strict=True)])


@pytest.mark.parametrize("n", [None, 500.0])
def test_linear_response_matches_transfer_function(n):
    # with the loop open, u responds to -y through C(z): compare with python-control
    pid = PID(2.0, 30.0, 0.01, dt=DT, n=n)
    rng = np.random.default_rng(0)
    y = np.concatenate([[0.0], rng.normal(size=299)])
    u = _run(pid, np.zeros_like(y), y)
    ref = ct.forced_response(pid.tf(), np.arange(y.size) * DT, -y).outputs
    np.testing.assert_allclose(u, ref, atol=1e-10)


def test_first_step_closed_form():
    pid = PID(1.5, 4.7568, 0.00062219, dt=DT)
    # no derivative kick on the first sample, backward-Euler integral includes e_0
    assert pid.step(1.0, 0.0) == pytest.approx(1.5 + 4.7568 * DT)
    # second sample: derivative of the error change 1 -> 0.8
    u = pid.step(1.0, 0.2)
    assert u == pytest.approx(1.5 * 0.8 + 4.7568 * DT * 1.8 + 0.00062219 * (-0.2) / DT)


def test_derivative_filter_recursion():
    n = 200.0
    pid = PID(0.0, 0.0, 1.0, dt=DT, n=n)
    pid.step(0.0, 0.0)
    u1 = pid.step(0.0, -1.0)        # ed jumps by +1
    assert u1 == pytest.approx(n / (1 + n * DT))
    u2 = pid.step(0.0, -1.0)
    assert u2 == pytest.approx(u1 / (1 + n * DT))


def test_setpoint_weights_and_derivative_on_measurement():
    pid = PID(2.0, 0.0, 0.1, dt=DT, b=0.5, derivative="measurement")
    assert pid.c == 0.0
    pid.step(0.0, 0.0)
    # reference step: P acts on b r, D sees nothing
    assert pid.step(1.0, 0.0) == pytest.approx(2.0 * 0.5)
    with pytest.raises(ValueError, match="c:"):
        PID(1.0, dt=DT, derivative="measurement", c=1.0)


def test_clamping_antiwindup_holds_integrator():
    pid = PID(1.0, 100.0, 0.0, dt=DT, umin=-1.0, umax=1.0)
    for _ in range(1000):
        u = pid.step(10.0, 0.0)
    assert u == 1.0
    # P alone (10) is beyond the limit: the integrator is held where it was
    assert pid.i_state == 0.0
    free = PID(1.0, 100.0, 0.0, dt=DT, umin=-1.0, umax=1.0, antiwindup="none")
    for _ in range(1000):
        free.step(10.0, 0.0)
    assert free.i_state == pytest.approx(100.0 * DT * 10.0 * 1000)
    # on reversal the clamped controller leaves saturation immediately, the free one not
    assert pid.step(-10.0, 0.0) == -1.0
    assert free.step(-10.0, 0.0) == 1.0


def test_backcalculation_tracks_limit():
    pid = PID(1.0, 100.0, 0.0, dt=DT, umin=-1.0, umax=1.0, antiwindup="backcalc", kt=1000.0)
    for _ in range(2000):
        pid.step(2.0, 0.0)
    # fixed point of I += dt (ki e + kt (umax - v)), v = kp e + I + ki dt e
    assert pid.i_state == pytest.approx(100.0 * 2.0 / 1000.0 + 1.0 - 2.0 - 100.0 * DT * 2.0,
                                        abs=1e-9)


def test_bumpless_gain_change():
    pid = PID(2.0, 10.0, 0.01, dt=DT)
    for k in range(50):
        u = pid.step(1.0, 0.01 * k)
    pid.set_gains(kp=5.0, kd=0.02)
    # the output equation with the new gains and adjusted states gives the last output
    ep = 1.0 - 0.49
    assert 5.0 * ep + pid.i_state + pid.d_state == pytest.approx(u, abs=1e-12)
    assert (pid.kp, pid.ki, pid.kd) == (5.0, 10.0, 0.02)


def test_forms_roundtrip():
    pid = PID.from_standard(2.0, 0.5, 0.01, dt=DT)
    assert (pid.kp, pid.ki, pid.kd) == pytest.approx((2.0, 4.0, 0.02))
    assert pid.to_standard() == pytest.approx((2.0, 0.5, 0.01))
    ser = PID.from_series(2.0, 0.5, 0.01, dt=DT)
    assert ser.kp == pytest.approx(2.0 * (1 + 0.01 / 0.5))
    assert ser.to_series() == pytest.approx((2.0, 0.5, 0.01))
    # the series form is the product (1 + 1/(Ti s))(1 + Td s): same transfer function
    s = ct.tf("s")
    c_ser = 2.0 * (1 + 1 / (0.5 * s)) * (1 + 0.01 * s)
    c_par = ser.kp + ser.ki / s + ser.kd * s
    w = np.logspace(-1, 3, 20)
    np.testing.assert_allclose(c_ser(1j * w), c_par(1j * w), rtol=1e-12)
    with pytest.raises(ValueError, match="complex"):
        PID(1.0, 10.0, 1.0, dt=DT).to_series()
    assert PID.from_standard(3.0, None, dt=DT).ki == 0.0
    assert PID(3.0, 0.0, 0.0, dt=DT).to_standard()[1] == math.inf


def test_dict_roundtrip_and_file(tmp_path):
    pid = PID(1.5, 4.7568, 0.00062219, dt=DT, n=800.0, umin=-5, umax=5, b=0.8,
              antiwindup="backcalc", kt=50.0)
    d = pid.to_dict()
    assert d["type"] == "pid" and d["kp"] == 1.5 and d["n"] == 800.0 and d["umax"] == 5
    back = controller_from_dict(d)
    assert isinstance(back, PID) and back.to_dict() == d
    path = save_controller(pid, tmp_path / "pid.json", criterion="itae", ms=1.23)
    loaded = load_controller(path)
    r = np.ones(50)
    y = np.linspace(0, 1, 50)
    np.testing.assert_array_equal(_run(pid, r, y), _run(loaded, r, y))


def test_pid_errors():
    with pytest.raises(ValueError, match="dt"):
        PID(1.0, dt=0.0)
    with pytest.raises(ValueError, match="umin"):
        PID(1.0, dt=DT, umin=2.0, umax=1.0)
    with pytest.raises(ValueError, match="antiwindup"):
        PID(1.0, dt=DT, antiwindup="magic")
    with pytest.raises(ValueError, match="kp"):
        PID(float("nan"), dt=DT)
    with pytest.raises(ValueError, match="dt"):
        PID.from_dict({"type": "pid", "kp": 1.0})


def test_cascade_composition_and_velocity_filter():
    outer = PID(10.0, 1.0, 0.0, dt=DT, umin=-20, umax=20)
    inner = PID(0.2, 2.0, 0.0, dt=DT, umin=-5, umax=5)
    nv = 100.0
    cas = CascadePID(outer, inner, nv=nv)
    o2, i2 = PID(10.0, 1.0, 0.0, dt=DT, umin=-20, umax=20), PID(0.2, 2.0, 0.0, dt=DT,
                                                                 umin=-5, umax=5)
    ys = np.sin(np.arange(100) * 0.05)
    v, y_prev = 0.0, ys[0]
    for y in ys:
        v = (v + nv * (y - y_prev)) / (1 + nv * DT)
        y_prev = y
        expect = i2.step(o2.step(1.0, y), v)
        assert cas.step(1.0, y) == pytest.approx(expect, abs=1e-12)
    # measured velocity: y = [position, velocity]
    m = CascadePID(PID(10.0, dt=DT), PID(0.2, dt=DT), velocity="measured")
    assert m.step(1.0, [0.5, 2.0]) == pytest.approx(0.2 * (10.0 * 0.5 - 2.0))
    with pytest.raises(ValueError, match="position, velocity"):
        m.step(1.0, 0.5)


def test_cascade_dict_roundtrip():
    cas = CascadePID(PID(37.993, 7.993, 0.03777, dt=DT),
                     PID(0.321653, 0.5442, 5.9563e-4, dt=DT, umin=-5, umax=5), nv=300.0)
    d = cas.to_dict()
    assert d["type"] == "cascade" and d["outer"]["kp"] == 37.993 and d["inner"]["umax"] == 5
    back = controller_from_dict(d)
    assert isinstance(back, CascadePID) and back.to_dict() == d
    with pytest.raises(ValueError, match="outer"):
        controller_from_dict({"type": "cascade", "inner": {}})
    with pytest.raises(ValueError, match="dt"):
        CascadePID(PID(1.0, dt=DT), PID(1.0, dt=0.002))
    with pytest.raises(TypeError, match="outer, inner: expected PID objects"):
        CascadePID(PID(1.0, dt=DT), "inner")


def test_pid_file_without_gains_is_refused():
    with pytest.raises(ValueError, match=r"pid: unknown key 'Kp' \(did you mean 'kp'\?\)"):
        PID.from_dict({"type": "pid", "Kp": 1.0, "Ki": 2.0, "dt": 0.001})
    with pytest.raises(ValueError, match="pid: missing key 'kp'"):
        controller_from_dict({"type": "pid", "dt": 0.001})
    assert PID.from_dict({"type": "pid", "kp": 2.0, "dt": 0.001}).kp == 2.0


def test_gain_attributes_recompute_the_discretization():
    # the coefficients are cached for step(); a gain set as an attribute must reach them
    a = PID(1.5, 4.7568, 0.00062219, dt=0.001, n=200.0)
    a.ki, a.kd, a.n = 2.0, 0.01, 50.0
    b = PID(1.5, 2.0, 0.01, dt=0.001, n=50.0)
    c = PID(1.5, 4.7568, 0.00062219, dt=0.002, n=200.0)
    c.dt = 0.001
    d = PID(1.5, 4.7568, 0.00062219, dt=0.001, n=200.0)
    for r, y in ((1.0, 0.0), (1.0, 0.2), (0.5, 0.4), (0.5, 0.45)):
        assert a.step(r, y) == b.step(r, y)
        assert c.step(r, y) == d.step(r, y)
    a.n = None  # back to the pure difference: beta = kd / dt
    assert a._coeffs() == (0.0, 0.01 / 0.001)
