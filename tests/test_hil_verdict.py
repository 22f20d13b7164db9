"""Run verdict warnings (hil.verdict) on synthetic signals with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from servotune.hil.verdict import (
    find_oscillations,
    miss_warning,
    rail_time,
    run_warnings,
)

DT = 0.001


def _step_run(e_after, t_end=3.0, t_step=0.5, noise=0.002, seed=0):
    """r: 5 -> 6 at t_step; y reaches r in 50 ms, then e = e_after(t - t_step - 0.05)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(t_end / DT)) + 1) * DT
    r = np.where(t < t_step, 5.0, 6.0)
    tau = t - t_step
    e = np.where(tau < 0, 0.0, np.where(tau < 0.05, 1.0 - tau / 0.05, 0.0))
    after = tau >= 0.05
    e[after] = e_after(tau[after] - 0.05)
    y = r - e + rng.normal(scale=noise, size=t.size)
    return t, r, y


def stick_slip(tt):
    # the rig's limit cycle: e sticks at +0.08, slips to -0.06, sticks, ... period 0.4 s
    return np.where(np.floor(tt / 0.2) % 2 == 0, -0.06, 0.08)


def test_stick_slip_limit_cycle_is_found_with_its_amplitude_and_frequency():
    t, r, y = _step_run(stick_slip)
    (o,) = find_oscillations(t, r, y)
    assert o.reference == 6.0
    assert o.amplitude == pytest.approx(0.07, abs=0.006)  # +/- (noise, 3 sigma)
    assert o.frequency == pytest.approx(2.5, rel=0.02)
    assert o.half_cycles == pytest.approx(2 * 2.5 * (3.0 - 0.55 - 0.2), abs=1)
    assert o.t_start == pytest.approx(0.55, abs=0.002)  # its first switch (to -0.06)
    (w,) = run_warnings(t, r, y, np.full(t.size, 5.0), t.size, 0, 0.0, 10.0, unit="cm")
    assert w.startswith("sustained oscillation of e after settling at r = 6 cm: +/-0.07")


def test_sinusoidal_limit_cycle_is_found():
    t, r, y = _step_run(lambda tt: 0.05 * np.sin(2 * np.pi * 3.0 * tt))
    (o,) = find_oscillations(t, r, y)
    assert o.frequency == pytest.approx(3.0, rel=0.03)
    assert o.amplitude == pytest.approx(0.05, abs=0.006)


def test_damped_ring_down_and_settled_responses_are_not_oscillations():
    # zeta = 0.2 at 3 Hz from 0.3 cm: below 0.02 cm within ~0.6 s of a 2.5 s segment
    wd = 2 * np.pi * 3.0
    ring = lambda tt: 0.3 * np.exp(-0.2 * wd * tt) * np.cos(wd * tt)  # noqa: E731
    t, r, y = _step_run(ring)
    assert find_oscillations(t, r, y) == []
    t, r, y = _step_run(lambda tt: 0.0 * tt)  # settles at once
    assert find_oscillations(t, r, y) == []
    # a swing that stays inside the band (0.01 < 0.02) is not an oscillation
    t, r, y = _step_run(lambda tt: 0.01 * np.sin(2 * np.pi * 3.0 * tt))
    assert find_oscillations(t, r, y) == []


def test_noise_alone_never_counts():
    # 0.01 cm sensor noise (5x the rig's): the threshold rises with it
    t, r, y = _step_run(lambda tt: 0.0 * tt, noise=0.01, seed=3)
    assert find_oscillations(t, r, y) == []


def test_only_constant_reference_segments_are_analysed():
    t = np.arange(3001) * DT
    r = 1.0 + 2.0 * t  # a ramp: the sawtooth of e while moving is not "after settling"
    y = r - stick_slip(t)
    assert find_oscillations(t, r, y) == []
    # a short dwell is skipped (min_segment)
    r = np.where(t < 2.9, 1.0 + 2.0 * t, 6.8)
    assert find_oscillations(t, r, r - stick_slip(t)) == []


def test_lost_samples_are_ignored():
    t, r, y = _step_run(stick_slip)
    y[::7] = np.nan
    assert len(find_oscillations(t, r, y)) == 1


def test_miss_warning_threshold():
    assert miss_warning(1000, 0) is None
    assert miss_warning(995, 5) is None  # exactly 0.5 %
    w = miss_warning(963, 37)
    assert w.startswith("deadline misses 37 of 1000 ticks (3.70 % > 0.5 %)")
    assert miss_warning(963, 37, limit=0.05) is None


def test_rail_time_counts_ticks_and_longest_stretch():
    v = np.full(1000, 5.0)
    v[100:150] = 10.0
    v[300:320] = 0.0
    v[500:530] = 9.995  # within the 0.01 V band
    rt = rail_time(v, 0.0, 10.0, DT)
    assert rt.fraction == pytest.approx(0.1) and rt.seconds == pytest.approx(0.1)
    assert rt.longest == pytest.approx(0.05)
    # the safe rail (a one-sided actuator resting at 0 V) does not count
    assert rail_time(v, 0.0, 10.0, DT, safe=0.0).fraction == pytest.approx(0.08)
    assert rail_time(np.empty(0), 0.0, 10.0, DT).fraction == 0.0


def test_run_warnings_order_and_clean_run():
    t, r, y = _step_run(lambda tt: 0.0 * tt)
    v = np.full(t.size, 5.0)
    assert run_warnings(t, r, y, v, t.size, 0, 0.0, 10.0) == []
    t, r, y = _step_run(stick_slip)
    v[:400] = 10.0  # 13 % of the run
    ws = run_warnings(t, r, y, v, t.size, 100, 0.0, 10.0, unit="cm")
    assert [w.split()[0] for w in ws] == ["deadline", "sustained", "valve"]
    assert "for 13.3 % of the run (0.4 s, longest 0.4 s; > 5 %)" in ws[2]


def test_bad_arrays_are_refused():
    with pytest.raises(ValueError, match="t, r, y"):
        find_oscillations(np.zeros(3), np.zeros(4), np.zeros(3))


def test_the_virtual_rigs_stick_slip_under_the_tuned_pid_is_found():
    # the reproduce study's step run (its PID, the virtual rig, lockstep): the +/-0.07 cm
    # limit cycle of the thesis' rig model
    from servotune.controllers import PID
    from servotune.hil.io.virtual import VirtualRig
    from servotune.hil.runner import profile_reference, run

    _, r = profile_reference("step", 2.0, DT)
    rig = VirtualRig(dt=DT, mode="lockstep", seed=0, position=float(r[0]) / 100.0)
    res = run(PID(kp=1.71, ki=1.14, kd=0.0231, umin=-5.0, umax=5.0, dt=DT), rig, r,
              duration=2.0)
    assert res.exit_reason == "completed"
    (o,) = find_oscillations(res.t, res.r, res.y)
    assert 0.04 < o.amplitude < 0.15 and 1.0 < o.frequency < 5.0
