"""Robustness of a linear loop, and the batched stability and Ms screens of the tuners.

The time-domain figures (ISE, IAE, ITAE, ITSE, overshoot, settling, rise) live in
:mod:`servotune.metrics` and are re-exported here for the tuners' callers.

Robustness of the loop broken at the plant input, ``L = C(z) G(z)``: maximum sensitivity
``Ms = max |1/(1 + L)|`` (inf for an unstable closed loop), gain margin in dB and phase
margin in degrees (python-control ``margin`` through :func:`servotune.lti.loop_margins`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import control as ct
import numba as nb
import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import minimize_scalar

from servotune.controllers.discretization import (
    derivative_coeffs,
    filter_code,
    integral_coeff,
    velocity_coeffs,
)
from servotune.controllers.pid import PID, CascadePID
from servotune.lti import discrete_ss, loop_margins, polys_from_ss, to_discrete
from servotune.metrics import (
    CRITERIA,
    MONOTONE,
    Performance,
    effort,
    iae,
    is_monotone,
    ise,
    itae,
    itse,
    overshoot,
    parse_criterion,
    performance,
    rise_time,
    settling_time,
)

__all__ = ["ise", "iae", "itae", "itse", "effort", "overshoot", "settling_time", "rise_time",
           "Performance", "performance", "Robustness", "robustness", "loop_tf",
           "parse_criterion", "is_monotone", "CRITERIA", "MONOTONE", "plant_polys", "pid_polys",
           "cascade_char_polys", "schur_stable", "ms_batch", "pid_basis", "pid_ms_batch",
           "polys_from_ss"]

# -- robustness of a linear loop ----------------------------------------------------------

@dataclass(frozen=True)
class Robustness:
    """Stability margins of the loop broken at the plant input."""

    stable: bool
    ms: float
    gm_db: float
    pm_deg: float
    w_ms: float
    spectral_radius: float

    def summary(self) -> str:
        if not self.stable:
            return (f"  UNSTABLE closed loop (largest pole |z| = {self.spectral_radius:.4g}); "
                    f"GM {self.gm_db:.3g} dB, PM {self.pm_deg:.3g} deg of the open loop")
        return (f"  Ms {self.ms:.4g} (at {self.w_ms:.4g} rad/s)  GM {self.gm_db:.4g} dB  "
                f"PM {self.pm_deg:.4g} deg")


def loop_tf(controller: Any, plant: ct.LTI) -> ct.TransferFunction:
    """Loop gain at the plant input ``L(z) = C_fb(z) G(z)`` of a PID or cascade.

    A cascade with a derived velocity has ``C_fb = Ci (Co + Dv)``; with a measured velocity
    (plant outputs [position, velocity]) ``L = Ci (Co Gp + Gv)``.
    """
    G = ct.tf(to_discrete(plant, controller.dt))
    if isinstance(controller, PID):
        if G.noutputs != 1 or G.ninputs != 1:
            raise ValueError("plant: a PID loop needs a SISO plant")
        return controller.tf() * G
    if isinstance(controller, CascadePID):
        co, ci = controller.outer.tf(), controller.inner.tf()
        if controller.velocity == "measured":
            if G.noutputs < 2:
                raise ValueError("plant: velocity='measured' needs outputs [position, velocity]")
            return ci * (co * G[0, 0] + G[1, 0])
        return ci * (co + controller.velocity_tf()) * G[0, 0]
    tf = getattr(controller, "tf", None)
    if callable(tf):
        return tf() * G
    raise TypeError("controller: loop_tf needs a PID, a CascadePID or an object with tf()")


def robustness(controller: Any, plant: ct.LTI, *, n_grid: int = 4000) -> Robustness:
    """Ms, gain margin (dB) and phase margin (deg) of ``controller`` on ``plant``.

    ``Ms`` is the peak of ``|S(e^{jw dt})|`` over a log grid from ``1e-4/dt`` up to the
    Nyquist frequency, refined by a bounded scalar search around the grid peak; it is inf
    when the closed loop is unstable (closed-loop poles from python-control).
    """
    L = loop_tf(controller, plant)
    dt = float(L.dt)
    S = ct.feedback(1, L)
    poles = S.poles()
    rho = float(np.max(np.abs(poles))) if poles.size else 0.0
    stable = rho < 1.0
    gm, pm, _, _ = loop_margins(L)
    gm_db = math.inf if gm is None or not np.isfinite(gm) else 20 * math.log10(gm)
    pm = math.inf if pm is None or not np.isfinite(pm) else float(pm)
    if not stable:
        return Robustness(False, math.inf, gm_db, pm, math.nan, rho)
    w = np.geomspace(1e-4 / dt, math.pi / dt, n_grid)
    num, den = L.num[0][0], L.den[0][0]

    def mag(wk):
        z = np.exp(1j * np.asarray(wk) * dt)
        return np.abs(np.polyval(den, z) / (np.polyval(den, z) + np.polyval(num, z)))

    m = mag(w)
    k = int(np.argmax(m))
    lo, hi = w[max(k - 1, 0)], w[min(k + 1, w.size - 1)]
    ms, wms = float(m[k]), float(w[k])
    if hi > lo:
        res = minimize_scalar(lambda x: -mag(x), bounds=(lo, hi), method="bounded",
                              options={"xatol": 1e-10 * hi})
        if -res.fun > ms:
            ms, wms = float(-res.fun), float(res.x)
    return Robustness(True, ms, gm_db, pm, wms, rho)


# -- batched versions for the swarm --------------------------------------------------------

def plant_polys(plant: ct.LTI, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Common-denominator polynomials of a one-input plant: ``(nums (ny, n+1), den (n+1,))``.

    From the realization of :func:`servotune.lti.discrete_ss` (see
    :func:`servotune.lti.polys_from_ss`).
    """
    return polys_from_ss(*discrete_ss(plant, dt))


def pid_polys(gains: np.ndarray, dt: float, n: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``C(z) = num/den`` (3 coefficients each) for gains ``(P, 3)``.

    Rows with ``ki = 0`` are reduced to first order (leading zero), so no spurious root at
    ``z = 1`` appears in the characteristic polynomial.
    """
    g = np.atleast_2d(np.asarray(gains, dtype=float))
    kp, ki, kd = g[:, 0], g[:, 1], g[:, 2]
    alpha, beta = derivative_coeffs(kd, filter_code(n), dt)
    kit = integral_coeff(ki, dt)
    num = np.stack([kp + kit + beta, -kp * (1 + alpha) - kit * alpha - 2 * beta,
                    kp * alpha + beta], axis=1)
    den = np.tile([1.0, -(1.0 + alpha), alpha], (g.shape[0], 1))
    red = ki == 0
    if np.any(red):
        num[red] = np.stack([np.zeros(red.sum()), kp[red] + beta[red],
                             -(kp[red] * alpha + beta[red])], axis=1)
        den[red] = [0.0, 1.0, -alpha]
    return num, den


def _mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise polynomial products; ``b`` may be one row shared by all."""
    a = np.atleast_2d(a)
    b = np.atleast_2d(b)
    rows = max(a.shape[0], b.shape[0])
    out = np.zeros((rows, a.shape[1] + b.shape[1] - 1))
    for j in range(b.shape[1]):
        out[:, j:j + a.shape[1]] += a * b[:, j:j + 1]
    return out


def _add(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    n = max(a.shape[1], b.shape[1])
    pa = np.pad(a, ((0, 0), (n - a.shape[1], 0)))
    pb = np.pad(b, ((0, 0), (n - b.shape[1], 0)))
    return pa + pb


def pid_char_polys(gains: ArrayLike, dt: float, n: float | None, plant_num: np.ndarray,
                   plant_den: np.ndarray) -> np.ndarray:
    """Characteristic polynomials ``den_C den_G + num_C num_G`` of PID loops, row-wise."""
    cn, cd = pid_polys(gains, dt, n)
    return _add(_mul(cd, plant_den), _mul(cn, plant_num))


def cascade_char_polys(gains: ArrayLike, dt: float, n_outer: float | None,
                       n_inner: float | None, nv: float | None,
                       plant_nums: Sequence[np.ndarray], plant_den: np.ndarray,
                       measured: bool) -> np.ndarray:
    """Characteristic polynomials of cascade loops (gains ``(P, 6)``), row-wise."""
    g = np.atleast_2d(np.asarray(gains, dtype=float))
    on, od = pid_polys(g[:, :3], dt, n_outer)
    inn, ind = pid_polys(g[:, 3:], dt, n_inner)
    gp = plant_nums[0]
    if measured:
        gv = plant_nums[1]
        inner_sum = _add(_mul(on, gp), _mul(od, gv))           # No Gp + Do Gv (over den)
        return _add(_mul(_mul(ind, od), plant_den), _mul(inn, inner_sum))
    a, g = velocity_coeffs(filter_code(nv), dt)
    vn, vd = g * np.array([1.0, -1.0]), np.array([1.0, -a])
    cfb_num = _mul(inn, _add(_mul(on, vd), _mul(od, vn)))
    cfb_den = _mul(_mul(ind, od), vd)
    return _add(_mul(cfb_den, plant_den), _mul(cfb_num, gp))


@nb.njit(cache=True)
def _schur_rows(polys, out):
    for p in range(polys.shape[0]):
        c = polys[p].copy()
        start = 0
        while start < c.size and c[start] == 0.0:
            start += 1
        a = c[start:].copy()
        ok = a.size > 0 and np.all(np.isfinite(a))
        while ok and a.size > 1:
            # Schur-Cohn step: |a_n| < |a_0| and (a0 p - an p*) / z stable
            m = a.size - 1
            if abs(a[m]) >= abs(a[0]):
                ok = False
                break
            k = a[m] / a[0]
            b = np.empty(m)
            for i in range(m):
                b[i] = a[i] - k * a[m - i]
            a = b
        out[p] = ok


def schur_stable(polys: np.ndarray) -> np.ndarray:
    """Row-wise: are all roots strictly inside the unit circle? (Schur-Cohn-Jury test)."""
    P = np.ascontiguousarray(np.atleast_2d(np.asarray(polys, dtype=float)))
    out = np.zeros(P.shape[0], dtype=np.bool_)
    _schur_rows(P, out)
    return out


@nb.njit(cache=True)
def _ms_rows(num, den, gz, z, out):
    for p in range(num.shape[0]):
        worst = 0.0
        for k in range(z.size):
            a = 0j
            b = 0j
            for j in range(num.shape[1]):
                a = a * z[k] + num[p, j]
            for j in range(den.shape[1]):
                b = b * z[k] + den[p, j]
            s = 1.0 / abs(1.0 + a / b * gz[k])
            if s > worst:
                worst = s
        out[p] = worst


def ms_batch(cfb_num: np.ndarray, cfb_den: np.ndarray, g_resp: np.ndarray,
             z: np.ndarray) -> np.ndarray:
    """``max_w |1/(1 + C G)|`` row-wise on the grid ``z = e^{jw dt}`` (``g_resp = G(z)``)."""
    num = np.ascontiguousarray(np.atleast_2d(cfb_num), dtype=float)
    den = np.ascontiguousarray(np.atleast_2d(cfb_den), dtype=float)
    if den.shape[0] != num.shape[0]:
        den = np.ascontiguousarray(np.broadcast_to(den, (num.shape[0], den.shape[1])))
    out = np.empty(num.shape[0])
    _ms_rows(num, den, np.ascontiguousarray(g_resp, dtype=complex),
             np.ascontiguousarray(z, dtype=complex), out)
    return out


def pid_basis(g_resp: np.ndarray, z: np.ndarray, dt: float, n: float | None) -> np.ndarray:
    """``[G, dt z/(z-1) G, Dk(z) G]`` on the grid, with ``C = kp + ki dt z/(z-1) + kd Dk``.

    ``1 + C G`` is then linear in the gains, so Ms of a whole swarm is two matrix products.
    """
    # the derivative coefficients per unit kd, so that kd scales the third row
    alpha, nfac = derivative_coeffs(1.0, filter_code(n), dt)
    b1 = dt * z / (z - 1.0)
    b2 = nfac * (z - 1.0) / (z - alpha)
    return np.vstack([g_resp, b1 * g_resp, b2 * g_resp])


def pid_ms_batch(gains: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Grid Ms of PID loops ``(P, 3)`` from :func:`pid_basis`."""
    g = np.atleast_2d(np.asarray(gains, dtype=float))
    re = 1.0 + g @ basis.real
    im = g @ basis.imag
    return 1.0 / np.sqrt(np.min(re * re + im * im, axis=1))


def grid(dt: float, n: int = 400) -> np.ndarray:
    """Frequencies (rad/s) for the swarm's Ms: log-spaced up to Nyquist."""
    return np.geomspace(1e-3 / dt, math.pi / dt, n)
