r"""ARMAX models by prediction-error minimisation (MATLAB ``armax``, Ljung 1999 ch. 7).

Model, with MATLAB's ``[na nb nc nk]`` orders:

.. math::

    A(q^{-1}) y(t) = q^{-n_k} B(q^{-1}) u(t) + C(q^{-1}) e(t),\qquad
    C = 1 + c_1 q^{-1} + \dots + c_{n_c} q^{-n_c}

so the disturbance :math:`C/A\, e` is coloured noise with the plant's own poles: what
closed-loop rig data and load disturbances look like. The one-step predictor is
:math:`\hat y(t|t-1) = \left(1 - \frac{A}{C}\right) y + \frac{q^{-n_k} B}{C} u`, and the
prediction error :math:`\varepsilon = (A y - q^{-n_k} B u)/C` is minimised in the least-
squares sense by ``scipy.optimize.least_squares`` (Levenberg-Marquardt) with the exact
Jacobian (:math:`\partial\varepsilon/\partial a_i = q^{-i} y / C`,
:math:`\partial\varepsilon/\partial b_j = -q^{-n_k-j} u / C`,
:math:`\partial\varepsilon/\partial c_i = -q^{-i} \varepsilon / C`).

Start (Hannan and Rissanen 1982): a high-order ARX fit whitens the data; its residuals
stand in for :math:`e`, and a linear regression on ``y``, ``u`` and those residuals gives
``A, B, C``. Roots of ``C`` outside the unit circle are reflected inside (the predictor
needs a stable ``1/C``); during the search a candidate with unstable ``C`` is rejected.
Samples before the record are taken as zero.
"""

from __future__ import annotations

import control as ct
import numpy as np
import scipy.signal as sig
from numpy.typing import ArrayLike
from scipy.optimize import least_squares

from servotune._checks import check_1d_finite, check_positive_float, check_positive_int
from servotune.ident.arx import ARX, arx_tf, check_excitation, n_start, regressors

__all__ = ["ARMAX"]


def _lag(x: np.ndarray, k: int) -> np.ndarray:
    """``x(t - k)`` with zeros before the record."""
    if k == 0:
        return x
    return np.r_[np.zeros(k), x[:-k]]


def _reflect(c: np.ndarray) -> np.ndarray:
    """Monic polynomial in q^-1 with roots outside the unit circle reflected inside."""
    if c.size <= 1:
        return c
    r = np.roots(c)
    if np.all(np.abs(r) < 1):
        return c
    r = np.where(np.abs(r) >= 1, 1 / np.conj(r) * (1 - 1e-6), r)
    return np.real(np.poly(r))


class ARMAX:
    """ARMAX model by prediction-error minimisation.

    Parameters
    ----------
    na : int
        Denominator coefficients ``a_1..a_na`` (>= 0).
    nb : int
        Numerator coefficients ``b_0..b_{nb-1}`` (>= 1).
    nc : int
        Noise-model coefficients ``c_1..c_nc`` (>= 0; 0 gives ARX by least squares).
    nk : int, default 1
        Input delay in samples.
    arx_order : int, optional
        Order of the whitening ARX model of the start; default
        ``max(20, 3 (na + nb + nc))`` capped so that it is determined by the data.
    max_nfev : int, default 200
        Budget of the search (residual evaluations).
    dt : float, default 1.0
        Sampling period (s).

    Attributes
    ----------
    a_, b_, c_ : ndarray
        ``[1, a_1..]``, ``[b_0..]``, ``[1, c_1..]`` in powers of ``q^-1``.
    params_ : ndarray
        ``[a_1..a_na, b_0..b_{nb-1}, c_1..c_nc]``.
    params_init_ : ndarray
        The Hannan-Rissanen start.
    model_ : control.TransferFunction
        ``q^-nk B / A`` (discrete, ``dt`` set).
    noise_model_ : control.TransferFunction
        ``C / A``.
    loss_ : float
        Mean squared one-step prediction error on the estimation data.
    noise_variance_ : float
        ``loss_ * N / (N - d)`` (unbiased estimate of the variance of ``e``).
    nfev_ : int
        Residual evaluations of the search.
    n_samples_ : int
    """

    def __init__(self, na: int, nb: int, nc: int, nk: int = 1, *,
                 arx_order: int | None = None, max_nfev: int = 200, dt: float = 1.0) -> None:
        self.na = check_positive_int("na", na, minimum=0)
        self.nb = check_positive_int("nb", nb)
        self.nc = check_positive_int("nc", nc, minimum=0)
        self.nk = check_positive_int("nk", nk, minimum=0)
        self.arx_order = None if arx_order is None else check_positive_int("arx_order",
                                                                            arx_order)
        self.max_nfev = check_positive_int("max_nfev", max_nfev)
        self.dt = check_positive_float("dt", dt)

    @property
    def n_params(self) -> int:
        """``na + nb + nc``."""
        return self.na + self.nb + self.nc

    def _split(self, th):
        na, nb = self.na, self.nb
        return (np.r_[1.0, th[:na]], th[na:na + nb], np.r_[1.0, th[na + nb:]])

    def _eps(self, th, u, y):
        a, b, c = self._split(th)
        v = sig.lfilter(a, [1.0], y) - sig.lfilter(np.r_[np.zeros(self.nk), b], [1.0], u)
        return sig.lfilter([1.0], c, v)

    def _start(self, u, y) -> np.ndarray:
        na, nb, nc, nk = self.na, self.nb, self.nc, self.nk
        phi = regressors(u, y, na, nb, nk, n_start(na, nb, nk))
        check_excitation(phi, na, nb)
        if nc == 0:
            return ARX(na, nb, nk).fit(u, y).params_
        nh = self.arx_order or max(20, 3 * self.n_params)
        # the whitening model must itself be determined: 2 nh parameters, 10x the samples
        nh = int(min(nh, max(na, nb + nk, nc, 1) + (u.size // 20)))
        # minimum-norm least squares: noise-free data leave a high-order ARX undetermined
        sh = n_start(nh, nh, nk)
        ph = regressors(u, y, nh, nh, nk, sh)
        th_h, *_ = np.linalg.lstsq(ph, y[sh:], rcond=None)
        e = np.zeros(y.size)
        e[sh:] = y[sh:] - ph @ th_h
        if float(e @ e) <= 1e-20 * float(y @ y):
            # nothing left to whiten: the noise model is not identifiable, start from C = 1
            return np.r_[ARX(na, nb, nk).fit(u, y).params_, np.zeros(nc)]
        cols = [-_lag(y, i) for i in range(1, na + 1)]
        cols += [_lag(u, nk + j) for j in range(nb)]
        cols += [_lag(e, i) for i in range(1, nc + 1)]
        s = max(n_start(na, nb, nk), nc, n_start(nh, nh, nk))
        Phi = np.column_stack(cols)[s:]
        th, *_ = np.linalg.lstsq(Phi, y[s:], rcond=None)
        a, b, c = self._split(th)
        return np.r_[th[:na + nb], _reflect(c)[1:]]

    def fit(self, u: ArrayLike, y: ArrayLike, *, dt: float | None = None) -> ARMAX:
        """Estimate ``A, B, C`` from input ``u`` and output ``y``.

        Parameters
        ----------
        u, y : array_like
            Input and output samples (1-D, same length).
        dt : float, optional
            Sampling period (s); replaces the one given to the constructor.

        Returns
        -------
        self
        """
        if dt is not None:
            self.dt = check_positive_float("dt", dt)
        u = check_1d_finite("u", u)
        y = check_1d_finite("y", y)
        if u.size != y.size:
            raise ValueError(f"y: expected {u.size} samples like u, got {y.size}")
        d = self.n_params
        need = max(n_start(self.na, self.nb, self.nk), self.nc) + 2 * d + 1
        if u.size < need:
            raise ValueError(f"u: too few samples for na={self.na}, nb={self.nb}, "
                             f"nc={self.nc}, nk={self.nk}: got {u.size}, need at least "
                             f"{need} ({d} parameters)")
        th0 = self._start(u, y)
        self.params_init_ = th0.copy()
        if self.nc == 0:
            th, nfev = th0, 0
        else:
            big = 1e3 * (float(np.sqrt(y @ y)) + 1.0)
            na, nb, nc, nk = self.na, self.nb, self.nc, self.nk

            def res(th):
                _, _, c = self._split(th)
                if np.any(np.abs(np.roots(c)) >= 1):
                    return np.full(y.size, big / np.sqrt(y.size))
                return self._eps(th, u, y)

            def jac(th):
                _, _, c = self._split(th)
                J = np.empty((y.size, d))
                yc = sig.lfilter([1.0], c, y)
                uc = sig.lfilter([1.0], c, u)
                ec = sig.lfilter([1.0], c, self._eps(th, u, y))
                for i in range(na):
                    J[:, i] = _lag(yc, i + 1)
                for j in range(nb):
                    J[:, na + j] = -_lag(uc, nk + j)
                for i in range(nc):
                    J[:, na + nb + i] = -_lag(ec, i + 1)
                return J

            ls = least_squares(res, th0, jac=jac, method="lm", max_nfev=self.max_nfev,
                               xtol=1e-12, ftol=1e-12, gtol=1e-12)
            th, nfev = ls.x, int(ls.nfev)
            if np.sum(res(th) ** 2) > np.sum(res(th0) ** 2):
                th = th0
        self.params_ = np.asarray(th, float)
        self.nfev_ = nfev
        e = self._eps(self.params_, u, y)
        self.loss_ = float(e @ e / e.size)
        self.n_samples_ = int(e.size)
        self.noise_variance_ = self.loss_ * e.size / max(e.size - d, 1)
        return self

    def _fitted(self) -> None:
        if not hasattr(self, "params_"):
            raise ValueError("ARMAX: call fit() first")

    @property
    def a_(self) -> np.ndarray:
        self._fitted()
        return self._split(self.params_)[0]

    @property
    def b_(self) -> np.ndarray:
        self._fitted()
        return self._split(self.params_)[1].copy()

    @property
    def c_(self) -> np.ndarray:
        self._fitted()
        return self._split(self.params_)[2]

    @property
    def model_(self) -> ct.TransferFunction:
        self._fitted()
        return arx_tf(self.a_[1:], self.b_, self.nk, self.dt)

    @property
    def noise_model_(self) -> ct.TransferFunction:
        self._fitted()
        n = max(self.na, self.nc)
        num = np.r_[self.c_, np.zeros(n - self.nc)]
        den = np.r_[self.a_, np.zeros(n - self.na)]
        return ct.tf(num, den, self.dt)

    def predict(self, u: ArrayLike, y: ArrayLike) -> np.ndarray:
        """One-step-ahead prediction :math:`\\hat y(t|t-1) = y(t) - \\varepsilon(t)`.

        Parameters
        ----------
        u, y : array_like
            Input and measured output (1-D, same length).

        Returns
        -------
        ndarray
        """
        self._fitted()
        u = check_1d_finite("u", u)
        y = check_1d_finite("y", y)
        if u.size != y.size:
            raise ValueError(f"y: expected {u.size} samples like u, got {y.size}")
        return y - self._eps(self.params_, u, y)

    def simulate(self, u: ArrayLike) -> np.ndarray:
        """Noise-free output ``q^-nk B/A u`` from rest.

        Parameters
        ----------
        u : array_like
            Input samples.

        Returns
        -------
        ndarray
        """
        self._fitted()
        u = check_1d_finite("u", u)
        return sig.lfilter(np.r_[np.zeros(self.nk), self.b_], self.a_, u)

    def summary(self) -> str:
        """Orders, polynomials and the noise variance."""
        self._fitted()

        def poly(v):
            return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"
        return "\n".join([
            f"ARMAX na={self.na} nb={self.nb} nc={self.nc} nk={self.nk} "
            f"(prediction error, {self.nfev_} evaluations from a Hannan-Rissanen start)",
            f"  A = {poly(self.a_)}",
            f"  B = {poly(self.b_)}",
            f"  C = {poly(self.c_)}",
            f"  noise variance {self.noise_variance_:.6g}",
        ])

    def __repr__(self) -> str:
        return (f"ARMAX(na={self.na}, nb={self.nb}, nc={self.nc}, nk={self.nk}, "
                f"dt={self.dt})")
