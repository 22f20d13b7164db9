"""The loop engine: command channel at tick boundaries, bumpless changes, E-stop latch,
observer isolation, the log fault, open-ended runs, the final safe-state sample."""

from __future__ import annotations

import errno
import json
import math
import threading

import numpy as np
import pytest

from servotune.controllers.lti import LTIController
from servotune.controllers.pid import PID, CascadePID
from servotune.hil.engine import (
    ArrayRecorder,
    CommandChannel,
    Engine,
    EStop,
    LogObserver,
    Reset,
    SetGains,
    SetPoint,
    StartProfile,
    Stop,
    StopProfile,
    SwapController,
)
from servotune.hil.io.base import Calibration, LinkLost
from servotune.hil.io.virtual import VirtualRig
from servotune.hil.log import read_log
from servotune.hil.runner import run
from servotune.hil.safety import SafetyConfig

DT = 0.001
CAL = Calibration(gain=1.0, offset=0.0, v_min=-100.0, v_max=100.0, unit="cm")
OPEN = SafetyConfig(y_min=None, y_max=None, frozen_time=0.0)


class Integrator:
    """y' = 2 (v - 5): a cylinder-like integrating rig in volts (exact in lockstep)."""

    def __init__(self, y0: float = 5.0) -> None:
        self.y0 = y0

    def reset(self) -> float:
        self.y = self.y0
        return self.y

    def step(self, v: float, dt: float) -> float:
        self.y += 2.0 * (v - 5.0) * dt
        return self.y


def rig(y0: float = 5.0) -> VirtualRig:
    return VirtualRig(Integrator(y0), CAL, mode="lockstep")


class Samples:
    """Keeps every sample; puts ``commands[k]`` on the channel during tick ``k``."""

    def __init__(self, channel: CommandChannel | None = None, commands=None) -> None:
        self.channel = channel
        self.commands = dict(commands or {})
        self.s = []
        self.stopped = None

    def on_start(self, info) -> None:
        self.info = info

    def on_tick(self, s) -> None:
        self.s.append(s)
        cmd = self.commands.get(s.k)
        if cmd is not None and not s.safe:
            self.channel.put(cmd)

    def on_stop(self, end) -> None:
        self.stopped = end

    def col(self, name: str) -> np.ndarray:
        return np.array([getattr(s, name) for s in self.s if not s.safe])

    def ticks(self):
        return [s for s in self.s if not s.safe]


def engine_with(commands: dict, controller=None, reference=None, n=None, **kw):
    ch = CommandChannel()
    obs = Samples(ch, commands)
    pid = controller or PID(1.0, 2.0, dt=DT)
    ref = np.full(n or 600, 5.5) if reference is None else reference
    eng = Engine(pid, rig(), ref, safety=OPEN, observers=[obs], commands=ch, **kw)
    return eng, obs, ch


# ----------------------------------------------------------------------------------
# reference commands


def test_setpoint_applies_from_the_next_tick_and_holds():
    cmd = SetPoint(6.25)
    eng, obs, _ = engine_with({100: cmd})
    end = eng.run(ticks=400)
    assert end.exit_reason == "completed" and end.samples == 400
    assert cmd.wait(0) and cmd.applied_at == 101 and cmd.error is None
    r = obs.col("r")
    assert np.all(r[:101] == 5.5) and np.all(r[101:] == 6.25)
    modes = obs.col("mode")
    assert set(modes[:101]) == {"run"} and set(modes[101:]) == {"hold"}


def test_start_and_stop_profile():
    prof = StartProfile(t=np.array([0.0, 0.1]), r=np.array([5.0, 6.0]), name="ramp")
    stop = StopProfile()
    eng, obs, _ = engine_with({49: prof, 249: stop}, n=400)
    eng.run(ticks=400)
    assert prof.applied_at == 50 and stop.applied_at == 250
    r = obs.col("r")
    np.testing.assert_allclose(r[50:151], np.linspace(5.0, 6.0, 101), atol=1e-12)
    assert np.all(r[151:] == 6.0)  # the profile's last value is held
    modes = obs.col("mode")
    assert modes[50] == "profile" and modes[150] == "profile" and modes[151] == "hold"


def test_bad_reference_commands_are_refused_and_change_nothing():
    bad = SetPoint(math.nan)
    bad_prof = StartProfile(t=[0.0, 0.1, 0.05], r=[1.0, 2.0, 3.0])
    eng, obs, _ = engine_with({10: bad, 20: bad_prof})
    eng.run(ticks=100)
    assert bad.applied_at is None and "finite" in bad.error
    assert bad_prof.applied_at is None and "increase" in bad_prof.error
    assert np.all(obs.col("r") == 5.5)


# ----------------------------------------------------------------------------------
# gains and controller swaps: bumpless


def _ep(obs, k):
    s = obs.ticks()[k]
    return s.r - s.y


def test_set_gains_is_bumpless():
    pid = PID(1.0, 2.0, dt=DT)
    cmd = SetGains({"kp": 4.0, "ki": 3.0})
    eng, obs, _ = engine_with({299: cmd}, controller=pid)
    eng.run(ticks=600)
    k = cmd.applied_at
    assert k == 300 and (pid.kp, pid.ki) == (4.0, 3.0)
    u = obs.col("u")
    # the change of u at the switch is the new controller's action on the change of the
    # error (proportional) plus one integral increment: no jump by (kp_new - kp_old) e
    expected = 4.0 * (_ep(obs, k) - _ep(obs, k - 1)) + 3.0 * DT * _ep(obs, k)
    assert u[k] - u[k - 1] == pytest.approx(expected, abs=1e-12)
    jump = (4.0 - 1.0) * _ep(obs, k)  # what setting pid.kp directly would add
    assert abs(jump) > 100 * abs(u[k] - u[k - 1])


@pytest.mark.parametrize("gains,needle", [({"kq": 1.0}, "kq"), ({"kp": math.nan}, "finite"),
                                          ({"kp": True}, "finite"), ({}, "non-empty")])
def test_invalid_gains_are_refused_and_the_controller_is_unchanged(gains, needle):
    pid = PID(1.0, 2.0, dt=DT)
    cmd = SetGains(gains)
    eng, obs, _ = engine_with({50: cmd}, controller=pid)
    end = eng.run(ticks=200)
    assert end.exit_reason == "completed"
    assert cmd.applied_at is None and needle in cmd.error
    assert (pid.kp, pid.ki, pid.kd) == (1.0, 2.0, 0.0)


def test_set_gains_of_a_cascade():
    casc = CascadePID(PID(2.0, dt=DT, umin=-20, umax=20), PID(0.5, 1.0, dt=DT))
    ok, bad = SetGains({"outer_kp": 3.0, "inner_ki": 2.0}), SetGains({"middle_kp": 1.0})
    eng, obs, _ = engine_with({100: ok, 200: bad}, controller=casc)
    eng.run(ticks=300)
    assert ok.applied_at == 101 and casc.outer.kp == 3.0 and casc.inner.ki == 2.0
    assert bad.applied_at is None and "middle_kp" in bad.error


@pytest.mark.parametrize("kind", ["pid", "lti", "cascade"])
def test_swap_controller_is_bumpless(kind):
    import control as ct

    old = PID(1.0, 2.0, dt=DT)
    if kind == "pid":
        new = PID(3.0, 5.0, dt=DT)
        prop = 3.0
    elif kind == "lti":
        new = LTIController.from_system(ct.tf([3.0, 5.0], [1.0, 0.0]), dt=DT)  # PI, tustin
        prop = float(new.D[0, 0])
    else:
        new = CascadePID(PID(4.0, dt=DT), PID(0.2, 1.0, dt=DT))
        prop = None
    cmd = SwapController(new)
    eng, obs, _ = engine_with({299: cmd}, controller=old, n=700)
    end = eng.run(ticks=700)
    assert end.exit_reason == "completed" and cmd.applied_at == 300
    assert eng.controller is new
    u = obs.col("u")
    k = cmd.applied_at
    du = u[k] - u[k - 1]
    step_before = abs(u[k - 1] - u[k - 2])
    de = _ep(obs, k) - _ep(obs, k - 1)
    if prop is not None:
        # no step beyond the new controller's proportional action on the change of e
        assert abs(du) <= abs(prop * de) + 6.0 * DT * abs(_ep(obs, k)) + 1e-12
        assert abs(du) < 10 * step_before + 1e-3
        # a cold start of the new controller would have jumped to its P action on e
        assert abs(du) < 0.2 * abs(u[k - 1])
    else:
        # the cascade takes over with the piston's derived velocity at rest: its inner
        # P acts on the first velocity sample (and the outer P on the change of e)
        y = obs.col("y")
        vel = (y[k] - y[k - 1]) / DT
        assert abs(du) <= 0.2 * (abs(vel) + 4.0 * abs(de)) + 1.0 * DT * 10 + 1e-9


def test_swap_to_a_controller_at_another_rate_is_refused():
    cmd = SwapController(PID(1.0, dt=0.002))
    eng, obs, _ = engine_with({10: cmd})
    eng.run(ticks=50)
    assert cmd.applied_at is None and "dt" in cmd.error


# ----------------------------------------------------------------------------------
# E-stop


class CountingPID(PID):
    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.steps = 0

    def step(self, r, y):
        self.steps += 1
        return super().step(r, y)


def test_estop_writes_safe_at_once_is_latched_and_reset_is_bumpless():
    pid = CountingPID(2.0, 1.0, dt=DT)
    stop, again, reset = EStop(), SetPoint(7.0), Reset()
    eng, obs, _ = engine_with({199: stop, 250: again, 399: reset}, controller=pid, n=600,
                              reference=np.full(600, 6.0))
    end = eng.run(ticks=600)
    assert end.exit_reason == "completed"
    assert stop.applied_at == 200 and reset.applied_at == 400
    v, mode = obs.col("v"), obs.col("mode")
    assert v[199] != 5.0
    # from the next tick (within one period): the safe value, every tick, until Reset;
    # a set point during the E-stop does not drive the valve
    assert np.all(v[200:400] == 5.0) and set(mode[200:400]) == {"estop"}
    assert pid.steps == 600 - 200
    # Reset: hold where the piston is, continue from the safe command without a jump
    y399 = obs.ticks()[399].y
    assert mode[400] == "hold" and obs.ticks()[400].r == y399
    assert abs(obs.col("u")[400]) < 2.0 * abs(obs.ticks()[400].r - obs.ticks()[400].y) + 1e-3


def test_estop_from_another_thread_takes_effect_within_a_period():
    """Wall clock, virtual rig in real time: a command from another thread is applied at
    the next tick boundary; the thread is told which tick."""
    ch = CommandChannel()
    obs = Samples()
    eng = Engine(PID(1.0, dt=DT), VirtualRig(seed=0), None, safety=SafetyConfig(
        max_missed=10**6), observers=[obs], commands=ch, handle_signals=False)
    done = {}
    th = threading.Thread(target=lambda: done.setdefault("end", eng.run(duration=None)))
    th.start()
    try:
        for _ in range(200):  # wait for the loop to run (bounded)
            if eng.state()["ticks"] > 20:
                break
            threading.Event().wait(0.01)
        e = ch.put(EStop())
        assert e.wait(2.0) and e.applied_at is not None
        s = ch.put(Stop())
        assert s.wait(2.0)
    finally:
        ch.put(Stop())
        th.join(5.0)
    assert not th.is_alive()
    end = done["end"]
    assert end.exit_reason == "stopped"
    after = [x for x in obs.ticks() if x.k >= e.applied_at]
    assert after and all(x.v == 5.0 and x.mode == "estop" for x in after)


# ----------------------------------------------------------------------------------
# open-ended runs, state, stop


def test_open_ended_run_ends_on_stop_and_keeps_no_arrays():
    ch = CommandChannel()
    cmd = Stop()
    obs = Samples(ch, {299: cmd})
    eng = Engine(PID(1.0, dt=DT), rig(4.0), None, safety=OPEN, observers=[obs], commands=ch)
    end = eng.run(duration=None)
    assert end.exit_reason == "stopped" and end.fault is None and end.samples == 300
    assert cmd.applied_at == 300
    # no reference: hold the first measured position
    assert np.all(obs.col("r") == 4.0) and set(obs.col("mode")) == {"hold"}
    assert not any(isinstance(v, np.ndarray) and v.size > 1000 for v in vars(eng).values())
    assert obs.stopped is end
    st = eng.state()
    assert st["ticks"] == 300 and st["mode"] == "ended" and st["fault"] is None
    # the final safe-state write is the last sample, marked
    last = obs.s[-1]
    assert last.safe and last.v == 5.0 and last.k == 300


def test_state_is_a_snapshot_during_the_run():
    seen = []

    class Peek:
        def on_tick(self, s):
            if s.k == 100:
                seen.append(eng.state())

    eng = Engine(PID(1.0, dt=DT), rig(), np.full(200, 5.5), safety=OPEN, observers=[Peek()])
    eng.run(ticks=200)
    st = seen[0]
    # the ticks completed before this one
    assert st["t"] == pytest.approx(0.099) and st["ticks"] == 100
    assert set(st) >= {"t", "r", "y", "u", "mode", "fault", "ticks", "missed",
                       "lateness_p99"}
    assert st["lateness_p99"] == 0.0  # simulated clock


def test_the_heap_is_frozen_while_the_loop_runs_and_handed_back_after():
    import gc

    counts = []

    class FreezeCount:
        def on_tick(self, s):
            if not s.safe:  # the safe-state row is reported after the loop
                counts.append(gc.get_freeze_count())

    assert gc.get_freeze_count() == 0
    Engine(PID(1.0, dt=DT), rig(), np.full(20, 5.5), safety=OPEN,
           observers=[FreezeCount()]).run(ticks=20)
    assert len(counts) == 20 and min(counts) > 1000  # the test process's objects
    assert gc.get_freeze_count() == 0


def test_pending_commands_are_refused_when_the_run_ends():
    ch = CommandChannel()
    eng = Engine(PID(1.0, dt=DT), rig(), np.full(10, 5.5), safety=OPEN, commands=ch)
    eng.run(ticks=10)
    late = ch.put(SetPoint(1.0))
    assert not late.done  # nobody is running: nothing applies it
    eng2 = Engine(PID(1.0, dt=DT), rig(), np.full(10, 5.5), safety=OPEN, commands=ch)
    eng2.run(ticks=10)
    assert late.applied_at == 0  # picked up by the next run at its first tick


def test_channel_put_never_blocks_and_drops_the_oldest():
    ch = CommandChannel(maxlen=2)
    a, b, c = SetPoint(1.0), SetPoint(2.0), SetPoint(3.0)
    for x in (a, b, c):
        ch.put(x)
    assert len(ch) == 2 and a.done and "full" in a.error and not b.done
    with pytest.raises(TypeError, match="Command"):
        ch.put("stop")
    with pytest.raises(ValueError, match="maxlen"):
        CommandChannel(0)


# ----------------------------------------------------------------------------------
# observers


class Boom:
    name = "boom"

    def __init__(self, at: int) -> None:
        self.at = at
        self.calls = 0

    def on_tick(self, s) -> None:
        self.calls += 1
        if s.k == self.at:
            raise RuntimeError("publisher fell over")


def test_a_failing_observer_is_disabled_and_the_run_goes_on(tmp_path):
    boom = Boom(at=50)
    res = run(PID(1.0, dt=DT), rig(), np.full(300, 5.5), safety=OPEN,
              log=tmp_path / "run.csv", observers=[boom])
    assert res.exit_reason == "completed" and res.samples == 300 and res.fault is None
    assert boom.calls == 51  # not called again after it raised
    assert res.info["observer_errors"] == {"boom": "RuntimeError: publisher fell over"}
    assert read_log(tmp_path / "run.csv")["t"].size == 301  # the log observer went on
    s = json.loads((tmp_path / "run.summary.json").read_text())
    assert s["observer_errors"]["boom"].startswith("RuntimeError")


def test_a_log_write_error_is_a_safety_fault(tmp_path, monkeypatch):
    """A full disk: the log observer's OSError stops the run through the safe state
    (fault "log", exit 3); the rows written so far stay readable; the summary is written."""
    from servotune.hil import log as hil_log

    real_flush = hil_log.LogWriter.flush
    state = {"flushes": 0}

    def flush(self):
        state["flushes"] += 1
        if state["flushes"] >= 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        real_flush(self)

    monkeypatch.setattr(hil_log.LogWriter, "flush", flush)
    io = rig()
    res = run(PID(1.0, dt=DT), io, np.full(2000, 5.5), safety=OPEN, log=tmp_path / "run.csv")
    assert res.exit_reason == "fault" and res.exit_code == 3
    assert res.fault.name == "log" and "No space left" in res.fault.detail
    assert res.samples < 2000 and io._v == 5.0
    s = json.loads((tmp_path / "run.summary.json").read_text())
    assert s["fault"]["name"] == "log" and s["exit_code"] == 3
    log = read_log(tmp_path / "run.csv")
    assert log["t"].size > 0 and np.all(np.isfinite(log["t"]))


def test_a_failed_start_does_not_claim_or_overwrite_a_log(tmp_path):
    """A backend that cannot be opened: no log, no summary, an earlier run's files kept."""
    first = run(PID(1.0, dt=DT), rig(), np.full(100, 5.5), safety=OPEN,
                log=tmp_path / "run.csv")
    assert first.summary_path is not None
    before = (tmp_path / "run.csv").read_text(), (tmp_path / "run.summary.json").read_text()

    class Dead(VirtualRig):
        def open(self):
            raise RuntimeError("card not found")

    res = run(PID(1.0, dt=DT), Dead(Integrator(), CAL, mode="lockstep"), np.full(100, 5.5),
              safety=OPEN, log=tmp_path / "run.csv")
    assert res.exit_reason == "fault" and res.fault.name == "backend"
    assert res.log_path is None and res.summary_path is None and res.samples == 0
    assert ((tmp_path / "run.csv").read_text(),
            (tmp_path / "run.summary.json").read_text()) == before


def test_no_rig_server_is_a_user_error_before_the_loop(tmp_path):
    from servotune.hil.engine import RigUnavailable

    with pytest.raises(RigUnavailable, match="no rig server at udp://127.0.0.1:9"):
        run(PID(1.0, dt=DT), "udp://127.0.0.1:9", np.full(100, 5.5),
            log=tmp_path / "run.csv")
    assert not (tmp_path / "run.csv").exists()


def test_parquet_without_pyarrow_is_a_user_error(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_pyarrow(name, *a, **kw):
        if name == "pyarrow" or name.startswith("pyarrow."):
            raise ImportError("no pyarrow")
        return real_import(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_pyarrow)
    with pytest.raises(ValueError, match=r"servotune\[parquet\]"):
        run(PID(1.0, dt=DT), rig(), np.full(100, 5.5), log=tmp_path / "x.parquet")
    assert not list(tmp_path.iterdir())


def test_recorder_matches_samples_and_runner_numbers():
    rec = ArrayRecorder(300)
    obs = Samples()
    eng = Engine(PID(1.0, 2.0, dt=DT), rig(), np.full(300, 5.5), safety=OPEN,
                 observers=[rec, obs])
    end = eng.run(ticks=300)
    a = rec.arrays()
    np.testing.assert_array_equal(a["y"], obs.col("y"))
    np.testing.assert_array_equal(a["v"], obs.col("v"))
    assert rec.safe_sample is obs.s[-1] and end.samples == 300
    res = run(PID(1.0, 2.0, dt=DT), rig(), np.full(300, 5.5), safety=OPEN)
    np.testing.assert_array_equal(res.y, a["y"])
    np.testing.assert_array_equal(res.u, a["u"])


class _MyRecorder(ArrayRecorder):
    pass


@pytest.mark.parametrize("cls", [ArrayRecorder, _MyRecorder], ids=["inline", "observer"])
def test_recorder_columns_equal_the_samples_written_inline_or_as_an_observer(cls):
    # the engine writes an ArrayRecorder's columns itself (a subclass is called as any
    # observer): both ways give the samples' own values, and a short recorder keeps the
    # first n ticks of a longer run
    n, rec, short, obs = 250, cls(250), cls(40), Samples()
    eng = Engine(PID(1.0, 2.0, dt=DT), rig(), 5.5 + 0.1 * np.sin(np.arange(n) / 20.0),
                 safety=OPEN, disturbance=0.01 * np.cos(np.arange(n) / 7.0),
                 observers=[rec, short, obs])
    eng.run(ticks=n)
    ticks = [x for x in obs.s if not x.safe]
    assert rec.i == n and short.i == 40
    a = rec.arrays()
    for col in ("t", "r", "y", "u", "v", "d", "lateness"):
        np.testing.assert_array_equal(a[col], [getattr(x, col) for x in ticks], err_msg=col)
    np.testing.assert_array_equal(a["io_time"], [x.t_read + x.t_write for x in ticks])
    assert np.all(a["work"] >= a["io_time"]) and np.all(a["work"] > 0)
    np.testing.assert_array_equal(short.arrays()["y"], a["y"][:40])
    assert rec.safe_sample is obs.s[-1] and short.safe_sample is obs.s[-1]


class _MyLog(LogObserver):
    pass


class _TwoChannelRig:
    """A lockstep rig with a second channel, losing the link on ticks 30-32 and with a
    measurement of an exponent's size (the slow path of the row formatting) on tick 40."""

    n_channels = 2
    lockstep = True
    safe_volts = 5.0
    calibration = CAL

    def __init__(self) -> None:
        self.inner = rig()
        self.k = 0

    def open(self):
        self.inner.open()

    def read(self):
        k, self.k = self.k, self.k + 1
        if 30 <= k <= 32:
            raise LinkLost("no reply (injected)")
        y = self.inner.read()
        return np.array([y[0], 1.5e-5 if k == 40 else y[0] * 2.0])

    def write(self, v):
        self.inner.write(v)

    def safe_state(self):
        self.inner.safe_state()

    def close(self):
        self.inner.close()


class _FirstChannelPID(PID):
    """A PID on the first channel of a measurement vector."""

    def step(self, r, y):
        return super().step(r, y if np.isscalar(y) else y[0])


@pytest.mark.parametrize("backend", [rig, _TwoChannelRig], ids=["one-channel", "two-channel"])
def test_log_rows_are_the_same_written_inline_or_by_the_observer(tmp_path, backend):
    # the engine builds a LogObserver's row itself (a subclass is called as any observer):
    # both files are byte for byte the same, held ticks and extra channels included
    n = 120
    logs = [LogObserver(tmp_path / "inline.csv"), _MyLog(tmp_path / "observer.csv")]
    end = Engine(_FirstChannelPID(1.0, 2.0, dt=DT), backend(),
                 5.5 + 0.1 * np.sin(np.arange(n) / 20.0), safety=OPEN,
                 observers=logs).run(ticks=n)
    assert end.samples == n
    inline, called = ((tmp_path / f).read_bytes() for f in ("inline.csv", "observer.csv"))
    assert inline == called
    log = read_log(tmp_path / "inline.csv")
    assert log["t"].size == n + 1 and log["safe"].tolist() == [0.0] * n + [1.0]
    if backend is _TwoChannelRig:
        assert np.isnan(log["y"][30:33]).all() and log["y1"][40] == 1.5e-5


def test_status_observer_reports_every_n_ticks_and_not_the_safe_row():
    from servotune.hil.engine import StatusObserver

    calls = []
    st = StatusObserver(lambda *a: calls.append(a), every=0.01)  # 10 ticks at 1 kHz
    obs = Samples()
    Engine(PID(1.0, 2.0, dt=DT), rig(), np.full(35, 5.5), safety=OPEN,
           observers=[st, obs]).run(ticks=35)
    ticks = [x for x in obs.s if not x.safe]
    assert [round(c[0] / DT) for c in calls] == [0, 10, 20, 30]
    for c, k in zip(calls, (0, 10, 20, 30), strict=True):
        s = ticks[k]
        assert c == (s.t, s.r, s.y, s.u, s.lateness)
