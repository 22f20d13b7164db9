"""The one loop engine of the HIL runner: set-up, a small tick, tear-down, observers, commands.

Every closed loop servotune runs against a rig -- ``hil run``, ``rig record``, the reproduce
study's experiments, the live workbench -- is one :class:`Engine`. Its lifecycle follows the
hardware interface of ros2_control: the per-cycle work is kept apart from the set-up and the
tear-down, and each part is timed on its own.

==============  ===========================================================================
phase           what happens
==============  ===========================================================================
configure       check the controller against the loop period, build the safety monitor,
                choose the clock, open the backend (a network rig that is not there is a
                user error, :class:`RigUnavailable`, before anything runs)
activate        observers' ``on_start(RunInfo)``, real-time scheduling on request, clock
                start
tick ``k``      wait for the deadline -> drain the command channel (non-blocking) ->
                ``read`` -> ``controller.step(r, y)`` -> limit -> ``write`` ->
                observers' ``on_tick(TickSample)``
safe state      on *every* exit (end, Stop, fault, Ctrl-C/SIGTERM, exception): the backend's
                ``safe_state()``; that last write is reported to the observers as one more
                :class:`TickSample` with ``safe=True``
close           the backend's ``close()``, then observers' ``on_stop(RunEnd)``
==============  ===========================================================================

Per-tick data lives in observers: :class:`ArrayRecorder` (the arrays of a finite run's
:class:`~servotune.hil.runner.RunResult`), :class:`LogObserver` (CSV/Parquet log),
:class:`IdentObserver` (on-line RLS), :class:`StatusObserver` (the CLI's status line), and
the workbench's publisher. The engine itself keeps no per-tick arrays, so an open-ended run
(``duration=None``) has a flat memory footprint. An observer that raises is disabled and
named in ``RunEnd.observer_errors``; the run goes on. The exception: an ``OSError`` from an
observer with a ``fault_name`` (the log writer: a full disk) is a safety fault of that name
("log"), since a run whose record is being lost must not go on driving the rig.

The :class:`CommandChannel` lets any thread change the reference (:class:`SetPoint`,
:class:`StartProfile`, :class:`StopProfile`), the gains (:class:`SetGains`, bumpless) or
the controller itself (:class:`SwapController`, bumpless through ``bumpless_init``), latch
an emergency stop (:class:`EStop` until :class:`Reset`) or end the run (:class:`Stop`).
Commands are applied between ticks, at the start of the next one, and never block the loop.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np

from servotune._checks import check_positive_float, check_positive_int
from servotune.controllers.base import Controller
from servotune.hil.clock import (
    DEFAULT_SPIN,
    ExternalClock,
    RealtimeStatus,
    SimulatedClock,
    Ticker,
    heap_frozen,
    realtime,
)
from servotune.hil.io.base import IOBackend, LinkLost, capabilities, valve_command
from servotune.hil.log import LogWriter
from servotune.hil.safety import Fault, SafetyConfig, SafetyMonitor

__all__ = ["Engine", "TickSample", "RunInfo", "RunEnd", "Observer", "CommandChannel",
           "Command", "SetPoint", "StartProfile", "StopProfile", "SetGains",
           "SwapController", "EStop", "Reset", "Stop", "ArrayRecorder", "LogObserver",
           "IdentObserver", "StatusObserver", "RigUnavailable", "choose_clock",
           "EXIT_REASONS"]

#: why a run ended
EXIT_REASONS = ("completed", "fault", "interrupt", "terminate", "stopped")


class RigUnavailable(ValueError):
    """The backend could not be opened because nothing answers at its address.

    Parameters
    ----------
    message : str
        The one-line error (``"rig: no rig server at ..."``).
    detail : str
        The backend's own reason (e.g. "connection refused"), also as ``.detail``.
    """

    def __init__(self, message: str, detail: str = "") -> None:
        super().__init__(message)
        self.detail = detail


# --------------------------------------------------------------------------------------
# what observers see


class TickSample(NamedTuple):
    """One executed tick (or the final safe-state write), as the observers receive it.

    Immutable (a named tuple: an observer may hand it to another thread as it is), and
    built in the loop without a Python-level constructor call (a tenth of the cost of a
    dataclass's ``__init__``).

    Attributes
    ----------
    k : int
        Tick index (tick ``k`` is due at ``k * period``).
    t : float
        Nominal time of the tick (s).
    r, y : float
        Reference and measured position (``y`` is nan when no sample came: link held).
    u, v, d : float
        Controller output (deviation V), absolute valve command written (V), load
        disturbance (V).
    lateness : float
        Wake-up lateness (s).
    t_read, t_update, t_write : float
        Time spent in the backend's ``read()``, in the controller and limit, and in
        ``write()`` (s).
    held : bool
        No fresh sample this tick: the last command was held.
    safe : bool
        This is the final safe-state write of the run.
    mode : str
        ``"run"`` (reference source), ``"hold"`` (set point), ``"profile"``, ``"estop"``.
    extra : tuple of float
        Further measured channels (e.g. a velocity).
    """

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
    extra: tuple[float, ...] = ()


@dataclass(frozen=True)
class RunInfo:
    """What a run is, handed to ``Observer.on_start`` before the first tick.

    Attributes
    ----------
    rate_hz, period : float
    controller : dict or str
        ``controller.to_dict()`` (the class name for a stand-in without it).
    backend : str
    safety : dict
        The :class:`~servotune.hil.safety.SafetyConfig` as a dict.
    safe_volts : float
    channels : tuple of str
        Names of the measured channels: ``("y",)``, then ``"y1"``, ``"y2"``, ...
    ticks : int or None
        Ticks of a finite run, None for an open-ended one.
    """

    rate_hz: float
    period: float
    controller: dict | str
    backend: str
    safety: dict
    safe_volts: float
    channels: tuple[str, ...]
    ticks: int | None


@dataclass(frozen=True)
class RunEnd:
    """How a run ended, handed to ``Observer.on_stop`` and returned by :meth:`Engine.run`.

    Attributes
    ----------
    exit_reason : {"completed", "fault", "interrupt", "terminate", "stopped"}
    fault : Fault or None
    samples : int
        Ticks executed (the safe-state row not counted).
    missed : int
        Deadlines skipped by the overrun policy.
    elapsed : float
        Wall time from activation to the safe state (s).
    clamped : int
        Ticks whose command hit the limits.
    realtime : RealtimeStatus
    observer_errors : dict
        Observer name -> the error that disabled it.
    phase_shifts : int
        Grid shifts of the Ticker's opt-in dodge.
    """

    exit_reason: str
    fault: Fault | None
    samples: int
    missed: int
    elapsed: float
    clamped: int = 0
    realtime: RealtimeStatus = field(default_factory=lambda: RealtimeStatus(requested=False))
    observer_errors: dict = field(default_factory=dict)
    phase_shifts: int = 0


class Observer(Protocol):
    """Receives every tick; ``on_tick`` runs in the loop after the write and must not block.

    Optional: ``on_tick_end(work)`` is called after all observers with the tick's total
    work time (wake-up to the end of the observers, s); a ``fault_name`` attribute makes
    an ``OSError`` of this observer a safety fault of that name instead of disabling it.
    """

    def on_start(self, info: RunInfo) -> None:
        """Before the first tick.

        Parameters
        ----------
        info : RunInfo
        """

    def on_tick(self, s: TickSample) -> None:
        """After the write of every executed tick, and once for the safe-state write.

        Parameters
        ----------
        s : TickSample
        """

    def on_stop(self, end: RunEnd) -> None:
        """After the safe state and the backend's close.

        Parameters
        ----------
        end : RunEnd
        """


# --------------------------------------------------------------------------------------
# commands


@dataclass(eq=False)
class Command:
    """A request to the running loop; applied (or refused) at a tick boundary.

    Attributes
    ----------
    applied_at : int or None
        The tick from which the command acts (None until applied, and when refused).
    error : str or None
        Why it was refused.
    """

    applied_at: int | None = field(default=None, init=False, repr=False)
    error: str | None = field(default=None, init=False, repr=False)
    _done: threading.Event = field(default_factory=threading.Event, init=False, repr=False)

    def wait(self, timeout: float | None = None) -> bool:
        """Block the caller (never the loop) until the command was applied or refused.

        Parameters
        ----------
        timeout : float, optional
            Seconds; None waits for good.

        Returns
        -------
        bool
            True when the command was handled (look at ``applied_at`` / ``error``).
        """
        return self._done.wait(timeout)

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def _applied(self, k: int) -> None:
        self.applied_at = k
        self._done.set()

    def _refused(self, reason: str) -> None:
        self.error = reason
        self._done.set()


@dataclass(eq=False)
class SetPoint(Command):
    """Hold the reference ``r`` from the next tick (mode ``"hold"``).

    Attributes
    ----------
    r : float
    """

    r: float = 0.0


@dataclass(eq=False)
class StartProfile(Command):
    """Play ``r(t)`` from the next tick (``t`` relative to it), then hold its last value.

    Attributes
    ----------
    t, r : array_like
        Increasing times (s) and reference values, interpolated onto the tick grid.
    name : str
    """

    t: Any = None
    r: Any = None
    name: str = "profile"


@dataclass(eq=False)
class StopProfile(Command):
    """Hold the current reference."""


@dataclass(eq=False)
class SetGains(Command):
    """``controller.set_gains(**gains)`` at a tick boundary (bumpless in PID).

    Attributes
    ----------
    gains : dict
        Gain name -> finite number (``kp``, ``ki``, ``kd``; ``outer_kp``, ... for a cascade).
    """

    gains: dict = field(default_factory=dict)


@dataclass(eq=False)
class SwapController(Command):
    """Replace the controller at a tick; the new one continues the command (bumpless).

    Attributes
    ----------
    controller : Controller
        Same ``dt``, one output, with ``bumpless_init(r, y, u)``.
    """

    controller: Any = None


@dataclass(eq=False)
class EStop(Command):
    """Write the safe state every tick from the next one, latched until :class:`Reset`."""


@dataclass(eq=False)
class Reset(Command):
    """Clear the E-stop latch; the controller restarts bumplessly at the held position."""


@dataclass(eq=False)
class Stop(Command):
    """End the run (safe state, close, ``on_stop``).

    Attributes
    ----------
    reason : str
    """

    reason: str = "stopped"


class CommandChannel:
    """Thread-safe queue of commands to a running :class:`Engine`; ``put`` never blocks.

    Parameters
    ----------
    maxlen : int
        When full, the oldest pending command is dropped (refused with a reason).
    """

    def __init__(self, maxlen: int = 64) -> None:
        if not isinstance(maxlen, int) or isinstance(maxlen, bool) or maxlen < 1:
            raise ValueError(f"maxlen: expected a positive integer, got {maxlen!r}")
        self.maxlen = maxlen
        self._q: deque[Command] = deque()
        self._lock = threading.Lock()

    def put(self, cmd: Command) -> Command:
        """Queue ``cmd`` for the next tick (any thread) and return it.

        Parameters
        ----------
        cmd : Command

        Returns
        -------
        Command
            ``cmd``, to ``wait()`` on.
        """
        if not isinstance(cmd, Command):
            raise TypeError(f"cmd: expected a Command, got {type(cmd).__name__}")
        with self._lock:
            if len(self._q) >= self.maxlen:
                self._q.popleft()._refused("dropped: command channel full")
            self._q.append(cmd)
        return cmd

    def __len__(self) -> int:
        return len(self._q)

    def _drain(self) -> list[Command]:
        with self._lock:
            cmds = list(self._q)
            self._q.clear()
        return cmds


# --------------------------------------------------------------------------------------
# the engine


class _Signals:
    """SIGINT / SIGTERM -> a flag the loop polls (main thread only; restored afterwards)."""

    def __init__(self, enable: bool) -> None:
        self.enable = enable and threading.current_thread() is threading.main_thread()
        self.reason: str | None = None
        self._old: dict[int, Any] = {}

    def _handler(self, signum, frame) -> None:
        self.reason = "interrupt" if signum == signal.SIGINT else "terminate"

    def __enter__(self) -> _Signals:
        if self.enable:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def choose_clock(clock: Any, io: IOBackend, period: float, spin: float = DEFAULT_SPIN,
                 spin_max: float | None = None, dodge: bool = False) -> Any:
    """The loop's clock: given, named, or the backend's default.

    Parameters
    ----------
    clock : {"realtime", "simulated", "external"}, clock object or None
        None: simulated for a lockstep backend, external for one that paces the loop
        (hardware-timed DAQ), otherwise the wall-clock :class:`~servotune.hil.clock.Ticker`.
    io : IOBackend
    period : float
        Loop period (s).
    spin, spin_max : float
        The Ticker's smallest and largest busy-wait margin (s).
    dodge : bool
        The Ticker's opt-in grid shift off a periodic disturbance.

    Returns
    -------
    clock object with ``start()`` and ``wait()``
    """
    if clock is None:
        caps = capabilities(io)
        if caps.lockstep:
            return SimulatedClock(period)
        if caps.paces_loop:
            return ExternalClock(period)
        return Ticker(period, spin=spin, spin_max=spin_max, dodge=dodge)
    if isinstance(clock, str):
        if clock == "simulated":
            return SimulatedClock(period)
        if clock == "realtime":
            return Ticker(period, spin=spin, spin_max=spin_max, dodge=dodge)
        if clock == "external":
            return ExternalClock(period)
        raise ValueError(f"clock: expected 'realtime', 'simulated' or 'external', got {clock!r}")
    if not (hasattr(clock, "start") and hasattr(clock, "wait")):
        raise TypeError("clock: expected a clock object with start() and wait()")
    return clock


def _controller_dict(controller: Any) -> dict | str:
    try:
        return controller.to_dict()
    except Exception:  # a stand-in without to_dict still runs
        return type(controller).__name__


def _as_float(u: Any) -> float:
    if type(u) is float:
        return u
    return float(np.asarray(u, dtype=float).reshape(-1)[0])  # numpy scalar, LTI array


def _check_controller(controller: Any, period: float, what: str = "controller") -> None:
    cdt = getattr(controller, "dt", None)
    if cdt is None or not callable(getattr(controller, "step", None)) or \
            not callable(getattr(controller, "reset", None)):
        raise TypeError(f"{what}: expected a Controller (dt, reset(), step(r, y))")
    if abs(float(cdt) - period) > 1e-9 * period:
        raise ValueError(f"rate_hz: the controller runs at dt = {cdt:g} s but the loop period "
                         f"is {period:g} s; retune or pass rate_hz = {1 / float(cdt):g}")


class Engine:
    """The HIL loop: ``controller`` against ``backend`` at a fixed rate, with observers.

    Parameters
    ----------
    controller : Controller
        ``controller.dt`` must equal the loop period; reset before the first tick.
    backend : IOBackend
        An unopened backend; the engine opens it, drives it to its safe state and closes it.
    reference : ndarray, number or None
        One value per tick (a shorter array holds its last value afterwards, mode
        ``"hold"``), a constant, or None: hold the first measured position.
    rate_hz : float, optional
        Loop rate; default ``1 / controller.dt``.
    disturbance : ndarray, optional
        Load disturbance (V at the valve) per tick, added to the command; zero past its end.
    safety : SafetyConfig or dict, optional
    clock : {"realtime", "simulated", "external"} or clock object, optional
        See :func:`choose_clock`.
    observers : sequence of Observer
    commands : CommandChannel, optional
    realtime_mode : bool
        SCHED_FIFO, CPU pinning and GC off during the ticks.
    spin, spin_max, dodge
        The Ticker's margins and opt-in dodge (:class:`servotune.hil.clock.Ticker`).
    handle_signals : bool
        SIGINT / SIGTERM end the run through the safe state (main thread only).
    name : str, optional
        The backend's name in :class:`RunInfo` and messages (default its class name).

    Examples
    --------
    >>> import numpy as np
    >>> from servotune.controllers.pid import PID
    >>> from servotune.hil.io.virtual import VirtualRig
    >>> rec = ArrayRecorder(501)
    >>> eng = Engine(PID(1.5, 4.7568, dt=0.001), VirtualRig(mode="lockstep", seed=0),
    ...              reference=np.full(501, 5.5), observers=[rec])
    >>> eng.run(duration=0.5).exit_reason
    'completed'
    """

    def __init__(self, controller: Controller, backend: IOBackend, reference: Any = None, *,
                 rate_hz: float | None = None, disturbance: np.ndarray | None = None,
                 safety: SafetyConfig | dict | None = None, clock: Any = None,
                 observers: Sequence[Observer] = (), commands: CommandChannel | None = None,
                 realtime_mode: bool = False, spin: float = DEFAULT_SPIN,
                 spin_max: float | None = None, dodge: bool = False,
                 handle_signals: bool = True, name: str | None = None) -> None:
        if rate_hz is None:
            cdt = getattr(controller, "dt", None)
            if cdt is None:
                raise TypeError("controller: expected a Controller (dt, reset(), step(r, y))")
            rate_hz = 1.0 / float(cdt)
        self.rate_hz = check_positive_float("rate_hz", rate_hz)
        self.period = 1.0 / self.rate_hz
        _check_controller(controller, self.period)
        for attr in ("open", "read", "write", "safe_state", "close"):
            if not callable(getattr(backend, attr, None)):
                raise TypeError(f"io: expected an IOBackend, {type(backend).__name__} has no "
                                f"{attr}()")
        self.controller = controller
        self.backend = backend
        self.name = name or type(backend).__name__
        self._ref = self._reference_array(reference, "reference")
        self._ref_const = float(reference) if reference is not None and \
            np.ndim(reference) == 0 else None
        self._dist = None if disturbance is None else \
            self._reference_array(disturbance, "disturbance")
        if isinstance(safety, dict):
            safety = SafetyConfig.from_dict(safety)
        self.safety = safety or SafetyConfig()
        self.caps = capabilities(backend)
        self.safe_volts = float(backend.safe_volts)
        self.monitor = SafetyMonitor(self.safety, self.caps.calibration, self.period,
                                     self.safe_volts)
        self.clock = choose_clock(clock, backend, self.period, spin, spin_max, dodge)
        self.observers = list(observers)
        for ob in self.observers:
            if not callable(getattr(ob, "on_tick", None)):
                raise TypeError(f"observers: {type(ob).__name__} has no on_tick(sample)")
        self.commands = commands
        self.realtime_mode = bool(realtime_mode)
        self.handle_signals = bool(handle_signals)
        self._configured = False
        self._running = False
        # the loop publishes one tuple per tick (t, r, y, u, mode, ticks, missed): a single
        # attribute store, so state() never sees half a tick
        self._snap: tuple = (0.0, math.nan, math.nan, 0.0, "idle", 0, 0)
        self._mode_override: str | None = None
        self._fault_dict: dict | None = None
        self._late_ring = [0.0] * max(1, int(round(self.rate_hz)))
        self._late_n = 0

    @staticmethod
    def _reference_array(a: Any, what: str) -> np.ndarray | None:
        if a is None or np.ndim(a) == 0:
            if a is not None and not math.isfinite(float(a)):
                raise ValueError(f"{what}: expected a finite number, got {a!r}")
            return None
        arr = np.ascontiguousarray(a, dtype=float)
        if arr.ndim != 1 or arr.size == 0:
            raise ValueError(f"{what}: expected a 1-D array of values per tick, got shape "
                             f"{arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{what}: non-finite values")
        return arr

    # -- lifecycle -----------------------------------------------------------------------
    def configure(self) -> None:
        """Open the backend (nothing is written yet).

        Raises
        ------
        RigUnavailable
            A network backend found nothing at its address (``LinkLost`` while opening).
        """
        if self._configured:
            return
        try:
            self.backend.open()
        except LinkLost as e:
            # a server that answered but refused us (busy, wrong key) is no missing server
            msg = f"rig: {e}" if getattr(e, "server_answered", False) else \
                f"rig: no rig server at {self.name} ({e})"
            raise RigUnavailable(msg, str(e)) from None
        self._configured = True

    def state(self) -> dict[str, Any]:
        """A snapshot of the loop (t, r, y, u, mode, fault, ticks, missed, lateness p99 of
        the last second in s); cheap, and safe to call from any thread."""
        t, r, y, u, mode, ticks, missed = self._snap
        n = min(self._late_n, len(self._late_ring))
        late = self._late_ring[:n]
        return {"t": t, "r": r, "y": y, "u": u, "mode": self._mode_override or mode,
                "fault": self._fault_dict, "ticks": ticks, "missed": missed,
                "lateness_p99": float(np.percentile(late, 99)) if n else math.nan}

    def run(self, duration: float | None = None, *, ticks: int | None = None) -> RunEnd:
        """Configure, activate, tick until the end, safe state, close; return the :class:`RunEnd`.

        Parameters
        ----------
        duration : float or None
            Seconds: ``round(duration * rate_hz) + 1`` ticks. None (and no ``ticks``): an
            open-ended run that ends on :class:`Stop`, a fault or a signal.
        ticks : int, optional
            The number of ticks instead of ``duration``.
        """
        if self._running:
            raise RuntimeError("Engine.run: already running")
        n: int | None = None
        if duration is not None and ticks is not None:
            raise ValueError("ticks: give duration or ticks, not both")
        if duration is not None:
            duration = check_positive_float("duration", duration)
            n = int(round(duration * self.rate_hz)) + 1
        elif ticks is not None:
            n = check_positive_int("ticks", ticks)
        self._running = True
        try:
            return self._run(n)
        finally:
            self._running = False

    def _info(self, n: int | None) -> RunInfo:
        extra = self.caps.n_channels - 1
        return RunInfo(rate_hz=self.rate_hz, period=self.period,
                       controller=_controller_dict(self.controller), backend=self.name,
                       safety=self.safety.to_dict(), safe_volts=self.safe_volts,
                       channels=("y",) + tuple(f"y{j}" for j in range(1, extra + 1)), ticks=n)

    def _run(self, n: int | None) -> RunEnd:
        io = self.backend
        self.controller.reset()
        try:
            self.configure()
        except RigUnavailable:
            raise
        except Exception as e:  # a driver that fails to open: a fault before t = 0
            try:
                io.safe_state()
            finally:
                io.close()
            fault = Fault("backend", 0.0, f"{type(e).__name__}: {e}")
            self._mode_override, self._fault_dict = "ended", fault.to_dict()
            return RunEnd(exit_reason="fault", fault=fault, samples=0, missed=0, elapsed=0.0,
                          realtime=RealtimeStatus(requested=self.realtime_mode))
        info = self._info(n)
        errors: dict[str, str] = {}
        live: list[Observer] = []
        fault: Fault | None = None
        for ob in self.observers:
            start = getattr(ob, "on_start", None)
            try:
                if start is not None:
                    start(info)
                live.append(ob)
            except Exception as e:
                if getattr(ob, "fault_name", None):  # the log could not be created
                    fault = Fault(ob.fault_name, 0.0, f"{type(e).__name__}: {e}")
                    break
                errors[_ob_name(ob)] = f"on_start: {type(e).__name__}: {e}"
        loop = _Loop(self, n, live, errors)
        t_start = time.perf_counter()
        rt_status = RealtimeStatus(requested=self.realtime_mode)
        with _Signals(self.handle_signals) as sigs:
            loop.sigs = sigs
            try:
                if fault is None:
                    # the heap frozen for the run: a full collection of a process that has
                    # matplotlib and python-control loaded costs 90 ms (clock.heap_frozen)
                    with heap_frozen(), realtime(self.realtime_mode) as rt_status:
                        loop.ticks()
            except _StopTicks:  # an observer's fault (the log): loop.fault is set
                pass
            except KeyboardInterrupt:
                loop.exit_reason = "interrupt"
                loop.fault = Fault("interrupt", loop.t_last, "KeyboardInterrupt")
            except LinkLost as e:  # raised by write(): the rig is gone
                loop.fault = Fault("link_lost", loop.t_last, str(e))
            except Exception as e:
                loop.fault = Fault("backend", loop.t_last, f"{type(e).__name__}: {e}")
            finally:
                try:
                    io.safe_state()
                finally:
                    try:
                        loop.report_safe()
                    finally:
                        io.close()
                        self._configured = False
        elapsed = time.perf_counter() - t_start
        if fault is not None:
            loop.fault = fault
        if loop.fault is not None and loop.exit_reason == "completed":
            loop.exit_reason = "fault"
        end = RunEnd(exit_reason=loop.exit_reason, fault=loop.fault, samples=loop.i,
                     missed=loop.missed, elapsed=elapsed, clamped=self.monitor.clamped,
                     realtime=rt_status, observer_errors=errors,
                     phase_shifts=int(getattr(self.clock, "phase_shifts", 0) or 0))
        for ob in list(loop.live):
            stop = getattr(ob, "on_stop", None)
            if stop is None:
                continue
            try:
                stop(end)
            except Exception as e:
                if isinstance(e, OSError) and getattr(ob, "fault_name", None):
                    if end.fault is None or end.exit_reason in ("completed", "stopped"):
                        end = _end_with_fault(end, Fault(ob.fault_name, loop.t_last,
                                                         f"{type(e).__name__}: {e}"))
                else:
                    errors[_ob_name(ob)] = f"on_stop: {type(e).__name__}: {e}"
        self._mode_override = "ended"
        self._fault_dict = end.fault.to_dict() if end.fault else None
        for cmd in self.commands._drain() if self.commands is not None else ():
            cmd._refused(f"run ended ({end.exit_reason})")
        return end


def _end_with_fault(end: RunEnd, fault: Fault) -> RunEnd:
    return replace(end, fault=fault, exit_reason="fault")


def _ob_name(ob: Any) -> str:
    return getattr(ob, "name", None) or type(ob).__name__


class _Loop:
    """The state of one run of the tick loop (kept apart from the Engine's configuration)."""

    def __init__(self, eng: Engine, n: int | None, live: list, errors: dict) -> None:
        self.eng = eng
        self.n = n
        self.live = live
        self.errors = errors
        self.sigs: _Signals | None = None
        self.i = 0
        self.missed = 0
        self.fault: Fault | None = None
        self.exit_reason = "completed"
        self.t_last = 0.0
        self.k_last = 0
        self.y_last = math.nan
        self.r_last = math.nan
        self.v_prev = eng.safe_volts
        self.u_prev = 0.0
        # reference state: "run" follows the engine's reference array, "hold" a value,
        # "profile" an array started at tick ``prof_k0``
        self.mode = "run" if eng._ref is not None else "hold"
        self.r_hold = eng._ref_const  # None: take the first measured position
        self.prof: np.ndarray | None = None
        self.prof_k0 = 0
        self.estop = False

    # -- commands --------------------------------------------------------------------------
    def apply(self, cmd: Command, k: int) -> None:
        eng = self.eng
        if isinstance(cmd, Stop):
            self.exit_reason = "stopped"
            self.stop_reason = cmd.reason
            cmd._applied(k)
            return
        if isinstance(cmd, EStop):
            self.estop = True
            cmd._applied(k)
            return
        if isinstance(cmd, Reset):
            if self.estop:
                self.estop = False
                y = self.y_last
                if math.isfinite(y):
                    self.mode, self.r_hold = "hold", y
                    _bumpless(eng.controller, y, y, 0.0)
                    self.u_prev = 0.0
            cmd._applied(k)
            return
        if isinstance(cmd, SetPoint):
            try:
                r = float(cmd.r)
            except (TypeError, ValueError):
                r = math.nan
            if not math.isfinite(r):
                cmd._refused(f"SetPoint: expected a finite reference, got {cmd.r!r}")
                return
            self.mode, self.r_hold = "hold", r
            cmd._applied(k)
            return
        if isinstance(cmd, StartProfile):
            try:
                prof = _profile_ticks(cmd.t, cmd.r, eng.period)
            except (TypeError, ValueError) as e:
                cmd._refused(f"StartProfile: {e}")
                return
            self.mode, self.prof, self.prof_k0 = "profile", prof, k
            self.profile_name = cmd.name
            cmd._applied(k)
            return
        if isinstance(cmd, StopProfile):
            if self.mode in ("profile", "run"):
                self.mode, self.r_hold = "hold", self.r_last
            cmd._applied(k)
            return
        if isinstance(cmd, SetGains):
            err = _set_gains(eng.controller, cmd.gains)
            if err:
                cmd._refused(err)
            else:
                cmd._applied(k)
            return
        if isinstance(cmd, SwapController):
            new = cmd.controller
            try:
                _check_controller(new, eng.period, "SwapController")
                if not callable(getattr(new, "bumpless_init", None)):
                    raise TypeError("SwapController: the new controller has no "
                                    "bumpless_init(r, y, u)")
                if getattr(new, "n_outputs", 1) != 1:
                    raise ValueError("SwapController: expected a single-output controller")
                new.reset()
                r = self.r_last if math.isfinite(self.r_last) else self.y_last
                if math.isfinite(self.y_last):
                    new.bumpless_init(r, self.y_last, self.u_prev)
            except Exception as e:
                cmd._refused(str(e) if isinstance(e, TypeError | ValueError)
                             else f"{type(e).__name__}: {e}")
                return
            eng.controller = new
            cmd._applied(k)
            return
        cmd._refused(f"unknown command {type(cmd).__name__}")

    def reference(self, k: int, y: float) -> float:
        """r_k for the current mode (called after the read: hold may need the position)."""
        mode = self.mode
        if mode == "run":
            ref = self.eng._ref
            if k < ref.size:
                return ref.item(k)
            self.mode, self.r_hold = "hold", ref.item(ref.size - 1)
            return self.r_hold
        if mode == "profile":
            j = k - self.prof_k0
            if j < self.prof.size:
                return self.prof.item(j)
            self.mode, self.r_hold = "hold", self.prof.item(self.prof.size - 1)
            return self.r_hold
        if self.r_hold is None:
            self.r_hold = y if math.isfinite(y) else 0.0
        return self.r_hold

    # -- the ticks -------------------------------------------------------------------------
    def ticks(self) -> None:
        """The tick loop (the per-cycle part of the lifecycle); returns at the end of the run.

        The hot path keeps its state in locals and writes it back to ``self`` in the
        ``finally`` (and before applying commands, which read it): attribute traffic on
        ``self`` would cost about a microsecond a tick.
        """
        eng = self.eng
        eng._mode_override = eng._fault_dict = None
        io = eng.backend
        monitor = eng.monitor
        clock = eng.clock
        safe = eng.safe_volts
        v_lo, v_hi = eng.safety.v_min, eng.safety.v_max
        period = eng.period
        n = self.n
        dist = eng._dist
        d_n = dist.size if dist is not None else 0
        d_at = dist.item if dist is not None else None
        ref = eng._ref
        ref_n = ref.size if ref is not None else 0
        ref_at = ref.item if ref is not None else None
        channel = eng.commands
        queue = channel._q if channel is not None else ()
        sigs = self.sigs
        perf_ns = time.perf_counter_ns
        ring = eng._late_ring
        n_ring = len(ring)
        n_ch = eng.caps.n_channels
        no_extra = ()
        held_extra = (math.nan,) * (n_ch - 1)
        # the run's own ArrayRecorder is written here, not called: two observer calls and
        # the sample's unpacking cost it about 2 us a tick, the stores themselves 0.3 us
        # (it still gets on_start, on_stop and the safe-state sample like any observer)
        rec = next((ob for ob in self.live if type(ob) is ArrayRecorder), None)
        if rec is not None:
            rec_t, rec_r, rec_y, rec_u, rec_v, rec_d, rec_lat, rec_io = rec._cols
            rec_work, rec_n, ri = rec._work, rec.n, rec.i
        else:
            rec_n = ri = 0
        # the run's LogObserver likewise: its row goes to the writer from here (the call and
        # the unpacking of the sample were about 0.8 us of a logged tick)
        log = next((ob for ob in self.live if type(ob) is LogObserver and ob.opened), None)
        log_append = log.writer.append if log is not None else None
        inline = (rec, log)
        on_tick = [(ob, ob.on_tick) for ob in self.live if ob not in inline]
        on_end = [(ob, ob.on_tick_end) for ob in self.live if ob not in inline and
                  callable(getattr(ob, "on_tick_end", None))]
        controller = eng.controller
        step = controller.step
        check_timing = monitor.check_timing
        check_measurement = monitor.check_measurement
        check_command = monitor.check_command
        link_ok = monitor.link_ok
        isfinite = math.isfinite
        nan = math.nan
        ndarray, f64 = np.ndarray, np.float64
        new_sample = tuple.__new__  # TickSample without its Python-level __new__
        # plain floats per tick: numpy scalars make every later operation (the command sum,
        # the limit, the backend's write, the observers) several times slower
        i, missed = self.i, self.missed
        v_prev, u_prev, r_last, y_last = self.v_prev, self.u_prev, self.r_last, self.y_last
        mode, estop = self.mode, self.estop
        k = self.k_last
        tk = self.t_last
        clock.start()
        try:
            while True:
                tick = clock.wait()
                wake = perf_ns()
                k = tick.index
                if n is not None and k >= n:
                    missed += max(0, n - (k - tick.missed))
                    k, tk = n, n * period
                    break
                missed += tick.missed
                tk = tick.t
                if sigs is not None and sigs.reason:
                    self.exit_reason = sigs.reason
                    self.fault = Fault(sigs.reason, tk, "SIGINT (Ctrl-C)" if sigs.reason ==
                                       "interrupt" else "SIGTERM")
                    break
                if queue:
                    self.v_prev, self.u_prev, self.r_last, self.y_last = \
                        v_prev, u_prev, r_last, y_last
                    self.mode, self.estop = mode, estop
                    for cmd in channel._drain():
                        self.apply(cmd, k)
                    if self.exit_reason == "stopped":
                        break
                    mode, estop, u_prev = self.mode, self.estop, self.u_prev
                    if eng.controller is not controller:
                        controller = eng.controller
                        step = controller.step
                fault = check_timing(tk, tick.missed)
                if fault:
                    self.fault = fault
                    break
                dk = d_at(k) if k < d_n else 0.0
                t_io = perf_ns()
                try:
                    meas = io.read()
                    if type(meas) is not ndarray or meas.ndim != 1 or meas.dtype != f64:
                        meas = np.asarray(meas, dtype=float).reshape(-1)
                except LinkLost as e:
                    fault = monitor.check_link_lost(tk, e)
                    if fault:
                        self.fault = fault
                        break
                    # hold the last command for this period; the controller is not stepped
                    # on a sample it did not get
                    t_r = perf_ns()
                    if mode == "run" and k < ref_n:
                        rk = ref_at(k)
                    else:
                        self.mode = mode
                        rk = self.reference(k, nan)
                        mode = self.mode
                    if estop:  # latched: the safe value, whatever the link does
                        u_prev, v_prev, dk = 0.0, safe, 0.0
                    t_w0 = perf_ns()
                    io.write(v_prev)
                    t_w1 = perf_ns()
                    s = new_sample(TickSample, (
                        k, tk, rk, nan, u_prev, v_prev, dk, tick.lateness,
                        (t_r - t_io) * 1e-9, (t_w0 - t_r) * 1e-9, (t_w1 - t_w0) * 1e-9, True,
                        False, "estop" if estop else mode, held_extra))
                    r_last = rk
                    y_snap = nan
                else:
                    t_r = perf_ns()
                    link_ok()
                    fault = check_measurement(tk, meas, v_prev)
                    yk = float(meas[0])
                    y_last = yk
                    if fault:
                        self.fault = fault
                        break
                    if mode == "run" and k < ref_n:
                        rk = ref_at(k)
                    else:
                        self.mode = mode
                        rk = self.reference(k, yk)
                        mode = self.mode
                    if estop:
                        uk, vk, dk = 0.0, safe, 0.0
                        tick_mode = "estop"
                    else:
                        tick_mode = mode
                        try:
                            uk = step(rk, yk if meas.size == 1 else meas)
                            if type(uk) is not float:
                                uk = _as_float(uk)
                        except Exception as e:  # any failure of the law is a safety stop
                            self.fault = Fault("controller", tk, f"controller.step raised "
                                               f"{type(e).__name__}: {e}")
                            break
                        if not isfinite(uk):
                            self.fault = Fault("controller", tk,
                                               f"non-finite command u = {uk}")
                            break
                        du = uk + dk
                        vk = valve_command(safe, du, v_lo, v_hi)
                        if vk != safe + du:
                            monitor.clamped += 1
                        fault = check_command(tk, vk)  # saturation / chatter
                        if fault:
                            self.fault = fault
                            break
                    t_w0 = perf_ns()
                    io.write(vk)
                    t_w1 = perf_ns()
                    s = new_sample(TickSample, (
                        k, tk, rk, yk, uk, vk, dk, tick.lateness, (t_r - t_io) * 1e-9,
                        (t_w0 - t_r) * 1e-9, (t_w1 - t_w0) * 1e-9, False, False, tick_mode,
                        no_extra if meas.size == 1 else tuple(meas[1:n_ch].tolist())))
                    v_prev, u_prev, r_last, y_snap = vk, uk, rk, yk
                i += 1
                if ri < rec_n:
                    rec_t[ri], rec_r[ri], rec_y[ri], rec_u[ri], rec_v[ri], rec_d[ri], \
                        rec_lat[ri], rec_io[ri] = s[1], s[2], s[3], s[4], s[5], s[6], s[7], \
                        s[8] + s[10]
                if log_append is not None:  # LogObserver.on_tick's row, built here
                    try:
                        extra = s[14]
                        log_append((s[1], s[2], s[3], s[4], s[5], s[6], s[7] * 1e6, *extra,
                                    0.0) if extra else
                                   (s[1], s[2], s[3], s[4], s[5], s[6], s[7] * 1e6, 0.0))
                    except Exception as e:
                        log_append = None
                        self._observer_failed(log, e, tk, on_tick, on_end)
                for ob, fn in on_tick:
                    try:
                        fn(s)
                    except Exception as e:
                        self._observer_failed(ob, e, tk, on_tick, on_end)
                if on_end or ri < rec_n:
                    work = (perf_ns() - wake) * 1e-9
                    if ri < rec_n:
                        rec_work[ri] = work
                        ri += 1
                    for ob, fn in on_end:
                        try:
                            fn(work)
                        except Exception as e:
                            self._observer_failed(ob, e, tk, on_tick, on_end)
                ring[i % n_ring] = tick.lateness
                eng._late_n = i
                eng._snap = (tk, r_last, y_snap, u_prev, s.mode, i, missed)
        finally:
            if rec is not None:
                rec.i = ri
            self.i, self.missed = i, missed
            self.v_prev, self.u_prev, self.r_last, self.y_last = v_prev, u_prev, r_last, y_last
            self.mode, self.estop = mode, estop
            self.k_last, self.t_last = k, tk
            eng._snap = eng._snap[:5] + (i, missed)

    def _observer_failed(self, ob: Any, e: Exception, t: float, on_tick: list,
                         on_end: list) -> None:
        on_tick[:] = [p for p in on_tick if p[0] is not ob]
        on_end[:] = [p for p in on_end if p[0] is not ob]
        if isinstance(e, OSError) and getattr(ob, "fault_name", None):
            # the run's record is being lost (full disk): stop as a safety fault; the
            # observer stays in the list for on_stop (it writes what it still can)
            if self.fault is None:
                self.fault = Fault(ob.fault_name, t, f"{type(e).__name__}: {e}")
            raise _StopTicks from None
        self.live[:] = [o for o in self.live if o is not ob]
        self.errors[_ob_name(ob)] = f"{type(e).__name__}: {e}"

    def report_safe(self) -> None:
        """The final safe-state write as one more sample (``safe=True``) to the observers."""
        s = TickSample(self.k_last, self.t_last,
                       self.r_last if math.isfinite(self.r_last) else math.nan,
                       math.nan, 0.0, self.eng.safe_volts, 0.0, 0.0, 0.0, 0.0, 0.0, False,
                       True, "estop" if self.estop else self.mode,
                       (math.nan,) * (self.eng.caps.n_channels - 1))
        for ob in list(self.live):
            try:
                ob.on_tick(s)
            except Exception as e:
                if isinstance(e, OSError) and getattr(ob, "fault_name", None):
                    if self.fault is None:
                        self.fault = Fault(ob.fault_name, s.t, f"{type(e).__name__}: {e}")
                else:
                    self.live[:] = [o for o in self.live if o is not ob]
                    self.errors[_ob_name(ob)] = f"{type(e).__name__}: {e}"


class _StopTicks(Exception):
    """Raised inside the tick to end the loop after a fault found by an observer."""


def _profile_ticks(t: Any, r: Any, period: float) -> np.ndarray:
    """A ``(t, r)`` profile on the tick grid from its start to its last time."""
    tt = np.asarray(t, dtype=float).reshape(-1)
    rr = np.asarray(r, dtype=float).reshape(-1)
    if tt.size < 1 or tt.shape != rr.shape:
        raise ValueError("expected t and r of equal length (at least 1)")
    if not (np.all(np.isfinite(tt)) and np.all(np.isfinite(rr))):
        raise ValueError("non-finite values in t or r")
    if tt.size > 1 and not np.all(np.diff(tt) > 0):
        raise ValueError("t must increase")
    span = float(tt[-1] - tt[0])
    n = int(round(span / period)) + 1
    if n > 100_000_000:
        raise ValueError(f"profile of {span:g} s is {n} ticks; at most 1e8")
    if tt.size == 1:
        return np.full(1, rr[0])
    return np.interp(tt[0] + np.arange(n) * period, tt, rr)


def _set_gains(controller: Any, gains: Any) -> str | None:
    """Apply gains at a tick boundary; the reason for a refusal, or None."""
    setter = getattr(controller, "set_gains", None)
    if not callable(setter):
        return f"SetGains: {type(controller).__name__} has no set_gains()"
    if not isinstance(gains, dict) or not gains:
        return "SetGains: expected a non-empty dict of gains"
    clean = {}
    for key, val in gains.items():
        if isinstance(val, bool) or not isinstance(val, int | float) or \
                not math.isfinite(float(val)):
            return f"SetGains: {key} must be a finite number, got {val!r}"
        clean[str(key)] = float(val)
    try:
        setter(**clean)
    except TypeError as e:
        return f"SetGains: {e}"
    except ValueError as e:
        return f"SetGains: {e}"
    return None


def _bumpless(controller: Any, r: float, y: float, u: float) -> None:
    init = getattr(controller, "bumpless_init", None)
    controller.reset()
    if callable(init):
        init(r, y, u)


# --------------------------------------------------------------------------------------
# observers the runner uses


class ArrayRecorder:
    """The per-tick arrays of a finite run (the :class:`~servotune.hil.runner.RunResult`).

    Parameters
    ----------
    n : int
        Ticks of the run; the arrays are allocated and touched up front so the loop
        allocates nothing and the resident memory stays flat.
    """

    name = "recorder"

    def __init__(self, n: int) -> None:
        if not isinstance(n, int | np.integer) or n < 1:
            raise ValueError(f"n: expected a positive number of ticks, got {n!r}")
        n = int(n)
        self.n = n
        self.t, self.r, self.y, self.u, self.v, self.d, self.lateness, self.work, \
            self.io_time = (np.full(n, math.nan) for _ in range(9))
        self.i = 0
        self.safe_sample: TickSample | None = None
        # memoryviews of the same arrays: a float stored through one costs half of a numpy
        # __setitem__ (nine stores a tick, about 0.4 us saved)
        self._cols = tuple(memoryview(a) for a in (self.t, self.r, self.y, self.u, self.v,
                                                    self.d, self.lateness, self.io_time))
        self._work = memoryview(self.work)

    def on_start(self, info: RunInfo) -> None:
        """Before the first tick.

        Parameters
        ----------
        info : RunInfo
        """
        self.i = 0

    def on_tick(self, s: TickSample) -> None:
        """After the write of every executed tick, and once for the safe-state write.

        Parameters
        ----------
        s : TickSample
        """
        _k, tk, rk, yk, uk, vk, dk, late, t_read, _t_upd, t_write, _held, safe, _m, _x = s
        if safe:
            self.safe_sample = s
            return
        i = self.i
        if i >= self.n:
            return
        t, r, y, u, v, d, lat, io = self._cols
        t[i], r[i], y[i], u[i], v[i], d[i], lat[i], io[i] = \
            tk, rk, yk, uk, vk, dk, late, t_read + t_write

    def on_tick_end(self, work: float) -> None:
        """The tick's total work time.

        Parameters
        ----------
        work : float
            Wake-up to the end of the observers (s).
        """
        i = self.i
        if i < self.n:
            self._work[i] = work
            self.i = i + 1

    def on_stop(self, end: RunEnd) -> None:
        """After the safe state and the backend's close.

        Parameters
        ----------
        end : RunEnd
        """
        pass

    def arrays(self) -> dict[str, np.ndarray]:
        """Copies of the recorded ticks: t, r, y, u, v, d, lateness, work, io_time."""
        i = self.i
        return {k: getattr(self, k)[:i].copy() for k in
                ("t", "r", "y", "u", "v", "d", "lateness", "work", "io_time")}


class LogObserver:
    """Streams the ticks to a CSV or Parquet log (:class:`~servotune.hil.log.LogWriter`).

    Columns ``t, r, y, u, v, d, lateness_us``, the extra channels ``y1, ...``, then
    ``safe`` (1 on the final safe-state row, else 0). The file is created in ``on_start``
    (after the backend opened), so a run that never started leaves an earlier log alone.
    A write error (``OSError``, e.g. a full disk) is the safety fault ``"log"``.

    Parameters
    ----------
    path : str or Path
    flush_every : float
        Seconds of rows per chunk.
    """

    name = "log"
    fault_name = "log"

    def __init__(self, path: Any, *, flush_every: float = 0.1) -> None:
        self.path = Path(path)
        self.flush_every = flush_every
        if self.path.suffix.lower() in (".parquet", ".pq"):
            try:  # a user error before the run, not a fault in it
                import pyarrow  # noqa: F401
            except ImportError:
                raise ValueError(f"log: {self.path.name} needs pyarrow: pip install "
                                 "'servotune[parquet]'") from None
        self.writer = None
        self.rows = 0

    @property
    def opened(self) -> bool:
        """Whether the log file was created (the run got as far as its first tick)."""
        return self.writer is not None

    def on_start(self, info: RunInfo) -> None:
        """Before the first tick.

        Parameters
        ----------
        info : RunInfo
        """
        cols = ["t", "r", "y", "u", "v", "d", "lateness_us", *info.channels[1:], "safe"]
        self.writer = LogWriter(self.path, cols, rate_hz=info.rate_hz,
                                flush_every=self.flush_every)
        self._append = self.writer.append

    def on_tick(self, s: TickSample) -> None:
        """After the write of every executed tick, and once for the safe-state write.

        Parameters
        ----------
        s : TickSample
        """
        _k, t, r, y, u, v, d, late, _tr, _tu, _tw, _held, safe, _mode, extra = s
        if extra:
            self._append((t, r, y, u, v, d, late * 1e6, *extra, 1.0 if safe else 0.0))
        else:
            self._append((t, r, y, u, v, d, late * 1e6, 1.0 if safe else 0.0))

    def on_stop(self, end: RunEnd) -> None:
        """After the safe state and the backend's close.

        Parameters
        ----------
        end : RunEnd
        """
        if self.writer is not None:
            self.writer.close()


class IdentObserver:
    """On-line identification: ``model.update(v - safe, y)`` on every tick with a sample.

    ``v - safe`` is the valve deviation actually applied (after the limits, with the
    disturbance). An error disables the observer (the engine records it); the rig goes on.

    Parameters
    ----------
    model : object
        With ``update(u, y)``, e.g. :class:`servotune.ident.RLS`.
    """

    name = "ident"

    def __init__(self, model: Any) -> None:
        if not callable(getattr(model, "update", None)):
            raise TypeError("online_ident: expected an object with update(u, y)")
        self.model = model
        self.safe = 0.0

    def on_start(self, info: RunInfo) -> None:
        """Before the first tick.

        Parameters
        ----------
        info : RunInfo
        """
        self.safe = info.safe_volts

    def on_tick(self, s: TickSample) -> None:
        """After the write of every executed tick, and once for the safe-state write.

        Parameters
        ----------
        s : TickSample
        """
        if not s.held and not s.safe:
            self.model.update(s.v - self.safe, s.y)

    def on_stop(self, end: RunEnd) -> None:
        """After the safe state and the backend's close.

        Parameters
        ----------
        end : RunEnd
        """
        pass


class StatusObserver:
    """Calls ``status(t, r, y, u, lateness)`` every ``every`` seconds of ticks.

    Parameters
    ----------
    status : callable
    every : float
        Seconds of ticks between calls.
    """

    name = "status"

    def __init__(self, status: Callable[[float, float, float, float, float], None],
                 every: float = 0.25) -> None:
        if not callable(status):
            raise TypeError("status: expected a callable status(t, r, y, u, lateness)")
        self.status = status
        self.every = float(every)
        self._n = 1
        self._left = 1

    def on_start(self, info: RunInfo) -> None:
        """Before the first tick.

        Parameters
        ----------
        info : RunInfo
        """
        self._n = max(1, int(round(self.every * info.rate_hz)))
        self._left = 1  # the first tick reports

    def on_tick(self, s: TickSample) -> None:
        """After the write of every executed tick, and once for the safe-state write.

        Parameters
        ----------
        s : TickSample
        """
        # a countdown, not ``i % n``: the common tick is one subtraction and one test
        left = self._left - 1
        if left:
            self._left = left
            return
        if s[12]:  # the safe-state row is not a status
            self._left = 1
            return
        self._left = self._n
        self.status(s[1], s[2], s[3], s[4], s[7])

    def on_stop(self, end: RunEnd) -> None:
        """After the safe state and the backend's close.

        Parameters
        ----------
        end : RunEnd
        """
        pass
