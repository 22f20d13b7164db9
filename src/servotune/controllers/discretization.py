"""The PID and cascade discretization coefficients, written once in plain Python.

Every path that runs or analyses a discrete PID takes its coefficients from here: the
controller objects (:class:`~servotune.controllers.pid.PID`,
:class:`~servotune.controllers.pid.CascadePID`), the batched numba kernels of
:mod:`servotune.sim.batch` (which compile these same functions with
``numba.njit(inline="always")``), and the polynomial stability and Ms screens of
:mod:`servotune.tune.criteria`. The functions use only arithmetic and a comparison, so they
run unchanged on floats, on numpy arrays of gains, and inside a numba kernel.

Derivative (backward Euler filter of ``kd n s / (s + n)``, or a pure difference)::

    D_k = alpha D_{k-1} + beta (ed_k - ed_{k-1})
    alpha = 1 / (1 + n dt),  beta = kd n / (1 + n dt)      (filter coefficient n rad/s)
    alpha = 0,               beta = kd / dt                (no filter)

Integral (backward Euler): ``I_k = I_{k-1} + (ki dt) e_k``.

Derived velocity of a cascade (backward Euler of ``nv s / (s + nv)``, or a difference)::

    v_k = (v_{k-1} + nv (y_k - y_{k-1})) / (1 + nv dt)     v_k = (y_k - y_{k-1}) / dt

whose transfer function is ``g (z - 1) / (z - a)`` with ``(a, g)`` from
:func:`velocity_coeffs`.

A filter coefficient is given as a float, negative meaning "no filter" (numba kernels carry
the settings in float vectors, where None has no place); :func:`filter_code` turns the
objects' ``None`` into that code.
"""

from __future__ import annotations

__all__ = ["NO_FILTER", "filter_code", "derivative_coeffs", "integral_coeff",
           "velocity_coeffs", "derived_velocity"]

#: the float code of "no filter" (a pure difference)
NO_FILTER = -1.0


def filter_code(n: float | None) -> float:
    """``n`` as the float code of the functions below (``None`` -> :data:`NO_FILTER`).

    Parameters
    ----------
    n : float or None
        A filter coefficient (rad/s), or None for no filter.
    """
    return NO_FILTER if n is None else float(n)


def derivative_coeffs(kd, n, dt):
    """``(alpha, beta)`` of ``D_k = alpha D_{k-1} + beta (ed_k - ed_{k-1})``.

    Parameters
    ----------
    kd : float or ndarray
        Derivative gain(s).
    n : float
        Filter coefficient (rad/s); negative for a pure difference.
    dt : float
        Sample period (s).

    Returns
    -------
    alpha : float
    beta : float or ndarray (like ``kd``)
    """
    if n < 0.0:
        return 0.0, kd / dt
    return 1.0 / (1.0 + n * dt), kd * n / (1.0 + n * dt)


def integral_coeff(ki, dt):
    """``ki dt``: the integrator's increment per unit error (backward Euler).

    Parameters
    ----------
    ki : float or ndarray
        Integral gain(s).
    dt : float
        Sample period (s).
    """
    return ki * dt


def velocity_coeffs(nv, dt):
    """``(a, g)`` of the derived velocity ``Dv(z) = g (z - 1) / (z - a)``.

    Parameters
    ----------
    nv : float
        Velocity filter coefficient (rad/s); negative for a pure difference.
    dt : float
        Sample period (s).
    """
    if nv < 0.0:
        return 0.0, 1.0 / dt
    a = 1.0 / (1.0 + nv * dt)
    return a, nv * a


def derived_velocity(v_prev, pos, pos_prev, nv, dt):
    """One step of the derived velocity (module doc) from the position samples.

    Parameters
    ----------
    v_prev : float
        The previous derived velocity.
    pos, pos_prev : float
        This and the previous position sample.
    nv : float
        Velocity filter coefficient (rad/s); negative for a pure difference.
    dt : float
        Sample period (s).
    """
    if nv < 0.0:
        return (pos - pos_prev) / dt
    return (v_prev + nv * (pos - pos_prev)) / (1.0 + nv * dt)
