"""Safety layer of the HIL loop: output limits and the faults that put the rig in its safe state.

The pneumatic thesis (section 6.1) names safety as a reason for HIL: an aggressive gain set
by mistake "may harm anyone in the scene or cause a potential damage to the components". The runner
checks every tick, in this order, and on the first fault drives the backend to its safe
state (valve centre, 5 V on the thesis' 5/3 valve), stops, flushes the log and records the
:class:`Fault`:

==================  =========================================================================
name                fires when
==================  =========================================================================
``link_lost``       the backend has raised ``LinkLost`` for longer than ``link_timeout`` s
                    (the rig stopped answering); shorter gaps are ridden through with the
                    last command held, and counted
``overrun``         ``max_missed`` or more consecutive deadlines were missed
``sensor_nan``      a measurement is NaN or infinite
``sensor_range``    a measurement is outside the backend calibration's volt range
                    (broken wire, shorted potentiometer)
``soft_limit``      the position leaves ``[y_min, y_max]`` (engineering units)
``sensor_frozen``   the measurement has not changed by more than ``frozen_tol`` for
                    ``frozen_time`` s while the valve was open (``|v - safe| > open_band``)
``controller``      the controller raised or returned a non-finite command
``saturation``      the (limited) command stayed on one rail (``v_min`` or ``v_max``, within
                    ``rail_band``) for more than ``rail_time`` s; a rail equal to the safe
                    value does not count
``chatter``         the command went from one rail to the other more than
                    ``max_reversals`` times within one second (a bang-bang limit cycle,
                    e.g. an absurd gain)
``interrupt``       SIGINT (Ctrl-C) arrived
``terminate``       SIGTERM arrived
``backend``         the backend raised anything else (driver error); recorded, not re-raised
``log``             the run log could not be written (``OSError``, e.g. a full disk): the
                    record of the run is being lost (:mod:`servotune.hil.engine`)
==================  =========================================================================

The command limit is not a fault: every command is clamped to ``[v_min, v_max]`` (0-10 V for
the thesis' valve) before it is written, and the number of clamped ticks is reported. A
command that *stays* clamped, or bangs between the two clamps, is one: ``saturation`` and
``chatter`` (:meth:`SafetyMonitor.check_command`, called after the limit).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from servotune._checks import (
    check_finite_float,
    check_nonneg_float,
    check_positive_float,
    check_positive_int,
)
from servotune.hil.io.base import Calibration

__all__ = ["Fault", "SafetyConfig", "SafetyMonitor", "FAULT_NAMES"]

FAULT_NAMES = ("link_lost", "overrun", "sensor_nan", "sensor_range", "soft_limit",
               "sensor_frozen", "controller", "saturation", "chatter", "interrupt",
               "terminate", "backend", "log")


@dataclass(frozen=True)
class Fault:
    """Which safety path fired, when (s since the start of the run) and why."""

    name: str
    time: float
    detail: str

    def to_dict(self) -> dict:
        return {"name": self.name, "time": self.time, "detail": self.detail}

    def __str__(self) -> str:
        return f"{self.name} at t = {self.time:.4f} s: {self.detail}"


@dataclass(frozen=True)
class SafetyConfig:
    """Limits of the safety layer (defaults for the pneumatic thesis' rig, 100 mm stroke in cm).

    Parameters
    ----------
    v_min, v_max : float
        Absolute actuator command limits (V); the thesis' valve takes 0-10 V.
    y_min, y_max : float or None
        Position soft limits in engineering units; None disables that side. Defaults keep
        the piston 5 mm away from both end stops of the 0-10 cm stroke.
    frozen_time : float
        Seconds the sensor may stay unchanged while the valve is open; 0 disables the check.
        0.5 s: long enough that stiction at a small opening (the PID integrator needs time
        to break it loose) is not mistaken for a dead sensor.
    frozen_tol : float
        Changes up to this size (units) count as "unchanged"; 0 means bit-identical.
    open_band : float
        The valve counts as open when ``|v - safe_volts| > open_band`` (V).
    max_missed : int
        Consecutive missed deadlines that trip ``overrun`` (10 = 10 ms blind at 1 kHz).
    link_timeout : float
        A link silent for longer than this (s, from the first period the backend reported
        it late) trips ``link_lost``. 50 ms rides through the stalls of a non-real-time
        process on a virtual machine (a few ms at p99.9, tens of ms at worst) with the
        last command held; on real hardware use about ten periods or fewer (e.g. 0.01 at
        1 kHz), bounded by how far the plant may drift with the valve held.
    link_lost_periods : int, optional
        Older form of the same limit, in periods; when given it replaces
        ``link_timeout`` (``link_lost_periods`` x period).
    rail_band : float
        A command within ``rail_band`` V of ``v_min`` or ``v_max`` counts as on that rail
        (for ``saturation`` and ``chatter``); below half the command range.
    rail_time : float
        Seconds the command may stay on one rail before ``saturation`` trips; 0 disables.
        2 s: an 8 cm step of the tuned PID saturates the virtual rig's valve for 50 ms (a
        slower real valve for longer); a valve held open for seconds means the loop lost
        control (piston on an end stop, sign error, broken actuator).
    max_reversals : int
        Rail-to-rail reversals allowed within any one second before ``chatter`` trips; 0
        disables. 10: the tuned loops of the reproduce study never go from one rail to the
        other; an absurd gain (kp = 1e6 on the virtual rig) does 33-40 times a second, and
        any kp from the ultimate gain (about 4) up does more than 10.
    """

    v_min: float = 0.0
    v_max: float = 10.0
    y_min: float | None = 0.5
    y_max: float | None = 9.5
    frozen_time: float = 0.5
    frozen_tol: float = 0.0
    open_band: float = 1.0
    max_missed: int = 10
    link_timeout: float = 0.05
    link_lost_periods: int | None = None
    rail_band: float = 0.01
    rail_time: float = 2.0
    max_reversals: int = 10

    def __post_init__(self) -> None:
        v_min = check_finite_float("v_min", self.v_min)
        v_max = check_finite_float("v_max", self.v_max)
        if v_min >= v_max:
            raise ValueError(f"v_max: expected > v_min ({v_min}), got {v_max}")
        for name in ("y_min", "y_max"):
            val = getattr(self, name)
            if val is not None:
                check_finite_float(name, val)
        if self.y_min is not None and self.y_max is not None and self.y_min >= self.y_max:
            raise ValueError(f"y_max: expected > y_min ({self.y_min}), got {self.y_max}")
        check_nonneg_float("frozen_time", self.frozen_time)
        check_nonneg_float("frozen_tol", self.frozen_tol)
        check_nonneg_float("open_band", self.open_band)
        check_positive_int("max_missed", self.max_missed)
        check_positive_float("link_timeout", self.link_timeout)
        if self.link_lost_periods is not None:
            check_positive_int("link_lost_periods", self.link_lost_periods)
        band = check_nonneg_float("rail_band", self.rail_band)
        if band >= 0.5 * (v_max - v_min):
            raise ValueError(f"rail_band: expected < half the command range "
                             f"({0.5 * (v_max - v_min):g} V), got {band:g}")
        check_nonneg_float("rail_time", self.rail_time)
        check_positive_int("max_reversals", self.max_reversals, minimum=0)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: dict) -> SafetyConfig:
        if not isinstance(d, dict):
            raise ValueError(f"safety: expected a JSON object of limits, got "
                             f"{type(d).__name__}")
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"safety: unknown keys {sorted(unknown)}")
        return cls(**d)


class SafetyMonitor:
    """Per-tick checks of :class:`SafetyConfig` (state: frozen-sensor and miss counters).

    Each ``check_*`` returns a :class:`Fault` or None; the runner acts on the first fault.
    """

    def __init__(self, config: SafetyConfig, calibration: Calibration, period: float,
                 safe_volts: float) -> None:
        self.config = config
        self.calibration = calibration
        self.period = float(period)
        self.safe_volts = float(safe_volts)
        if not config.v_min <= self.safe_volts <= config.v_max:
            raise ValueError(f"safe_volts: {self.safe_volts} V is outside the command limits "
                             f"[{config.v_min}, {config.v_max}] V")
        self._frozen_ticks = (int(math.ceil(config.frozen_time / self.period))
                              if config.frozen_time > 0 else 0)
        # the rails as plain-float thresholds; a rail that is the safe value (a one-sided
        # actuator resting at v_min) is where the loop is meant to sit, not saturation
        band = config.rail_band
        self._rail_hi = config.v_max - band
        self._rail_lo = config.v_min + band
        self._hi_counts = not self.safe_volts >= self._rail_hi
        self._lo_counts = not self.safe_volts <= self._rail_lo
        self.reset()

    def reset(self) -> None:
        self._missed_run = 0
        self._lost_run = 0
        self._t_lost: float | None = None
        #: periods ridden through with the command held, and the longest such gap (s)
        self.link_held = 0
        self.link_longest = 0.0
        self._last_y = math.nan
        self._same = 0
        self.clamped = 0
        self._rail = 0            # the rail the command is on now: -1, 0 (neither), +1
        self._rail_t0 = 0.0       # when it arrived there
        self._last_rail = 0       # the last rail it touched (for reversals)
        # times of the latest max_reversals + 1 reversals: a full ring spanning <= 1 s is
        # "more than max_reversals per second"
        self._reversals: deque[float] = deque(maxlen=self.config.max_reversals + 1)

    def limit(self, v: float) -> float:
        """Clamp an absolute command to ``[v_min, v_max]`` (counts the clamped ticks)."""
        c = self.config
        if v < c.v_min:
            self.clamped += 1
            return c.v_min
        if v > c.v_max:
            self.clamped += 1
            return c.v_max
        return v

    def check_command(self, t: float, v: float) -> Fault | None:
        """Saturation and chatter of the limited command ``v`` (V) written at time ``t`` (s).

        Call once per executed tick, after :meth:`limit`. Returns a ``saturation`` Fault when
        ``v`` has been on one rail (within ``rail_band`` of ``v_min`` / ``v_max``, and that
        rail is not the safe value) for more than ``rail_time`` s, a ``chatter`` Fault when
        it reached the opposite rail more than ``max_reversals`` times within one second,
        otherwise None. Plain float comparisons: a fraction of a microsecond per tick.
        """
        if v >= self._rail_hi:
            rail = 1 if self._hi_counts else 0
        elif v <= self._rail_lo:
            rail = -1 if self._lo_counts else 0
        else:
            self._rail = 0
            return None
        if rail == 0:
            self._rail = 0
            return None
        c = self.config
        if rail != self._rail:
            self._rail = rail
            self._rail_t0 = t
            if rail == -self._last_rail and c.max_reversals:
                self._last_rail = rail
                ring = self._reversals
                ring.append(t)
                if len(ring) == ring.maxlen and t - ring[0] <= 1.0:
                    return Fault("chatter", t, f"{len(ring)} rail-to-rail reversals of the "
                                 f"command in {t - ring[0]:.3g} s (limit "
                                 f"{c.max_reversals} per second): the loop is banging "
                                 f"between {c.v_min:g} and {c.v_max:g} V")
            self._last_rail = rail
            return None
        if c.rail_time and t - self._rail_t0 > c.rail_time:
            where = c.v_max if rail > 0 else c.v_min
            return Fault("saturation", t, f"command on the {where:g} V rail for "
                         f"{t - self._rail_t0:.3g} s (limit {c.rail_time:g} s)")
        return None

    def check_timing(self, t: float, missed: int) -> Fault | None:
        """Overrun: consecutive missed deadlines (a tick on time resets the count)."""
        self._missed_run = self._missed_run + missed if missed else 0
        if self._missed_run >= self.config.max_missed:
            return Fault("overrun", t, f"{self._missed_run} consecutive deadlines missed "
                         f"(limit {self.config.max_missed}, period "
                         f"{self.period * 1e3:g} ms)")
        return None

    def link_ok(self) -> None:
        self._lost_run = 0
        self._t_lost = None

    @property
    def link_timeout(self) -> float:
        """The effective link timeout (s): ``link_lost_periods`` periods when given."""
        c = self.config
        return c.link_lost_periods * self.period if c.link_lost_periods is not None \
            else c.link_timeout

    def check_link_lost(self, t: float, error: BaseException) -> Fault | None:
        """One more period without an answer from the rig: ridden through (counted) while
        the link has been silent for at most ``link_timeout``, a fault after that."""
        self._lost_run += 1
        if self._t_lost is None:
            self._t_lost = t
        gap = t - self._t_lost + self.period  # this period included
        limit = self.link_timeout
        if gap > limit + 1e-9 * self.period:
            return Fault("link_lost", t, f"no answer from the rig for {1e3 * gap:.4g} ms "
                         f"({self._lost_run} periods; link timeout {1e3 * limit:g} ms): "
                         f"{error}")
        self.link_held += 1
        if gap > self.link_longest:
            self.link_longest = gap
        return None

    def check_measurement(self, t: float, y: np.ndarray, v_prev: float) -> Fault | None:
        """Sensor NaN, out of calibrated range, position soft limits, frozen sensor.

        ``y`` is the measurement vector in engineering units, ``v_prev`` the command that was
        on the valve during the last period (what moves the piston into this sample).
        """
        cal = self.calibration
        if type(y) is np.ndarray and y.size == 1 and type(cal) is Calibration \
                and y.dtype.kind == "f" and cal.gain != 0:
            # the common one-channel case in plain floats (the same IEEE operations as
            # Calibration.to_volts / in_range, without five numpy calls per tick); any
            # failure goes through the general checks below for the fault and its message
            pos = float(y.item())
            volts = (pos - cal.offset) / cal.gain
            fast_ok = math.isfinite(pos) and math.isfinite(volts) and \
                volts >= cal.v_min and volts <= cal.v_max
        else:
            fast_ok = False
        if not fast_ok:
            if not np.all(np.isfinite(y)):
                return Fault("sensor_nan", t, f"non-finite measurement {y.tolist()}")
            volts = cal.to_volts(y)
            if not cal.in_range(volts):
                return Fault("sensor_range", t, f"sensor reads {np.round(volts, 4).tolist()} "
                             f"V, outside the calibrated range [{cal.v_min}, {cal.v_max}] V")
            pos = float(y[0])
        c = self.config
        if c.y_min is not None and pos < c.y_min:
            return Fault("soft_limit", t, f"position {pos:.4g} {cal.unit} below the soft "
                         f"limit {c.y_min:g} {cal.unit}")
        if c.y_max is not None and pos > c.y_max:
            return Fault("soft_limit", t, f"position {pos:.4g} {cal.unit} above the soft "
                         f"limit {c.y_max:g} {cal.unit}")
        if self._frozen_ticks:
            valve_open = abs(v_prev - self.safe_volts) > c.open_band
            if valve_open and abs(pos - self._last_y) <= c.frozen_tol:
                self._same += 1
            else:
                self._same = 0
            self._last_y = pos
            if self._same >= self._frozen_ticks:
                return Fault("sensor_frozen", t, f"position stuck at {pos:.6g} {cal.unit} for "
                             f"{self._same * self.period:.3g} s with the valve open "
                             f"(|v - {self.safe_volts:g} V| > {c.open_band:g} V)")
        return None
