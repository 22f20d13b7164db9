r"""Output-error identification by particle swarm, the pneumatic thesis' sections 3.3 and 5.4.

The model is :math:`y(t) = \frac{B(q^{-1})}{F(q^{-1})} u(t) + e(t)` with

.. math::

    F = 1 + f_1 q^{-1} + \dots + f_{n_f} q^{-n_f},\qquad
    B = q^{-n_k}(b_0 + b_1 q^{-1} + \dots + b_{n_b-1} q^{-n_b+1})

and the swarm minimizes the pneumatic thesis' eq. (3.1), :math:`f = \sqrt{\sum (Y_m - Y_a)^2}`,
where
:math:`Y_m` is the *simulated* model output (free run from rest), not a one-step
prediction.

Stages (each reported in ``OutputErrorPSO.stages_``):

1. ``init``: an ARX estimate refined by simplified refined instrumental variables
   (SRIV, Young 1976; Steiglitz-McBride iterations with instruments from the simulated
   output). Consistent under white output noise, where plain ARX is biased.
2. ``swarm``: :func:`servotune.optim.pso.minimize` with all particles simulated in one
   batched, jitted evaluation. Three parametrizations:

   - ``"poly"``: the thesis' coding, raw coefficients ``[f_1..f_nf, b_0..b_{nb-1}]`` in the
     box ``[-5, 10]`` (the pneumatic thesis' section 5.4). Unstable candidates get a graded penalty.
   - ``"ct"``: the denominator by its continuous-time poles, pairs ``(log wn, zeta)`` (and
     ``log a`` for a real pole when ``nf`` is odd), mapped exactly to z through
     :math:`z = e^{sT}`; every candidate is stable by construction. The numerator is not
     searched: for a given F it enters linearly and is solved by least squares
     (variable projection, Golub-Pereyra 1973) in the difference basis
     :math:`(1 - q^{-1})^j`, which stays well conditioned at fast sampling.
   - ``"sos"``: the denominator as stable second-order sections in the stability
     triangle (``_sos_to_den``), numerator by variable projection as for ``"ct"``;
     stable by construction and able to hold negative real poles, which ``"ct"`` cannot
     (the thesis' PSO model has one at -0.6041).
3. ``polish``: ``scipy.optimize.least_squares`` on the same criterion from the best point.

Why: at 1 kHz the poles sit near z = 1. Raw coefficients are then ill-conditioned
(a 1e-4 change moves a pole by percent), an ARX start is biased under output noise, and
both the thesis' plain swarm and a local polish from ARX stop in wrong minima. SRIV gives a
consistent start, and the pole parametrization makes the search box and the polish
well scaled.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np
import scipy.signal as sig
from numpy.typing import ArrayLike
from scipy.optimize import least_squares

from servotune._checks import check_1d_finite, check_positive_float, check_positive_int
from servotune.ident.arx import ARX, arx_tf, n_start, regressors
from servotune.ident.metrics import fit_percent
from servotune.optim.pso import SwarmResult, as_bounds, minimize

if TYPE_CHECKING:
    import control as ct
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["OutputErrorPSO", "OEStage", "sriv", "oe_cost"]


# ---------------------------------------------------------------- batched kernels


@numba.njit(parallel=True, cache=True)
def _sse_poly(F, B, u, y, nk):  # pragma: no cover - jitted
    """Sum of squared simulation errors of every particle's B/F (rows of F, B)."""
    n_p, nf = F.shape
    nb = B.shape[1]
    n = u.size
    out = np.empty(n_p)
    # zero-padded input so the numerator needs no branch for t < nk + nb - 1
    up = np.zeros(n + nk + nb)
    up[nk + nb:] = u
    for p in numba.prange(n_p):
        f = F[p].copy()
        b = B[p].copy()
        yh = np.zeros(nf + 1)
        sse = 0.0
        for t in range(n):
            acc = 0.0
            for j in range(nb):
                acc += b[j] * up[t + nb - j]
            # oldest output first, newest last: the sample-to-sample dependency is one FMA
            for i in range(nf - 1, -1, -1):
                acc -= f[i] * yh[i]
            for i in range(nf - 1, 0, -1):
                yh[i] = yh[i - 1]
            yh[0] = acc
            e = y[t] - acc
            sse += e * e
            if not abs(acc) < 1e100:
                sse = np.inf
                break
        out[p] = sse
    return out


@numba.njit(parallel=True, cache=True)
def _sse_vp(F, u, y, nk, nb):  # pragma: no cover - jitted
    """Least-squares SSE over the numerator for each denominator (variable projection).

    For row p, ``w = u / F_p`` is filtered once; the numerator basis is
    ``d_j(t) = (1 - q^-1)^j w(t - nk)``, built recursively
    (``d_j(t) = d_{j-1}(t) - d_{j-1}(t-1)``). The Gram matrix and the cross terms are
    accumulated on the fly, then solved after Jacobi scaling by Cholesky.
    """
    n_p, nf = F.shape
    n = u.size
    out = np.empty(n_p)
    yy = 0.0
    for t in range(n):
        yy += y[t] * y[t]
    for p in numba.prange(n_p):
        f = F[p].copy()
        w = np.zeros(nf + nk + 1)
        d = np.zeros(nb)
        dprev = np.zeros(nb)
        G = np.zeros((nb, nb))
        c = np.zeros(nb)
        for t in range(n):
            acc = u[t]
            for i in range(nf - 1, -1, -1):
                acc -= f[i] * w[i]
            for i in range(w.size - 1, 0, -1):
                w[i] = w[i - 1]
            w[0] = acc
            d[0] = w[nk]
            for j in range(1, nb):
                d[j] = d[j - 1] - dprev[j - 1]
            yt = y[t]
            for j in range(nb):
                dj = d[j]
                dprev[j] = dj
                c[j] += dj * yt
                for k in range(j + 1):
                    G[j, k] += dj * d[k]
        out[p] = _vp_solve(G, c, yy)
    return out


@numba.njit(cache=True)
def _vp_solve(G, c, yy):  # pragma: no cover - jitted
    nb = c.size
    s = np.empty(nb)
    for j in range(nb):
        if not G[j, j] > 0.0 or not np.isfinite(G[j, j]):
            return np.inf
        s[j] = np.sqrt(G[j, j])
    L = np.zeros((nb, nb))
    for j in range(nb):
        for k in range(j + 1):
            v = G[j, k] / (s[j] * s[k])
            if j == k:
                v += 1e-13
            for m in range(k):
                v -= L[j, m] * L[k, m]
            if j == k:
                if v <= 0.0:
                    return np.inf
                L[j, j] = np.sqrt(v)
            else:
                L[j, k] = v / L[k, k]
    z = np.empty(nb)
    for j in range(nb):
        v = c[j] / s[j]
        for m in range(j):
            v -= L[j, m] * z[m]
        z[j] = v / L[j, j]
    sse = yy
    for j in range(nb):
        sse -= z[j] * z[j]
    return max(sse, 0.0)


# ---------------------------------------------------------------- parametrizations


def _diff_matrix(n: int) -> np.ndarray:
    """Row j: coefficients of ``(1 - q^-1)^j`` in powers ``q^0 .. q^-(n-1)``."""
    C = np.zeros((n, n))
    row = np.array([1.0])
    for j in range(n):
        C[j, :row.size] = row
        row = np.convolve(row, [1.0, -1.0])
    return C


def _ct_to_den(x: np.ndarray, nf: int, dt: float) -> np.ndarray:
    """Monic F coefficients ``[f_1..f_nf]`` for each row of CT-pole parameters ``x``.

    Pair ``(log wn, zeta)``: :math:`z^2 - 2 e^{-\\zeta w_n T} C z + e^{-2 \\zeta w_n T}` with
    ``C = cos(wn T sqrt(1 - zeta^2))`` (``cosh`` for ``zeta > 1``: two real poles), the exact
    image of :math:`s^2 + 2\\zeta w_n s + w_n^2` under ``z = exp(sT)``. Odd ``nf``: a last
    real pole ``exp(-a T)``, ``a = exp(x[-1])``.
    """
    x = np.atleast_2d(x)
    n_p = x.shape[0]
    poly = np.ones((n_p, 1))
    for k in range(nf // 2):
        wn = np.exp(x[:, 2 * k])
        zeta = x[:, 2 * k + 1]
        r = np.exp(-zeta * wn * dt)
        q = 1.0 - zeta * zeta
        arg = wn * dt * np.sqrt(np.abs(q))
        cc = np.where(q >= 0, np.cos(arg), np.cosh(arg))
        quad = np.column_stack([np.ones(n_p), -2.0 * r * cc, r * r])
        poly = _polymul_rows(poly, quad)
    if nf % 2:
        a = np.exp(x[:, -1])
        poly = _polymul_rows(poly, np.column_stack([np.ones(n_p), -np.exp(-a * dt)]))
    return poly[:, 1:]


def _polymul_rows(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    out = np.zeros((p.shape[0], p.shape[1] + q.shape[1] - 1))
    for j in range(q.shape[1]):
        out[:, j:j + p.shape[1]] += p * q[:, j:j + 1]
    return out


def _den_to_ct(f: np.ndarray, dt: float) -> np.ndarray | None:
    """CT-pole parameters of monic ``F``; None when a pole has no real CT image.

    Poles outside the unit circle are reflected inside first (a starting point only);
    negative real poles (no real ``s`` with ``exp(sT)`` = z) make the map fail.
    """
    nf = f.size
    z = np.roots(np.concatenate([[1.0], f]))
    mag = np.abs(z)
    z = np.where(mag >= 1.0, z / mag**2, z)
    z = np.where(np.abs(z) > 1 - 1e-9, z / np.abs(z) * (1 - 1e-9), z)
    z = np.where(np.abs(z) < 1e-12, 1e-12, z)
    tol = 1e-9
    real = z[np.abs(z.imag) <= tol * np.maximum(1, np.abs(z))].real
    cplx = z[z.imag > tol * np.maximum(1, np.abs(z))]
    if np.any(real <= 0):
        return None
    s_real = np.sort(np.log(real) / dt)
    s_cplx = np.log(cplx) / dt
    x = []
    for s in s_cplx:
        wn = abs(s)
        x += [np.log(wn), -s.real / wn]
    pairs = s_real.size // 2
    for k in range(pairs):
        s1, s2 = s_real[2 * k], s_real[2 * k + 1]
        wn = np.sqrt(s1 * s2)
        x += [np.log(wn), -(s1 + s2) / (2 * wn)]
    if s_real.size % 2:
        x.append(np.log(-s_real[-1]))
    if len(x) != nf:
        return None
    return np.asarray(x)


def _ct_bounds(x0: np.ndarray | None, nf: int, dt: float) -> np.ndarray:
    """Search box for CT-pole parameters: around ``x0`` if given, else the whole band."""
    lo_w, hi_w = np.log(1e-4 / dt), np.log(np.pi / dt)
    rows = []
    for k in range(nf // 2):
        if x0 is None:
            rows += [(lo_w, hi_w), (1e-3, 3.0)]
        else:
            lw = x0[2 * k]
            rows += [(max(lo_w, lw - np.log(5.0)), min(hi_w, lw + np.log(5.0))),
                     (1e-3, max(3.0, 2 * x0[2 * k + 1]))]
    if nf % 2:
        if x0 is None:
            rows.append((lo_w, hi_w))
        else:
            rows.append((max(lo_w, x0[-1] - np.log(5.0)), min(hi_w, x0[-1] + np.log(5.0))))
    return np.asarray(rows, dtype=float)


def _sos_to_den(x: np.ndarray, nf: int) -> np.ndarray:
    """Monic F from stable second-order sections in the stability triangle.

    Section ``(p, q)``: :math:`z^2 + c_1 z + c_2` with :math:`c_2 = \tanh q`,
    :math:`c_1 = (1 + c_2)\tanh p`, which covers exactly the stable sections
    (:math:`|c_2| < 1`, :math:`|c_1| < 1 + c_2`), negative real poles included. Odd ``nf``:
    a last real pole :math:`\tanh r`.
    """
    x = np.atleast_2d(x)
    n_p = x.shape[0]
    poly = np.ones((n_p, 1))
    for k in range(nf // 2):
        c2 = np.tanh(x[:, 2 * k + 1])
        c1 = (1.0 + c2) * np.tanh(x[:, 2 * k])
        poly = _polymul_rows(poly, np.column_stack([np.ones(n_p), c1, c2]))
    if nf % 2:
        poly = _polymul_rows(poly, np.column_stack([np.ones(n_p), -np.tanh(x[:, -1])]))
    return poly[:, 1:]


def _den_to_sos(f: np.ndarray) -> np.ndarray:
    """Section parameters of monic ``F`` (poles outside the unit circle reflected inside)."""
    z = np.roots(np.concatenate([[1.0], f]))
    mag = np.abs(z)
    z = np.where(mag >= 1.0, z / np.maximum(mag, 1e-300) ** 2, z)
    z = np.where(np.abs(z) > 1 - 1e-9, z / np.abs(z) * (1 - 1e-9), z)
    tol = 1e-9
    real = np.sort(z[np.abs(z.imag) <= tol].real)
    cplx = z[z.imag > tol]
    quads = [(-2 * p.real, abs(p) ** 2) for p in cplx]
    quads += [(-(real[2 * k] + real[2 * k + 1]), real[2 * k] * real[2 * k + 1])
              for k in range(real.size // 2)]
    lim = 1 - 1e-12
    x = []
    for c1, c2 in quads:
        c2 = np.clip(c2, -lim, lim)
        x += [np.arctanh(np.clip(c1 / (1 + c2), -lim, lim)), np.arctanh(c2)]
    if real.size % 2:
        x.append(np.arctanh(np.clip(real[-1], -lim, lim)))
    return np.asarray(x)


def _sos_bounds(x0: np.ndarray | None, nf: int) -> np.ndarray:
    """Box in section coordinates: +/- 2 around the start (within +/- 6), else +/- 4."""
    if x0 is None:
        return np.tile([-4.0, 4.0], (nf, 1))
    return np.column_stack([np.maximum(x0 - 2.0, -6.0), np.minimum(x0 + 2.0, 6.0)])


def _vp_numerator(f: np.ndarray, u: np.ndarray, y: np.ndarray, nk: int, nb: int):
    """Numerator ``b`` minimizing the simulation error for denominator ``F = [1, f]``."""
    w = sig.lfilter([1.0], np.concatenate([[1.0], f]), u)
    C = _diff_matrix(nb)
    wp = np.concatenate([np.zeros(nk + nb), w])
    lags = np.column_stack([wp[nk + nb - nk - i: nk + nb - nk - i + u.size] for i in range(nb)])
    D = lags @ C.T
    scale = np.linalg.norm(D, axis=0)
    scale[scale == 0] = 1.0
    beta, *_ = np.linalg.lstsq(D / scale, y, rcond=None)
    beta = beta / scale
    return C.T @ beta


def _stabilize(f: np.ndarray) -> np.ndarray:
    """Reflect poles outside the unit circle inside (same magnitude response shape)."""
    r = np.roots(np.concatenate([[1.0], f]))
    if r.size == 0 or np.all(np.abs(r) < 1):
        return f
    r = np.where(np.abs(r) >= 1, 1 / np.conj(r) * (1 - 1e-6), r)
    return np.real(np.poly(r))[1:]


def _simulate(f: np.ndarray, b: np.ndarray, nk: int, u: np.ndarray) -> np.ndarray:
    return sig.lfilter(np.concatenate([np.zeros(nk), b]), np.concatenate([[1.0], f]), u)


def oe_cost(f: np.ndarray, b: np.ndarray, nk: int, u: ArrayLike, y: ArrayLike) -> float:
    """The pneumatic thesis' eq. (3.1): ``sqrt(sum (y - B/F u)^2)`` of one model (inf: diverged)."""
    with np.errstate(over="ignore", invalid="ignore"):
        e = np.asarray(y, float) - _simulate(np.asarray(f, float), np.asarray(b, float), nk,
                                             np.asarray(u, float))
        c = float(np.sqrt(e @ e))
    return c if np.isfinite(c) else float("inf")


# ---------------------------------------------------------------- SRIV start


def _delta_lstsq(A: np.ndarray, rhs: np.ndarray, blocks: list[int], Z: np.ndarray | None = None):
    """Solve ``A theta = rhs`` (LS, or IV with instruments ``Z``) in a difference basis.

    Each block of lagged columns is re-expressed through ``(1 - q^-1)^j`` combinations and
    scaled to unit norm: the same solution, but nearly orthogonal columns when the lags of
    a slow (fast-sampled) signal are almost equal.
    """
    T = np.zeros((A.shape[1], A.shape[1]))
    i = 0
    for nblk in blocks:
        T[i:i + nblk, i:i + nblk] = _diff_matrix(nblk).T
        i += nblk
    Ad = A @ T
    s = np.linalg.norm(Ad, axis=0)
    s[s == 0] = 1.0
    Ad = Ad / s
    if Z is None:
        th, *_ = np.linalg.lstsq(Ad, rhs, rcond=None)
    else:
        Zd = Z @ T
        Zd = Zd / s
        th, *_ = np.linalg.lstsq(Zd.T @ Ad, Zd.T @ rhs, rcond=None)
    return T @ (th / s)


def sriv(u: ArrayLike, y: ArrayLike, nf: int, nb: int, nk: int = 1, *, max_iter: int = 20,
         tol: float = 1e-9, start: tuple[np.ndarray, np.ndarray] | None = None,
         ) -> tuple[np.ndarray, np.ndarray, int]:
    r"""Simplified refined instrumental-variable estimate of an output-error model.

    Steiglitz-McBride iterations (Steiglitz & McBride 1965) with instrumental variables
    (Young 1976): with the current :math:`\hat F`, prefilter
    :math:`u_f = u/\hat F`, :math:`y_f = y/\hat F` and the simulated output
    :math:`x_f = (\hat B/\hat F)u/\hat F`; solve the IV equations
    :math:`\sum \zeta\,(y_f - \varphi_f^T\theta) = 0` with :math:`\varphi_f` the ARX
    regressor of the filtered data and :math:`\zeta` the same with :math:`x_f` for
    :math:`y_f`. Started from ARX; unstable iterates are reflected into the unit circle.

    Returns
    -------
    f, b : ndarray
        ``[f_1..f_nf]`` and ``[b_0..b_{nb-1}]``.
    n_iter : int
        Iterations performed.
    """
    u = np.asarray(u, float)
    y = np.asarray(y, float)
    if start is None:
        arx = ARX(nf, nb, nk).fit(u, y)
        f, b = arx.params_[:nf].copy(), arx.params_[nf:].copy()
    else:
        f, b = (np.asarray(v, float).copy() for v in start)
    s = n_start(nf, nb, nk)
    n_iter = 0
    while n_iter < max_iter:
        n_iter += 1
        f = _stabilize(f)
        den = np.concatenate([[1.0], f])
        uf = sig.lfilter([1.0], den, u)
        yf = sig.lfilter([1.0], den, y)
        xf = sig.lfilter([1.0], den, _simulate(f, b, nk, u))
        phi = regressors(uf, yf, nf, nb, nk, s)
        zeta = regressors(uf, xf, nf, nb, nk, s)
        theta = _delta_lstsq(phi, yf[s:], [nf, nb], zeta)
        if not np.all(np.isfinite(theta)):
            break
        change = np.linalg.norm(theta - np.concatenate([f, b])) / max(
            np.linalg.norm(theta), 1e-300)
        f, b = theta[:nf], theta[nf:]
        if change < tol:
            break
    return _stabilize(f), b, n_iter


# ---------------------------------------------------------------- estimator


@dataclass(frozen=True)
class OEStage:
    """One stage of :class:`OutputErrorPSO`: its cost (the thesis' eq. (3.1)), fit and time."""

    name: str
    cost: float
    fit_percent: float
    elapsed: float
    f: np.ndarray
    b: np.ndarray

    def line(self) -> str:
        return (f"{self.name:<7} cost {self.cost:12.6g}   fit {self.fit_percent:7.3f} %   "
                f"{self.elapsed:7.3f} s")


class OutputErrorPSO:
    """Output-error model ``B/F`` by particle swarm (the pneumatic thesis' eq. (3.1), Table 5.1).

    Parameters
    ----------
    nf : int
        Number of denominator coefficients (poles).
    nb : int
        Number of numerator coefficients.
    nk : int, default 1
        Input delay in samples (0: direct term, as the thesis' printed models).
    parametrization : {"auto", "ct", "sos", "poly"}, default "auto"
        Swarm coordinates (module docstring). ``"auto"``: ``"ct"`` when the starting
        estimate's poles have a continuous-time image, else ``"sos"``; ``"poly"`` when
        there is no start (``init=None``: the thesis' swarm).
    init : {"sriv", "arx", None}, default "sriv"
        Starting estimate placed as one particle (and used to centre the ``"ct"`` box).
        ``None`` with ``"poly"`` is the thesis' plain swarm.
    polish : bool, default True
        Run the local least-squares stage after the swarm.
    bounds : (lo, hi) or array (n_dims, 2), optional
        Swarm box. Default: the pneumatic thesis' section 5.4, ``(-5, 10)`` for every ``"poly"``
        coefficient; for ``"ct"`` a box around the start (wn within a factor 5,
        zeta in ``[0.001, 3]``); for ``"sos"`` +/- 2 around the start in section
        coordinates.
    n_particles, max_iter, c1, c2, inertia, v_max, seed
        Passed to :func:`servotune.optim.pso.minimize`. Defaults: the pneumatic thesis' Table 5.1
        (500 particles, 100 iterations, c1 = c2 = 2); inertia (0.9, 0.4).
    patience : int, None or "auto", default "auto"
        Early stop of the swarm when its best cost improved by less than ``tol``
        (relative) over ``patience`` iterations. ``"auto"``: 10 when the swarm starts from an
        estimate (``init`` not None), where it is a safety net around an already good
        point, and the full budget (None) for the thesis' plain swarm.
    tol : float, default 1e-6
        Relative improvement for ``patience``.
    dt : float, default 1.0
        Sampling period (s) of the data.

    Attributes
    ----------
    f_, b_ : ndarray
        ``[f_1..f_nf]`` and ``[b_0..b_{nb-1}]``.
    params_ : ndarray
        ``[f_1..f_nf, b_0..b_{nb-1}]``.
    model_ : control.TransferFunction
        Discrete, ``dt`` set, descending powers of z.
    result_ : SwarmResult
        The swarm stage's result (``x`` in swarm coordinates).
    stages_ : list of OEStage
        Cost, fit % and time after each stage (``init``, ``swarm``, ``polish``).
    parametrization_ : str
        The swarm coordinates actually used.
    init_ : str
        The start actually used (``"sriv"``, or ``"arx"`` when it simulated better; None
        without a start).
    cost_ : float
        Final the pneumatic thesis' eq. (3.1) cost on the estimation data.
    """

    def __init__(self, nf: int, nb: int, nk: int = 1, *, parametrization: str = "auto",
                 init: str | None = "sriv", polish: bool = True,
                 bounds: ArrayLike | None = None, n_particles: int = 500,
                 max_iter: int = 100, c1: float = 2.0, c2: float = 2.0,
                 inertia: float | tuple[float, float] = (0.9, 0.4),
                 v_max: float | None = 0.2, seed: int | None = None,
                 patience: int | str | None = "auto", tol: float = 1e-6,
                 dt: float = 1.0) -> None:
        self.nf = check_positive_int("nf", nf)
        self.nb = check_positive_int("nb", nb)
        self.nk = check_positive_int("nk", nk, minimum=0)
        if parametrization not in ("auto", "ct", "sos", "poly"):
            raise ValueError("parametrization: expected 'auto', 'ct', 'sos' or 'poly', got "
                             f"{parametrization!r}")
        if init not in ("sriv", "arx", None):
            raise ValueError(f"init: expected 'sriv', 'arx' or None, got {init!r}")
        self.parametrization = parametrization
        self.init = init
        self.polish = bool(polish)
        self.bounds = bounds
        self.n_particles = check_positive_int("n_particles", n_particles, minimum=2)
        self.max_iter = check_positive_int("max_iter", max_iter)
        self.c1, self.c2, self.inertia, self.v_max = c1, c2, inertia, v_max
        if patience == "auto":
            patience = None if init is None else 10
        self.seed, self.patience, self.tol = seed, patience, tol
        self.dt = check_positive_float("dt", dt)

    # -- helpers
    def _fit_pct(self, f, b, u, y) -> float:
        with np.errstate(over="ignore", invalid="ignore"):
            yhat = _simulate(f, b, self.nk, u)
        # an unstable start (ARX can be) diverges: report it, do not fail on it
        return fit_percent(y, yhat) if np.all(np.isfinite(yhat)) else float("-inf")

    def _stage(self, name, f, b, u, y, t0) -> OEStage:
        return OEStage(name, oe_cost(f, b, self.nk, u, y), self._fit_pct(f, b, u, y),
                       time.perf_counter() - t0, np.array(f, float), np.array(b, float))

    def _den(self, X, kind):
        if kind == "ct":
            return _ct_to_den(X, self.nf, self.dt)
        return _sos_to_den(X, self.nf)

    def _decode(self, x, kind, u, y):
        if kind in ("ct", "sos"):
            f = self._den(x, kind)[0]
            return f, _vp_numerator(f, u, y, self.nk, self.nb)
        return x[:self.nf].copy(), x[self.nf:].copy()

    def _batch_cost(self, kind, u, y):
        nf, nk, nb = self.nf, self.nk, self.nb
        ynorm = float(np.sqrt(y @ y)) + 1e-300
        if kind in ("ct", "sos"):
            def cost(X):
                F = np.ascontiguousarray(self._den(X, kind))
                return np.sqrt(_sse_vp(F, u, y, nk, nb))
            return cost

        def cost(X):
            F = np.ascontiguousarray(X[:, :nf])
            B = np.ascontiguousarray(X[:, nf:])
            # spectral radius of every candidate at once (companion matrices)
            comp = np.zeros((X.shape[0], nf, nf))
            comp[:, 0, :] = -F
            if nf > 1:
                comp[:, np.arange(1, nf), np.arange(nf - 1)] = 1.0
            rho = np.max(np.abs(np.linalg.eigvals(comp)), axis=1)
            out = np.full(X.shape[0], np.inf)
            ok = rho < 1.0
            if ok.any():
                out[ok] = np.sqrt(_sse_poly(F[ok], B[ok], u, y, nk))
            # graded penalty: worse than any stable model within 1e3 |y|, ranked by rho
            out[~ok] = ynorm * (1e3 + rho[~ok])
            return out
        return cost

    def _residual(self, kind, u, y):
        nk = self.nk
        big = float(np.sqrt(y @ y)) * 1e3 / np.sqrt(y.size) + 1.0

        def res(x):
            f, b = self._decode(x, kind, u, y)
            if kind == "poly" and np.any(np.abs(np.roots(np.concatenate([[1.0], f]))) >= 1):
                return np.full(y.size, big)
            e = y - _simulate(f, b, nk, u)
            return e if np.all(np.isfinite(e)) else np.full(y.size, big)
        return res

    def fit(self, u: ArrayLike, y: ArrayLike, *, dt: float | None = None) -> OutputErrorPSO:
        """Estimate ``B/F`` from input ``u`` and output ``y`` (1-D, same length)."""
        if dt is not None:
            self.dt = check_positive_float("dt", dt)
        u = check_1d_finite("u", u)
        y = check_1d_finite("y", y)
        if u.size != y.size:
            raise ValueError(f"y: expected {u.size} samples like u, got {y.size}")
        nf, nb, nk = self.nf, self.nb, self.nk
        need = n_start(nf, nb, nk) + nf + nb
        if u.size < need:
            raise ValueError(f"u: too few samples for nf={nf}, nb={nb}, nk={nk}: got {u.size}, "
                             f"need at least {need}")
        stages: list[OEStage] = []
        t0 = time.perf_counter()
        start = None
        self.init_ = None
        if self.init is not None:
            arx = ARX(nf, nb, nk).fit(u, y)  # also runs the excitation checks
            f0, b0 = arx.params_[:nf], arx.params_[nf:]
            self.init_ = "arx"
            if self.init == "sriv":
                fs, bs, _ = sriv(u, y, nf, nb, nk, start=(f0, b0))
                # SRIV is consistent under output noise but can stop at a poor fixed point
                # when the structure is wrong; keep whichever start simulates better
                if oe_cost(fs, bs, nk, u, y) <= oe_cost(f0, b0, nk, u, y):
                    f0, b0, self.init_ = fs, bs, "sriv"
            start = (f0, b0)
            stages.append(self._stage("init", f0, b0, u, y, t0))
        kind = self.parametrization
        x0 = None
        if kind == "auto":
            if start is None:
                kind = "poly"
            else:
                x0 = _den_to_ct(start[0], self.dt)
                kind = "ct" if x0 is not None else "sos"
        elif kind == "ct" and start is not None:
            x0 = _den_to_ct(start[0], self.dt)
            if x0 is None:
                raise ValueError("parametrization: 'ct' needs a start without negative real "
                                 "poles; use 'sos' or 'auto'")
        if kind == "sos" and start is not None and x0 is None:
            x0 = _den_to_sos(start[0])
        n_dims = nf if kind in ("ct", "sos") else nf + nb
        if self.bounds is not None:
            b_ = np.asarray(self.bounds, float)
            bounds = as_bounds(np.tile(b_, (n_dims, 1)) if b_.shape == (2,) else b_)
        elif kind == "ct":
            bounds = _ct_bounds(x0, nf, self.dt)
        elif kind == "sos":
            bounds = _sos_bounds(x0, nf)
        else:
            bounds = np.tile([-5.0, 10.0], (n_dims, 1))
        if bounds.shape[0] != n_dims:
            raise ValueError(f"bounds: expected {n_dims} rows for parametrization {kind!r}, "
                             f"got {bounds.shape[0]}")
        if kind in ("ct", "sos"):
            init_rows = None if x0 is None else x0[None, :]
        else:
            init_rows = None if start is None else np.concatenate(start)[None, :]
        if init_rows is not None:
            # the box must hold the start, or the swarm could only get worse than it
            bounds = np.column_stack([np.minimum(bounds[:, 0], init_rows[0]),
                                      np.maximum(bounds[:, 1], init_rows[0])])
        t1 = time.perf_counter()
        res = minimize(self._batch_cost(kind, u, y), bounds, n_particles=self.n_particles,
                       max_iter=self.max_iter, inertia=self.inertia, c1=self.c1, c2=self.c2,
                       v_max=self.v_max, init=init_rows, seed=self.seed,
                       patience=self.patience, tol=self.tol)
        f, b = self._decode(res.x, kind, u, y)
        stages.append(self._stage("swarm", f, b, u, y, t1))
        x_best = res.x
        if self.polish:
            t2 = time.perf_counter()
            lo, hi = bounds[:, 0], bounds[:, 1]
            ls = least_squares(self._residual(kind, u, y), np.clip(res.x, lo, hi),
                               bounds=(lo, hi), x_scale="jac", method="trf", max_nfev=200)
            fp, bp = self._decode(ls.x, kind, u, y)
            stages.append(self._stage("polish", fp, bp, u, y, t2))
            if stages[-1].cost <= stages[-2].cost:
                f, b, x_best = fp, bp, ls.x
        best = min(stages, key=lambda s: s.cost)
        self.f_, self.b_ = best.f.copy(), best.b.copy()
        self.params_ = np.concatenate([self.f_, self.b_])
        self.cost_ = best.cost
        self.result_: SwarmResult = res
        self.x_ = x_best
        self.stages_ = stages
        self.parametrization_ = kind
        return self

    def _fitted(self) -> None:
        if not hasattr(self, "params_"):
            raise ValueError("OutputErrorPSO: call fit() first")

    @property
    def model_(self) -> ct.TransferFunction:
        self._fitted()
        # B/F has the same z-form as ARX with a = f
        return arx_tf(self.f_, self.b_, self.nk, self.dt)

    def simulate(self, u: ArrayLike) -> np.ndarray:
        """Simulated output ``B/F u`` from rest."""
        self._fitted()
        return _simulate(self.f_, self.b_, self.nk, check_1d_finite("u", u))

    def predict(self, u: ArrayLike, y: ArrayLike | None = None) -> np.ndarray:
        """For an output-error model the one-step prediction is the simulation."""
        return self.simulate(u)

    def summary(self) -> str:
        """Stage report: what SRIV, the swarm and the polish each gave."""
        self._fitted()
        start = f"start {self.init_}, " if self.init is not None else "no start, "
        lines = [f"output-error B/F, nf={self.nf} nb={self.nb} nk={self.nk}, {start}"
                 f"swarm in {self.parametrization_!r} coordinates "
                 f"({self.result_.nfev} evaluations)"]
        lines += ["  " + s.line() for s in self.stages_]
        return "\n".join(lines)

    def plot(self, ax: Axes | None = None) -> Figure:
        """Swarm best cost per iteration, with the cost after each stage marked.

        Parameters
        ----------
        ax : Axes or sequence of Axes, optional
            Axes to draw on (as many as the plot has); a new figure by default.

        Returns
        -------
        matplotlib.figure.Figure
        """
        self._fitted()
        fig = self.result_.plot(ax, label="swarm best")
        ax = fig.axes[0] if ax is None else ax
        for i, st in enumerate(self.stages_):
            ax.axhline(st.cost, color=f"C{i + 1}", ls="--", lw=1,
                       label=f"{st.name}: {st.cost:.4g} ({st.fit_percent:.1f} %)")
        ax.set_ylabel("eq. (3.1) cost")
        ax.set_yscale("log")
        ax.legend(fontsize=8)
        return fig

    def __repr__(self) -> str:
        return f"OutputErrorPSO(nf={self.nf}, nb={self.nb}, nk={self.nk}, dt={self.dt})"
