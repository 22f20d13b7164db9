"""HIL runner: loop semantics against closed forms, agreement with off-line simulation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from servotune.hil.io.base import Calibration
from servotune.hil.io.virtual import DeviationPlant, VirtualRig
from servotune.hil.log import read_log
from servotune.hil.runner import (
    RunResult,
    compare,
    disturbance_signal,
    reference_signal,
    run,
)
from servotune.hil.safety import SafetyConfig

DT = 0.001
CAL = Calibration(gain=1.0, offset=0.0, v_min=0.0, v_max=10.0, unit="cm")
OPEN = SafetyConfig(y_min=None, y_max=None, frozen_time=0.0)


class FirstOrderRig:
    """x+ = a x + b (v - 5), sensor volts 5 + x: a minimal stand-in rig (absolute volts in)."""

    def __init__(self, a: float = 0.99, b: float = 0.02):
        self.a, self.b = a, b

    def reset(self) -> float:
        self.x = 0.0
        return 5.0

    def step(self, v: float, dt: float) -> float:
        self.x = self.a * self.x + self.b * (v - 5.0)
        return 5.0 + self.x


class PController:
    """u = kp (r - y), the smallest object of the Controller protocol."""

    def __init__(self, kp: float, dt: float = DT):
        self.kp, self.dt = kp, dt

    def reset(self) -> None:
        pass

    def step(self, r, y):
        return self.kp * (r - y)

    def to_dict(self):
        return {"type": "p", "kp": self.kp, "dt": self.dt}


def _closed_form(kp, a, b, r, d, vmin=0.0, vmax=10.0):
    """Independent recursion of the P loop on FirstOrderRig, with the 0-10 V clamp."""
    x, ys, vs = 0.0, [], []
    for rk, dk in zip(r, d, strict=True):
        y = 5.0 + x
        v = min(max(5.0 + kp * (rk - y) + dk, vmin), vmax)
        ys.append(y)
        vs.append(v)
        x = a * x + b * (v - 5.0)
    return np.array(ys), np.array(vs)


def test_lockstep_loop_matches_closed_form_with_disturbance_and_clamp(tmp_path):
    n = 1500
    r = np.where(np.arange(n) >= 10, 7.0, 5.0)
    d = disturbance_signal("step:-0.8@0.6", n, DT)
    res = run(PController(4.0), VirtualRig(FirstOrderRig(), CAL, mode="lockstep"), r,
              disturbance="step:-0.8@0.6", safety=OPEN, log=tmp_path / "p.csv")
    y_ref, v_ref = _closed_form(4.0, 0.99, 0.02, r, d)
    assert res.exit_reason == "completed" and res.exit_code == 0 and res.fault is None
    assert res.samples == n and res.missed == 0
    np.testing.assert_allclose(res.y, y_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.v, v_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.t, np.arange(n) * DT)
    # the step to 7 asks for 5 + 4 * 2 = 13 V: clamped to 10 V
    assert res.clamped > 0 and res.v.max() == 10.0
    assert np.all(res.d[res.t >= 0.6] == -0.8) and np.all(res.d[res.t < 0.599] == 0.0)
    log = read_log(tmp_path / "p.csv")
    assert list(log) == ["t", "r", "y", "u", "v", "d", "lateness_us", "safe"]
    # one row per tick, then the final safe-state write (marked, valve at its centre)
    assert log["safe"].size == n + 1 and np.all(log["safe"][:-1] == 0) and log["safe"][-1] == 1
    assert log["v"][-1] == 5.0 and log["t"][-1] == pytest.approx(n * DT)
    np.testing.assert_allclose(log["y"][:-1], res.y, rtol=1e-9)
    summary = json.loads((tmp_path / "p.summary.json").read_text())
    assert summary["samples"] == n and summary["exit_reason"] == "completed"
    assert summary["fault"] is None and summary["clamped_ticks"] == res.clamped
    ay = np.abs(r - y_ref)
    assert summary["tracking"]["abs_e"]["mean"] == pytest.approx(ay.mean(), rel=1e-9)
    assert summary["tracking"]["abs_e"]["std"] == pytest.approx(ay.std(), rel=1e-9)
    assert summary["tracking"]["y"]["max"] == pytest.approx(y_ref.max(), rel=1e-12)


def test_virtual_rig_run_agrees_exactly_with_sim_simulate():
    """Lockstep virtual pneumatic rig vs servotune.sim.simulate: same controller, same rig
    model and noise seed, same profile and disturbance -> identical to 1e-12."""
    from servotune.controllers.pid import PID
    from servotune.models.pneumatic import RIG_CALIBRATION, PneumaticRig
    from servotune.sim.loop import simulate

    pid = PID(1.5, 4.7568, 0.00062219, dt=DT, umin=-5, umax=5)  # the pneumatic thesis' Table 5.4
    n = 1201
    r = np.where(np.arange(n) >= 50, 6.0, 5.0)
    d = disturbance_signal("pulse:0.5@0.7:0.2", n, DT)
    res = run(pid, VirtualRig(mode="lockstep", seed=3), r, disturbance="pulse:0.5@0.7:0.2")
    sim = simulate(pid, DeviationPlant(PneumaticRig(seed=3), RIG_CALIBRATION), r,
                   umin=-5, umax=5, load_disturbance=d)
    assert res.exit_reason == "completed"
    np.testing.assert_allclose(res.y, sim.y, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.u, sim.u, rtol=0, atol=1e-12)
    assert res.y[-1] == pytest.approx(6.0, abs=0.3)  # it tracks


@pytest.mark.realtime
def test_short_realtime_run_agrees_with_simulation_within_tolerance(tmp_path):
    """1 s at 1 kHz on the wall clock. While every tick wakes less than half a period late,
    the virtual rig has advanced exactly k periods at tick k, so the run equals the off-line
    simulation exactly. A later tick lets the plant run one more period on the held command
    and skipped ticks leave the controller blind: the stated tolerance then is 0.5 cm on
    this 1 cm step (a shared, overloaded machine; the figures are in the summary)."""
    from servotune.controllers.pid import PID

    pid = PID(1.5, 4.7568, 0.00062219, dt=DT, umin=-5, umax=5)
    n = 1001
    r = np.where(np.arange(n) >= 50, 6.0, 5.0)
    res = run(pid, VirtualRig(mode="realtime", seed=5), r, log=tmp_path / "rt.csv",
              safety=SafetyConfig(max_missed=10**6))
    assert res.exit_reason == "completed", res.fault
    assert res.samples + res.missed == n
    assert np.all(res.lateness >= 0) and res.elapsed >= 0.99
    cmp = compare(tmp_path / "rt.csv", pid, "virtual", seed=5)
    if res.missed == 0 and res.lateness.max() < 0.5 * DT:
        assert cmp.max_abs_dy == 0.0, cmp.summary()
    else:
        assert cmp.max_abs_dy < 0.5, cmp.summary()
    assert "Table 5.7" in cmp.summary()


def test_compare_lockstep_run_is_exact_and_linear_plant_path(tmp_path):
    import control as ct

    from servotune.controllers.pid import PID

    pid = PID(2.0, 1.0, 0.0, dt=DT, umin=-5, umax=5)
    n = 801
    r = np.where(np.arange(n) >= 20, 5.5, 5.0)
    run(pid, VirtualRig(mode="lockstep", seed=9), r, log=tmp_path / "l.csv",
        disturbance="step:0.3@0.4")
    cmp = compare(tmp_path / "l.csv", pid, "virtual", seed=9)
    assert cmp.max_abs_dy == 0.0 and cmp.rms_dy == 0.0
    # linear plant path: an integrator with the stand-in's gain, deviation variables
    run(PController(3.0), VirtualRig(FirstOrderRig(1.0, 0.01), CAL, mode="lockstep"), r,
        safety=OPEN, log=tmp_path / "i.csv")
    g = ct.tf([0.01], [1, -1], DT)
    cmp2 = compare(tmp_path / "i.csv", PController(3.0), g)
    assert cmp2.max_abs_dy < 1e-9
    fig = cmp2.plot()
    assert len(fig.axes) == 2


def test_online_rls_identifies_the_loop_plant(tmp_path):
    from servotune.ident import RLS

    n = 3000
    rng = np.random.default_rng(0)
    # a random-step reference keeps the loop excited
    r = 5.0 + np.repeat(rng.uniform(-1, 1, n // 100), 100)
    rls = RLS(1, 1, 1, dt=DT)
    # an integrating rig (like the cylinder): y+ = y + 0.05 u holds on absolute y too, so
    # ARX(1, 1) fed with (applied deviation volts, position) recovers it exactly
    res = run(PController(2.0), VirtualRig(FirstOrderRig(1.0, 0.05), CAL, mode="lockstep"), r,
              safety=OPEN, online_ident=rls, log=tmp_path / "id.csv")
    assert res.ident_path == tmp_path / "id.rls.json" and res.ident_path.is_file()
    assert rls.a_[-1] == pytest.approx(-1.0, abs=1e-6)
    assert rls.b_[-1] == pytest.approx(0.05, abs=1e-6)
    from servotune.models.io import load_plant

    model = load_plant(res.ident_path)
    assert model.dt == pytest.approx(DT)
    assert json.loads((tmp_path / "id.summary.json").read_text())["ident_model"] == \
        str(res.ident_path)


def test_online_ident_sees_applied_deviation_and_position():
    class Recorder:
        def __init__(self):
            self.rows = []

        def update(self, u, y):
            self.rows.append((u, y))

    rec = Recorder()
    n = 200
    res = run(PController(10.0), VirtualRig(FirstOrderRig(), CAL, mode="lockstep"),
              np.full(n, 6.0), safety=OPEN, online_ident=rec)
    u, y = np.array(rec.rows).T
    np.testing.assert_allclose(u, res.v - 5.0)
    np.testing.assert_allclose(y, res.y)


def test_status_callback_and_result_methods():
    calls = []
    res = run(PController(1.0), VirtualRig(FirstOrderRig(), CAL, mode="lockstep"),
              np.full(1001, 5.5), safety=OPEN, status=lambda *a: calls.append(a),
              status_every=0.25)
    assert [c[0] for c in calls] == pytest.approx([0.0, 0.25, 0.5, 0.75, 1.0])
    assert isinstance(res, RunResult)
    text = res.summary()
    assert "Table 5.7" in text and "completed" in text
    fig = res.plot()
    assert len(fig.axes) == 3
    with pytest.raises(AttributeError):
        res.samples = 0  # frozen


def test_reference_forms_and_duration():
    n = 11
    np.testing.assert_allclose(reference_signal([1.0, 2.0], n, 0.1), [1, 2] + [2] * 9)
    np.testing.assert_allclose(reference_signal(lambda t: 2 * t, n, 0.1), 0.2 * np.arange(n))
    np.testing.assert_allclose(reference_signal(([0, 1], [0, 10]), n, 0.1), np.arange(n))
    np.testing.assert_allclose(reference_signal(3.0, n, 0.1), 3.0)
    with pytest.raises(ValueError, match="reference"):
        reference_signal([1.0, np.nan], n, 0.1)
    res = run(PController(1.0), VirtualRig(FirstOrderRig(), CAL, mode="lockstep"), 5.0,
              duration=0.5, safety=OPEN)
    assert res.samples == 501 and res.t[-1] == pytest.approx(0.5)


def test_disturbance_specs():
    d = disturbance_signal("step:1.5@0.002", 5, DT)
    np.testing.assert_allclose(d, [0, 0, 1.5, 1.5, 1.5])
    d = disturbance_signal("pulse:-1@0.001:0.002", 5, DT)
    np.testing.assert_allclose(d, [0, -1, -1, 0, 0])
    np.testing.assert_allclose(disturbance_signal(None, 3, DT), 0)
    np.testing.assert_allclose(disturbance_signal("none", 3, DT), 0)
    for bad in ("ramp:1@2", "step:1", "step:x@1", "pulse:1@1", "step:1@-1", "pulse:1@1:0",
                "step:1@1:2"):
        with pytest.raises(ValueError, match="disturbance"):
            disturbance_signal(bad, 5, DT)


def test_input_errors():
    io = VirtualRig(FirstOrderRig(), CAL, mode="lockstep")
    with pytest.raises(ValueError, match="rate_hz"):
        run(PController(1.0, dt=0.002), io, np.ones(10))
    with pytest.raises(ValueError, match="duration"):
        run(PController(1.0), io, 5.0)
    with pytest.raises(TypeError, match="controller"):
        run(object(), io, np.ones(10))
    with pytest.raises(TypeError, match="io"):
        run(PController(1.0), object(), np.ones(10))
    with pytest.raises(ValueError, match="rig"):
        run(PController(1.0), "serial:/dev/tty0", np.ones(10))
    with pytest.raises(ValueError, match="clock"):
        run(PController(1.0), io, np.ones(10), clock="sundial")
    with pytest.raises(ValueError, match="safety: unknown"):
        run(PController(1.0), io, np.ones(10), safety={"v_maxx": 3})
    with pytest.raises(ValueError, match="mode"):
        VirtualRig(FirstOrderRig(), CAL, mode="turbo")
    with pytest.raises(ValueError, match="calibration"):
        VirtualRig(FirstOrderRig())
    with pytest.raises(TypeError, match="plant"):
        VirtualRig(object(), CAL)


@pytest.mark.realtime
def test_virtual_rig_defaults_to_pneumatic_rig_and_realtime_catch_up():
    import time

    from servotune.models.pneumatic import RIG_CALIBRATION, PneumaticRig

    rig = VirtualRig(seed=1)
    assert isinstance(rig.plant, PneumaticRig) and rig.calibration == RIG_CALIBRATION
    assert rig.mode == "realtime" and rig.safe_volts == 5.0
    with rig:
        a = time.perf_counter()
        y0 = rig.read()
        b = time.perf_counter()
        assert y0.shape == (1,) and y0[0] == pytest.approx(5.0, abs=0.05)
        time.sleep(0.02)
        c = time.perf_counter()
        rig.read()
        d = time.perf_counter()
        # the model caught up with the wall clock (rounded to whole periods), holding the
        # last command
        assert int((c - b) / DT + 0.5) <= rig.steps <= int((d - a) / DT + 0.5) + 1
        assert rig.steps >= 19


@pytest.mark.parametrize("profile", ["step", "speed", "multi-speed"])
def test_run_profile_with_and_without_disturbance_matches_simulation(profile):
    """What the reproduce study calls: a the pneumatic thesis' section 5.7 experiment on the virtual
    rig, each agreeing exactly with its off-line simulation."""
    from servotune.controllers.pid import PID
    from servotune.hil.runner import profile_reference, run_profile

    pid = PID(1.5, 4.7568, 0.00062219, dt=DT, umin=-5, umax=5)
    t, r = profile_reference(profile, 2.5, DT)
    for dist in (None, "step:0.5@1.5"):
        res = run_profile(pid, profile, duration=2.5, disturbance=dist, seed=4)
        assert res.exit_reason == "completed" and res.samples == t.size
        np.testing.assert_array_equal(res.r, r)
        cols = {"t": res.t, "r": res.r, "y": res.y, "u": res.u, "d": res.d}
        cmp = compare(cols, pid, "virtual", seed=4,
                      rig_kw={"position": res.info["rig_position_m"]})
        assert cmp.max_abs_dy == 0.0
        assert res.y[0] == pytest.approx(r[0], abs=0.01)  # the piston starts on the profile
    with pytest.raises(ValueError, match="profile"):
        run_profile(pid, "zigzag", duration=1.0)
    with pytest.raises(ValueError, match="fast"):
        run_profile(pid, "step", rig="udp://127.0.0.1:9", duration=1.0)


def test_cascade_and_lti_controllers_run_unchanged_and_match_simulation():
    """Any Controller runs in the loop as verified off-line: CascadePID (the pneumatic thesis' Table
    5.6 gains) and an LTIController built from a discretized PI."""
    import control as ct

    from servotune.controllers.lti import LTIController
    from servotune.controllers.pid import PID, CascadePID
    from servotune.models.pneumatic import RIG_CALIBRATION, PneumaticRig
    from servotune.sim.loop import simulate

    n = 1001
    r = np.where(np.arange(n) >= 50, 5.5, 5.0)
    cascade = CascadePID(PID(37.993, 7.993, 0.03777, dt=DT, umin=-20, umax=20),
                         PID(0.321653, 0.5442, 5.9563e-4, dt=DT, umin=-5, umax=5), nv=200.0)
    lti = LTIController.from_system(ct.tf([2.0, 4.0], [1.0, 0.0]), DT)
    for ctrl in (cascade, lti):
        # the Table 5.6 cascade bangs its inner loop between the valve's rails at this
        # step (chatter, hil.safety): off here, this test is about the arithmetic
        res = run(ctrl, VirtualRig(mode="lockstep", seed=2), r,
                  safety=SafetyConfig(max_reversals=0))
        sim = simulate(ctrl, DeviationPlant(PneumaticRig(seed=2), RIG_CALIBRATION), r,
                       umin=-5, umax=5)
        assert res.exit_reason == "completed", res.fault
        np.testing.assert_allclose(res.y, sim.y, rtol=0, atol=1e-12)
        np.testing.assert_allclose(res.v - 5.0, np.clip(sim.u, -5, 5), rtol=0, atol=1e-12)
