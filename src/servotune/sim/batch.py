"""Batched closed-loop kernels: a whole swarm of PID / cascade controllers in one call.

The per-sample loop of :func:`servotune.sim.loop.simulate` is run by numba over particles,
with the PID arithmetic of ``controllers/pid.py`` inlined and the same exact
solution of the feedthrough algebraic loop, so both paths agree to 1e-9 (tests). The kernel
streams the criteria features (ISE, IAE, ITAE, ITSE, effort, extrema, settling and rise
indices) instead of storing traces, unless ``record=True``.

The kernels are serial on purpose: one swarm iteration is a few milliseconds of work, and
numba's threads cost more than they save once the machine is shared (measured on the 2-core
build machine under load: 1000 iterations of 200 particles in 3.6 s serial, 12.7 s with
OpenMP threads). Run independent tunings in separate processes to use more cores.

Only SISO-input LTI plants (discretized with :func:`servotune.lti.discrete_ss`) go
through the kernels; nonlinear plants use the object path.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba as nb
import numpy as np

from servotune.controllers.discretization import (
    derivative_coeffs,
    derived_velocity,
    filter_code,
    integral_coeff,
    velocity_coeffs,
)
from servotune.controllers.pid import PID, CascadePID
from servotune.lti import discrete_ss, polys_from_ss

if TYPE_CHECKING:
    import control as ct
    from numpy.typing import ArrayLike

__all__ = ["BatchResult", "simulate_batch", "FEATURES"]

#: columns of the feature matrix returned by the kernels
FEATURES = ("ise", "iae", "itae", "itse", "effort", "ymax", "ymin", "k_settle", "k10", "k90",
            "diverged", "pruned")

_AW = {"clamping": 0, "backcalc": 1, "none": 2}
_BIG = 1e12


def _loop_cfg(pid: PID) -> np.ndarray:
    """Fixed settings of one PID as a float vector (gains come per particle)."""
    return np.array([
        pid.b, pid.c, pid.bias,
        -np.inf if pid.umin is None else pid.umin,
        np.inf if pid.umax is None else pid.umax,
        float(_AW[pid.antiwindup]), pid.kt,
        filter_code(pid.n),
    ])


# the coefficients of servotune.controllers.discretization, compiled into the kernels: the
# object path and the kernels run one rule
_derivative_coeffs = nb.njit(cache=True, inline="always")(derivative_coeffs)
_integral_coeff = nb.njit(cache=True, inline="always")(integral_coeff)
_velocity_coeffs = nb.njit(cache=True, inline="always")(velocity_coeffs)
_derived_velocity = nb.njit(cache=True, inline="always")(derived_velocity)


@nb.njit(cache=True, inline="always")
def _dcoef(kd, cfg, dt):
    """(alpha, beta) of ``D_k = alpha D_{k-1} + beta (ed_k - ed_{k-1})``, once per particle."""
    return _derivative_coeffs(kd, cfg[7], dt)


@nb.njit(cache=True, inline="always")
def _pid_eval(kp, kit, alpha, beta, cfg, i_state, d_state, ed_prev, first, r, y):
    """Mirror of ``PID._compute``: returns (u, v, i_new, d_new, slope du/dy).

    ``kit = ki dt`` and the derivative coefficients come precomputed (:func:`_dcoef`).
    """
    b, c, bias, umin, umax = cfg[0], cfg[1], cfg[2], cfg[3], cfg[4]
    aw = cfg[5]
    e = r - y
    ep = b * r - y
    ed = c * r - y
    if first:
        ed_prev = ed
    d = alpha * d_state + beta * (ed - ed_prev)
    p = kp * ep
    inc = kit * e
    rest = p + d + bias
    i_new = i_state + inc
    slope = -(kp + kit + beta)
    if aw == 0.0:
        if inc > 0.0 and umax < np.inf:
            lim = umax - rest
            if i_new > lim:
                i_new = lim
                slope = 0.0
            if i_new < i_state:
                i_new = i_state
                slope = 0.0
        elif inc < 0.0 and umin > -np.inf:
            lim = umin - rest
            if i_new < lim:
                i_new = lim
                slope = 0.0
            if i_new > i_state:
                i_new = i_state
                slope = 0.0
    v = rest + i_new
    u = v
    if u > umax:
        u = umax
        slope = 0.0
    if u < umin:
        u = umin
        slope = 0.0
    return u, v, i_new, d, slope


@nb.njit(cache=True, inline="always")
def _newton_step(u, h, dh, lo, hi):
    """One safeguarded Newton step for an increasing ``h``: (u_next, lo, hi, converged).

    Plain Newton can cycle between the affine pieces of a saturating law; keeping the
    bracket ``[lo, hi]`` of the iterates and bisecting when a step leaves it cannot.
    """
    if h > 0.0:
        hi = min(hi, u)
    else:
        lo = max(lo, u)
    un = u - h / dh if dh > 0.0 else np.nan
    if not (lo < un < hi):
        if lo > -np.inf and hi < np.inf:
            un = 0.5 * (lo + hi)
        elif lo > -np.inf:
            un = lo + 2.0 * (1.0 + abs(lo))
        else:
            un = hi - 2.0 * (1.0 + abs(hi))
    done = hi - lo <= 1e-15 * (1.0 + abs(un))
    return un, lo, hi, done


@nb.njit(cache=True, inline="always")
def _ref_slope(kp, kit, beta, cfg):
    """d u / d r of a PID on its unsaturated piece (used for the inner loop's vref input)."""
    return kp * cfg[0] + kit + beta * cfg[1]


@nb.njit(cache=True, inline="always")
def _acc(a, k, t_k, e, y, u, r_f, r_i, band_abs, amp):
    """Add sample ``k`` to the running features ``a`` (a local tuple, kept in registers).

    ``a = (ise, iae, itae, itse, effort, ymax, ymin, k_settle, k10, k90)`` with the sums not
    yet multiplied by ``dt``.
    """
    s0, s1, s2, s3, s4, ymax, ymin, ks, k10, k90 = a
    ae = abs(e)
    e2 = e * e
    s0 += e2
    s1 += ae
    s2 += t_k * ae
    s3 += t_k * e2
    s4 += u * u
    if y > ymax:
        ymax = y
    if y < ymin:
        ymin = y
    if abs(y - r_f) > band_abs:
        ks = k
    if amp != 0.0 and (k10 < 0.0 or k90 < 0.0):
        frac = (y - r_i) / amp
        if k10 < 0.0 and frac >= 0.1:
            k10 = k
        if k90 < 0.0 and frac >= 0.9:
            k90 = k
    return (s0, s1, s2, s3, s4, ymax, ymin, ks, k10, k90)


@nb.njit(cache=True, inline="always")
def _acc_init():
    return (0.0, 0.0, 0.0, 0.0, 0.0, -np.inf, np.inf, -1.0, -1.0, -1.0)


@nb.njit(cache=True, inline="always")
def _over(a, w, limit_sum):
    """Weighted monotone criterion (sums without dt) above ``limit / dt``."""
    return w[0] * a[0] + w[1] * a[1] + w[2] * a[2] + w[3] * a[3] + w[4] * a[4] > limit_sum


@nb.njit(cache=True)
def _store(f, a, dt, diverged, pruned):
    if diverged:
        for j in range(5):
            f[j] = np.inf
        f[5] = a[5]
        f[6] = a[6]
        f[7] = np.inf
        f[8] = a[8]
        f[9] = a[9]
        f[10] = 1.0
        f[11] = 0.0
        return
    for j in range(5):
        f[j] = a[j] * dt
    for j in range(5, 10):
        f[j] = a[j]
    f[10] = 0.0
    f[11] = 1.0 if pruned else 0.0


@nb.njit(cache=True)
def _features_diverged(f):
    for j in range(5):
        f[j] = np.inf
    f[5] = -np.inf
    f[6] = np.inf
    f[7] = np.inf
    f[8] = -1.0
    f[9] = -1.0
    f[10] = 1.0
    f[11] = 0.0


@nb.njit(cache=True, inline="always")
def _df2t(s, b, a, u, y):
    """Plant state update, transposed direct form II of ``b(z)/a(z)`` (``a[0] = 1``):
    ``y_k = s_0 + b_0 u_k``; ``s_i <- s_{i+1} + b_{i+1} u_k - a_{i+1} y_k``.

    O(order) per sample (a dense state-space update is O(order^2) and three times slower
    here); the outputs equal the state-space recursion of the object path to rounding.
    """
    n = a.size - 1
    for i in range(n - 1):
        s[i] = s[i + 1] + b[i + 1] * u - a[i + 1] * y
    if n > 0:
        s[n - 1] = b[n] * u - a[n] * y


@nb.njit(cache=True)
def _pid_kernel(num, den, r, dl, gains, cfg, dt, r_f, r_i, band, skip, w, limit, record, Y,
                U, F):
    n = r.shape[0]
    nx = den.size - 1
    npart = gains.shape[0]
    d0 = num[0, 0]
    feed = d0 != 0.0
    amp = r_f - r_i
    band_abs = band * abs(amp)
    for p in range(npart):
        f = F[p]
        if skip[p]:
            _features_diverged(f)
            continue
        a = _acc_init()
        # a pruned run must stay above its limit after rounding: keep a 1e-12 margin
        lim = limit[p] / dt * (1.0 + 1e-12)
        diverged = False
        pruned = False
        kp, kit = gains[p, 0], _integral_coeff(gains[p, 1], dt)
        al, be = _dcoef(gains[p, 2], cfg, dt)
        x = np.zeros(max(nx, 1))
        i_state = 0.0
        d_state = 0.0
        ed_prev = 0.0
        first = True
        u = 0.0
        for k in range(n):
            rk = r[k]
            dk = dl[k]
            cx = x[0] if nx > 0 else 0.0
            if feed:
                # safeguarded Newton on h(u) = u - U(cx + D (u + d)) (see sim.loop)
                lo = -np.inf
                hi = np.inf
                for _ in range(200):
                    y = cx + d0 * (u + dk)
                    uu, v, i_new, d_new, sl = _pid_eval(kp, kit, al, be, cfg, i_state, d_state,
                                                        ed_prev, first, rk, y)
                    h = u - uu
                    if abs(h) <= 1e-14 * (1.0 + abs(u)):
                        break
                    u, lo, hi, done = _newton_step(u, h, 1.0 - sl * d0, lo, hi)
                    if done:
                        y = cx + d0 * (u + dk)
                        uu, v, i_new, d_new, sl = _pid_eval(kp, kit, al, be, cfg, i_state,
                                                            d_state, ed_prev, first, rk, y)
                        break
            else:
                y = cx
                uu, v, i_new, d_new, sl = _pid_eval(kp, kit, al, be, cfg, i_state, d_state,
                                                    ed_prev, first, rk, y)
            # the state update uses the last evaluation, made at the solved y
            u = uu
            y = cx + d0 * (u + dk)
            if cfg[5] == 1.0:
                i_new += cfg[6] * dt * (u - v)
            i_state = i_new
            d_state = d_new
            ed_prev = cfg[1] * rk - y
            first = False
            if not (abs(y) < _BIG):
                diverged = True
                break
            a = _acc(a, float(k), k * dt, rk - y, y, u, r_f, r_i, band_abs, amp)
            if record:
                Y[p, k] = y
                U[p, k] = u
            if _over(a, w, lim):
                pruned = True
                break
            _df2t(x, num[0], den, u + dk, y)
        _store(f, a, dt, diverged, pruned)


@nb.njit(cache=True)
def _cascade_kernel(num, den, r, dl, gains, cfo, cfi, nv, measured, dt, r_f, r_i, band,
                    skip, w, limit, record, Y, U, F):
    n = r.shape[0]
    nx = den.size - 1
    npart = gains.shape[0]
    d0 = num[0, 0]
    d1 = num[1, 0] if measured else 0.0
    feed = d0 != 0.0 or d1 != 0.0
    # d vel / d pos of the velocity filter, for the Newton slope
    gv = _velocity_coeffs(nv, dt)[1]
    amp = r_f - r_i
    band_abs = band * abs(amp)
    for p in range(npart):
        f = F[p]
        if skip[p]:
            _features_diverged(f)
            continue
        a = _acc_init()
        # a pruned run must stay above its limit after rounding: keep a 1e-12 margin
        lim = limit[p] / dt * (1.0 + 1e-12)
        diverged = False
        pruned = False
        kpo, kito = gains[p, 0], _integral_coeff(gains[p, 1], dt)
        kpi, kiti = gains[p, 3], _integral_coeff(gains[p, 4], dt)
        alo, beo = _dcoef(gains[p, 2], cfo, dt)
        ali, bei = _dcoef(gains[p, 5], cfi, dt)
        rs_in = _ref_slope(kpi, kiti, bei, cfi)
        x = np.zeros(max(nx, 1))
        x1 = np.zeros(max(nx, 1))
        io = 0.0
        do = 0.0
        edo = 0.0
        ii = 0.0
        di = 0.0
        edi = 0.0
        v_state = 0.0
        y_prev = 0.0
        first = True
        u = 0.0
        for k in range(n):
            rk = r[k]
            dk = dl[k]
            cx0 = x[0] if nx > 0 else 0.0
            cx1 = x1[0] if nx > 0 else 0.0
            lo = -np.inf
            hi = np.inf
            for _ in range(200 if feed else 1):
                pos = cx0 + d0 * (u + dk)
                if measured:
                    vel = cx1 + d1 * (u + dk)
                    dvel = d1
                else:
                    yp = pos if first else y_prev
                    vel = _derived_velocity(v_state, pos, yp, nv, dt)
                    dvel = gv * d0
                vref, vo, io_n, do_n, so = _pid_eval(kpo, kito, alo, beo, cfo, io, do, edo,
                                                     first, rk, pos)
                uu, vi, ii_n, di_n, si = _pid_eval(kpi, kiti, ali, bei, cfi, ii, di, edi,
                                                   first, vref, vel)
                if not feed:
                    u = uu
                    break
                h = u - uu
                if abs(h) <= 1e-14 * (1.0 + abs(u)):
                    break
                # du/dy through both loops; zero when the inner output is saturated
                sl = 0.0
                if si != 0.0:
                    sl = rs_in * so * d0 + si * dvel
                u, lo, hi, done = _newton_step(u, h, 1.0 - sl, lo, hi)
                if done:
                    break
            pos = cx0 + d0 * (u + dk)
            if measured:
                vel = cx1 + d1 * (u + dk)
            else:
                yp = pos if first else y_prev
                vel = _derived_velocity(v_state, pos, yp, nv, dt)
            vref, vo, io_n, do_n, so = _pid_eval(kpo, kito, alo, beo, cfo, io, do, edo, first,
                                                 rk, pos)
            uu, vi, ii_n, di_n, si = _pid_eval(kpi, kiti, ali, bei, cfi, ii, di, edi, first,
                                               vref, vel)
            u = uu
            if cfo[5] == 1.0:
                io_n += cfo[6] * dt * (vref - vo)
            if cfi[5] == 1.0:
                ii_n += cfi[6] * dt * (u - vi)
            io, do, edo = io_n, do_n, cfo[1] * rk - pos
            ii, di, edi = ii_n, di_n, cfi[1] * vref - vel
            if not measured:
                v_state = vel
                y_prev = pos
            first = False
            if not (abs(pos) < _BIG):
                diverged = True
                break
            a = _acc(a, float(k), k * dt, rk - pos, pos, u, r_f, r_i, band_abs, amp)
            if record:
                Y[p, k] = pos
                U[p, k] = u
            if _over(a, w, lim):
                pruned = True
                break
            _df2t(x, num[0], den, u + dk, pos)
            if measured:
                _df2t(x1, num[1], den, u + dk, vel)
        _store(f, a, dt, diverged, pruned)


@dataclass(frozen=True)
class BatchResult:
    """Features (and optionally traces) of a batch of closed-loop runs.

    ``features`` has one row per particle and the columns :data:`FEATURES`; ``y``/``u`` are
    ``(n_particles, n)`` traces when recorded (nan after a divergence).
    """

    features: np.ndarray
    t: np.ndarray
    r: np.ndarray
    y: np.ndarray | None
    u: np.ndarray | None

    def feature(self, name: str) -> np.ndarray:
        return self.features[:, FEATURES.index(name)]


def simulate_batch(template: PID | CascadePID, params: ArrayLike, plant: ct.LTI,
                   reference: ArrayLike | tuple[ArrayLike, ArrayLike], *,
                   load_disturbance: ArrayLike | None = None, record: bool = False,
                   band: float = 0.02, initial: float = 0.0, skip: ArrayLike | None = None,
                   weights: ArrayLike | None = None, limit: ArrayLike | None = None,
                   realization: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
                   | None = None,
                   polys: tuple[np.ndarray, np.ndarray] | None = None) -> BatchResult:
    """Simulate ``template`` with each row of ``params`` as its gains, all at once.

    Parameters
    ----------
    template : PID or CascadePID
        Fixed settings (dt, filter, weights, limits, anti-windup, velocity source); its gains
        are replaced by each row of ``params``.
    params : array (n_particles, 3) for a PID ``[kp, ki, kd]``, (n_particles, 6) for a
        cascade ``[kp_o, ki_o, kd_o, kp_i, ki_i, kd_i]``.
    plant : python-control LTI with one input (two outputs for a cascade with
        ``velocity="measured"``).
    reference : array (n,) or (t, r) pair.
    load_disturbance : scalar or array (n,), optional
        Added at the plant input, as in :func:`~servotune.sim.loop.simulate`.
    record : bool
        Keep the ``y`` and ``u`` traces.
    band, initial : float
        Settling band (fraction of the step ``r[-1] - initial``) and the level the run
        starts from, for the settling / rise features.
    skip : bool array (n_particles,), optional
        Particles known to be unstable: not simulated, features set to inf.
    weights, limit : array (5,) and array (n_particles,), optional
        Pruning for the swarm: a run stops (feature ``pruned`` = 1, sums partial) as soon
        as ``weights . [ise, iae, itae, itse, effort]`` exceeds its ``limit``. The sums only
        grow, so the pruned value is a lower bound already above the limit.
    realization : (A, B, C, D), optional
        ``discrete_ss(plant, dt)`` computed once by a caller that runs many batches.
    polys : (nums (ny, n+1), den (n+1,)), optional
        The plant as common-denominator polynomials in ``z`` at ``dt`` (``den`` monic,
        as :func:`servotune.tune.criteria.polys_from_ss` gives them), instead of ``plant``
        or ``realization``: a caller that runs one controller on many plants (a
        robustness study) builds them directly.
    """
    if isinstance(reference, tuple) and len(reference) == 2:
        reference = reference[1]
    r = np.ascontiguousarray(reference, dtype=float)
    if r.ndim != 1 or r.size < 2:
        raise ValueError(f"reference: expected a 1-D array of >= 2 samples, got {r.shape}")
    n = r.size
    dt = template.dt
    if polys is not None:
        nums = np.ascontiguousarray(np.atleast_2d(polys[0]), dtype=float)
        den = np.ascontiguousarray(polys[1], dtype=float)
        if nums.shape[1] != den.size or den[0] != 1.0:
            raise ValueError("polys: expected nums (ny, n+1) and a monic den (n+1,)")
        C = nums  # only its row count is used below
    else:
        A, B, C, D = discrete_ss(plant, dt) if realization is None else realization
        nums, den = polys_from_ss(A, B, C, D)
        if B.shape[1] != 1:
            raise ValueError(f"plant: the batched kernels need one input, got {B.shape[1]}")
    P = np.ascontiguousarray(np.atleast_2d(np.asarray(params, dtype=float)))
    if load_disturbance is None:
        dl = np.zeros(n)
    else:
        dl = np.asarray(load_disturbance, dtype=float)
        if dl.ndim > 1 or (dl.ndim == 1 and dl.size != n):
            raise ValueError(f"load_disturbance: expected a scalar or {n} samples (one per "
                             f"reference sample), got shape {dl.shape}")
        if not np.all(np.isfinite(dl)):
            raise ValueError("load_disturbance: non-finite values")
        dl = np.broadcast_to(dl, (n,)).copy()
    skip = np.zeros(P.shape[0], dtype=np.bool_) if skip is None else np.asarray(skip, bool)
    Y = np.full((P.shape[0], n) if record else (1, 1), np.nan)
    U = np.full((P.shape[0], n) if record else (1, 1), np.nan)
    F = np.zeros((P.shape[0], len(FEATURES)))
    w = np.zeros(5) if weights is None else np.ascontiguousarray(weights, dtype=float)
    lim = np.full(P.shape[0], np.inf) if limit is None else np.ascontiguousarray(
        np.broadcast_to(np.asarray(limit, dtype=float), (P.shape[0],)))
    r_f = float(r[-1])
    if isinstance(template, CascadePID):
        if P.shape[1] != 6:
            raise ValueError(f"params: a cascade needs 6 gains per row, got {P.shape[1]}")
        measured = template.velocity == "measured"
        if measured and C.shape[0] < 2:
            raise ValueError("plant: velocity='measured' needs outputs [position, velocity]")
        nv = filter_code(template.nv)
        _cascade_kernel(nums, den, r, dl, P, _loop_cfg(template.outer),
                        _loop_cfg(template.inner), nv, measured, dt, r_f, float(initial),
                        float(band), skip, w, lim, record, Y, U, F)
    elif isinstance(template, PID):
        if P.shape[1] != 3:
            raise ValueError(f"params: a PID needs 3 gains per row, got {P.shape[1]}")
        if C.shape[0] != 1:
            raise ValueError(f"plant: a PID needs one output, got {C.shape[0]}")
        _pid_kernel(nums, den, r, dl, P, _loop_cfg(template), dt, r_f, float(initial),
                    float(band), skip, w, lim, record, Y, U, F)
    else:
        raise TypeError("template: expected a PID or CascadePID")
    t = np.arange(n) * dt
    return BatchResult(F, t, r, Y if record else None, U if record else None)
