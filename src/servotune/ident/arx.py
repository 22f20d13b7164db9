r"""ARX models by batch least squares and by recursive least squares (pneumatic thesis, 5.3).

Model, the pneumatic thesis' eqs. (5.1)-(5.3) with a general input delay ``nk``:

.. math::

    y(t) + a_1 y(t-1) + \dots + a_{n_a} y(t-n_a)
        = b_0 u(t-n_k) + b_1 u(t-n_k-1) + \dots + b_{n_b-1} u(t-n_k-n_b+1) + e(t)

i.e. :math:`y = \frac{B(q^{-1})}{A(q^{-1})} u + \frac{1}{A(q^{-1})} e`, MATLAB's
``arx(data, [na nb nk])`` convention (``nb`` counts coefficients, ``nk`` is the delay in
samples). ``nk=0`` gives a direct term, which both printed rig models have: the RLS model
of the pneumatic thesis' section 5.5 is ARX with ``na=4, nb=4, nk=0``.

Parameter vector ``params_ = [a_1 .. a_na, b_0 .. b_{nb-1}]``; regressor
:math:`\varphi(t) = [-y(t-1) .. -y(t-n_a), u(t-n_k) .. u(t-n_k-n_b+1)]`.
"""

from __future__ import annotations

import math

import control as ct
import numba
import numpy as np
import scipy.signal as sig
from numpy.typing import ArrayLike

from servotune._checks import (
    check_1d_finite,
    check_nonneg_float,
    check_positive_float,
    check_positive_int,
)

__all__ = ["ARX", "RLS", "regressors", "arx_tf", "n_start"]


def n_start(na: int, nb: int, nk: int) -> int:
    """First sample index whose regressor uses only recorded data: ``max(na, nk + nb - 1)``."""
    return max(na, nk + nb - 1)


def regressors(u: np.ndarray, y: np.ndarray, na: int, nb: int, nk: int,
               start: int | None = None) -> np.ndarray:
    """Regressor matrix, one row :math:`\\varphi(t)^T` per ``t`` from ``start`` to ``N - 1``.

    With ``start=0`` samples before the record are taken as zero (zero initial
    conditions, as one-step prediction from rest).
    """
    n = u.size
    s = n_start(na, nb, nk) if start is None else start
    up = np.concatenate([np.zeros(nk + nb), u])
    yp = np.concatenate([np.zeros(na), y])
    rows = np.arange(s, n)
    cols = []
    for i in range(1, na + 1):
        cols.append(-yp[na + rows - i])
    for j in range(nb):
        cols.append(up[nk + nb + rows - nk - j])
    return np.column_stack(cols) if cols else np.empty((rows.size, 0))


def arx_tf(a: np.ndarray, b: np.ndarray, nk: int, dt: float) -> ct.TransferFunction:
    """Discrete ``TransferFunction`` in descending powers of z from ARX polynomials.

    ``G(z) = z^{-nk} (b_0 + .. + b_{nb-1} z^{-nb+1}) / (1 + a_1 z^{-1} + ..)`` multiplied
    through by ``z^N``, ``N = max(na, nk + nb - 1)``, so num and den have ``N + 1``
    coefficients; trailing zeros of num are kept (a pole-free zero at z = 0, as the
    seed prints it).
    """
    na, nb = a.size, b.size
    order = max(na, nk + nb - 1)
    den = np.zeros(order + 1)
    den[0] = 1.0
    den[1:na + 1] = a
    num = np.zeros(order + 1)
    num[nk:nk + nb] = b
    return ct.tf(num, den, dt)


def _check_orders(na, nb, nk) -> tuple[int, int, int]:
    na = check_positive_int("na", na, minimum=0)
    nb = check_positive_int("nb", nb)
    nk = check_positive_int("nk", nk, minimum=0)
    return na, nb, nk


def _check_io(u, y, na: int, nb: int, nk: int) -> tuple[np.ndarray, np.ndarray]:
    u = check_1d_finite("u", u)
    y = check_1d_finite("y", y)
    if u.size != y.size:
        raise ValueError(f"y: expected {u.size} samples like u, got {y.size}")
    d = na + nb
    need = n_start(na, nb, nk) + d
    if u.size < need:
        raise ValueError(
            f"u: too few samples for na={na}, nb={nb}, nk={nk}: got {u.size}, need at least "
            f"{need} ({d} parameters after the first {n_start(na, nb, nk)} samples)"
        )
    return u, y


def _rank(m: np.ndarray) -> int:
    # columns scaled to unit norm so a small-amplitude signal is not mistaken for no signal
    norms = np.linalg.norm(m, axis=0)
    if not np.all(norms > 0):
        return int(np.count_nonzero(norms > 0) and np.linalg.matrix_rank(m[:, norms > 0]))
    s = np.linalg.svd(m / norms, compute_uv=False)
    return int(np.count_nonzero(s > s[0] * max(m.shape) * 1e-12))


def check_excitation(phi: np.ndarray, na: int, nb: int) -> None:
    """Rank test: the lagged inputs, then the whole regressor, must have full column rank.

    Raises ValueError saying which part is deficient: an input that is not persistently
    exciting of order ``nb`` (e.g. a constant), or output lags that are linearly dependent
    (model order higher than the data support).
    """
    with np.errstate(over="ignore"):
        norms = np.linalg.norm(phi, axis=0)
    if not np.all(np.isfinite(norms)):
        # the norms overflow: the rank test would read "rank 0" and blame the excitation
        big = float(np.max(np.abs(phi)))
        raise ValueError(f"u, y: values up to {big:.3g} overflow the regressor (sums of "
                         f"squares); scale the data (e.g. to volts and cm)")
    ucols = phi[:, na:]
    r = _rank(ucols)
    if r < nb:
        raise ValueError(
            f"u: input is not persistently exciting of order nb={nb} (rank {r} of the {nb} "
            f"lagged-input columns); use a richer excitation (PRBS, multisine) or lower nb"
        )
    r = _rank(phi)
    if r < phi.shape[1]:
        raise ValueError(
            f"y: regressor matrix has rank {r} < {phi.shape[1]} parameters; the data do not "
            f"determine an ARX({na}, {nb}) model (order too high for the data?)"
        )



def _prepare_fit(est, u: ArrayLike, y: ArrayLike, dt: float | None):
    """Shared start of ARX.fit and RLS.fit: checked data, first usable sample, regressors."""
    if dt is not None:
        est.dt = check_positive_float("dt", dt)
    u, y = _check_io(u, y, est.na, est.nb, est.nk)
    s = n_start(est.na, est.nb, est.nk)
    phi = regressors(u, y, est.na, est.nb, est.nk, s)
    check_excitation(phi, est.na, est.nb)
    return u, y, s, phi

class ARX:
    """ARX model estimated by linear least squares, the pneumatic thesis' eqs. (5.1)-(5.3).

    Parameters
    ----------
    na : int
        Number of denominator coefficients (``>= 0``).
    nb : int
        Number of numerator coefficients (``>= 1``).
    nk : int, default 1
        Input delay in samples; ``0`` allows a direct term ``b_0``.
    dt : float, default 1.0
        Sampling period (s) of the data, stored in ``model_.dt``. Also accepted by ``fit``.

    Attributes
    ----------
    params_ : ndarray, shape (na + nb,)
        ``[a_1 .. a_na, b_0 .. b_{nb-1}]``.
    a_, b_ : ndarray
        ``[1, a_1, .., a_na]`` and ``[b_0, .., b_{nb-1}]`` (powers of ``q^{-1}``).
    model_ : control.TransferFunction
        Discrete, ``dt`` set, coefficients in descending powers of z (:func:`arx_tf`).
    loss_ : float
        Mean squared one-step prediction error on the estimation data.
    n_samples_ : int
        Equations used (``N - max(na, nk + nb - 1)``).

    Notes
    -----
    The normal equations square the condition number, which at 1 ms sampling (poles near
    z = 1, nearly collinear output lags) loses most digits; the regression is solved with
    ``numpy.linalg.lstsq`` (SVD) on the regressor matrix instead. Before solving, a rank
    test refuses data that do not determine the model (``check_excitation``).

    Examples
    --------
    >>> import numpy as np, scipy.signal as sig
    >>> u = np.random.default_rng(0).standard_normal(500)
    >>> y = sig.lfilter([0, 0.5], [1, -0.8], u)
    >>> ARX(1, 1).fit(u, y).params_.round(6)
    array([-0.8,  0.5])
    """

    def __init__(self, na: int, nb: int, nk: int = 1, dt: float = 1.0) -> None:
        self.na, self.nb, self.nk = _check_orders(na, nb, nk)
        self.dt = check_positive_float("dt", dt)

    def fit(self, u: ArrayLike, y: ArrayLike, *, dt: float | None = None) -> ARX:
        """Estimate ``params_`` from input ``u`` and output ``y`` (1-D, same length)."""
        u, y, s, phi = _prepare_fit(self, u, y, dt)
        theta, *_ = np.linalg.lstsq(phi, y[s:], rcond=None)
        self._set(theta)
        e = y[s:] - phi @ theta
        self.loss_ = float(e @ e / e.size)
        self.n_samples_ = int(e.size)
        return self

    def _set(self, theta: np.ndarray) -> None:
        self.params_ = np.asarray(theta, dtype=float).copy()

    @property
    def a_(self) -> np.ndarray:
        self._fitted()
        return np.concatenate([[1.0], self.params_[:self.na]])

    @property
    def b_(self) -> np.ndarray:
        self._fitted()
        return self.params_[self.na:].copy()

    def _fitted(self) -> None:
        if not hasattr(self, "params_"):
            raise ValueError(f"{type(self).__name__}: call fit() first")

    @property
    def model_(self) -> ct.TransferFunction:
        self._fitted()
        return arx_tf(self.params_[:self.na], self.params_[self.na:], self.nk, self.dt)

    def predict(self, u: ArrayLike, y: ArrayLike) -> np.ndarray:
        """One-step-ahead prediction :math:`\\hat y(t|t-1) = \\varphi(t)^T \\theta`.

        Same length as ``u``; samples before the record are taken as zero.
        """
        self._fitted()
        u = check_1d_finite("u", u)
        y = check_1d_finite("y", y)
        if u.size != y.size:
            raise ValueError(f"y: expected {u.size} samples like u, got {y.size}")
        return regressors(u, y, self.na, self.nb, self.nk, 0) @ self.params_

    def simulate(self, u: ArrayLike) -> np.ndarray:
        """Simulated (free-run) output :math:`B/A\\, u` from zero initial conditions."""
        self._fitted()
        u = check_1d_finite("u", u)
        num = np.concatenate([np.zeros(self.nk), self.b_])
        return sig.lfilter(num, self.a_, u)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(na={self.na}, nb={self.nb}, nk={self.nk}, dt={self.dt})"


@numba.njit(cache=True)
def _rls_step(theta, P, phi, kgain, pphi, y_k, lam):  # pragma: no cover - jitted
    # one RLS update with forgetting (Ljung 1999 eq. (11.65)); returns the a-priori error
    d = theta.size
    e = y_k
    for i in range(d):
        e -= phi[i] * theta[i]
    den = lam
    for i in range(d):
        acc = 0.0
        for j in range(d):
            acc += P[i, j] * phi[j]
        pphi[i] = acc
        den += phi[i] * acc
    for i in range(d):
        kgain[i] = pphi[i] / den
        theta[i] += kgain[i] * e
    inv_lam = 1.0 / lam
    for i in range(d):
        for j in range(i, d):
            v = (P[i, j] - kgain[i] * pphi[j]) * inv_lam
            P[i, j] = v
            P[j, i] = v
    return e


@numba.njit(cache=True)
def _rls_push(phi, ubuf, u_k, na, nb, nk):  # pragma: no cover - jitted
    # input history ubuf[i] = u(t - i); the regressor takes u(t-nk) .. u(t-nk-nb+1)
    for i in range(ubuf.size - 1, 0, -1):
        ubuf[i] = ubuf[i - 1]
    ubuf[0] = u_k
    for j in range(nb):
        phi[na + j] = ubuf[nk + j]


@numba.njit(cache=True)
def _rls_shift_y(phi, y_k, na):  # pragma: no cover - jitted
    # output lags for the next sample: -y(t) becomes -y((t+1)-1)
    for i in range(na - 1, 0, -1):
        phi[i] = phi[i - 1]
    if na > 0:
        phi[0] = -y_k


@numba.njit(cache=True)
def _rls_update(theta, P, phi, kgain, pphi, ubuf, u_k, y_k, lam, na, nb, nk):
    # pragma: no cover - jitted
    _rls_push(phi, ubuf, u_k, na, nb, nk)
    e = _rls_step(theta, P, phi, kgain, pphi, y_k, lam)
    _rls_shift_y(phi, y_k, na)
    return e


#: largest |u_k|, |y_k| RLS.update accepts: squares and products with P stay finite
MAX_SAMPLE = 1e100


@numba.njit(cache=True)
def _rls_update_checked(theta, P, phi, kgain, pphi, ubuf, bak, u_k, y_k, lam, na, nb, nk):
    # pragma: no cover - jitted
    # one update, undone when it leaves anything non-finite (an overflow: a huge sample,
    # or P grown without bound under forgetting); returns nan then, the state as before
    d = theta.size
    nu = ubuf.size
    for i in range(d):
        bak[i] = theta[i]
        bak[d + i] = phi[i]
        for j in range(d):
            bak[2 * d + i * d + j] = P[i, j]
    for i in range(nu):
        bak[2 * d + d * d + i] = ubuf[i]
    e = _rls_update(theta, P, phi, kgain, pphi, ubuf, u_k, y_k, lam, na, nb, nk)
    ok = math.isfinite(e)
    for i in range(d):
        ok = ok and math.isfinite(theta[i])
        for j in range(d):
            ok = ok and math.isfinite(P[i, j])
    if ok:
        return e
    for i in range(d):
        theta[i] = bak[i]
        phi[i] = bak[d + i]
        for j in range(d):
            P[i, j] = bak[2 * d + i * d + j]
    for i in range(nu):
        ubuf[i] = bak[2 * d + d * d + i]
    return math.nan


@numba.njit(cache=True)
def _rls_run(theta, P, phi, kgain, pphi, ubuf, u, y, start, lam, na, nb, nk, err):
    # pragma: no cover - jitted
    for k in range(start):
        _rls_push(phi, ubuf, u[k], na, nb, nk)
        _rls_shift_y(phi, y[k], na)
    for k in range(start, u.size):
        err[k] = _rls_update(theta, P, phi, kgain, pphi, ubuf, u[k], y[k], lam, na, nb, nk)


class RLS(ARX):
    r"""ARX model estimated by recursive least squares with exponential forgetting.

    The recursion of the pneumatic thesis' section 5.3 (Saleem et al. 2009), in Ljung's form, with
    a-priori error :math:`e(t) = y(t) - \varphi(t)^T\hat\theta(t-1)`:

    .. math::

        K(t) = \frac{P(t-1)\varphi(t)}{\lambda + \varphi(t)^T P(t-1)\varphi(t)},\quad
        \hat\theta(t) = \hat\theta(t-1) + K(t)e(t),\quad
        P(t) = \frac{P(t-1) - K(t)\varphi(t)^T P(t-1)}{\lambda}

    started from :math:`\hat\theta = 0`, :math:`P = p_0 I`. With :math:`\lambda = 1` it
    minimizes :math:`\sum e^2 + \|\theta\|^2/p_0`, so for large ``p0`` it equals the batch
    :class:`ARX` estimate on the same samples.

    Parameters
    ----------
    na, nb, nk : int
        Orders as :class:`ARX`.
    forgetting : float, default 1.0
        :math:`\lambda \in (0, 1]`; the memory is about :math:`1/(1-\lambda)` samples.
        Below 1 tracks a drifting plant; with poor excitation ``P`` then grows
        (covariance wind-up), so keep exciting the plant when tracking.
    p0 : float, default 1e4
        Initial covariance :math:`P(0) = p_0 I`.
    dt : float, default 1.0
        Sampling period (s).

    Attributes
    ----------
    params_, a_, b_, model_ : as :class:`ARX`, the current estimate.
    P_ : ndarray, shape (d, d)
        Current covariance matrix.
    errors_ : ndarray
        A-priori prediction errors of ``fit`` (zeros for the first samples, which only
        fill the regressor).
    n_updates_ : int
        Updates applied since the last ``fit``/``reset``.
    loss_ : float
        Mean squared a-priori error over the record after ``fit`` (includes the start-up
        transient from the zero estimate, so it is larger than :class:`ARX`'s loss).

    Notes
    -----
    ``update`` is the real-time path (HIL runner at 1 kHz): a jitted kernel on arrays
    allocated once in ``reset``, no Python-level allocation per call. ``model_`` builds a
    ``TransferFunction`` on demand only.
    """

    def __init__(self, na: int, nb: int, nk: int = 1, forgetting: float = 1.0,
                 p0: float = 1e4, dt: float = 1.0) -> None:
        super().__init__(na, nb, nk, dt=dt)
        lam = check_nonneg_float("forgetting", forgetting)
        if not 0.0 < lam <= 1.0:
            raise ValueError(f"forgetting: expected a number in (0, 1], got {forgetting!r}")
        self.forgetting = lam
        self.p0 = check_positive_float("p0", p0)
        self.reset()

    def reset(self) -> None:
        """Zero estimate, ``P = p0 I``, empty regressor (zero past samples)."""
        d = self.na + self.nb
        self._theta = np.zeros(d)
        self.P_ = np.eye(d) * self.p0
        self._phi = np.zeros(d)
        self._k = np.zeros(d)
        self._pphi = np.zeros(d)
        self._ubuf = np.zeros(self.nk + self.nb)
        self._bak = np.zeros(d + d * d + d + self._ubuf.size)
        self.n_updates_ = 0
        self._set(self._theta)

    def _set(self, theta: np.ndarray) -> None:
        # params_ is the live estimate itself, so update() never copies
        self.params_ = self._theta

    def fit(self, u: ArrayLike, y: ArrayLike, *, dt: float | None = None) -> RLS:
        """Reset, then run the recursion over the record.

        The first ``max(na, nk + nb - 1)`` samples only fill the regressor, so the result is
        comparable with :meth:`ARX.fit` on the same data.
        """
        u, y, s, phi = _prepare_fit(self, u, y, dt)
        self.reset()
        err = np.zeros(u.size)
        _rls_run(self._theta, self.P_, self._phi, self._k, self._pphi, self._ubuf, u, y, s,
                 self.forgetting, self.na, self.nb, self.nk, err)
        if not (np.all(np.isfinite(self._theta)) and np.all(np.isfinite(self.P_))):
            self.reset()
            raise ValueError("u, y: the recursion overflowed on these data (samples too "
                             "large; scale u and y)")
        self.errors_ = err
        self.n_updates_ = u.size - s
        self._set(self._theta)
        e = err[s:]
        self.loss_ = float(e @ e / e.size)
        self.n_samples_ = int(e.size)
        return self

    def update(self, u_k: float, y_k: float) -> float:
        """One recursion step with the new sample pair; returns the a-priori error.

        Returns :math:`e(t) = y(t) - \\varphi(t)^T\\hat\\theta(t-1)`, the one-step prediction
        error of the estimate before this sample (the prediction is ``y_k - e``). The
        estimate in ``params_`` is updated in place.
        """
        u_k, y_k = float(u_k), float(y_k)
        if not (math.isfinite(u_k) and math.isfinite(y_k)):
            # one NaN would poison theta and P for good: refuse it, keep the estimate
            bad = "u_k" if not math.isfinite(u_k) else "y_k"
            raise ValueError(f"{bad}: expected a finite sample, got {u_k if bad == 'u_k' else y_k}")
        if abs(u_k) > MAX_SAMPLE or abs(y_k) > MAX_SAMPLE:
            # its square overflows phi' P phi, and it would stay in the regressor for the
            # next nb / na updates: refuse it before it enters
            bad = "u_k" if abs(u_k) > MAX_SAMPLE else "y_k"
            raise ValueError(f"{bad}: {u_k if bad == 'u_k' else y_k:g} is too large for the "
                             f"recursion (|sample| <= {MAX_SAMPLE:g}); refused, the estimate "
                             f"is unchanged")
        e = _rls_update_checked(self._theta, self.P_, self._phi, self._k, self._pphi,
                                self._ubuf, self._bak, u_k, y_k, self.forgetting, self.na,
                                self.nb, self.nk)
        if e != e:  # nan: the update overflowed and was undone
            raise ValueError(f"u_k, y_k: the update with u_k = {u_k:g}, y_k = {y_k:g} "
                             f"overflows the recursion (samples too large, or P unbounded "
                             f"under forgetting); refused, the estimate is unchanged")
        self.n_updates_ += 1
        return e

    def __repr__(self) -> str:
        return (f"RLS(na={self.na}, nb={self.nb}, nk={self.nk}, forgetting={self.forgetting}, "
                f"p0={self.p0}, dt={self.dt})")
