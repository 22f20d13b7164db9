"""Warnings on a finished HIL run: the things that make "completed" not mean "good".

A run can end without a safety fault and still be a bad experiment: the loop missed many
deadlines (the timing the controller was designed for did not hold), the piston never came
to rest (a stick-slip limit cycle around the set point, as the pneumatic thesis' rig model
shows under a PID with integral action: the static friction holds the piston until the
integrator has wound up enough to break it loose, it jumps past the set point, and the
cycle repeats), or the valve spent a large part of the run on a rail (the controller asked
for more than the valve can give, so the response is the valve's, not the design's).

:func:`run_warnings` turns the logged signals into one-line warnings, pure functions of the
arrays (no I/O, no state): the summary, the printed verdict and the summary JSON show them.
The individual detectors are public so that studies and tests can use their numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from servotune._checks import check_nonneg_float, check_positive_float

__all__ = ["run_warnings", "miss_warning", "rail_time", "RailTime", "find_oscillations",
           "Oscillation", "oscillation_warnings", "MISS_FRACTION", "RAIL_FRACTION"]

#: deadline misses above this fraction of the ticks are warned about
MISS_FRACTION = 0.005
#: valve time on a rail above this fraction of the run is warned about
RAIL_FRACTION = 0.05


def miss_warning(samples: int, missed: int, *, limit: float = MISS_FRACTION) -> str | None:
    """A warning when ``missed / (samples + missed)`` exceeds ``limit``, else None.

    Parameters
    ----------
    samples : int
        Ticks executed.
    missed : int
        Deadlines skipped (ticks not executed).
    limit : float
        Largest fraction that passes silently (default 0.5 %).
    """
    total = int(samples) + int(missed)
    if total <= 0 or missed <= 0:
        return None
    frac = missed / total
    if frac <= limit:
        return None
    return (f"deadline misses {missed} of {total} ticks ({100 * frac:.2f} % > "
            f"{100 * limit:g} %): the loop did not run at its design rate, so the "
            f"response is not the controller's alone")


@dataclass(frozen=True)
class RailTime:
    """How long the command sat on a rail.

    Attributes
    ----------
    fraction : float
        Fraction of the ticks with the command within ``band`` of ``v_min`` or ``v_max``.
    seconds : float
        The same as time (ticks x period).
    longest : float
        The longest uninterrupted stretch on one rail (s).
    """

    fraction: float
    seconds: float
    longest: float


def rail_time(v: np.ndarray, v_min: float, v_max: float, period: float, *,
              band: float = 0.01, safe: float | None = None) -> RailTime:
    """Time the absolute command ``v`` spent on a rail (``v_min`` / ``v_max`` within ``band``).

    ``safe``: a rail equal to the safe value (an actuator resting at ``v_min``) does not
    count. Non-finite samples count as off the rails.
    """
    v = np.asarray(v, dtype=float)
    period = check_positive_float("period", period)
    band = check_nonneg_float("band", band)
    hi = v >= v_max - band
    lo = v <= v_min + band
    if safe is not None:
        if safe >= v_max - band:
            hi[:] = False
        if safe <= v_min + band:
            lo[:] = False
    if v.size == 0:
        return RailTime(0.0, 0.0, 0.0)
    longest = max(_longest_run(hi), _longest_run(lo))
    n = int(np.count_nonzero(hi | lo))
    return RailTime(n / v.size, n * period, longest * period)


def _longest_run(mask: np.ndarray) -> int:
    """Length of the longest run of True in a boolean array."""
    if not mask.any():
        return 0
    m = np.r_[False, mask, False].astype(np.int8)
    edges = np.flatnonzero(np.diff(m))
    return int((edges[1::2] - edges[::2]).max())


@dataclass(frozen=True)
class Oscillation:
    """A sustained oscillation of the tracking error on one constant-reference segment.

    Attributes
    ----------
    t_start, t_end : float
        The part of the segment analysed (after the response first reached the set point).
    reference : float
        The constant reference of the segment.
    amplitude : float
        Half the peak-to-peak of ``e`` over that part (units of ``y``).
    frequency : float
        Estimated from the half-cycles (Hz).
    half_cycles : int
        Crossings of the hysteresis band (each a half-cycle).
    """

    t_start: float
    t_end: float
    reference: float
    amplitude: float
    frequency: float
    half_cycles: int


def find_oscillations(t: np.ndarray, r: np.ndarray, y: np.ndarray, *,
                      min_amplitude: float = 0.02, min_half_cycles: int = 3,
                      min_segment: float = 0.2) -> list[Oscillation]:
    """Sustained oscillations of ``e = r - y`` where the reference is constant, after settling.

    On each segment where ``r`` stays constant for at least ``min_segment`` s, the error is
    passed through a Schmitt trigger with thresholds ``+/- h`` about the centre of its swings
    (mid-way between the 5th and 95th percentiles of the second half; ``h`` =
    ``min_amplitude``, or 5 x the sensor noise estimated from the sample-to-sample
    differences when that is larger, so noise never counts). The analysis starts at the
    trigger's first switch (the response has reached the set point: the rise is not an
    oscillation). The segment oscillates when, after that, the trigger switches at least
    ``min_half_cycles`` more times, its last switch lies in the second half of the analysed
    part (still going at the end) and the swings do not decay (the half-cycle peaks of the
    second half are at least half those of the first): a stick-slip limit cycle, not a
    damped ring-down. A run that ends still oscillating is reported whatever its length.

    Parameters
    ----------
    t, r, y : array (n,)
        Tick times (s), reference and measured position; non-finite ``y`` samples are
        ignored.
    min_amplitude : float
        Smallest swing (units of ``y``, from the median) that counts (default 0.02: cm on
        the thesis' rig, ten times its sensor noise).
    min_half_cycles : int
        Half-cycles after the first switch that make an oscillation (default 3).
    min_segment : float
        Shortest constant-reference segment analysed (s).

    Returns
    -------
    list of Oscillation
    """
    t = np.asarray(t, dtype=float)
    r = np.asarray(r, dtype=float)
    y = np.asarray(y, dtype=float)
    if not (t.shape == r.shape == y.shape) or t.ndim != 1:
        raise ValueError(f"t, r, y: expected 1-D arrays of one length, got shapes "
                         f"{t.shape}, {r.shape}, {y.shape}")
    min_amplitude = check_positive_float("min_amplitude", min_amplitude)
    out = []
    for i0, i1 in _constant_segments(r):
        if i1 - i0 < 3 or t[i1 - 1] - t[i0] < min_segment:
            continue
        osc = _segment_oscillation(t[i0:i1], r[i0], r[i0:i1] - y[i0:i1], min_amplitude,
                                   min_half_cycles)
        if osc is not None:
            out.append(osc)
    return out


def _constant_segments(r: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges ``[i0, i1)`` over which ``r`` does not change (to rounding)."""
    if r.size == 0:
        return []
    tol = 1e-9 * max(1.0, float(np.nanmax(np.abs(r))) if np.isfinite(r).any() else 1.0)
    change = np.flatnonzero(~(np.abs(np.diff(r)) <= tol)) + 1
    bounds = np.r_[0, change, r.size]
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


def _segment_oscillation(t: np.ndarray, r0: float, e: np.ndarray, min_amplitude: float,
                         min_half_cycles: int) -> Oscillation | None:
    ok = np.isfinite(e)
    t, e = t[ok], e[ok]
    if e.size < 3:
        return None
    d = np.diff(e)
    # robust noise level from the differences (a jump of the stick-slip cycle is an
    # outlier to the median, not part of the estimate)
    noise = 1.4826 * float(np.median(np.abs(d - np.median(d)))) / math.sqrt(2.0)
    h = max(min_amplitude, 5.0 * noise)
    # the centre of the swings: mid-way between the 5th and 95th percentiles of the second
    # half (a stick-slip cycle dwells unequally on its two sides, so not the median)
    lo, hi = np.percentile(e[e.size // 2:], [5.0, 95.0])
    switches, peaks = _schmitt(e - 0.5 * float(lo + hi), h)
    if switches.size < 1 + min_half_cycles:
        return None
    first, last = int(switches[0]), int(switches[-1])
    t0, t1 = t[first], t[-1]
    if t[last] < 0.5 * (t0 + t1):
        return None  # it stopped swinging in the first half: a ring-down that settled
    p = peaks[1:]  # the half-cycles after the first switch (the overshoot)
    half = p.size // 2
    if half >= 1 and np.median(p[half:]) < 0.5 * np.median(p[:half]):
        return None  # decaying
    seg = e[first:]
    amp = 0.5 * float(seg.max() - seg.min())
    n_half = int(switches.size) - 1
    span = t[last] - t[first]
    freq = n_half / (2.0 * span) if span > 0 else math.nan
    return Oscillation(float(t0), float(t1), float(r0), amp, float(freq), n_half)


def _schmitt(x: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """A Schmitt trigger on ``x`` with thresholds ``+/- h``.

    Returns the indices where it switches (its first setting is not a switch) and the peak
    ``|x|`` of each state interval after the first (one per switch; the last interval may
    be cut short by the end of the data).
    """
    idx = np.flatnonzero(np.abs(x) > h)  # only samples outside the band set the state
    if idx.size == 0:
        return idx, np.empty(0)
    state = np.where(x[idx] > 0, 1, -1)
    starts = np.r_[0, np.flatnonzero(np.diff(state)) + 1]  # positions in idx
    peaks = np.maximum.reduceat(np.abs(x[idx]), starts)
    return idx[starts[1:]], peaks[1:]


def oscillation_warnings(t: np.ndarray, r: np.ndarray, y: np.ndarray, *,
                         unit: str = "", **kw) -> list[str]:
    """One warning per constant-reference segment with a sustained oscillation of ``e``.

    ``kw`` go to :func:`find_oscillations`.
    """
    u = f" {unit}" if unit else ""
    return [f"sustained oscillation of e after settling at r = {o.reference:g}{u}: "
            f"+/-{o.amplitude:.3g}{u} at {o.frequency:.3g} Hz ({o.half_cycles} half-cycles "
            f"in t = {o.t_start:.3g}..{o.t_end:.3g} s; a limit cycle, e.g. stick-slip, "
            f"not a settled response)"
            for o in find_oscillations(t, r, y, **kw)]


def run_warnings(t: np.ndarray, r: np.ndarray, y: np.ndarray, v: np.ndarray, samples: int,
                 missed: int, v_min: float, v_max: float, *, period: float | None = None,
                 safe: float | None = None, rail_band: float = 0.01,
                 miss_limit: float = MISS_FRACTION, rail_limit: float = RAIL_FRACTION,
                 unit: str = "", **osc_kw) -> list[str]:
    """Every warning on a finished run, in a fixed order: misses, oscillation, rail time.

    Parameters
    ----------
    t, r, y, v : array (n,)
        Tick times (s), reference, measured position and absolute command (V) of the
        executed ticks (``RunResult.t``, ``.r``, ``.y``, ``.v``).
    samples, missed : int
        Ticks executed and deadlines missed (``RunResult.samples``, ``.missed``).
    v_min, v_max : float
        The command limits (``SafetyConfig.v_min`` / ``v_max``).
    period : float, optional
        Loop period (s); default the median spacing of ``t``.
    safe : float, optional
        The safe command; a rail equal to it does not count as saturation.
    rail_band : float
        A command within this of a rail counts as on it (V).
    miss_limit, rail_limit : float
        Fractions above which misses and rail time are warned about (0.5 %, 5 %).
    unit : str
        Unit of ``y`` for the messages (e.g. ``"cm"``).
    osc_kw
        Passed to :func:`find_oscillations` (``min_amplitude``, ``min_half_cycles``,
        ``min_segment``).

    Returns
    -------
    list of str
        One line each; empty for a clean run.
    """
    out = []
    w = miss_warning(samples, missed, limit=miss_limit)
    if w:
        out.append(w)
    t = np.asarray(t, dtype=float)
    if t.size >= 3:
        out += oscillation_warnings(t, r, y, unit=unit, **osc_kw)
    if period is None:
        period = float(np.median(np.diff(t))) if t.size >= 2 else 1.0
    rt = rail_time(v, v_min, v_max, period, band=rail_band, safe=safe)
    if rt.fraction > rail_limit:
        out.append(f"valve on a rail ({v_min:g} or {v_max:g} V) for {100 * rt.fraction:.1f} "
                   f"% of the run ({rt.seconds:.3g} s, longest {rt.longest:.3g} s; > "
                   f"{100 * rail_limit:g} %): the valve, not the controller, shaped the "
                   f"response")
    return out
