"""PID.set_gains with the filter coefficient and the set-point weights (the workbench edits
all six while the loop runs): the next output continues the last one."""

from __future__ import annotations

import numpy as np
import pytest

from servotune.controllers.pid import PID


def _run(pid, n=200, seed=3):
    rng = np.random.default_rng(seed)
    r = 2.0
    for k in range(n):
        y = 1.5 + 0.3 * np.sin(k / 20) + 0.01 * rng.normal()
        u = pid.step(r, y)
    return r, y, u


@pytest.mark.parametrize("change", [{"b": 0.4}, {"c": 0.0}, {"n": 50.0}, {"kp": 2.0, "b": 0.7,
                                    "c": 0.5, "n": 200.0, "kd": 0.02}])
def test_same_sample_after_the_change_continues_the_output(change):
    pid = PID(1.2, 3.0, 0.01, dt=0.001, n=100.0)
    r, y, u = _run(pid)
    d_old, kd_old = pid.d_state, pid.kd
    pid.set_gains(**change)
    for key, val in change.items():
        assert getattr(pid, key) == val
    # the same sample again: P and the derivative input unchanged, so only the integral
    # increment and the filter's own decay move the output (independent of the change)
    d_new = d_old * pid.kd / kd_old
    alpha = 1.0 / (1.0 + pid.n * pid.dt)
    expected = u + pid.ki * pid.dt * (r - y) + (alpha - 1.0) * d_new
    assert pid.peek(r, y) == pytest.approx(expected, abs=1e-12)


def test_bad_live_gains_are_refused_and_change_nothing():
    pid = PID(1.0, 1.0, 0.0, dt=0.001, derivative="measurement")
    _run(pid, 20)
    before = pid.to_dict()
    with pytest.raises(ValueError, match="c"):
        pid.set_gains(c=1.0)
    with pytest.raises(ValueError, match="n"):
        pid.set_gains(n=-5.0)
    assert pid.to_dict() == before
