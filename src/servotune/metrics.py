"""Performance figures of a closed-loop response, on plain arrays.

A leaf module (numpy only), shared by the simulation results, the tuners, the HIL summaries
and the studies. Time-domain criteria (the pneumatic thesis section 4.3.5 uses an error
criterion; ISE/IAE/ITAE/ITSE are the classic family) are rectangle-rule sums over the samples
``t_k = k dt``::

    ISE = sum e_k^2 dt      IAE = sum |e_k| dt      ITAE = sum t_k |e_k| dt
    ITSE = sum t_k e_k^2 dt     effort = sum u_k^2 dt

exactly what the batched kernels of :mod:`servotune.sim.batch` accumulate, so a criterion
computed from a :class:`~servotune.sim.loop.SimResult` equals the swarm's to 1e-9.

Step-response figures are measured against the final reference ``r_f = r[-1]`` and the level
the run starts from, ``initial`` (0: plants start at rest): overshoot in percent of the step
``r_f - initial``, 2 % settling time (first time after which the output stays within
``band |r_f - initial|`` of ``r_f``; inf if it is outside at the last sample), 10-90 % rise
time.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["ise", "iae", "itae", "itse", "effort", "overshoot", "settling_time", "rise_time",
           "Performance", "performance", "parse_criterion", "is_monotone", "CRITERIA",
           "MONOTONE"]

#: criteria that can be weighted in a cost; the first five are monotone sums
CRITERIA = ("ise", "iae", "itae", "itse", "effort", "overshoot", "settling", "rise")
MONOTONE = ("ise", "iae", "itae", "itse", "effort")


def _dt(t: np.ndarray) -> float:
    t = np.asarray(t, dtype=float)
    if t.size < 2:
        raise ValueError("t: expected at least 2 samples")
    return float(t[1] - t[0])


def ise(t: ArrayLike, e: ArrayLike) -> float:
    """Integral of squared error (rectangle rule)."""
    e = np.asarray(e, dtype=float)
    return float(np.sum(e * e) * _dt(t))


def iae(t: ArrayLike, e: ArrayLike) -> float:
    """Integral of absolute error."""
    return float(np.sum(np.abs(np.asarray(e, dtype=float))) * _dt(t))


def itae(t: ArrayLike, e: ArrayLike) -> float:
    """Integral of time-weighted absolute error."""
    t = np.asarray(t, dtype=float)
    return float(np.sum(t * np.abs(np.asarray(e, dtype=float))) * _dt(t))


def itse(t: ArrayLike, e: ArrayLike) -> float:
    """Integral of time-weighted squared error."""
    t = np.asarray(t, dtype=float)
    e = np.asarray(e, dtype=float)
    return float(np.sum(t * e * e) * _dt(t))


def effort(t: ArrayLike, u: ArrayLike) -> float:
    """Control effort ``sum u^2 dt`` (V^2 s)."""
    u = np.asarray(u, dtype=float)
    return float(np.sum(u * u) * _dt(t))


def overshoot(y: ArrayLike, r_final: float, initial: float = 0.0) -> float:
    """Peak beyond ``r_final`` in percent of the step ``r_final - initial`` (>= 0)."""
    y = np.asarray(y, dtype=float)
    amp = float(r_final) - float(initial)
    if amp == 0:
        return 0.0
    peak = np.max((y - r_final) * np.sign(amp))
    return float(max(0.0, peak / abs(amp) * 100.0))


def settling_time(t: ArrayLike, y: ArrayLike, r_final: float, band: float = 0.02,
                  initial: float = 0.0) -> float:
    """First time after which ``|y - r_final| <= band |r_final - initial|`` for good."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    out = np.flatnonzero(~(np.abs(y - r_final) <= band * abs(r_final - initial)))
    if out.size == 0:
        return 0.0
    k = out[-1]
    return math.inf if k + 1 >= t.size else float(t[k + 1])


def rise_time(t: ArrayLike, y: ArrayLike, r_final: float, initial: float = 0.0, lo: float = 0.1,
              hi: float = 0.9) -> float:
    """Time from ``lo`` to ``hi`` of the step (first crossings); inf if never reached."""
    t = np.asarray(t, dtype=float)
    amp = float(r_final) - float(initial)
    if amp == 0:
        return 0.0
    frac = (np.asarray(y, dtype=float) - initial) / amp
    a = np.flatnonzero(frac >= lo)
    b = np.flatnonzero(frac >= hi)
    if a.size == 0 or b.size == 0:
        return math.inf
    return float(t[b[0]] - t[a[0]])


@dataclass(frozen=True)
class Performance:
    """Time-domain figures of one response (module doc for the definitions)."""

    ise: float
    iae: float
    itae: float
    itse: float
    effort: float
    overshoot: float
    settling_time: float
    rise_time: float
    steady_state_error: float

    def value(self, criterion: Any) -> float:
        """Weighted criterion (see :func:`parse_criterion`) from these figures."""
        weights = parse_criterion(criterion)
        named = {"ise": self.ise, "iae": self.iae, "itae": self.itae, "itse": self.itse,
                 "effort": self.effort, "overshoot": self.overshoot,
                 "settling": self.settling_time, "rise": self.rise_time}
        return float(sum(w * named[k] for k, w in weights.items()))

    def summary(self) -> str:
        return (f"  ISE {self.ise:.4g}  IAE {self.iae:.4g}  ITAE {self.itae:.4g}  "
                f"ITSE {self.itse:.4g}  effort {self.effort:.4g} V^2 s\n"
                f"  overshoot {self.overshoot:.3g} %  settling (2 %) {self.settling_time:.4g} s"
                f"  rise {self.rise_time:.4g} s  final error {self.steady_state_error:.3g}")


def performance(result: Any = None, *, t: ArrayLike | None = None,
                r: ArrayLike | None = None, y: ArrayLike | None = None,
                u: ArrayLike | None = None, band: float = 0.02,
                initial: float = 0.0) -> Performance:
    """Figures of a response given as arrays (or anything with ``t, r, y, u`` attributes).

    Parameters
    ----------
    result : object, optional
        A :class:`~servotune.sim.loop.SimResult` or any object with ``t, r, y, u`` arrays;
        the first output/reference column and the command norm are used for MIMO runs.
    t, r, y, u : array_like, optional
        The same as plain arrays when ``result`` is not given (``u`` defaults to zeros).
    band : float
        Settling band as a fraction of the step.
    initial : float
        The level the run starts from.

    Returns
    -------
    Performance
        All figures; every one inf when ``y`` is not finite.
    """
    if result is not None:
        t, r, y, u = result.t, result.r, result.y, result.u
        if np.ndim(y) == 2:
            y = y[:, 0]
        if np.ndim(r) == 2:
            r = r[:, 0]
        if np.ndim(u) == 2:
            u = np.linalg.norm(u, axis=1)
    if t is None or r is None or y is None:
        raise ValueError("performance: expected a SimResult or t, r and y")
    t, r, y = (np.asarray(a, dtype=float) for a in (t, r, y))
    u = np.zeros_like(t) if u is None else np.asarray(u, dtype=float)
    if not np.all(np.isfinite(y)):
        inf = math.inf
        return Performance(inf, inf, inf, inf, inf, inf, inf, inf, inf)
    e = r - y
    rf = float(r[-1])
    return Performance(ise(t, e), iae(t, e), itae(t, e), itse(t, e), effort(t, u),
                       overshoot(y, rf, initial), settling_time(t, y, rf, band, initial),
                       rise_time(t, y, rf, initial), float(e[-1]))


def parse_criterion(criterion: Any) -> dict[str, float]:
    """``"itae"``, ``"itae+0.01*effort"`` or ``{"itae": 1, "effort": 0.01}`` -> weights."""
    if isinstance(criterion, str):
        weights: dict[str, float] = {}
        for term in criterion.replace(" ", "").lower().split("+"):
            if not term:
                raise ValueError(f"criterion: empty term in {criterion!r}")
            if "*" in term:
                w, name = term.split("*", 1)
                try:
                    wv = float(w)
                except ValueError:
                    raise ValueError(f"criterion: bad weight {w!r} in {criterion!r}") from None
            else:
                wv, name = 1.0, term
            weights[name] = weights.get(name, 0.0) + wv
    elif isinstance(criterion, Mapping):
        weights = {str(k).lower(): float(v) for k, v in criterion.items()}
    else:
        raise ValueError(f"criterion: expected a name, 'a*x+b*y' or a dict, got {criterion!r}")
    for k, w in weights.items():
        if k not in CRITERIA:
            raise ValueError(f"criterion: unknown term {k!r}; expected any of {CRITERIA}")
        if not math.isfinite(w) or w < 0:
            raise ValueError(f"criterion: weight of {k!r} must be finite and >= 0, got {w}")
    if not weights:
        raise ValueError("criterion: no terms")
    return weights


def is_monotone(weights: Mapping[str, float]) -> bool:
    """True when the criterion only sums non-negative per-sample terms (pruning allowed).

    Parameters
    ----------
    weights : mapping
        Criterion weights, as :func:`parse_criterion` returns them.
    """
    return all(k in MONOTONE for k in weights)
