"""Every safety path of the HIL runner, fired by fault injection."""

from __future__ import annotations

import json
import math
import signal
import time

import numpy as np
import pytest

from servotune.hil.clock import SimulatedClock, Tick
from servotune.hil.io.base import Calibration, LinkLost
from servotune.hil.io.virtual import VirtualRig
from servotune.hil.log import read_log
from servotune.hil.runner import run
from servotune.hil.safety import FAULT_NAMES, Fault, SafetyConfig, SafetyMonitor

DT = 0.001
CAL = Calibration(gain=1.0, offset=0.0, v_min=0.0, v_max=10.0, unit="cm")
NO_LIMITS = SafetyConfig(y_min=None, y_max=None, frozen_time=0.0)


class Integrator:
    """y+ = y + 0.002 (v - 5): a stand-in cylinder that moves while the valve is open."""

    def reset(self):
        self.y = 5.0
        return self.y

    def step(self, v, dt):
        self.y += 0.002 * (v - 5.0)
        return self.y


class P:
    dt = DT

    def __init__(self, kp=2.0, hook=None):
        self.kp, self.hook, self.k = kp, hook, 0

    def reset(self):
        self.k = 0

    def step(self, r, y):
        if self.hook:
            self.hook(self.k)
        self.k += 1
        return self.kp * (r - y)

    def to_dict(self):
        return {"type": "p", "kp": self.kp}


class FaultyIO:
    """Wraps a lockstep virtual rig; injects one fault from read number ``at`` on and
    records every call so the tests can check what reached the valve and in which order."""

    def __init__(self, kind=None, at=100, count=10**9, plant=None):
        self.inner = VirtualRig(plant or Integrator(), CAL, mode="lockstep")
        self.lockstep = True
        self.calibration = CAL
        self.safe_volts = 5.0
        self.kind, self.at, self.count = kind, at, count
        self.reads = 0
        self.calls: list[tuple] = []
        self._frozen = None

    def open(self):
        self.calls.append(("open",))
        self.inner.open()

    def read(self):
        k = self.reads
        self.reads += 1
        y = self.inner.read()
        if self.kind and self.at <= k < self.at + self.count:
            if self.kind == "nan":
                return np.array([math.nan])
            if self.kind == "range":
                return np.array([11.5])  # 11.5 V: beyond the calibrated 0-10 V
            if self.kind == "frozen":
                if self._frozen is None:
                    self._frozen = y.copy()
                return self._frozen.copy()
            if self.kind == "lost":
                raise LinkLost("no reply from rig (injected)")
            if self.kind == "boom":
                raise RuntimeError("driver crashed (injected)")
        return y

    def write(self, v):
        self.calls.append(("write", float(v)))
        if self.kind == "write_lost" and self.reads > self.at:
            raise LinkLost("send failed (injected)")
        self.inner.write(v)

    def safe_state(self):
        self.calls.append(("safe",))
        self.inner.safe_state()

    def close(self):
        self.calls.append(("close",))
        self.inner.close()

    @property
    def writes(self):
        return [c[1] for c in self.calls if c[0] == "write"]


def _assert_safe_exit(io, res, name, tmp_path=None):
    assert res.fault is not None and res.fault.name == name, res.fault
    assert res.exit_reason == "fault" and res.exit_code == 3
    # the last two things that happened to the rig: safe state, then close
    assert io.calls[-2:] == [("safe",), ("close",)]
    assert io.inner._v == 5.0  # valve centre
    if tmp_path is not None:
        s = json.loads((tmp_path / "run.summary.json").read_text())
        assert s["fault"]["name"] == name and s["exit_code"] == 3
        assert s["fault"]["time"] == pytest.approx(res.fault.time)
        log = read_log(tmp_path / "run.csv")
        # everything up to the fault was flushed, then the safe-state write (marked)
        assert log["t"].size == res.samples + 1 and np.all(log["safe"][:-1] == 0)
        assert log["safe"][-1] == 1 and log["v"][-1] == 5.0
        assert log["t"][-1] == pytest.approx(res.fault.time)


def test_sensor_nan_fires_and_stops_before_any_write(tmp_path):
    io = FaultyIO("nan", at=100)
    res = run(P(), io, np.full(1000, 6.0), safety=NO_LIMITS, log=tmp_path / "run.csv")
    _assert_safe_exit(io, res, "sensor_nan", tmp_path)
    assert res.samples == 100 and len(io.writes) == 100
    assert res.fault.time == pytest.approx(0.1)


def test_sensor_out_of_calibrated_range(tmp_path):
    io = FaultyIO("range", at=50)
    res = run(P(), io, np.full(1000, 6.0), safety=NO_LIMITS, log=tmp_path / "run.csv")
    _assert_safe_exit(io, res, "sensor_range", tmp_path)
    assert "11.5" in res.fault.detail and res.samples == 50


def test_position_soft_limit():
    io = FaultyIO()
    cfg = SafetyConfig(y_min=1.0, y_max=7.0, frozen_time=0.0)
    res = run(P(kp=3.0), io, np.full(3000, 9.0), safety=cfg)
    _assert_safe_exit(io, res, "soft_limit", None)
    assert res.y.max() <= 7.0 and "above" in res.fault.detail
    io = FaultyIO()
    res = run(P(kp=3.0), io, np.full(3000, 0.0), safety=cfg)
    _assert_safe_exit(io, res, "soft_limit", None)
    assert "below" in res.fault.detail


def test_frozen_sensor_with_open_valve_fires_after_frozen_time():
    cfg = SafetyConfig(y_min=None, y_max=None, frozen_time=0.05, open_band=0.5)
    io = FaultyIO("frozen", at=100)
    res = run(P(kp=2.0), io, np.full(2000, 8.0), safety=cfg)  # valve wide open
    _assert_safe_exit(io, res, "sensor_frozen", None)
    # frozen from read 100 on, tripped after 50 identical samples
    assert res.fault.time == pytest.approx(0.1 + 0.05, abs=2e-3)


def test_frozen_sensor_with_closed_valve_is_not_a_fault():
    cfg = SafetyConfig(y_min=None, y_max=None, frozen_time=0.05, open_band=0.5)
    io = FaultyIO("frozen", at=10)
    res = run(P(kp=2.0), io, np.full(500, 5.0), safety=cfg)  # at set point: valve centred
    assert res.exit_reason == "completed" and res.fault is None


def test_link_silent_within_link_timeout_is_ridden_through():
    io = FaultyIO("lost", at=100, count=40)  # 40 ms < the default 50 ms link timeout
    res = run(P(), io, np.full(300, 6.0), safety=NO_LIMITS)
    assert res.exit_reason == "completed" and res.samples == 300
    assert np.isnan(res.y[100:140]).all() and np.isfinite(res.y[140:]).all()
    # the command is held (not recomputed) while no sample arrives
    np.testing.assert_allclose(res.v[100:140], res.v[99])


def test_link_silent_for_longer_than_link_timeout_stops(tmp_path):
    io = FaultyIO("lost", at=100, count=200)
    res = run(P(), io, np.full(300, 6.0), safety=NO_LIMITS, log=tmp_path / "run.csv")
    _assert_safe_exit(io, res, "link_lost", tmp_path)
    assert res.fault.time == pytest.approx(0.150)  # 51 silent periods > 50 ms
    assert "no reply" in res.fault.detail and "51 periods; link timeout 50 ms" in \
        res.fault.detail


@pytest.mark.parametrize("safety, t_fault, periods", [
    ({"link_timeout": 0.005}, 0.105, 6),
    ({"link_lost_periods": 3}, 0.103, 4),  # the older form, in periods
])
def test_link_timeout_is_configurable(safety, t_fault, periods):
    io = FaultyIO("lost", at=100, count=200)
    res = run(P(), io, np.full(300, 6.0), safety={**NO_LIMITS.to_dict(), **safety})
    assert res.fault.name == "link_lost" and res.fault.time == pytest.approx(t_fault)
    assert f"{periods} periods" in res.fault.detail
    with pytest.raises(ValueError, match="link_timeout: expected a positive number"):
        SafetyConfig(link_timeout=0.0)


def test_monitor_counts_held_periods_and_the_longest_gap():
    from servotune.hil.safety import SafetyMonitor

    mon = SafetyMonitor(SafetyConfig(), Calibration(), 0.001, 5.0)
    for k in range(10):
        assert mon.check_link_lost(0.2 + 0.001 * k, LinkLost("x")) is None
    mon.link_ok()
    assert mon.check_link_lost(0.5, LinkLost("x")) is None
    assert mon.link_held == 11 and mon.link_longest == pytest.approx(0.010)


def test_link_lost_on_write_stops():
    io = FaultyIO("write_lost", at=20)
    res = run(P(), io, np.full(300, 6.0), safety=NO_LIMITS)
    _assert_safe_exit(io, res, "link_lost", None)


def test_backend_exception_goes_safe_and_is_recorded():
    io = FaultyIO("boom", at=30)
    res = run(P(), io, np.full(300, 6.0), safety=NO_LIMITS)
    _assert_safe_exit(io, res, "backend", None)
    assert "RuntimeError: driver crashed" in res.fault.detail


class MissClock(SimulatedClock):
    """Simulated clock that reports ``missed`` skipped deadlines at ticks in ``at``."""

    def __init__(self, period, at, missed):
        super().__init__(period)
        self.at, self.missed = set(at), missed

    def wait(self):
        tick = super().wait()
        if tick.index in self.at:
            self._next += self.missed
            k = tick.index + self.missed
            return Tick(k, k * self.period, 0.0, self.missed)
        return tick


def test_consecutive_overruns_fire_but_isolated_ones_do_not():
    cfg = SafetyConfig(y_min=None, y_max=None, frozen_time=0.0, max_missed=5)
    io = FaultyIO()
    res = run(P(), io, np.full(400, 6.0), safety=cfg, clock=MissClock(DT, [50, 150], 2))
    assert res.exit_reason == "completed" and res.missed == 4
    assert res.samples == 396
    io = FaultyIO()
    res = run(P(), io, np.full(400, 6.0), safety=cfg,
              clock=MissClock(DT, [50, 53, 56], 2))  # 2 + 2 + 2 in a row
    _assert_safe_exit(io, res, "overrun", None)
    assert "6 consecutive" in res.fault.detail


def test_real_overrun_on_the_wall_clock():
    """A controller that stalls 15 ms once, on the real Ticker: 14+ deadlines missed."""
    def stall(k):
        if k == 20:
            time.sleep(0.015)

    io = VirtualRig(Integrator(), CAL, mode="realtime")
    res = run(P(hook=stall), io, np.full(200, 5.0), safety=NO_LIMITS)
    assert res.fault is not None and res.fault.name == "overrun"
    # tick 20 at the latest (an overloaded machine may trip it earlier, which is correct)
    assert res.missed >= 10 and res.samples <= 21


@pytest.mark.parametrize("sig,reason,code", [(signal.SIGINT, "interrupt", 130),
                                             (signal.SIGTERM, "terminate", 143)])
def test_signals_go_safe_flush_log_and_write_summary(tmp_path, sig, reason, code):
    def raise_at(k):
        if k == 250:
            signal.raise_signal(sig)

    old = signal.getsignal(sig)
    io = FaultyIO()
    res = run(P(hook=raise_at), io, np.full(1000, 6.0), safety=NO_LIMITS,
              log=tmp_path / "run.csv")
    assert signal.getsignal(sig) == old  # handlers restored
    assert res.exit_reason == reason and res.exit_code == code
    assert res.fault.name == reason and res.samples == 251
    assert io.calls[-2:] == [("safe",), ("close",)]
    s = json.loads((tmp_path / "run.summary.json").read_text())
    assert s["exit_reason"] == reason and s["exit_code"] == code
    log = read_log(tmp_path / "run.csv")
    assert log["t"].size == 252 and log["safe"][-1] == 1 and log["v"][-1] == 5.0


def test_keyboard_interrupt_without_handlers():
    def ctrl_c(k):
        if k == 10:
            raise KeyboardInterrupt

    io = FaultyIO()
    res = run(P(hook=ctrl_c), io, np.full(100, 6.0), safety=NO_LIMITS, handle_signals=False)
    assert res.exit_reason == "interrupt" and io.calls[-2:] == [("safe",), ("close",)]


def test_controller_exception_and_non_finite_output():
    def boom(k):
        if k == 5:
            raise ZeroDivisionError("gain schedule")

    io = FaultyIO()
    res = run(P(hook=boom), io, np.full(100, 6.0), safety=NO_LIMITS)
    _assert_safe_exit(io, res, "controller", None)
    assert "ZeroDivisionError" in res.fault.detail
    io = FaultyIO()
    res = run(P(kp=math.inf), io, np.full(100, 6.0), safety=NO_LIMITS)
    _assert_safe_exit(io, res, "controller", None)
    assert "non-finite" in res.fault.detail and len(io.writes) == 0


def test_output_is_clamped_to_valve_range():
    io = FaultyIO()
    res = run(P(kp=100.0), io, np.full(200, 9.0), safety=NO_LIMITS)
    assert max(io.writes) == 10.0 and res.clamped > 0
    io = FaultyIO()
    res = run(P(kp=100.0), io, np.full(200, 1.0), safety=NO_LIMITS)
    assert min(io.writes) == 0.0
    assert all(0.0 <= w <= 10.0 for w in io.writes)


def test_every_fault_name_is_exercised_above():
    tested = {"link_lost", "overrun", "sensor_nan", "sensor_range", "soft_limit",
              "sensor_frozen", "controller", "interrupt", "terminate", "backend",
              "saturation", "chatter",  # tests/test_hil_saturation.py
              "log"}  # tests/test_hil_engine.py (a full disk)
    assert set(FAULT_NAMES) == tested


def test_safety_config_validation():
    with pytest.raises(ValueError, match="v_max"):
        SafetyConfig(v_min=5, v_max=5)
    with pytest.raises(ValueError, match="y_max"):
        SafetyConfig(y_min=3, y_max=2)
    with pytest.raises(ValueError, match="max_missed"):
        SafetyConfig(max_missed=0)
    with pytest.raises(ValueError, match="frozen_time"):
        SafetyConfig(frozen_time=-1)
    with pytest.raises(ValueError, match="safe_volts"):
        SafetyMonitor(SafetyConfig(v_min=0, v_max=4), CAL, DT, 5.0)
    cfg = SafetyConfig(y_min=None)
    assert SafetyConfig.from_dict(cfg.to_dict()) == cfg
    f = Fault("overrun", 1.5, "x")
    assert str(f) == "overrun at t = 1.5000 s: x" and f.to_dict()["time"] == 1.5
