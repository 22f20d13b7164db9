"""The saturation / chatter monitor of the safety layer (SafetyMonitor.check_command)."""

from __future__ import annotations

import numpy as np
import pytest

from servotune.controllers import PID
from servotune.hil.io.base import Calibration
from servotune.hil.io.virtual import VirtualRig
from servotune.hil.runner import profile_reference, run
from servotune.hil.safety import SafetyConfig, SafetyMonitor

DT = 0.001
CAL = Calibration(gain=1.0, offset=0.0, v_min=0.0, v_max=10.0, unit="cm")
# the PID `servotune reproduce pneumatic --quick` tunes (seed 0), rounded
REPRO_PID = dict(kp=1.71, ki=1.14, kd=0.0231, umin=-5.0, umax=5.0)


def monitor(**kw) -> SafetyMonitor:
    return SafetyMonitor(SafetyConfig(**kw), CAL, DT, 5.0)


def first_fault(mon: SafetyMonitor, v: np.ndarray):
    for k, vk in enumerate(v):
        f = mon.check_command(k * DT, float(vk))
        if f is not None:
            return f
    return None


def test_command_on_a_rail_longer_than_rail_time_is_saturation():
    mon = monitor(rail_time=0.5)
    v = np.full(2000, 10.0)
    f = first_fault(mon, v)
    assert f.name == "saturation" and f.time == pytest.approx(0.501)
    assert "10 V rail" in f.detail and "0.5 s" in f.detail
    # the low rail too, and within rail_band of it counts
    f = first_fault(monitor(rail_time=0.5, rail_band=0.05), np.full(2000, 0.04))
    assert f.name == "saturation" and "0 V rail" in f.detail


def test_leaving_the_rail_restarts_the_clock():
    # 0.4 s on, one tick off the rail, 0.4 s on: never 0.5 s in one go
    v = np.r_[np.full(400, 10.0), 9.0, np.full(400, 10.0), np.full(400, 5.0)]
    assert first_fault(monitor(rail_time=0.5), v) is None


def test_rail_at_the_safe_value_does_not_count():
    # a one-sided actuator whose safe (off) state is v_min sits there legitimately
    mon = SafetyMonitor(SafetyConfig(rail_time=0.1), CAL, DT, 0.0)
    assert first_fault(mon, np.full(1000, 0.0)) is None
    assert first_fault(mon, np.full(1000, 10.0)).name == "saturation"


def test_more_than_max_reversals_per_second_is_chatter():
    # square wave between the rails, 12 reversals per second (half-period 1/12 s)
    t = np.arange(3000) * DT
    v = np.where(np.floor(t * 12) % 2 == 0, 10.0, 0.0)
    f = first_fault(monitor(max_reversals=10), v)
    assert f.name == "chatter" and "11 rail-to-rail reversals" in f.detail
    assert f.time == pytest.approx(11 / 12, abs=2e-3)
    # 8 per second is allowed
    v = np.where(np.floor(t * 8) % 2 == 0, 10.0, 0.0)
    assert first_fault(monitor(max_reversals=10), v) is None


def test_reversal_needs_the_opposite_rail():
    # touching the same rail again and again (with excursions between) is no reversal
    t = np.arange(3000) * DT
    v = np.where(np.floor(t * 40) % 2 == 0, 10.0, 5.0)
    assert first_fault(monitor(max_reversals=1, rail_time=0.0), v) is None
    # via the middle still counts when the other rail is reached
    v = np.tile(np.r_[np.full(10, 10.0), np.full(10, 5.0), np.full(10, 0.0)], 10)
    assert first_fault(monitor(max_reversals=3), v).name == "chatter"


def test_zero_disables_each_check():
    t = np.arange(3000) * DT
    v = np.where(np.floor(t * 50) % 2 == 0, 10.0, 0.0)
    assert first_fault(monitor(max_reversals=0), v) is None
    assert first_fault(monitor(rail_time=0.0), np.full(5000, 10.0)) is None


def test_reset_clears_the_state():
    mon = monitor(rail_time=0.5)
    assert first_fault(mon, np.full(450, 10.0)) is None
    mon.reset()
    assert first_fault(mon, np.full(450, 10.0)) is None


def test_config_fields_validate_and_round_trip():
    cfg = SafetyConfig()
    assert (cfg.rail_time, cfg.max_reversals, cfg.rail_band) == (2.0, 10, 0.01)
    assert SafetyConfig.from_dict(cfg.to_dict()) == cfg
    assert SafetyConfig.from_dict({"rail_time": 1.5}).rail_time == 1.5
    with pytest.raises(ValueError, match="rail_time"):
        SafetyConfig(rail_time=-1)
    with pytest.raises(ValueError, match="max_reversals"):
        SafetyConfig(max_reversals=-1)
    with pytest.raises(ValueError, match="max_reversals"):
        SafetyConfig.from_dict({"max_reversals": 2.5})
    with pytest.raises(ValueError, match="rail_band"):
        SafetyConfig(rail_band=5.0)
    with pytest.raises(ValueError, match="rail_time"):
        SafetyConfig.from_dict({"rail_time": "long"})


def _virtual_run(kp: float, profile: str, duration: float):
    pid = PID(**{**REPRO_PID, "kp": kp}, dt=DT)
    if kp > 100:  # the absurd gain set by mistake: no output limit either
        pid = PID(kp=kp, ki=REPRO_PID["ki"], kd=REPRO_PID["kd"], dt=DT)
    _, r = profile_reference(profile, duration, DT)
    rig = VirtualRig(dt=DT, mode="lockstep", seed=0, position=float(r[0]) / 100.0)
    return run(pid, rig, r, rate_hz=1000.0, duration=duration,
               safety=SafetyConfig(y_min=None, y_max=None))


def test_absurd_gain_on_the_virtual_rig_trips_chatter_quickly():
    res = _virtual_run(1e6, "step", 1.0)
    # the loop engine calls check_command every tick: the run itself stops on chatter,
    # through the safe state, exit 3
    assert res.fault is not None and res.fault.name == "chatter" and res.fault.time < 0.5
    assert res.exit_code == 3
    # and the monitor replayed on the commands written (all before the fault) agrees that
    # the fault came on the very next rail reversal
    f = first_fault(SafetyMonitor(SafetyConfig(), CAL, DT, 5.0), res.v)
    assert f is None


@pytest.mark.parametrize("profile", ["step", "multi-speed"])
def test_tuned_pid_runs_do_not_trip(profile):
    res = _virtual_run(REPRO_PID["kp"], profile, 4.0)
    assert res.exit_reason == "completed"
    assert first_fault(SafetyMonitor(SafetyConfig(), CAL, DT, 5.0), res.v) is None
