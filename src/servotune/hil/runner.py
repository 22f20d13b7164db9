"""The hardware-in-the-loop runner: read -> controller.step(r, y) -> limit -> write -> log.

The pneumatic thesis' chapters 3.5-3.6 and 5.7: the controller verified off-line is applied to the
rig through a DAQ card, swapped by replacing one component, while its signals are monitored,
logged and fed to identification. :func:`run` does this for any Controller (PID,
CascadePID, LTIController) against any IOBackend (virtual rig, UDP rig server, NI card).

Command convention
------------------
The controller's output ``u`` is the valve command as a *deviation from the valve's closed
centre* in volts (``servotune.controllers.pid``), so a controller tuned on an identified
model around the centre runs unchanged. Each tick the runner writes the absolute command::

    v_k = clip(io.safe_volts + (u_k + d_k), v_min, v_max)

with ``io.safe_volts`` = 5 V for the thesis' 5/3 valve, ``[v_min, v_max]`` = 0-10 V
(:class:`~servotune.hil.safety.SafetyConfig`), and ``d_k`` the optional *load disturbance*:
volts added to the controller's command at the valve, the "small disturbance" of the pneumatic
thesis Figs. 5.22, 5.26, 5.31 and 5.33. ``y`` is the position in engineering units (cm on the
rig) through the backend's :class:`~servotune.hil.io.base.Calibration`.

Tick order and timing
---------------------
For tick ``k`` (due at ``k / rate_hz`` s): wait for the deadline, check timing (overrun),
``read()`` (link and sensor checks), ``u_k = controller.step(r_k, y_k)``, limit, ``write``,
then the work that may use the slack of the period: log row, on-line identification update,
status line. The clocks and the overrun policy (skip missed ticks and count them) are in
:mod:`servotune.hil.clock`; the fault paths in :mod:`servotune.hil.safety`. On every exit
-- end of the profile, a fault, Ctrl-C, SIGTERM, an exception -- the backend is driven to
its safe state, the log (when one is asked for) is flushed and closed and the summary JSON
written next to it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from servotune import signals
from servotune._checks import check_positive_float
from servotune.controllers.base import Controller
from servotune.hil.clock import DEFAULT_SPIN, RealtimeStatus
from servotune.hil.engine import (
    ArrayRecorder,
    CommandChannel,
    Engine,
    IdentObserver,
    LogObserver,
    RigUnavailable,
    RunEnd,
    StatusObserver,
    choose_clock,
)
from servotune.hil.io import open_backend, parse_spec
from servotune.hil.io.base import IOBackend, link_stats
from servotune.hil.log import read_log, summary_path_for, table57_stats, write_summary
from servotune.hil.safety import Fault, SafetyConfig
from servotune.hil.verdict import run_warnings
from servotune.models.io import save_plant

__all__ = ["RunResult", "run", "run_profile", "profile_reference", "PROFILE_OPTIONS",
           "Comparison", "compare", "disturbance_signal", "reference_signal",
           "read_log_columns", "EXIT_CODES"]

#: process exit code per exit reason (the CLI returns these)
EXIT_CODES = {"completed": 0, "stopped": 0, "fault": 3, "interrupt": 130, "terminate": 143}


@dataclass(frozen=True)
class RunResult:
    """One HIL run, as :func:`run` returns it.

    Attributes
    ----------
    t, r, y, u, v, d : ndarray (samples,)
        Tick time (nominal, s), reference, measured position, controller output (deviation,
        V), absolute command written (V) and load disturbance (V) of each executed tick.
        Skipped ticks (overruns) have no row; a tick where the link was lost has ``y`` = nan.
    lateness : ndarray (samples,)
        Wake-up lateness of each tick (s).
    work : ndarray (samples,)
        Time from wake-up to the end of the tick's work: read, controller, write, log (s).
    io_time : ndarray (samples,)
        The part of ``work`` spent in the backend's ``read()`` and ``write()`` (s).
    samples : int
        Ticks executed.
    missed : int
        Deadlines skipped by the overrun policy.
    clamped : int
        Ticks whose command hit the 0-10 V limits.
    fault : Fault or None
        The safety path that stopped the run (name, time, detail).
    exit_reason : {"completed", "fault", "interrupt", "terminate"}
    rate_hz : float
    elapsed : float
        Wall time of the loop (s).
    log_path, summary_path, ident_path : Path or None
    ident_model : python-control model or None
        The on-line RLS estimate at the end of the run.
    realtime : RealtimeStatus
    info : dict
        Controller, backend, safety configuration, reference/disturbance descriptions, and
        for a network backend its link figures (``"link"``: received, lost, held, ... and
        the one-line ``"text"``).
    """

    t: np.ndarray
    r: np.ndarray
    y: np.ndarray
    u: np.ndarray
    v: np.ndarray
    d: np.ndarray
    lateness: np.ndarray
    work: np.ndarray
    io_time: np.ndarray
    samples: int
    missed: int
    clamped: int
    fault: Fault | None
    exit_reason: str
    rate_hz: float
    elapsed: float
    log_path: Path | None = None
    summary_path: Path | None = None
    ident_path: Path | None = None
    ident_model: Any = None
    realtime: RealtimeStatus = field(default_factory=lambda: RealtimeStatus(requested=False))
    info: dict = field(default_factory=dict)

    @property
    def exit_code(self) -> int:
        """0 completed, 3 safety fault, 130 SIGINT, 143 SIGTERM."""
        return EXIT_CODES[self.exit_reason]

    @property
    def e(self) -> np.ndarray:
        """Tracking error ``r - y``."""
        return self.r - self.y

    def stats(self) -> dict[str, Any]:
        """The numbers of the summary JSON (timing, faults, the Table 5.7 statistics)."""
        late_us = self.lateness * 1e6
        work_us = self.work * 1e6

        def pct(a: np.ndarray) -> dict[str, float]:
            if a.size == 0:
                return {"p50": math.nan, "p99": math.nan, "max": math.nan, "mean": math.nan}
            p50, p99 = np.percentile(a, [50, 99])
            return {"p50": float(p50), "p99": float(p99), "max": float(a.max()),
                    "mean": float(a.mean())}

        e = self.e
        total = self.samples + self.missed
        return {
            "samples": self.samples,
            "rate_hz": self.rate_hz,
            "duration_s": float(self.t[-1]) if self.samples else 0.0,
            "elapsed_s": self.elapsed,
            "lateness_us": pct(late_us),
            "work_us": pct(work_us),
            "io_us": pct(self.io_time * 1e6),
            "compute_us": pct(work_us - self.io_time * 1e6),
            "deadline_misses": self.missed,
            "miss_fraction": self.missed / total if total else 0.0,
            "overrun_policy": "skip missed ticks, count them",
            "clamped_ticks": self.clamped,
            "fault": self.fault.to_dict() if self.fault else None,
            "exit_reason": self.exit_reason,
            "exit_code": self.exit_code,
            "tracking": {"y": table57_stats(self.y), "abs_e": table57_stats(np.abs(e)),
                         "rms_e": float(np.sqrt(np.nanmean(e**2))) if self.samples
                         else math.nan},
            "realtime": self.realtime.to_dict(),
            "log": str(self.log_path) if self.log_path else None,
            "ident_model": str(self.ident_path) if self.ident_path else None,
            **self.info,
        }

    def summary(self) -> str:
        s = self.stats()
        lat, work = s["lateness_us"], s["work_us"]
        ty, te = s["tracking"]["y"], s["tracking"]["abs_e"]
        warns = self.info.get("warnings") or []
        lines = [
            f"HIL run: {self.exit_reason}"
            + (f" ({self.fault})" if self.fault else "")
            + (f", {len(warns)} warning{'s' if len(warns) > 1 else ''}" if warns else ""),
            f"  samples {self.samples} at {self.rate_hz:g} Hz ({s['duration_s']:.3f} s of "
            f"profile in {self.elapsed:.3f} s wall)",
            f"  lateness p50 {lat['p50']:.1f} us  p99 {lat['p99']:.1f} us  "
            f"max {lat['max']:.1f} us; deadline misses {self.missed} "
            f"({100 * s['miss_fraction']:.3f} %)",
            f"  work per tick p50 {work['p50']:.1f} us  p99 {work['p99']:.1f} us "
            f"(I/O p50 {s['io_us']['p50']:.1f} us); clamped ticks {self.clamped}",
            "  Table 5.7     min        max        mean       std",
            f"    y       {ty['min']:10.5g} {ty['max']:10.5g} {ty['mean']:10.5g} "
            f"{ty['std']:10.5g}",
            f"    |e|     {te['min']:10.5g} {te['max']:10.5g} {te['mean']:10.5g} "
            f"{te['std']:10.5g}",
        ]
        lines.extend(f"  warning: {w}" for w in warns)
        if self.info.get("phase_shifts"):
            lines.append(f"  grid shifted by half a period {self.info['phase_shifts']} time(s) "
                         "off a periodic disturbance (servotune.hil.clock)")
        link = self.info.get("link")
        if isinstance(link, dict) and link.get("text"):
            lines.append(f"  {link['text']}")
        if self.log_path:
            lines.append(f"  log {self.log_path}")
        if self.summary_path:
            lines.append(f"  summary {self.summary_path}")
        if self.ident_path:
            lines.append(f"  on-line RLS model {self.ident_path}")
        return "\n".join(lines)

    def plot(self) -> Any:
        """Figure: reference and position, command, lateness histogram."""
        import matplotlib.pyplot as plt  # matplotlib loads only when a figure is drawn

        fig, axes = plt.subplots(3, 1, figsize=(8, 8), constrained_layout=True)
        ax = axes[0]
        ax.plot(self.t, self.r, label="r (reference)")
        ax.plot(self.t, self.y, label="y (measured)")
        if self.fault:
            ax.axvline(self.fault.time, color="red", ls="--", label=f"fault: {self.fault.name}")
        ax.set_ylabel("position (cm)")
        ax.legend(loc="best")
        axes[1].plot(self.t, self.v, label="v (valve, absolute)")
        if np.any(self.d):
            axes[1].plot(self.t, self.d, label="d (load disturbance)")
        axes[1].set_ylabel("volts")
        axes[1].set_xlabel("t (s)")
        axes[1].legend(loc="best")
        if self.samples and np.any(self.lateness > 0):
            axes[2].hist(self.lateness * 1e6, bins=100, log=True)
            axes[2].set_ylabel("ticks")
        else:
            axes[2].text(0.5, 0.5, "simulated clock: no lateness", ha="center",
                         va="center", transform=axes[2].transAxes)
        axes[2].set_xlabel("lateness (us)")
        return fig


def reference_signal(reference: Any, n: int, period: float) -> np.ndarray:
    """The reference as ``n`` samples at ``period``.

    ``reference`` is an array (one sample per tick; shorter ones hold their last value), a
    ``(t, r)`` pair (interpolated onto the tick grid), a callable ``r(t)`` on the tick
    times, a number, or a profile name for :func:`servotune.signals.reference`.
    """
    t = np.arange(n) * period
    if isinstance(reference, str):
        _, r = signals.reference(reference, (n - 1) * period, period)
        return _fit_length(np.asarray(r, dtype=float), n, "reference")
    if callable(reference):
        r = np.broadcast_to(np.asarray(reference(t), dtype=float), (n,)).copy()
    elif isinstance(reference, tuple) and len(reference) == 2:
        tr, rr = (np.asarray(a, dtype=float) for a in reference)
        if tr.ndim != 1 or tr.shape != rr.shape or tr.size < 2:
            raise ValueError("reference: a (t, r) pair needs two 1-D arrays of equal length")
        r = np.interp(t, tr, rr)
    elif np.ndim(reference) == 0:
        r = np.full(n, float(reference))
    else:
        r = _fit_length(np.asarray(reference, dtype=float), n, "reference")
    if not np.all(np.isfinite(r)):
        raise ValueError("reference: non-finite values")
    return r


def _fit_length(a: np.ndarray, n: int, name: str) -> np.ndarray:
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"{name}: expected a 1-D array, got shape {a.shape}")
    if a.size >= n:
        return a[:n].copy()
    return np.concatenate([a, np.full(n - a.size, a[-1])])


def disturbance_signal(spec: Any, n: int, period: float) -> np.ndarray:
    """Load disturbance ``d_k`` (volts at the valve) for ``n`` ticks.

    ``spec`` is None (zero), an array / ``(t, d)`` pair / callable / number as for
    :func:`reference_signal`, or a string:

    - ``"step:AMP@T"``: ``AMP`` volts from ``T`` seconds on;
    - ``"pulse:AMP@T:WIDTH"``: ``AMP`` volts during ``[T, T + WIDTH)``;
    - ``"none"``.
    """
    if spec is None:
        return np.zeros(n)
    if isinstance(spec, str):
        return _parse_disturbance(spec, n, period)
    return reference_signal(spec, n, period)


def _parse_disturbance(spec: str, n: int, period: float) -> np.ndarray:
    s = spec.strip().lower()
    t = np.arange(n) * period
    if s in ("", "none", "0"):
        return np.zeros(n)
    msg = (f"disturbance: expected 'step:AMP@T' or 'pulse:AMP@T:WIDTH' (volts, seconds), "
           f"got {spec!r}")
    kind, _, rest = s.partition(":")
    if kind not in ("step", "pulse") or "@" not in rest:
        raise ValueError(msg)
    amp_s, _, when = rest.partition("@")
    parts = when.split(":")
    try:
        amp = float(amp_s)
        t0 = float(parts[0])
        width = float(parts[1]) if kind == "pulse" and len(parts) == 2 else None
    except ValueError:
        raise ValueError(msg) from None
    if (kind == "pulse") != (width is not None) or (kind == "step" and len(parts) != 1):
        raise ValueError(msg)
    if not (math.isfinite(amp) and math.isfinite(t0) and t0 >= 0):
        raise ValueError(msg)
    if t0 > (n - 1) * period:
        raise ValueError(f"disturbance: T = {t0:g} s is after the end of the run "
                         f"({(n - 1) * period:g} s), the disturbance would never act")
    # half a period of slack so "@0.5" switches on the tick at 0.5 s despite rounding
    on = t >= t0 - 0.5 * period
    if width is not None:
        if not (math.isfinite(width) and width > 0):
            raise ValueError(msg)
        on &= t < t0 + width - 0.5 * period
    return np.where(on, amp, 0.0)


#: the clock choice of the engine, under its old name (tests and the bench import it)
_choose_clock = choose_clock


def _ticks_of(reference: Any, duration: float | None, rate_hz: float) -> int:
    """Ticks of a finite run: from ``duration``, else one per reference sample."""
    if duration is not None:
        duration = check_positive_float("duration", duration)
        n = int(round(duration * rate_hz)) + 1
    elif isinstance(reference, str) or callable(reference) or np.ndim(reference) == 0:
        raise ValueError("duration: required with a profile name, callable or constant "
                         "reference")
    elif isinstance(reference, tuple) and len(reference) == 2:
        n = int(round(float(np.asarray(reference[0])[-1]) * rate_hz)) + 1
    else:
        n = int(np.asarray(reference).shape[0])
    if n < 1:
        raise ValueError("reference: empty")
    if n > MAX_TICKS:
        raise ValueError(f"duration: {n} ticks at {rate_hz:g} Hz; at most {MAX_TICKS:.0e} "
                         "ticks in one run with per-tick arrays")
    return n


#: largest finite run (its nine per-tick arrays take 72 bytes a tick: 7.2 GB here)
MAX_TICKS = 100_000_000


def run(controller: Controller, io: IOBackend | str, reference: Any, *,
        rate_hz: float = 1000.0, duration: float | None = None,
        safety: SafetyConfig | dict | None = None, log: str | Path | None = None,
        online_ident: Any = None, disturbance: Any = None, clock: Any = None,
        realtime_mode: bool = False, spin: float = DEFAULT_SPIN,
        spin_max: float | None = None, dodge: bool = False,
        status: Callable[[float, float, float, float, float], None] | None = None,
        status_every: float = 0.25, handle_signals: bool = True,
        info: dict | None = None, observers: Sequence[Any] = (),
        commands: CommandChannel | None = None) -> RunResult:
    """Run ``controller`` against the rig behind ``io`` along ``reference`` at ``rate_hz``.

    A finite run of the loop engine (:class:`servotune.hil.engine.Engine`) with the
    observers that make a :class:`RunResult`: the per-tick arrays, the log, the on-line
    identification and the status line.

    Parameters
    ----------
    controller : Controller
        Any object of the Controller protocol; ``controller.dt`` must equal ``1 / rate_hz``.
        It is reset first and stepped once per executed tick.
    io : IOBackend or str
        An unopened backend (the runner opens and closes it) or a rig spec for
        :func:`servotune.hil.io.open_backend` (``"virtual"``, ``"udp://127.0.0.1:5555"``,
        ``"nidaqmx:Dev1/ai0,Dev1/ao0"``).
    reference : array, (t, r) pair, callable, number or profile name
        See :func:`reference_signal`; profile names (``"step"``, ``"ramp"``, ``"speed"``,
        ``"multi-speed"``) need ``duration``.
    rate_hz : float
        Loop rate (the pneumatic thesis: 1 kHz).
    duration : float, optional
        Seconds of profile; the run has ``round(duration * rate_hz) + 1`` ticks. Default: one
        tick per reference sample.
    safety : SafetyConfig or dict, optional
        Limits and fault thresholds (default :class:`SafetyConfig`).
    log : path, optional
        ``*.csv`` or ``*.parquet`` log (columns in :class:`servotune.hil.engine.LogObserver`,
        the last row the final safe-state write); the summary goes to
        ``<stem>.summary.json`` and the on-line model to ``<stem>.rls.json``. Neither is
        written by a run that failed before its first tick.
    online_ident : object, optional
        Updated every tick with ``update(u_k, y_k)``, ``u_k = v_k - safe_volts`` the valve
        deviation actually applied (after limits, with the disturbance) and ``y_k`` the
        position; its ``model_`` is saved at the end (e.g. ``servotune.ident.RLS``).
    disturbance : str, array, callable or number, optional
        Load disturbance in volts added to the command (:func:`disturbance_signal`).
    clock : {"realtime", "simulated", "external"} or clock object, optional
        Default: simulated for a lockstep virtual rig, external for a backend that paces the
        loop (hardware-timed DAQ), otherwise the wall-clock :class:`Ticker`.
    realtime_mode : bool
        SCHED_FIFO, CPU pinning and GC off for the loop (:func:`servotune.hil.clock.realtime`);
        warns and continues where not permitted.
    spin, spin_max : float
        Smallest and largest busy-wait margin of the Ticker (s); the margin adapts to the
        kernel's wake-up latency in between (:class:`servotune.hil.clock.Ticker`; default
        200 us and half a period). ``spin = 0``: plain sleep.
    dodge : bool
        Let the Ticker shift its grid by half a period off a periodic disturbance
        (:class:`servotune.hil.clock.Ticker`, opt-in; shifts in ``info["phase_shifts"]``).
    status : callable, optional
        ``status(t, r, y, u, lateness)`` every ``status_every`` seconds of profile (the CLI's
        live status line).
    handle_signals : bool
        Turn SIGINT / SIGTERM into a safe stop (main thread only).
    info : dict, optional
        Extra entries for the summary JSON.
    observers : sequence, optional
        More engine observers (e.g. a live publisher), after the runner's own.
    commands : CommandChannel, optional
        Commands to the running loop (set point, gains, E-stop, stop).

    Returns
    -------
    RunResult
        ``exit_reason`` says why the run ended; the summary JSON holds the same numbers.

    Raises
    ------
    servotune.hil.engine.RigUnavailable
        Nothing answers at a network rig's address (before the first tick).

    Notes
    -----
    The pneumatic thesis' Table 5.7 compares min, max, mean and std of simulated and experimental
    responses; ``RunResult.stats()["tracking"]`` gives them for ``y`` and for ``|r - y|``.
    """
    rate_hz = check_positive_float("rate_hz", rate_hz)
    period = 1.0 / rate_hz
    n = _ticks_of(reference, duration, rate_hz)
    r_arr = reference_signal(reference, n, period)
    d_arr = disturbance_signal(disturbance, n, period)
    backend_name = io if isinstance(io, str) else type(io).__name__
    if isinstance(io, str):
        io = open_backend(io, rate_hz=rate_hz)
    log_path = Path(log) if log is not None else None
    recorder = ArrayRecorder(n)
    obs: list[Any] = [recorder]
    log_obs = LogObserver(log_path) if log_path is not None else None
    if log_obs is not None:
        obs.append(log_obs)
    ident_obs = IdentObserver(online_ident) if online_ident is not None else None
    if ident_obs is not None:
        obs.append(ident_obs)
    if status is not None:
        obs.append(StatusObserver(status, status_every))
    obs.extend(observers)
    engine = Engine(controller, io, r_arr, rate_hz=rate_hz,
                    disturbance=d_arr if disturbance is not None else None, safety=safety,
                    clock=clock, observers=obs, commands=commands,
                    realtime_mode=realtime_mode, spin=spin, spin_max=spin_max, dodge=dodge,
                    handle_signals=handle_signals, name=backend_name)
    end = engine.run(ticks=n)
    return _result(end, engine, recorder, log_obs, ident_obs, io, backend_name, disturbance,
                   info)


def _result(end: RunEnd, engine: Engine, recorder: ArrayRecorder, log_obs: Any,
            ident_obs: Any, io: Any, backend_name: str, disturbance: Any,
            info: dict | None) -> RunResult:
    """The RunResult of a finished engine run, its RLS model and summary files written."""
    log_path = log_obs.path if log_obs is not None and log_obs.opened else None
    ident_error = end.observer_errors.get("ident")
    ident_model = ident_path = None
    if ident_obs is not None and ident_error is None:
        ident_model = getattr(ident_obs.model, "model_", None)
        if ident_model is not None and log_path is not None:
            ident_path = log_path.with_name(log_path.stem + ".rls.json")
            try:
                save_plant(ident_model, ident_path)
            except Exception as e:  # a model that cannot be written must not hide the run
                ident_error = f"saving {ident_path}: {type(e).__name__}: {e}"
                ident_path = None
    run_info = {"controller": _controller_dict(engine.controller), "backend": backend_name,
                "safety": engine.safety.to_dict(), "safe_volts": engine.safe_volts,
                "disturbance": disturbance if isinstance(disturbance, str | None) else "array"}
    if ident_error:
        run_info["ident_error"] = ident_error.removeprefix("ident: ")
    others = {k: v for k, v in end.observer_errors.items() if k != "ident"}
    if others:
        run_info["observer_errors"] = others
    link = link_stats(io)
    if link is not None:
        run_info["link"] = link
    if end.phase_shifts:  # the Ticker moved its grid off a periodic disturbance (hil.clock)
        run_info["phase_shifts"] = end.phase_shifts
    a = recorder.arrays()
    run_info["warnings"] = run_warnings(
        a["t"], a["r"], a["y"], a["v"], end.samples, end.missed, engine.safety.v_min,
        engine.safety.v_max, period=engine.period, safe=engine.safe_volts,
        rail_band=engine.safety.rail_band, unit=engine.caps.calibration.unit)
    run_info.update(info or {})
    result = RunResult(t=a["t"], r=a["r"], y=a["y"], u=a["u"], v=a["v"], d=a["d"],
                       lateness=a["lateness"], work=a["work"], io_time=a["io_time"],
                       samples=end.samples, missed=end.missed, clamped=end.clamped,
                       fault=end.fault, exit_reason=end.exit_reason, rate_hz=engine.rate_hz,
                       elapsed=end.elapsed, log_path=log_path, ident_path=ident_path,
                       ident_model=ident_model, realtime=end.realtime, info=run_info)
    if log_path is not None:
        try:
            sp = write_summary(summary_path_for(log_path), result.stats())
        except OSError:  # a full disk: the run's result stands, without its summary file
            sp = None
        result = _replace(result, summary_path=sp)
    return result


def _replace(result: RunResult, **kw: Any) -> RunResult:
    return replace(result, **kw)



def _controller_dict(controller: Any) -> dict | str:
    try:
        return controller.to_dict()
    except Exception:  # a stand-in without to_dict still runs
        return type(controller).__name__


@dataclass(frozen=True)
class Comparison:
    """A logged HIL run next to the off-line simulation of the same controller and profile.

    Attributes
    ----------
    t, r : ndarray
        Logged tick times and reference.
    y_run, y_sim : ndarray
        Measured and simulated position at those ticks.
    u_run, u_sim : ndarray
        Logged and simulated controller output (deviation volts).
    stats_run, stats_sim : dict
        The pneumatic thesis' Table 5.7 statistics (min, max, mean, std) of ``y`` and of ``|e|``.
    max_abs_dy, rms_dy : float
        Largest and RMS difference ``y_run - y_sim``.
    plant : str
        What was simulated.
    """

    t: np.ndarray
    r: np.ndarray
    y_run: np.ndarray
    y_sim: np.ndarray
    u_run: np.ndarray
    u_sim: np.ndarray
    stats_run: dict
    stats_sim: dict
    max_abs_dy: float
    rms_dy: float
    plant: str

    def summary(self) -> str:
        lines = [f"HIL run vs off-line simulation ({self.plant}), in the layout of Table 5.7 "
                 "of the pneumatic thesis",
                 f"{'':8s}{'run':>44s}{'simulation':>44s}",
                 f"{'':8s}" + "".join(f"{c:>11s}" for c in ("min", "max", "mean", "std") * 2)]
        for key, label in (("y", "y"), ("abs_e", "|e|")):
            a, b = self.stats_run[key], self.stats_sim[key]
            lines.append(f"{label:8s}" + "".join(f"{a[c]:11.5g}" for c in ("min", "max",
                         "mean", "std")) + "".join(f"{b[c]:11.5g}" for c in ("min", "max",
                                                                             "mean", "std")))
        lines.append(f"agreement: max |y_run - y_sim| = {self.max_abs_dy:.4g}, "
                     f"rms = {self.rms_dy:.4g}")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {"plant": self.plant, "run": self.stats_run, "sim": self.stats_sim,
                "max_abs_dy": self.max_abs_dy, "rms_dy": self.rms_dy}

    def plot(self) -> Any:
        import matplotlib.pyplot as plt  # matplotlib loads only when a figure is drawn

        fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True, constrained_layout=True)
        axes[0].plot(self.t, self.r, label="r")
        axes[0].plot(self.t, self.y_run, label="y (HIL run)")
        axes[0].plot(self.t, self.y_sim, "--", label=f"y (simulation, {self.plant})")
        axes[0].set_ylabel("position (cm)")
        axes[0].legend(loc="best")
        axes[1].plot(self.t, self.u_run, label="u (HIL run)")
        axes[1].plot(self.t, self.u_sim, "--", label="u (simulation)")
        axes[1].set_ylabel("u (V, deviation)")
        axes[1].set_xlabel("t (s)")
        axes[1].legend(loc="best")
        return fig


def compare(log: str | Path | dict, controller: Any, plant: Any = "virtual", *,
            seed: int | None = None, rig_kw: dict | None = None, safe_volts: float = 5.0,
            v_min: float = 0.0, v_max: float = 10.0) -> Comparison:
    """Simulate a logged run off-line and set the two side by side (pneumatic thesis, Table 5.7).

    Parameters
    ----------
    log : path or dict
        A run log (:func:`servotune.hil.log.read_log`) or its columns; needs ``t``, ``r``,
        ``y``, ``u`` and ``d``.
    controller : Controller
        The controller of the run (e.g. loaded from the same ``pid.json``).
    plant : "virtual", nonlinear plant object, or python-control LTI model
        ``"virtual"`` is the pneumatic thesis' pneumatic rig model with ``seed`` for its sensor
        noise (the rig of ``--rig virtual``). A nonlinear object takes absolute valve volts and
        returns sensor volts, calibrated with the rig's ``RIG_CALIBRATION``. A linear model
        maps valve deviation volts to the log's position units around the first logged
        position (deviation variables).
    seed : int, optional
        Noise seed of the virtual rig; the same seed as the run reproduces it exactly.
    rig_kw : dict, optional
        More :class:`~servotune.models.pneumatic.PneumaticRig` arguments for ``"virtual"``
        (e.g. ``position``, the start position of the run in m).
    safe_volts, v_min, v_max : float
        Valve centre and command limits of the run.

    Returns
    -------
    Comparison
    """
    # loaded on use: servotune.sim brings numba, which only the off-line comparison needs
    from servotune.sim.loop import is_lti, simulate

    cols = read_log_columns(log)
    t_log = cols["t"]
    if t_log.size < 2:
        raise ValueError("log: need at least 2 samples to compare")
    period = float(controller.dt)
    k_idx = np.rint(t_log / period).astype(int)
    if np.any(np.abs(k_idx * period - t_log) > 1e-6 * max(1.0, float(t_log[-1]))) or \
            np.any(np.diff(k_idx) <= 0):
        raise ValueError(f"log: tick times are not on the controller's grid "
                         f"(dt = {period:g} s)")
    n = int(k_idx[-1]) + 1
    grid = np.arange(n)
    r_full = np.interp(grid, k_idx, cols["r"])
    d_full = np.interp(grid, k_idx, cols["d"]) if "d" in cols else np.zeros(n)
    umin, umax = v_min - safe_volts, v_max - safe_volts
    if isinstance(plant, str):
        if plant != "virtual":
            raise ValueError(f"plant: expected 'virtual', a plant object or an LTI model, "
                             f"got {plant!r}")
        # loaded on use: the rig model brings numba, which servotune.hil starts without
        from servotune.hil.io.virtual import DeviationPlant, default_rig

        rig, cal = default_rig(seed=seed, **(rig_kw or {}))
        sim_plant, label, offset = DeviationPlant(rig, cal, safe_volts=safe_volts, v_min=v_min,
                                                  v_max=v_max), "virtual rig", 0.0
    elif is_lti(plant):
        sim_plant, label = plant, "linear model"
        offset = float(cols["y"][np.isfinite(cols["y"])][0])
    else:
        # loaded on use: the rig model brings numba, which servotune.hil starts without
        from servotune.hil.io.virtual import DeviationPlant
        from servotune.models.pneumatic import RIG_CALIBRATION

        sim_plant = DeviationPlant(plant, RIG_CALIBRATION, safe_volts=safe_volts,
                                   v_min=v_min, v_max=v_max)
        label, offset = type(plant).__name__, 0.0
    sim = simulate(controller, sim_plant, r_full - offset, umin=umin, umax=umax,
                   load_disturbance=d_full)
    y_sim = np.asarray(sim.y)[k_idx] + offset
    u_sim = np.asarray(sim.u)[k_idx]
    y_run = cols["y"]
    dy = y_run - y_sim
    ok = np.isfinite(dy)
    r_log = cols["r"]
    return Comparison(
        t=t_log, r=r_log, y_run=y_run, y_sim=y_sim, u_run=cols["u"], u_sim=u_sim,
        stats_run={"y": table57_stats(y_run), "abs_e": table57_stats(np.abs(r_log - y_run))},
        stats_sim={"y": table57_stats(y_sim), "abs_e": table57_stats(np.abs(r_log - y_sim))},
        max_abs_dy=float(np.max(np.abs(dy[ok]))) if ok.any() else math.nan,
        rms_dy=float(np.sqrt(np.mean(dy[ok] ** 2))) if ok.any() else math.nan,
        plant=label)


def read_log_columns(log: str | Path | dict) -> dict[str, np.ndarray]:
    """Columns of a run log given as a path or already as a dict (checked for t, r, y, u);
    the controller's ticks only (the rows marked ``safe`` are left out)."""
    cols = log if isinstance(log, dict) else read_log(log)
    missing = [c for c in ("t", "r", "y", "u") if c not in cols]
    if missing:
        raise ValueError(f"log: missing columns {missing}")
    out = {k: np.asarray(v, dtype=float) for k, v in cols.items()}
    if "safe" in out:  # the final safe-state write is no tick of the controller
        keep = out["safe"] == 0
        out = {k: v[keep] for k, v in out.items() if k != "safe"}
    return out


#: options of ``signals.reference`` per profile for a rig whose piston rests at mid-stroke:
#: the thesis' unit step and a slow ramp start at 5 cm; the speed and multi-speed profiles
#: use the package defaults (1 -> 7 cm; 1 -> 4 -> 7 -> 2 cm), all inside the 10 cm stroke
PROFILE_OPTIONS: dict[str, dict[str, float]] = {
    "step": {"initial": 5.0, "amplitude": 1.0, "t0": 0.5},
    "ramp": {"initial": 5.0, "slope": 0.3, "t0": 0.5},
    "speed": {},
    "multi-speed": {},
}


def profile_reference(name: str, duration: float, dt: float,
                      **options: Any) -> tuple[np.ndarray, np.ndarray]:
    """A profile of the thesis, ``(t, r)`` in cm: :data:`PROFILE_OPTIONS` + ``options``."""
    if name not in signals.REFERENCES:
        raise ValueError(f"profile: expected one of {signals.REFERENCES}, got {name!r}")
    return signals.reference(name, duration, dt, **{**PROFILE_OPTIONS[name], **options})


def run_profile(controller: Controller, profile: str | tuple = "step", *,
                duration: float = 10.0, disturbance: Any = None, rig: str = "virtual",
                fast: bool = True, seed: int | None = 0, log: str | Path | None = None,
                rate_hz: float | None = None, calibration: Any = None,
                **kw: Any) -> RunResult:
    """One experiment of the pneumatic thesis (5.7): a profile, with or without load disturbance.

    The entry point of the reproduce study and of ``servotune hil run``: builds the profile
    (:func:`profile_reference`), on the virtual rig starts the piston where the profile
    starts (``fast`` = lockstep, as fast as the CPU allows, else real time) and calls
    :func:`run` (``kw`` passed on, e.g. ``safety=``, ``online_ident=``,
    ``realtime_mode=``).

    Parameters
    ----------
    controller : Controller
    profile : str or (t, r) pair
        A profile name (``"step"``, ``"ramp"``, ``"speed"``, ``"multi-speed"``) or a
        reference as sample times and values (interpolated onto the tick grid).
    duration : float
        Seconds of profile.
    disturbance : str, array, callable or number, optional
        Load disturbance (:func:`disturbance_signal`).
    rig : str
        Rig spec (:func:`servotune.hil.io.open_backend`).
    fast : bool
        Virtual rig only: lockstep with the simulated clock.
    seed : int, optional
        The virtual rig's sensor-noise seed.
    log : path, optional
    rate_hz : float, optional
        Loop rate; default ``1 / controller.dt`` (another rate is refused by :func:`run`).
    calibration : Calibration, optional
        Sensor calibration of a UDP / NI rig (default: the backend's).

    Returns
    -------
    RunResult

    Examples
    --------
    >>> from servotune.controllers.pid import PID
    >>> pid = PID(1.5, 4.7568, 0.00062219, dt=0.001, umin=-5, umax=5)
    >>> res = run_profile(pid, "speed", duration=3, disturbance="step:0.5@2")
    >>> res.exit_reason
    'completed'
    """
    rate = 1.0 / float(controller.dt) if rate_hz is None else \
        check_positive_float("rate_hz", rate_hz)
    if isinstance(profile, str):
        t, r = profile_reference(profile, duration, 1.0 / rate)
        name: str | None = profile
    else:
        t, r = (np.asarray(a, dtype=float) for a in profile)
        name = None
    kind, _ = parse_spec(rig)
    info = {"profile": name, "rig": rig}
    if kind == "virtual":
        if calibration is not None:
            raise ValueError("calibration: the virtual rig has its own (RIG_CALIBRATION)")
        # the virtual piston starts where the profile starts (a real rig is positioned by
        # hand or by its own homing before a run)
        position = min(max(float(np.interp(0.0, t, r)), 0.0), 10.0) / 100.0
        io = open_backend(rig, rate_hz=rate, seed=seed, position=position,
                          mode="lockstep" if fast else "realtime")
        info.update(rig_seed=seed, rig_position_m=position,
                    rig_mode="lockstep" if fast else "realtime")
    else:
        if fast:
            raise ValueError("fast: only with the virtual rig (a real rig runs in real time)")
        io = open_backend(rig, rate_hz=rate,
                          **({"calibration": calibration} if calibration is not None else {}))
    info.update(kw.pop("info", None) or {})
    try:
        return run(controller, io, (t, r), rate_hz=rate, duration=duration,
                   disturbance=disturbance, log=log, info=info, **kw)
    except RigUnavailable as e:  # name the rig as the user wrote it
        raise RigUnavailable(f"rig: no rig server at {rig} ({e.detail})", e.detail) from None
