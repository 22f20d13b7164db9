"""Fixed-rate scheduling for the hardware-in-the-loop runner.

The pneumatic thesis runs its HIL loop at Ts = 1 ms under MATLAB Real-Time Windows Target (section
5.2); servotune runs the same loop from Python on an ordinary Linux kernel. Three clocks share one
interface (``start()``, ``wait() -> Tick``, ``period``):

- :class:`Ticker` -- wall-clock ticks on the monotonic clock, *hybrid sleep then spin*:
  ``time.sleep`` until a margin before the deadline, then a busy wait on
  ``time.perf_counter_ns`` up to the deadline. The margin adapts to the kernel's wake-up
  latency (below).
- :class:`SimulatedClock` -- no waiting at all: tick ``k`` is at ``k * period`` and is never
  late. With the virtual rig in lockstep mode this runs a HIL session as fast as the CPU
  allows, sample for sample what the real-time loop does when it keeps its deadlines.
- :class:`ExternalClock` -- the backend paces the loop (a DAQ card in hardware-timed single
  point mode blocks in ``read()`` until its sample clock); lateness is measured against the
  software time base and used only for statistics.

Overrun policy (all clocks): a tick that wakes up at or after the *next* deadline has missed
the deadlines in between. Those ticks are **skipped, not run late in a burst**: the clock
jumps to the latest deadline that has passed, ``Tick.missed`` says how many were skipped, and
``Tick.index`` keeps counting periods since ``start()`` so the reference stays aligned with
wall time. The safety layer turns a run of consecutive misses into a fault
(:mod:`servotune.hil.safety`).

Adaptive margin: the margin must exceed how late ``time.sleep`` wakes, and that varies a
lot: tens of microseconds on an idle bare-metal kernel, but on the 2-core development VM
(whose idle vCPU halts and is woken by the host) a SCHED_FIFO task's sleep overshot by
41 us median, 324 us at p99 and 3 ms at p99.9 (20,000 sleeps; README, "HIL loop"). A
fixed 200 us margin then makes about 1 % of the ticks late. So the Ticker
measures each sleep's overshoot and keeps the margin at ``1.5 x`` a peak-hold of recent
overshoots (the peak decays by 0.1 % per tick, a time constant of 1000 ticks), never below
``spin`` and never above ``spin_max`` (half a period by default, so the spin takes at most
half of each period: a SCHED_FIFO task that never sleeps would run into the kernel's
real-time throttling, and a normal task would be preempted as a CPU hog). ``spin_max =
spin`` gives a fixed margin; ``spin = 0`` the plain sleep loop.

Periodic interference: on the development VM, in some runs the late ticks come exactly
10 periods apart for the whole run, 50-220 us late each: a 10 ms disturbance outside the
process (it shows with the bare Ticker loop too) that is phase-locked to the loop's grid
because both derive from the same clock, so it hits the same spot before every 10th
deadline. ``dodge=True`` (opt-in) watches for that: seven late ticks (> 20 us) in a row
at the same spacing of 2-50 periods shift the grid by half a period (at most every 0.25 s),
which moves the deadlines away from the disturbance. Tick indices keep counting; the period
in which the shift happens is 1.5 periods long. ``Ticker.phase_shifts`` counts the shifts.
It is off by default because on that VM the disturbance often came back at the new phase
(up to 28 shifts a minute, each a 1.5-period sample) and the measured p99 was better in some
runs and worse in others (README, "HIL loop"); a clean phase-locked disturbance it removes
(tests/test_hil_clock.py).

:func:`realtime` asks the kernel for SCHED_FIFO, pins the process to one CPU and keeps the
garbage collector out of the loop; where the process is not permitted to, it warns and goes
on at normal priority.
"""

from __future__ import annotations

import gc
import os
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

from servotune._checks import check_nonneg_float, check_positive_float

__all__ = ["Tick", "Ticker", "SimulatedClock", "ExternalClock", "RealtimeStatus", "realtime",
           "heap_frozen", "DEFAULT_SPIN", "SPIN_MAX_FRACTION"]

#: default busy-wait margin before each deadline (s); Linux wakes ``time.sleep`` 50-100 us
#: late on an idle, non-real-time kernel, so 200 us covers the common case with margin
DEFAULT_SPIN = 200e-6
#: default upper bound of the adaptive margin, as a fraction of the period
SPIN_MAX_FRACTION = 0.5
#: the adaptive margin is this many times the recent peak sleep overshoot
_SPIN_GAIN = 1.5
#: per-tick decay of that peak (time constant 1000 ticks)
_PEAK_DECAY = 0.999
#: periodic-interference dodge: a tick later than this (ns) counts as late ...
_DODGE_LATE_NS = 20_000
#: ... and this many equal spacings (2..50 periods) between late ticks in a row shift the grid
_DODGE_RUN = 6
#: at most one shift per this many seconds
_DODGE_EVERY_S = 0.25


@dataclass(frozen=True)
class Tick:
    """One period of the loop.

    Attributes
    ----------
    index : int
        Periods since ``start()`` (tick ``k`` is due at ``k * period``).
    t : float
        Nominal time of the tick, ``index * period`` (s).
    lateness : float
        Wake-up time minus deadline (s), >= 0 for the wall clocks, 0 for the simulated one.
    missed : int
        Deadlines skipped just before this tick (overrun policy in the module docstring).
    """

    index: int
    t: float
    lateness: float
    missed: int



def _skip_to_latest(clock, k: int, late_ns: int) -> Tick:
    """The overrun policy shared by the wall clocks: a tick ``late_ns`` after deadline ``k``
    skips to the latest deadline that has passed (run it, not a burst of stale ones)."""
    missed = late_ns // clock._period_ns
    if missed:
        k += missed
        late_ns -= missed * clock._period_ns
    clock._next = k + 1
    return Tick(k, k * clock.period, late_ns * 1e-9, int(missed))

class Ticker:
    """Wall-clock ticks at a fixed period: sleep until a margin before the deadline, then spin.

    Parameters
    ----------
    period : float
        Tick period (s), e.g. 0.001 for the thesis' 1 kHz loop.
    spin : float
        Smallest busy-wait margin (s) before each deadline; 0 with the default ``spin_max``
        means sleep only, no spin and no adaptation (the plain ``time.sleep`` loop the
        benchmark compares against).
    spin_max : float, optional
        Largest margin (s) the adaptation may reach (module doc); default
        ``SPIN_MAX_FRACTION * period`` (0 when ``spin`` is 0), at least ``spin``.
        ``spin_max = spin`` fixes the margin; a margin of a period or more never sleeps
        (at rates above 2.5 kHz the default 200 us ``spin`` is already half a period or
        more: no adaptation there).
    dodge : bool
        Shift the grid by half a period when late ticks recur at a fixed spacing (module
        doc, "Periodic interference"); off by default, and never for the plain sleep loop
        (``spin = 0``).

    Attributes
    ----------
    margin : float
        The current margin (s).
    """

    def __init__(self, period: float, *, spin: float = DEFAULT_SPIN,
                 spin_max: float | None = None, dodge: bool = False) -> None:
        self.period = check_positive_float("period", period)
        self.spin = check_nonneg_float("spin", spin)
        if spin_max is None:  # no spin: the plain sleep loop, unless asked to adapt
            spin_max = max(self.spin, SPIN_MAX_FRACTION * self.period) if self.spin else 0.0
        self.spin_max = check_nonneg_float("spin_max", spin_max)
        if self.spin_max < self.spin:
            raise ValueError(f"spin_max: expected >= spin ({self.spin}), got {spin_max}")
        self._period_ns = int(round(self.period * 1e9))
        self._spin_ns = int(round(self.spin * 1e9))
        self._spin_max_ns = int(round(self.spin_max * 1e9))
        self._margin_ns = self._spin_ns
        self._peak_ns = 0.0
        self._t0 = 0
        self._next = 0
        self._started = False
        self.dodge = bool(dodge) and self.spin > 0
        self.phase_shifts = 0
        self._late_k: int | None = None
        self._late_gap = 0
        self._late_run = 0
        self._shift_k = -(1 << 62)
        self._dodge_every = max(1, int(round(_DODGE_EVERY_S / self.period)))

    @property
    def margin(self) -> float:
        return self._margin_ns * 1e-9

    def start(self) -> None:
        """Make *now* tick 0; the first ``wait()`` returns it immediately."""
        self._t0 = time.perf_counter_ns()
        self._next = 0
        self._started = True

    def wait(self) -> Tick:
        """Block until the next deadline and return its :class:`Tick`."""
        if not self._started:
            raise RuntimeError("Ticker.wait() called before start()")
        k = self._next
        deadline = self._t0 + k * self._period_ns
        now = time.perf_counter_ns()
        margin = self._margin_ns
        remaining = deadline - now
        adaptive = self._spin_max_ns > self._spin_ns
        if remaining > margin:
            time.sleep((remaining - margin) * 1e-9)
            if adaptive:
                self._adapt(time.perf_counter_ns() - (deadline - margin))
        elif adaptive:
            self._adapt(0)  # no sleep this tick (work ran long): the peak still decays
        while True:
            now = time.perf_counter_ns()
            if now >= deadline:
                break
        tick = _skip_to_latest(self, k, now - deadline)
        if self.dodge and now - deadline > _DODGE_LATE_NS:
            self._watch_periodic(tick.index)
        return tick

    def _watch_periodic(self, k: int) -> None:
        """Shift the grid by half a period when late ticks recur at a fixed spacing."""
        gap = 0 if self._late_k is None else k - self._late_k
        self._late_k = k
        if 2 <= gap <= 50 and gap == self._late_gap:
            self._late_run += 1
        else:
            self._late_gap, self._late_run = gap, 1
        if self._late_run >= _DODGE_RUN and k - self._shift_k >= self._dodge_every:
            self._t0 += self._period_ns // 2
            self._shift_k = k
            self._late_run = 0
            self.phase_shifts += 1

    def _adapt(self, overshoot_ns: int) -> None:
        """Margin = 1.5 x the decaying peak of sleep overshoots, within [spin, spin_max];
        called once per tick, with 0 when the tick did not sleep."""
        peak = self._peak_ns * _PEAK_DECAY
        if overshoot_ns > peak:
            # held no higher than what spin_max can absorb: a long stall must not keep
            # the margin at its maximum for longer than a stall at the limit would
            peak = min(float(overshoot_ns), self._spin_max_ns / _SPIN_GAIN)
        self._peak_ns = peak
        m = int(_SPIN_GAIN * peak)
        self._margin_ns = min(max(m, self._spin_ns), self._spin_max_ns)

    def now(self) -> float:
        """Seconds since ``start()`` on the monotonic clock."""
        return (time.perf_counter_ns() - self._t0) * 1e-9


class SimulatedClock:
    """Ticks on a simulated time axis: never waits, never late (as-fast-as-possible runs)."""

    def __init__(self, period: float) -> None:
        self.period = check_positive_float("period", period)
        self._next = 0

    def start(self) -> None:
        self._next = 0

    def wait(self) -> Tick:
        k = self._next
        self._next = k + 1
        return Tick(k, k * self.period, 0.0, 0)

    def now(self) -> float:
        return self._next * self.period


class ExternalClock:
    """The backend paces the loop (hardware-timed DAQ); ``wait()`` only keeps the books.

    Each ``wait()`` is one hardware sample. Lateness is the wall time since ``start()`` minus
    ``index * period``; when it exceeds a period the backend has dropped samples and the same
    skip-and-count policy as :class:`Ticker` applies.
    """

    def __init__(self, period: float) -> None:
        self.period = check_positive_float("period", period)
        self._period_ns = int(round(self.period * 1e9))
        self._t0 = 0
        self._next = 0

    def start(self) -> None:
        self._t0 = time.perf_counter_ns()
        self._next = 0

    def wait(self) -> Tick:
        k = self._next
        return _skip_to_latest(self, k, max(0, time.perf_counter_ns()
                                            - (self._t0 + k * self._period_ns)))

    def now(self) -> float:
        return (time.perf_counter_ns() - self._t0) * 1e-9


@dataclass(frozen=True)
class RealtimeStatus:
    """What :func:`realtime` obtained: scheduler, CPU, GC state and the warnings it raised."""

    requested: bool
    sched_fifo: bool = False
    priority: int | None = None
    cpu: int | None = None
    gc_disabled: bool = False
    warnings: tuple[str, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict:
        return {"requested": self.requested, "sched_fifo": self.sched_fifo,
                "priority": self.priority, "cpu": self.cpu, "gc_disabled": self.gc_disabled,
                "warnings": list(self.warnings)}


@contextmanager
def heap_frozen() -> Iterator[bool]:
    """Keep the objects alive at the start of the block out of the garbage collector's
    full collections while the block runs (``gc.freeze``), then hand them back.

    A full (generation-2) collection walks every tracked object of the process: about
    15 ms in a bare rig server and about 90 ms in a process that has imported
    python-control, scipy and matplotlib (measured on the two-core test machine, idle;
    two to four times that with the cores shared). At 1 kHz that is tens of missed
    deadlines, or a rig server silent for longer than the link timeout. With the heap
    frozen, a collection walks only what the block itself created. The collector stays
    on: reference cycles made in the block are still freed.

    Yields
    ------
    bool
        True when this block froze the heap; False when something else had frozen
        objects already (then it is left as it is, and nothing is unfrozen on exit).
    """
    if gc.get_freeze_count():
        yield False
        return
    gc.freeze()
    try:
        yield True
    finally:
        gc.unfreeze()


@contextmanager
def realtime(enable: bool = True, *, priority: int = 80,
             cpu: int | None = None) -> Iterator[RealtimeStatus]:
    """Run the enclosed block with real-time scheduling, a pinned CPU and the GC held off.

    Parameters
    ----------
    enable : bool
        False yields a status that records nothing was asked (so callers need no branch).
    priority : int
        SCHED_FIFO priority (1-99); 80 leaves room above for kernel threads that must preempt.
    cpu : int, optional
        CPU to pin to; default the last CPU this process may run on (CPU 0 takes most
        interrupts on a stock kernel).

    Yields
    ------
    RealtimeStatus
        What was actually obtained. Anything refused (no CAP_SYS_NICE, no affinity support)
        is reported by a ``RuntimeWarning`` and in ``status.warnings``; the run goes on.

    Notes
    -----
    The garbage collector is frozen (``gc.freeze``) and disabled for the block, then restored:
    a generation-2 collection takes milliseconds, i.e. several deadlines at 1 kHz. The loop
    allocates little (preallocated buffers), so memory stays flat without it.
    Scheduler policy and affinity are restored on exit.
    """
    if not enable:
        yield RealtimeStatus(requested=False)
        return
    notes: list[str] = []
    old_policy = old_param = old_affinity = None
    fifo = False
    pinned = None
    try:
        old_policy = os.sched_getscheduler(0)
        old_param = os.sched_getparam(0)
        lo = os.sched_get_priority_min(os.SCHED_FIFO)
        hi = os.sched_get_priority_max(os.SCHED_FIFO)
        prio = min(max(int(priority), lo), hi)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        fifo = True
    except (AttributeError, OSError) as e:
        notes.append(f"SCHED_FIFO not granted ({type(e).__name__}: {e}); running at normal "
                     "priority")
    try:
        old_affinity = os.sched_getaffinity(0)
        target = max(old_affinity) if cpu is None else int(cpu)
        os.sched_setaffinity(0, {target})
        pinned = target
    except (AttributeError, OSError, ValueError) as e:
        notes.append(f"CPU pinning not granted ({type(e).__name__}: {e})")
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    for msg in notes:
        warnings.warn(f"--realtime: {msg}", RuntimeWarning, stacklevel=3)
    try:
        yield RealtimeStatus(requested=True, sched_fifo=fifo, priority=prio if fifo else None,
                             cpu=pinned, gc_disabled=True, warnings=tuple(notes))
    finally:
        if gc_was_enabled:
            gc.enable()
        gc.unfreeze()
        if fifo and old_policy is not None:
            try:
                os.sched_setscheduler(0, old_policy, old_param)
            except OSError:
                pass
        if pinned is not None and old_affinity is not None:
            try:
                os.sched_setaffinity(0, old_affinity)
            except OSError:
                pass
