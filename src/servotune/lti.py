"""Linear-model helpers every layer uses: discretization, realizations, stability margins.

A leaf module (it imports nothing from servotune but :mod:`servotune._checks`), so
simulation, tuning, identification and the studies share one rule for each job:

- :func:`to_discrete`: a continuous plant sampled with a zero-order hold at ``dt``;
- :func:`discrete_ss`: the ``(A, B, C, D)`` realization the object simulation and the batched
  kernels both run;
- :func:`polys_from_ss`: common-denominator polynomials of a one-input realization;
- :func:`loop_margins` / :func:`margins`: the one wrapper of python-control's ``margin``.
"""

from __future__ import annotations

import warnings
from typing import Any

import control as ct
import numpy as np
from numpy.typing import ArrayLike

__all__ = ["is_lti", "is_continuous", "to_discrete", "discrete_ss", "polys_from_ss",
           "loop_margins", "margins"]


def is_lti(plant: Any) -> bool:
    """True for a python-control linear system (``StateSpace``, ``TransferFunction``)."""
    return isinstance(plant, ct.LTI)


def is_continuous(plant: ct.LTI) -> bool:
    """True for a continuous-time system (``dt`` 0 or None).

    Parameters
    ----------
    plant : control.LTI
    """
    return bool(plant.isctime(strict=True) or plant.dt == 0)


def to_discrete(plant: ct.LTI, dt: float) -> ct.LTI:
    """``plant`` at period ``dt``: continuous systems ZOH-sampled, discrete ones unchanged.

    Parameters
    ----------
    plant : control.LTI
        Continuous or discrete linear system.
    dt : float
        Sample period (s) for a continuous plant.

    Returns
    -------
    control.LTI
        A state-space model for a sampled continuous plant, ``plant`` itself otherwise.
    """
    if plant.isdtime(strict=True):
        return plant
    return ct.c2d(ct.ss(plant), dt, method="zoh")


def discrete_ss(plant: ct.LTI, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                    np.ndarray]:
    """``(A, B, C, D)`` of ``plant`` at period ``dt``; continuous plants are ZOH-discretized.

    One realization shared by :func:`servotune.sim.loop.simulate` and the batched kernels, so
    both run the same arithmetic.

    Parameters
    ----------
    plant : control.LTI
        Continuous, or discrete with the period ``dt``.
    dt : float
        Sample period (s).

    Returns
    -------
    tuple of ndarray
        C-contiguous float ``A, B, C, D``.
    """
    if is_continuous(plant):
        sys = ct.c2d(ct.ss(plant), dt, method="zoh")
    else:
        pdt = True if plant.dt is True else float(plant.dt)
        if pdt is not True and abs(pdt - dt) > 1e-12 * max(dt, pdt):
            raise ValueError(
                f"dt: the controller period {dt:g} s differs from the discrete plant's {pdt:g} s"
            )
        sys = ct.ss(plant)
    # C-contiguous copies: the numba kernels are compiled for that layout only
    return tuple(np.ascontiguousarray(m, dtype=float) for m in (sys.A, sys.B, sys.C, sys.D))


def polys_from_ss(A: ArrayLike, B: np.ndarray, C: np.ndarray,
                  D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``G_i(z) = [det(zI - A + B C_i) - det(zI - A)] / det(zI - A) + D_i`` (one input).

    Returns
    -------
    nums : ndarray (ny, n+1)
        One numerator row per output.
    den : ndarray (n+1,)
        The common denominator ``det(zI - A)``.
    """
    A = np.atleast_2d(np.asarray(A, dtype=float)) if np.size(A) else np.zeros((0, 0))
    den = np.real(np.poly(A)) if A.size else np.array([1.0])
    nums = []
    for i in range(C.shape[0]):
        pi = np.real(np.poly(A - B @ C[i:i + 1])) if A.size else np.array([1.0])
        nums.append(pi - den + D[i, 0] * den)
    return np.ascontiguousarray(nums, dtype=float), np.ascontiguousarray(den, dtype=float)


def loop_margins(L: ct.LTI) -> tuple[float, float, float, float]:
    """python-control's ``margin`` of the loop gain ``L`` under unity negative feedback.

    Parameters
    ----------
    L : control.LTI
        The loop gain (SISO).

    Returns
    -------
    gm : float
        Gain margin (absolute; inf without a phase crossover).
    pm : float
        Phase margin (deg; inf without a gain crossover).
    w_gm, w_pm : float
        Phase- and gain-crossover frequencies (rad/s).
    """
    with warnings.catch_warnings():
        # python-control falls back to a frequency grid near z = 1 and says so: expected
        warnings.simplefilter("ignore", UserWarning)
        gm, pm, wg, wp = ct.margin(L)
    return gm, pm, wg, wp


def margins(sys: ct.LTI) -> tuple[float, float, float, float]:
    """Gain margin (dB), phase margin (deg) and their crossover frequencies (rad/s).

    Of the loop gain ``sys`` itself under unity negative feedback (:func:`loop_margins`);
    ``inf`` when there is no crossover.
    """
    gm, pm, wg, wp = loop_margins(sys)
    gm_db = float(20 * np.log10(gm)) if np.isfinite(gm) and gm > 0 else float("inf")
    return gm_db, float(pm), float(wg), float(wp)
