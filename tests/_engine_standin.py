"""A small stand-in for servotune.hil.engine (the ENGINE_SPEC names), for the web tests.

Ticks a backend in real time, applies the commands at tick boundaries and puts a
TickSample to every observer; just enough of the contract to drive the workbench.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np


@dataclass(slots=True)
class TickSample:
    k: int
    t: float
    r: float
    y: float
    u: float
    v: float
    d: float
    lateness: float
    t_read: float
    t_update: float
    t_write: float
    held: bool
    safe: bool
    mode: str
    extra: tuple = ()


@dataclass
class RunInfo:
    rate_hz: float
    period: float
    controller: dict
    backend: str
    safety: dict
    channels: tuple


@dataclass
class RunEnd:
    exit_reason: str
    fault: object
    samples: int
    missed: int
    elapsed: float


class _Cmd:
    def __init__(self):
        self._done = threading.Event()
        self.applied_at = None
        self.error = None

    def wait(self, timeout=None):
        return self._done.wait(timeout)

    def _finish(self, k, error=None):
        self.applied_at, self.error = k, error
        self._done.set()


class SetPoint(_Cmd):
    def __init__(self, r):
        super().__init__()
        self.r = float(r)


class StartProfile(_Cmd):
    def __init__(self, t, r, name="profile"):
        super().__init__()
        self.t, self.r, self.name = np.asarray(t), np.asarray(r), name


class StopProfile(_Cmd):
    pass


class SetGains(_Cmd):
    def __init__(self, gains):
        super().__init__()
        self.gains = dict(gains)


class SwapController(_Cmd):
    def __init__(self, controller):
        super().__init__()
        self.controller = controller


class EStop(_Cmd):
    pass


class Reset(_Cmd):
    pass


class Stop(_Cmd):
    def __init__(self, reason="stopped"):
        super().__init__()
        self.reason = reason


class CommandChannel:
    def __init__(self, maxlen=64):
        self._q = collections.deque(maxlen=maxlen)

    def put(self, cmd):
        self._q.append(cmd)
        return cmd

    def drain(self):
        while self._q:
            try:
                yield self._q.popleft()
            except IndexError:
                return


@dataclass
class _State:
    lock: threading.Lock = field(default_factory=threading.Lock)
    snap: dict = field(default_factory=dict)


class Engine:
    def __init__(self, controller, backend, *, reference, safety, observers, commands,
                 rate_hz, **kw):
        self.controller, self.io = controller, backend
        self.r_hold = float(reference)
        self.safety, self.observers, self.commands = safety, observers, commands
        self.rate_hz = rate_hz
        self._st = _State()
        self._st.snap = {"t": None, "r": None, "y": None, "u": None, "mode": "hold",
                         "fault": None, "ticks": 0, "missed": 0, "lateness_p99": None}

    def state(self):
        with self._st.lock:
            return dict(self._st.snap)

    def run(self, duration=None):
        period = 1.0 / self.rate_hz
        io, c = self.io, self.controller
        c.reset()
        io.open()
        safe = io.safe_volts
        for o in self.observers:
            o.on_start(RunInfo(self.rate_hz, period, c.to_dict(), type(io).__name__, {},
                               ("y",)))
        mode, prof, prof_k0 = "hold", None, 0
        r = self.r_hold
        u = 0.0
        y = math.nan
        k = 0
        reason = "completed"
        t0 = time.perf_counter()
        lates = collections.deque(maxlen=int(self.rate_hz))
        try:
            while duration is None or k * period <= duration:
                due = t0 + k * period
                while True:
                    now = time.perf_counter()
                    if now >= due:
                        break
                    if due - now > 0.0003:
                        time.sleep(due - now - 0.0002)
                late = time.perf_counter() - due
                stop = None
                for cmd in self.commands.drain():
                    err = None
                    if isinstance(cmd, SetPoint):
                        r, mode, prof = cmd.r, ("estop" if mode == "estop" else "hold"), None
                    elif isinstance(cmd, StartProfile):
                        prof, prof_k0 = cmd, k
                        mode = "estop" if mode == "estop" else "profile"
                    elif isinstance(cmd, StopProfile):
                        prof = None
                        mode = "estop" if mode == "estop" else "hold"
                    elif isinstance(cmd, SetGains):
                        try:
                            c.set_gains(**cmd.gains)
                        except Exception as e:
                            err = str(e)
                    elif isinstance(cmd, SwapController):
                        new = cmd.controller
                        new.reset()
                        new.set_gains()  # keeps state; stand-in: plain reset
                        c = self.controller = new
                    elif isinstance(cmd, EStop):
                        mode = "estop"
                    elif isinstance(cmd, Reset):
                        if mode == "estop":
                            mode = "hold"
                            c.reset()
                            r = y if y == y else r
                    elif isinstance(cmd, Stop):
                        stop = cmd
                    cmd._finish(k, err)
                if stop is not None:
                    reason = "stopped"
                    break
                if prof is not None:
                    tt = (k - prof_k0) * period
                    r = float(np.interp(tt, prof.t, prof.r))
                    if tt > prof.t[-1]:
                        prof = None
                        mode = "hold" if mode == "profile" else mode
                y = float(io.read()[0])
                if mode == "estop":
                    v, u = safe, 0.0
                else:
                    u = float(c.step(r, y))
                    v = min(max(safe + u, 0.0), 10.0)
                io.write(v)
                s = TickSample(k, k * period, r, y, u, v, 0.0, late, 0, 0, 0, False, False,
                               mode)
                for o in self.observers:
                    o.on_tick(s)
                lates.append(late)
                with self._st.lock:
                    self._st.snap = {"t": k * period, "r": r, "y": y, "u": u, "mode": mode,
                                     "fault": None, "ticks": k + 1, "missed": 0,
                                     "lateness_p99": float(np.percentile(lates, 99))
                                     if k % 100 == 0 else self._st.snap["lateness_p99"]}
                k += 1
        except KeyboardInterrupt:
            reason = "interrupt"
        finally:
            io.safe_state()
            s = TickSample(k, k * period, r, y, 0.0, safe, 0.0, 0.0, 0, 0, 0, False, True,
                           mode)
            for o in self.observers:
                o.on_tick(s)
            io.close()
        end = RunEnd(reason, None, k, 0, time.perf_counter() - t0)
        for o in self.observers:
            o.on_stop(end)
        return end
