"""Identification records from the servo-pneumatic rig: ``servotune rig record``'s library.

The excitation (the pneumatic thesis sec. 5.3 ran the rig "open loop"; an open-loop
cylinder is an integrator and drifts into a stop within a second): a low-gain
proportional loop holds the piston around the reference (mid-stroke), and the excitation
signal ``e`` is added to the valve command::

    u_volts[k] = 5 V + kp (r - y[k]) + e[k],   u[k] = u_volts[k] - 5 V

The recorded ``u`` is the valve deviation actually applied, so ``u -> y`` is the plant's
input-output pair (closed-loop data: the sensor noise also reaches ``u`` through ``kp``;
with the default ``kp`` = 0.5 V/cm the noise part of ``u`` is 0.6 mV rms against a 0.5 V
excitation, so the ARX bias is negligible).
"""

from __future__ import annotations

import csv
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from servotune import signals
from servotune._checks import (
    check_finite_float,
    check_nonneg_float,
    check_positive_float,
    check_positive_int,
)
from servotune.models.interface import SAFE_VOLTS, clip_valve
from servotune.models.pneumatic import RIG_CALIBRATION, PneumaticRig, RigParams, sensor_calibration

if TYPE_CHECKING:
    from collections.abc import Sequence

    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["record", "RecordResult", "SIGNALS"]

SIGNALS = ("prbs", "multisine", "chirp", "steps")
_CENTRE = SAFE_VOLTS


@dataclass(frozen=True)
class RecordResult:
    """One excitation run: samples at ``t`` and the settings that produced them."""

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
    band: tuple[float, float] | None = None
    period: float | None = None
    crest_factor: float | None = None

    def summary(self) -> str:
        s = (f"rig record: {self.rig}, {self.signal} +/-{self.amplitude:g} V, kp {self.kp:g} "
             f"V/cm around {self.reference:g} cm, {self.t.size} samples at "
             f"{1e3 * self.dt:g} ms in {self.elapsed:.2f} s (incl. {self.settle:g} s settling); "
             f"y in [{self.y.min():.3f}, "
             f"{self.y.max():.3f}] cm, u rms {np.sqrt(np.mean(self.u**2)):.3f} V")
        if self.band is not None:
            per = f", period {self.period:g} s" if self.period else ""
            s += (f"\nexcitation band {self.band[0]:g} .. {self.band[1]:g} Hz{per}, crest factor "
                  f"{self.crest_factor:.2f}")
        return s + (f"\n{self.link}" if self.link else "")

    def to_csv(self, path: str | Path) -> None:
        """Write ``t, u, u_volts, y, y_volts, e`` (header line, then one row per sample)."""
        with open(path, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(["t", "u", "u_volts", "y", "y_volts", "e"])
            for row in zip(self.t, self.u, self.u_volts, self.y, self.y_volts, self.e,
                           strict=True):
                w.writerow([f"{row[0]:.6f}", f"{row[1]:.6f}", f"{row[2]:.6f}",
                            f"{row[3]:.6f}", f"{row[4]:.6f}", f"{row[5]:.6f}"])

    def plot(self, ax: Sequence[Axes] | None = None) -> Figure:
        """Valve deviation and position versus time, on two axes (``ax``: a pair to use).

        Returns
        -------
        matplotlib.figure.Figure
        """
        import matplotlib.pyplot as plt  # matplotlib loads only when a figure is drawn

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


def _default_band(dt: float) -> tuple[float, float]:
    """0.1 Hz up to 20 Hz or a fifth of the sampling rate, whichever is lower."""
    if 0.2 / dt <= 0.1:  # tones from 0.1 Hz up to a fifth of the sampling rate
        raise ValueError(f"dt: the multisine excitation needs dt < 2 s (tones from 0.1 Hz "
                         f"to 0.2/dt), got {dt:g}")
    return 0.1, min(20.0, 0.2 / dt)


def _excitation(signal: str, n: int, dt: float, amplitude: float, hold: float,
                seed: int | None, band: tuple[float, float] | None = None,
                period: float | None = None) -> tuple[np.ndarray, dict]:
    """The excitation samples and what describes them (band, period, crest factor)."""
    if signal == "prbs":
        return signals.prbs(n, amplitude=amplitude, hold=max(1, round(hold / dt)), order=10,
                            seed=seed), {}
    if signal in ("multisine", "chirp"):
        lo, hi = band if band is not None else _default_band(dt)
        if not 0 < lo < hi < 0.5 / dt:
            raise ValueError(f"band: expected 0 < low < high < {0.5 / dt:g} Hz (Nyquist), got "
                             f"{lo:g}, {hi:g}")
        per = min(10.0, n * dt) if period is None else check_positive_float("period", period)
        if per > n * dt * (1 + 1e-9):
            raise ValueError(f"period: {per:g} s is longer than the record ({n * dt:g} s)")
        if signal == "multisine":
            ms = signals.periodic_multisine(per, dt, f_min=lo, f_max=hi, amplitude=amplitude,
                                            n_periods=-(-n // int(round(per / dt))),
                                            seed=seed)
            x = ms.signal[:n]
            return x, {"band": (float(ms.freqs[0]), float(ms.freqs[-1])), "period": ms.period,
                       "crest_factor": ms.crest_factor}
        m = int(round(per / dt))
        sweep = signals.chirp(np.arange(m) * dt, f0=lo, f1=hi, amplitude=amplitude)
        x = np.tile(sweep, -(-n // m))[:n]
        return x, {"band": (lo, hi), "period": m * dt if m < n else None,
                   "crest_factor": signals.crest_factor(x)}
    if signal == "steps":
        h = max(1, round(hold / dt))
        return signals.random_steps(n, amplitude=amplitude, min_hold=h, max_hold=5 * h,
                                    seed=seed), {}
    raise ValueError(f"signal: expected one of {', '.join(SIGNALS)}, got {signal!r}")


def record(rig: str = "virtual", signal: str = "prbs", duration: float = 20.0, *,
           dt: float = 0.001, amplitude: float = 0.5, kp: float = 0.5,
           reference: float = 5.0, hold: float | None = None, settle: float = 1.0,
           guard: float = 4.0, seed: int | None = 0,
           params: RigParams | str | Path | None = None,
           reset: bool = True, band: tuple[float, float] | None = None,
           period: float | None = None) -> RecordResult:
    """Excite the rig around ``reference`` and record valve deviation and position.

    Parameters
    ----------
    rig : str
        ``"virtual"`` (in-process :class:`~servotune.models.pneumatic.PneumaticRig`) or
        ``"udp://host:port"`` (a running ``servotune rig serve``, paced in real time).
    signal : {"prbs", "multisine", "chirp", "steps"}
        Excitation added to the valve command (:mod:`servotune.signals`). ``multisine``:
        :func:`~servotune.signals.periodic_multisine`, every DFT line of the period inside
        ``band`` with Schroeder phases (crest factor about 1.7), peak ``amplitude``;
        ``chirp``: a logarithmic sweep over ``band`` (crest factor 1.41), once over the
        record or once per ``period``.
    duration, dt : float
        Record length and sampling period (s).
    amplitude : float
        Excitation amplitude (V of valve deviation).
    kp : float
        Gain of the stabilizing proportional loop (V per cm), see the module doc.
    reference : float
        Position held by the loop (cm), mid-stroke by default.
    hold : float, optional
        PRBS bit length / shortest step (s): 20 ms for PRBS, 200 ms for steps.
    settle : float
        Seconds of loop-only running before the record starts (pull-in to the reference).
    guard : float
        The run is aborted (valve to centre) when the position leaves
        ``reference +/- guard`` cm: the excitation is too strong for the loop.
    seed : int, optional
        Seed of the excitation and of the virtual rig's sensor noise.
    params : RigParams or path, optional
        Virtual rig parameters (ignored for a UDP rig).
    reset : bool
        Put the (virtual or remote) rig back to rest first.
    band : (float, float), optional
        Multisine / chirp band in Hz; default 0.1 Hz to ``min(20 Hz, 0.2 / dt)``.
    period : float, optional
        Multisine period (s; the frequency resolution is ``1 / period``), default
        ``min(10 s, duration)``; for a chirp, the length of one sweep (default: the record).

    Returns
    -------
    RecordResult
    """
    duration = check_positive_float("duration", duration)
    dt = check_positive_float("dt", dt)
    amplitude = check_finite_float("amplitude", amplitude)
    kp = check_finite_float("kp", kp)
    if kp < 0:
        raise ValueError(f"kp: expected >= 0 (negative feedback), got {kp}")
    reference = check_finite_float("reference", reference)
    settle = check_nonneg_float("settle", settle)
    if seed is not None:
        seed = check_positive_int("seed", seed, minimum=0)
    guard = check_positive_float("guard", guard)
    if signal not in SIGNALS:
        raise ValueError(f"signal: expected one of {', '.join(SIGNALS)}, got {signal!r}")
    if hold is None:
        hold = 0.2 if signal == "steps" else 0.02
    hold = check_positive_float("hold", hold)
    n = int(round(duration / dt))
    if n < 2:
        raise ValueError(f"duration: {duration:g} s at dt = {dt:g} s gives {n} samples; "
                         "need at least 2")
    n_settle = max(0, int(round(settle / dt)))
    x, described = _excitation(signal, n, dt, amplitude, hold, seed, band, period)
    e = np.concatenate([np.zeros(n_settle), x])
    cal = RIG_CALIBRATION
    u_log = np.empty(n)
    yv_log = np.empty(n)

    if rig == "virtual":
        if params is not None and not isinstance(params, RigParams):
            params = RigParams.load(params)
        plant = PneumaticRig(params, seed=seed)
        stroke_cm = 100.0 * plant.params.cylinder.stroke
        if not 0.0 < reference < stroke_cm:
            raise ValueError(f"reference: expected a position inside the stroke (0, "
                             f"{stroke_cm:g}) cm, got {reference:g}")
        cal = _calibration_for(params)
        y = plant.reset() if reset else plant.y
        t0 = time.perf_counter()
        for k in range(n_settle + n):
            yc = cal.gain * y + cal.offset
            if abs(yc - reference) > guard:
                raise ValueError(_guard_msg(yc, reference, guard, k - n_settle, dt))
            u = clip_valve(_CENTRE + kp * (reference - yc) + e[k])
            if k >= n_settle:
                u_log[k - n_settle] = u
                yv_log[k - n_settle] = y
            y = plant.step(u, dt)
        link = ""
        name = "virtual rig"
    elif isinstance(rig, str) and rig.startswith("udp://"):
        from servotune.hil.io.udp import UDPRig  # the network backend loads only for a UDP rig

        with UDPRig(rig) as io:
            if reset:
                io.reset_rig()
            t0 = time.perf_counter()
            deadline = t0
            try:
                for k in range(n_settle + n):
                    deadline += dt
                    y = io.read_volts()
                    yc = cal.gain * y + cal.offset
                    if abs(yc - reference) > guard:
                        raise ValueError(_guard_msg(yc, reference, guard, k - n_settle, dt))
                    u = clip_valve(_CENTRE + kp * (reference - yc) + e[k])
                    io.write(u)
                    if k >= n_settle:
                        u_log[k - n_settle] = u
                        yv_log[k - n_settle] = y
                    _pace(deadline)
            finally:
                io.safe_state()
            link = io.stats.summary()
        name = rig
    else:
        raise ValueError(f"rig: expected 'virtual' or udp://HOST:PORT, got {rig!r}")
    elapsed = time.perf_counter() - t0
    t = np.arange(n) * dt
    return RecordResult(t=t, u=u_log - _CENTRE, u_volts=u_log,
                        y=cal.gain * yv_log + cal.offset, y_volts=yv_log,
                        e=e[n_settle:], rig=name, signal=signal, dt=dt, kp=kp,
                        amplitude=amplitude, reference=reference, seed=seed,
                        elapsed=elapsed, settle=n_settle * dt, link=link, **described)


def _calibration_for(params):
    return RIG_CALIBRATION if params is None else sensor_calibration(params)


def _guard_msg(yc: float, ref: float, guard: float, k: int, dt: float) -> str:
    return (f"amplitude: the excitation drove the piston to {yc:.2f} cm at t = "
            f"{max(k, 0) * dt:.3f} s (guard {ref:g} +/- {guard:g} cm); lower --amplitude "
            "or raise --kp")


def _pace(deadline: float) -> None:
    """Sleep until ``deadline`` (perf_counter), spinning the last 0.3 ms for precision."""
    while True:
        rem = deadline - time.perf_counter()
        if rem <= 0:
            return
        if rem > 3e-4:
            time.sleep(rem - 2e-4)
