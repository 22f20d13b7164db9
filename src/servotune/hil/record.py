"""Identification records from the rig: a stabilizing P loop plus excitation, run by the engine.

The pneumatic thesis (section 5.3) excites its rig "open loop"; an open-loop cylinder is an
integrator and drifts into a stop within a second. :func:`record` therefore runs the
controller :class:`~servotune.controllers.excitation.ProportionalExcitation` -- a low-gain
proportional loop around the reference (mid-stroke) plus the excitation ``e`` -- in the
loop engine (:mod:`servotune.hil.engine`), the same loop as ``hil run``::

    u_volts[k] = 5 V + kp (r - y[k]) + e[k],   u[k] = u_volts[k] - 5 V

The recorded ``u`` is the valve deviation actually applied (after the 0-10 V limits), so
``u -> y`` is the plant's input-output pair (closed-loop data: the sensor noise also reaches
``u`` through ``kp``; with the default ``kp`` = 0.5 V/cm the noise part of ``u`` is 0.6 mV
rms against a 0.5 V excitation, so the ARX bias is negligible).

The virtual rig runs in lockstep (as fast as the CPU allows, the simulated clock); a rig
server (``udp://HOST:PORT``) in real time on the engine's wall clock. ``e`` is an array of
volts per tick or a name for :func:`servotune.signals.excitation`.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from servotune._checks import (
    MAX_SAMPLES,
    check_finite_float,
    check_nonneg_float,
    check_positive_float,
    check_positive_int,
)
from servotune.controllers.excitation import ProportionalExcitation
from servotune.hil.engine import ArrayRecorder, CommandChannel, Engine, LogObserver, Stop
from servotune.hil.io.base import IOBackend, LinkLost, link_stats
from servotune.hil.io.virtual import VirtualRig
from servotune.hil.safety import SafetyConfig
from servotune.models.pneumatic import (
    RIG_CALIBRATION,
    PneumaticRig,
    RigParams,
    sensor_calibration,
)
from servotune.signals import EXCITATIONS

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["record", "RecordResult", "SIGNALS"]

#: excitation names of :func:`record` (``servotune rig record --signal``)
SIGNALS = EXCITATIONS


@dataclass(frozen=True)
class RecordResult:
    """One excitation run: samples at ``t`` and the settings that produced them.

    Attributes
    ----------
    t : ndarray (n,)
        Sample times from the end of the lead-in (s).
    u, u_volts : ndarray (n,)
        Valve deviation applied (V) and the absolute command (V).
    y, y_volts : ndarray (n,)
        Position (cm) and sensor volts.
    e : ndarray (n,)
        The excitation (V).
    rig, signal : str
        Where it was recorded; the excitation's name (``"array"`` for given samples).
    dt, kp, amplitude, reference : float
        Period (s), loop gain (V/cm), excitation amplitude (V), held position (cm).
    seed : int or None
    elapsed : float
        Wall time of the record (s).
    settle : float
        Lead-in (s).
    link : str
        A network rig's link figures.
    log_path : Path or None
        The engine's run log, when one was asked for.
    missed : int
        Deadlines missed (real time; every sample is kept).
    """

    t: np.ndarray
    u: np.ndarray
    u_volts: np.ndarray
    y: np.ndarray
    y_volts: np.ndarray
    e: np.ndarray
    rig: str
    signal: str
    dt: float
    kp: float
    amplitude: float
    reference: float
    seed: int | None
    elapsed: float
    settle: float = 0.0
    link: str = ""
    log_path: Path | None = None
    missed: int = 0

    def summary(self) -> str:
        s = (f"rig record: {self.rig}, {self.signal} +/-{self.amplitude:g} V, kp {self.kp:g} "
             f"V/cm around {self.reference:g} cm, {self.t.size} samples at "
             f"{1e3 * self.dt:g} ms in {self.elapsed:.2f} s (incl. {self.settle:g} s settling); "
             f"y in [{self.y.min():.3f}, "
             f"{self.y.max():.3f}] cm, u rms {np.sqrt(np.mean(self.u**2)):.3f} V")
        if self.missed:
            s += (f"\n{self.missed} deadlines missed (the record keeps every sample; the "
                  "excitation went on sample by sample)")
        return s + (f"\n{self.link}" if self.link else "")

    def to_csv(self, path: str | Path) -> None:
        """Write ``t, u, u_volts, y, y_volts, e`` (header line, then one row per sample).

        Parameters
        ----------
        path : str or Path
            The CSV file to write.
        """
        with open(path, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(["t", "u", "u_volts", "y", "y_volts", "e"])
            for row in zip(self.t, self.u, self.u_volts, self.y, self.y_volts, self.e,
                           strict=True):
                w.writerow([f"{row[0]:.6f}", f"{row[1]:.6f}", f"{row[2]:.6f}",
                            f"{row[3]:.6f}", f"{row[4]:.6f}", f"{row[5]:.6f}"])

    def plot(self, ax: Any = None) -> Figure:
        """Valve deviation and position versus time.

        Parameters
        ----------
        ax : pair of Axes, optional
            Where to draw; default a new figure.

        Returns
        -------
        matplotlib.figure.Figure
        """
        import matplotlib.pyplot as plt  # optional dependency, only for figures

        if ax is None:
            fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
        else:
            a1, a2 = ax
            fig = a1.figure
        a1.plot(self.t, self.u, lw=0.7)
        a1.set_ylabel("u: valve deviation (V)")
        a2.plot(self.t, self.y, lw=0.7)
        a2.axhline(self.reference, color="k", lw=0.5, ls="--")
        a2.set_ylabel("y: position (cm)")
        a2.set_xlabel("t (s)")
        a1.set_title(f"{self.rig}: {self.signal} excitation")
        fig.tight_layout()
        return fig


class _StopAfter:
    """Ends the run once ``n`` ticks were executed (the Stop applies before the next read)."""

    name = "record-length"

    def __init__(self, n: int, channel: CommandChannel) -> None:
        self.n = n
        self.channel = channel
        self.i = 0

    def on_tick(self, s: Any) -> None:
        if s.safe:
            return
        self.i += 1
        if self.i == self.n:
            self.channel.put(Stop("record complete"))


def _calibration_for(params: Any):
    return RIG_CALIBRATION if params is None else sensor_calibration(params)


def _backend(rig: str | IOBackend, dt: float, seed: int | None, params: Any,
             reference: float, link_timeout: float) -> tuple[Any, Any, str]:
    """(backend, calibration, name) for ``rig``."""
    if not isinstance(rig, str):
        cal = getattr(rig, "calibration", None) or RIG_CALIBRATION
        return rig, cal, type(rig).__name__
    if rig == "virtual":
        if params is not None and not isinstance(params, RigParams):
            params = RigParams.load(params)
        plant = PneumaticRig(params, seed=seed)
        stroke_cm = 100.0 * plant.params.cylinder.stroke
        if not 0.0 < reference < stroke_cm:
            raise ValueError(f"reference: expected a position inside the stroke (0, "
                             f"{stroke_cm:g}) cm, got {reference:g}")
        cal = _calibration_for(params)
        return VirtualRig(plant, cal, dt=dt, mode="lockstep"), cal, "virtual rig"
    if rig.startswith("udp://"):
        from servotune.hil.io.udp import UDPRig  # the network backend loads only for a UDP rig

        # the UDP client's own timeouts, not the loop period's: a record tolerates a late
        # sample (the P loop holds), as it always has
        return (UDPRig(rig, calibration=RIG_CALIBRATION, link_timeout=link_timeout),
                RIG_CALIBRATION, rig)
    raise ValueError(f"rig: expected 'virtual' or udp://HOST:PORT, got {rig!r}")


def _reset_remote(io: Any) -> None:
    """Ask a rig server to put its rig back to rest; on failure leave the valve safe."""
    try:
        io.reset_rig()
    except BaseException as e:
        try:
            io.safe_state()
        finally:
            io.close()
        if isinstance(e, LinkLost):
            raise ValueError(f"--rig: {e}") from None
        raise


def record(rig: str | IOBackend = "virtual", signal: str | Any = "prbs",
           duration: float | None = 20.0, *, dt: float = 0.001, amplitude: float = 0.5,
           kp: float = 0.5, reference: float = 5.0, hold: float | None = None,
           settle: float = 1.0, guard: float = 4.0, seed: int | None = 0,
           params: RigParams | str | Path | None = None, reset: bool = True,
           log: str | Path | None = None, observers: tuple = (),
           link_timeout: float = 0.05, band: tuple[float, float] | None = None,
           period: float | None = None) -> RecordResult:
    """Excite the rig around ``reference`` and record valve deviation and position.

    Parameters
    ----------
    rig : str or IOBackend
        ``"virtual"`` (in-process :class:`~servotune.models.pneumatic.PneumaticRig`, lockstep),
        ``"udp://host:port"`` (a running ``servotune rig serve``, real time), or an unopened
        backend.
    signal : {"prbs", "multisine", "chirp", "steps"} or array_like
        Excitation added to the valve command: a name for
        :func:`servotune.signals.excitation`, or volts per tick (then its length sets the
        record and ``duration`` may be None).
    duration, dt : float
        Record length and sampling period (s).
    amplitude : float
        Excitation amplitude (V of valve deviation) of a named signal.
    kp : float
        Gain of the stabilizing proportional loop (V per cm), see the module doc.
    reference : float
        Position held by the loop (cm), mid-stroke by default.
    hold : float, optional
        PRBS bit length / shortest step (s): 20 ms for PRBS, 200 ms for steps.
    settle : float
        Seconds of loop-only running before the record starts (pull-in to the reference).
    guard : float
        The run is stopped (valve to centre) when the position leaves
        ``reference +/- guard`` cm: the excitation is too strong for the loop.
    seed : int, optional
        Seed of the excitation and of the virtual rig's sensor noise.
    params : RigParams or path, optional
        Virtual rig parameters (ignored for a UDP rig).
    reset : bool
        Put a remote rig back to rest first (a virtual one starts at rest).
    log : path, optional
        Also write the engine's run log (the columns of ``hil run``).
    observers : tuple
        More engine observers.
    link_timeout : float
        A UDP rig silent for longer than this (s) ends the record (link_lost); shorter gaps
        repeat the last sample and are counted in the link figures.
    band, period : optional
        Multisine / chirp band (Hz) and period (s) (:func:`servotune.signals.excitation`).

    Returns
    -------
    RecordResult

    Raises
    ------
    ValueError
        Bad arguments; no rig server (:class:`~servotune.hil.engine.RigUnavailable`); the
        guard tripped or another safety stop ended the record early.
    KeyboardInterrupt
        Ctrl-C during the record (after the safe state).
    """
    dt = check_positive_float("dt", dt)
    if dt > 1.0:  # a sampling period; a real-time loop would sleep for it
        raise ValueError(f"dt: expected a sampling period <= 1 s, got {dt:g}")
    kp = check_finite_float("kp", kp)
    if kp < 0:
        raise ValueError(f"kp: expected >= 0 (negative feedback), got {kp}")
    reference = check_finite_float("reference", reference)
    settle = check_nonneg_float("settle", settle)
    if seed is not None:
        seed = check_positive_int("seed", seed, minimum=0)
    guard = check_positive_float("guard", guard)
    if isinstance(signal, str):
        if signal not in SIGNALS:
            raise ValueError(f"signal: expected one of {', '.join(SIGNALS)}, got {signal!r}")
        amplitude = check_finite_float("amplitude", amplitude)
        duration = check_positive_float("duration", 20.0 if duration is None else duration)
        if duration / dt > MAX_SAMPLES:
            raise ValueError(f"duration: {duration:g} s at dt = {dt:g} s is "
                             f"{duration / dt:.3g} samples; at most {MAX_SAMPLES:.0e}")
        n = int(round(duration / dt))
        if n < 2:
            raise ValueError(f"duration: {duration:g} s at dt = {dt:g} s gives {n} samples; "
                             "need at least 2")
        name = signal
    else:
        e_given = np.asarray(signal, dtype=float)
        if e_given.ndim != 1 or e_given.size < 2 or not np.all(np.isfinite(e_given)):
            raise ValueError("signal: expected a name or a 1-D array of finite volts per tick "
                             "(at least 2)")
        n = e_given.size
        if duration is not None and int(round(check_positive_float("duration", duration)
                                              / dt)) != n:
            raise ValueError(f"duration: {duration:g} s at dt = {dt:g} s does not match the "
                             f"{n} samples of the excitation array")
        name = "array"
        amplitude = float(np.max(np.abs(e_given)))
    if settle / dt > MAX_SAMPLES:
        raise ValueError(f"settle: at most {MAX_SAMPLES * dt:g} s")
    n_settle = max(0, int(round(settle / dt)))
    if name == "array":
        ctl = ProportionalExcitation(kp, np.concatenate([np.zeros(n_settle), e_given]), dt=dt,
                                     settle=n_settle, guard=guard)
    else:
        ctl = ProportionalExcitation.from_signal(kp, name, n, dt=dt, amplitude=amplitude,
                                                 hold=hold, seed=seed, settle=n_settle,
                                                 guard=guard, band=band, period=period)
    io, cal, rig_name = _backend(rig, dt, seed, params, reference, link_timeout)
    total = n_settle + n
    recorder = ArrayRecorder(total)
    obs: list[Any] = [recorder]
    log_obs = LogObserver(log) if log is not None else None
    if log_obs is not None:
        obs.append(log_obs)
    obs.extend(observers)
    channel = CommandChannel()
    obs.append(_StopAfter(total, channel))
    # the guard is the record's position limit; the other safety checks stay on, except
    # that late ticks do not stop a record: every sample is kept, the excitation goes on
    # sample by sample, and the skipped deadlines are counted (RecordResult.missed)
    engine = Engine(ctl, io, reference, rate_hz=1.0 / dt,
                    safety=SafetyConfig(y_min=None, y_max=None, max_missed=2**62,
                                        link_timeout=link_timeout),
                    observers=obs, commands=channel,
                    name=rig_name if isinstance(rig, str) else None)
    engine.configure()  # opens the backend: no rig server -> a user error, nothing run
    if reset and isinstance(rig, str) and rig.startswith("udp://"):
        _reset_remote(io)
    end = engine.run(duration=None)  # ends by _StopAfter once every sample is in
    if end.exit_reason == "interrupt":
        raise KeyboardInterrupt
    if end.fault is not None or end.samples < total or end.exit_reason != "stopped":
        detail = end.fault.detail if end.fault else end.exit_reason
        if end.fault is not None and end.fault.name == "controller" and "GuardExceeded" in detail:
            raise ValueError(detail.split("GuardExceeded: ", 1)[1])
        if end.fault is not None and end.fault.name == "link_lost":
            raise ValueError(f"--rig: {end.fault.detail}")
        raise ValueError(f"rig record stopped after {max(end.samples - n_settle, 0)} of {n} "
                         f"samples: {end.fault or end.exit_reason}")
    a = recorder.arrays()
    u_volts = a["v"][n_settle:]
    y = a["y"][n_settle:]
    link = link_stats(io)
    return RecordResult(t=np.arange(n) * dt, u=u_volts - engine.safe_volts, u_volts=u_volts,
                        y=y, y_volts=np.asarray(cal.to_volts(y), dtype=float),
                        e=ctl.excitation[n_settle:].copy(), rig=rig_name, signal=name, dt=dt,
                        kp=kp, amplitude=amplitude, reference=reference, seed=seed,
                        elapsed=end.elapsed, settle=n_settle * dt,
                        link=link["text"] if link else "", missed=end.missed,
                        log_path=log_obs.path if log_obs is not None and log_obs.opened
                        else None)
