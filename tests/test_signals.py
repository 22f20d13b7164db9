"""Reference profiles and disturbances (signals.py additions)."""

import numpy as np
import pytest

from servotune import signals as sg

DT = 0.001


def test_trapezoid_kinematics():
    t = sg.time_vector(3.0, DT)
    x = sg.trapezoid(t, 1.0, 7.0, v_max=5.0, a_max=50.0, t0=0.5)
    v = np.diff(x) / DT
    a = np.diff(v) / DT
    assert x[0] == 1.0 and x[-1] == pytest.approx(7.0)
    assert np.max(v) == pytest.approx(5.0, rel=1e-3)
    assert np.max(np.abs(a)) <= 50.0 * 1.05
    # move time = 2 ta + (d - a ta^2) / v with ta = v/a
    moving = t[1:][np.abs(v) > 1e-9]
    assert moving[-1] - moving[0] == pytest.approx(0.2 + (6 - 0.5) / 5, abs=2 * DT)
    tri = sg.trapezoid(t, 5.0, 4.9, v_max=5.0, a_max=50.0)
    assert tri[-1] == pytest.approx(4.9) and np.max(np.abs(np.diff(tri) / DT)) < 5.0


def test_named_references_and_stroke():
    for name in sg.REFERENCES:
        t, r = sg.reference(name, 4.0, DT)
        assert t.shape == r.shape and t[1] - t[0] == pytest.approx(DT)
        assert np.all((r >= 0) & (r <= sg.STROKE_CM))
    _, r = sg.reference("step", 1.0, DT)
    assert np.all(r == 1.0)
    _, r = sg.reference("multi-speed", 6.0, DT)
    assert r[0] == 1.0 and r[-1] == pytest.approx(2.0)
    assert np.max(np.abs(np.diff(r))) / DT == pytest.approx(8.0, rel=1e-3)
    with pytest.raises(ValueError, match="reference"):
        sg.reference("sine", 1.0, DT)
    with pytest.raises(ValueError, match="reference 'step'"):
        sg.reference("step", 1.0, DT, bogus=1)
    with pytest.raises(ValueError, match="end"):
        sg.speed_profile(np.arange(10) * DT, end=12.0)
    with pytest.raises(ValueError, match="speeds"):
        sg.multi_speed_profile(np.arange(10) * DT, speeds=(1.0,))


def test_load_step():
    t = sg.time_vector(2.0, DT)
    d = sg.load_step(t, 0.5, t0=1.0, duration=0.5)
    assert d[t < 1.0].max() == 0 and np.all(d[(t >= 1.0) & (t < 1.5 - DT / 2)] == 0.5)
    assert d[-1] == 0
    with pytest.raises(ValueError, match="duration"):
        sg.load_step(t, 0.5, duration=0)


def test_negative_seed_and_nan_t0_are_named():
    import numpy as np
    import pytest

    from servotune import signals

    with pytest.raises(ValueError, match="seed: expected an integer >= 0, got -1"):
        signals.prbs(10, seed=-1)
    with pytest.raises(ValueError, match="seed: expected an integer >= 0, got -2"):
        signals.random_steps(100, seed=-2)
    with pytest.raises(ValueError, match="t0: expected a finite number, got nan"):
        signals.load_step(np.arange(10) * 0.1, 0.5, float("nan"))
