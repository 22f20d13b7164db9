r"""Continuous-time transfer functions from sampled data: SRIVC (MATLAB ``tfest``, CONTSID).

Model (output error, continuous time, input delay :math:`\tau` a whole number of samples):

.. math::

    y(t_k) = \frac{B(p)}{A(p)} u(t - \tau)\Big|_{t = t_k} + e(t_k),\quad
    A(p) = p^{n} + a_1 p^{n-1} + \dots + a_n,\quad B(p) = b_0 p^{m} + \dots + b_m

with ``p`` the derivative operator, ``n`` poles and ``m`` zeros (``m < n``: strictly
proper; ``m = n`` only with ``proper=True``), and ``u`` held constant between samples (the
DAC's zero-order hold). Stages, each reported in :attr:`TFEst.stages_`:

1. ``svf``: least squares on state-variable-filtered signals (Young 1964): every
   derivative :math:`p^i y` is replaced by :math:`p^i / (p + \lambda)^n\, y`, which exists
   for sampled data; linear in the coefficients, biased under noise, used as the start.
   The cut-off :math:`\lambda` comes from the data (:func:`cutoff_from_data`): the
   frequency below which 90 % of the input-output cross-spectrum lies.
2. ``srivc``: simplified refined instrumental variables for continuous time (Young and
   Jakeman 1980; Garnier and Young 2014): the prefilter becomes :math:`1/\hat A(p)`
   (the optimal one under white output noise), and the instruments are built from the
   noise-free auxiliary output :math:`\hat x = \hat B/\hat A\, u`. Iterated to a fixed
   point; consistent under white or coloured output noise. Unstable roots of
   :math:`\hat A` are reflected into the left half plane for the prefilter.
3. ``refine``: the simulation-error criterion :math:`\sum (y_k - \hat y_k)^2` of the
   exactly ZOH-sampled model, minimised by ``scipy.optimize.least_squares`` from the
   SRIVC point with the exact Jacobian (sampled sensitivity systems); candidates with
   unstable poles are rejected, so a stable start gives a stable result. The SRIVC
   filtering of ``y`` assumes a hold between samples, which biases the estimate by a
   fraction of ``lambda dt``; this stage removes it (noise-free data: exact to 1e-8).

Everything is computed in scaled time :math:`\sigma = p/\omega_c` (:math:`\omega_c =
\lambda`), so that the coefficients are of order one whatever the bandwidth.

:meth:`TFEst.fit_frf` fits the same model to a measured frequency response instead
(frequency-domain least squares weighted by coherence, Levy start, Sanathanan-Koerner
iterations, then ``least_squares`` on the complex error).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import control as ct
import numpy as np
import scipy.signal as sig
from numpy.typing import ArrayLike
from scipy.optimize import least_squares

from servotune._checks import (
    check_1d_finite,
    check_nonneg_float,
    check_positive_float,
    check_positive_int,
)
from servotune.ident.metrics import fit_percent

if TYPE_CHECKING:
    from servotune.ident.frf import FRF

__all__ = ["TFEst", "TFStage", "cutoff_from_data", "zoh_tf", "delay_samples"]


# ---------------------------------------------------------------- sampled filters


def _expm_small(M: np.ndarray) -> np.ndarray:
    """Matrix exponential of a small matrix: scaling and squaring with a 16-term Taylor sum.

    Why not ``scipy.linalg.expm``: its Pade kernel calls threaded BLAS, which on a loaded
    machine costs milliseconds per 3 x 3 call, and the estimator needs hundreds of them.
    With the norm scaled below 1/2 the truncation error is below 1e-19 relative.
    """
    nrm = float(np.max(np.sum(np.abs(M), axis=1))) if M.size else 0.0
    j = max(0, int(np.ceil(np.log2(nrm / 0.5)))) if nrm > 0.5 else 0
    A = M / 2.0 ** j
    eye = np.eye(M.shape[0])
    E = eye
    for k in range(16, 0, -1):
        E = eye + (A @ E) / k
    for _ in range(j):
        E = E @ E
    return E


class _ZOHBasis:
    r"""ZOH sampling of every ``c(s) / den(s)`` with one denominator, from one exponential.

    Controllable canonical realization of ``1/den``; :math:`\Phi, \Gamma` from
    :math:`\exp([[A, B], [0, 0]] T)`; the discrete denominator
    :math:`d(z) = \det(zI - \Phi)`; for a numerator the Markov parameters
    :math:`h_k = c\,\Phi^k \Gamma` give the discrete numerator as the leading terms of
    :math:`d * h`.
    """

    def __init__(self, den: np.ndarray, dt: float) -> None:
        den = np.asarray(den, float)
        self.a = den / den[0]
        n = self.n = den.size - 1
        if n == 0:
            self.dz, self.V = np.array([1.0]), np.zeros((0, 0))
            return
        M = np.zeros((n + 1, n + 1))
        M[0, :n] = -self.a[1:] * dt
        if n > 1:
            M[np.arange(1, n), np.arange(n - 1)] = dt
        M[0, n] = dt
        E = _expm_small(M)
        Phi, Gam = E[:n, :n], E[:n, n]
        self.dz = np.real(np.poly(np.linalg.eigvals(Phi)))
        V = np.empty((n, n))
        v = Gam
        for k in range(n):
            V[:, k] = v
            v = Phi @ v
        self.V = V

    def numerator(self, num: np.ndarray) -> np.ndarray:
        """Discrete numerator (powers of ``z^-1``) of the sampled ``num(s)/den(s)``."""
        n = self.n
        num = np.asarray(num, float)
        d = num[0] if num.size == n + 1 else 0.0
        full = np.r_[np.zeros(n + 1 - num.size), num]
        if n == 0:
            return np.array([d])
        c = full[1:] - d * self.a[1:]
        h = c @ self.V
        out = d * self.dz
        out[1:] += np.convolve(self.dz[:n], h)[:n]
        return out

    def filter(self, num: np.ndarray, x: np.ndarray) -> np.ndarray:
        """``x`` through the sampled ``num(s)/den(s)``."""
        return sig.lfilter(self.numerator(num), self.dz, x)


def zoh_tf(num: np.ndarray, den: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    r"""ZOH-sampled ``num(s)/den(s)`` as ``(b, a)`` in powers of ``z^-1`` for ``lfilter``.

    One matrix exponential of the augmented controllable-canonical realization
    (:math:`\exp([[A, B], [0, 0]] T)`), then the numerator from the Markov parameters
    :math:`h_k = C \Phi^{k} \Gamma`: with the characteristic polynomial
    :math:`d(z) = \det(zI - \Phi)` the numerator is the first terms of :math:`d * h`.
    Proper ``num`` (degree <= degree of ``den``) allowed.

    Parameters
    ----------
    num, den : ndarray
        Coefficients in descending powers of s.
    dt : float
        Sampling period.

    Returns
    -------
    b, a : ndarray
        Numerator and denominator in powers of ``z^-1`` (``a[0] = 1``).
    """
    den = np.asarray(den, float)
    basis = _ZOHBasis(den, dt)
    return basis.numerator(np.asarray(num, float) / den[0]), basis.dz


def _monomial(i: int) -> np.ndarray:
    """Coefficients of ``s^i`` in descending powers."""
    c = np.zeros(i + 1)
    c[0] = 1.0
    return c


def _filter_bank(x: np.ndarray, basis: _ZOHBasis, orders: int) -> np.ndarray:
    """Columns ``p^i / den(p) x`` for ``i = 0 .. orders`` (ZOH between samples)."""
    out = np.empty((x.size, orders + 1))
    for i in range(orders + 1):
        out[:, i] = basis.filter(_monomial(i), x)
    return out


def _stable_poly(den: np.ndarray) -> np.ndarray:
    """Monic polynomial with right-half-plane roots reflected into the left half plane."""
    r = np.roots(den)
    if r.size == 0 or np.all(r.real < 0):
        return den / den[0]
    r = np.where(r.real >= 0, -np.abs(r.real) - 1e-6 * np.abs(r) + 1j * r.imag, r)
    return np.real(np.poly(r))


def cutoff_from_data(u: ArrayLike, y: ArrayLike, dt: float, fraction: float = 0.9) -> float:
    """State-variable-filter cut-off (rad/s) from the data.

    The frequency below which ``fraction`` of the magnitude of the input-output
    cross-spectrum lies (Welch), clipped to ``[20 / (N dt), 0.6 pi / dt]``. Output noise
    uncorrelated with ``u`` averages out of the cross-spectrum, so the choice follows the
    plant's passband rather than the noise floor; CONTSID recommends a cut-off a little
    above the bandwidth, and the 90 % point of ``|S_uy|`` lands there for broadband
    excitation.

    Parameters
    ----------
    u, y : array_like
        Input and output records.
    dt : float
        Sampling period (s).
    fraction : float, default 0.9
        Share of the cross-spectrum below the cut-off.

    Returns
    -------
    float
        Cut-off in rad/s.
    """
    u = np.asarray(u, float)
    y = np.asarray(y, float)
    nper = int(min(u.size, max(64, u.size // 8)))
    f, puy = sig.csd(u, y, fs=1.0 / dt, nperseg=nper, detrend="constant")
    mag = np.abs(puy)
    mag[0] = 0.0
    cum = np.cumsum(mag)
    if not cum[-1] > 0:
        return 0.1 * np.pi / dt
    fc = float(f[np.searchsorted(cum, fraction * cum[-1])])
    lo, hi = 20.0 / (u.size * dt), 0.6 * np.pi / dt
    return float(np.clip(2 * np.pi * fc, 2 * np.pi * lo, hi))


def delay_samples(delay: float, dt: float) -> int:
    """``delay`` (s) as a whole number of samples; ValueError naming ``delay`` if it is not.

    Parameters
    ----------
    delay : float
        Delay (s), >= 0.
    dt : float
        Sampling period (s).

    Returns
    -------
    int
    """
    delay = check_nonneg_float("delay", delay)
    k = delay / dt
    if abs(k - round(k)) > 1e-6 * max(1.0, k):
        raise ValueError(f"delay: expected a whole number of samples of {dt:g} s, got "
                         f"{delay:g} s ({k:.4g} samples)")
    return int(round(k))


# ---------------------------------------------------------------- estimator


@dataclass(frozen=True)
class TFStage:
    """One stage of :class:`TFEst`: its cost (root of the squared simulation error), fit, time.

    Attributes
    ----------
    name : str
        ``"svf"``, ``"srivc"``, ``"refine"`` (time domain) or ``"sk"``, ``"refine"`` (FRF).
    cost : float
        Square root of the summed squared error (weighted, for an FRF fit).
    fit_percent : float
        Simulation fit on the estimation data (NaN for an FRF fit).
    elapsed : float
        Seconds spent in the stage.
    num, den : ndarray
        The stage's estimate, descending powers of s.
    n_iter : int
        Iterations (SRIVC, SK) or evaluations (refine).
    """

    name: str
    cost: float
    fit_percent: float
    elapsed: float
    num: np.ndarray
    den: np.ndarray
    n_iter: int = 0

    def line(self) -> str:
        it = f" ({self.n_iter} iterations)" if self.n_iter else ""
        fit = (f"fit {self.fit_percent:7.3f} %" if np.isfinite(self.fit_percent)
               else "fit       - " if np.isnan(self.fit_percent) else "fit  diverges")
        return f"{self.name:<7} cost {self.cost:12.6g}   {fit}   {self.elapsed:7.3f} s{it}"


class TFEst:
    """Continuous-time transfer function ``B(s)/A(s)`` from sampled data (SRIVC).

    Parameters
    ----------
    n_poles : int
        Number of poles ``n`` (>= 1).
    n_zeros : int, default 0
        Number of zeros ``m`` (< n; = n needs ``proper=True``).
    delay : float, default 0.0
        Known input delay (s), a whole number of sampling periods.
    proper : bool, default False
        Allow ``n_zeros == n_poles`` (a direct feedthrough).
    cutoff : float, optional
        State-variable-filter cut-off (rad/s); default from the data
        (:func:`cutoff_from_data`). Also the time scale of the computation.
    max_iter : int, default 30
        SRIVC iterations at most.
    tol : float, default 1e-10
        SRIVC stops when the relative parameter change falls below ``tol``.
    refine : bool, default True
        Run the simulation-error refinement after SRIVC.
    dt : float, default 1.0
        Sampling period (s) of the data (also accepted by ``fit``).

    Attributes
    ----------
    num_, den_ : ndarray
        Coefficients in descending powers of s, ``den_[0] = 1``.
    model_ : control.TransferFunction
        Continuous (``dt = 0``).
    sampled_model_ : control.TransferFunction
        ZOH-sampled at ``dt`` with the delay as ``z^-k`` (what the data see).
    poles_, zeros_ : ndarray
    stable_ : bool
        All poles in the open left half plane.
    cutoff_ : float
        Cut-off used (rad/s).
    n_iter_ : int
        SRIVC iterations done.
    cost_ : float
        :math:`\\sqrt{\\sum (y - \\hat y)^2}` on the estimation data (time-domain fit), or the
        weighted frequency-domain cost (:meth:`fit_frf`).
    stages_ : list of TFStage
    """

    def __init__(self, n_poles: int, n_zeros: int = 0, *, delay: float = 0.0,
                 proper: bool = False, cutoff: float | None = None, max_iter: int = 30,
                 tol: float = 1e-10, refine: bool = True, dt: float = 1.0) -> None:
        self.n_poles = check_positive_int("n_poles", n_poles)
        self.n_zeros = check_positive_int("n_zeros", n_zeros, minimum=0)
        self.proper = bool(proper)
        if self.n_zeros > self.n_poles or (self.n_zeros == self.n_poles and not self.proper):
            need = "<=" if self.proper else "<"
            raise ValueError(
                f"n_zeros: expected {need} n_poles ({self.n_poles}) for a "
                f"{'proper' if self.proper else 'strictly proper'} model, got {self.n_zeros}"
                + ("" if self.proper else "; pass proper=True (--proper) for a direct term"))
        self.delay = check_nonneg_float("delay", delay)
        self.cutoff = None if cutoff is None else check_positive_float("cutoff", cutoff)
        self.max_iter = check_positive_int("max_iter", max_iter)
        self.tol = check_positive_float("tol", tol)
        self.refine = bool(refine)
        self.dt = check_positive_float("dt", dt)

    @property
    def n_params(self) -> int:
        """Number of estimated coefficients, ``n + m + 1``."""
        return self.n_poles + self.n_zeros + 1

    # -- scaled-time helpers (sigma = s / wc, step h = wc dt)
    def _split(self, theta):
        n = self.n_poles
        return np.r_[1.0, theta[:n]], theta[n:]

    def _simulate_scaled(self, theta, u, h):
        den, num = self._split(theta)
        b, a = zoh_tf(num, den, h)
        return sig.lfilter(b, a, u)

    def _unscale(self, theta, wc):
        n, m = self.n_poles, self.n_zeros
        den, num = self._split(theta)
        den = den * wc ** np.arange(n + 1)
        num = num * wc ** (n - m + np.arange(m + 1))
        return num, den

    def _scale(self, num, den, wc):
        n, m = self.n_poles, self.n_zeros
        a = np.asarray(den, float) / den[0]
        b = np.asarray(num, float)[-(m + 1):] / den[0]
        return np.r_[a[1:] / wc ** np.arange(1, n + 1), b / wc ** (n - m + np.arange(m + 1))]

    def _regression(self, uf, yf, xf=None):
        """Regressor (and instrument) matrices from filter banks; rhs is p^n y."""
        n, m = self.n_poles, self.n_zeros
        ycols = [-yf[:, n - i] for i in range(1, n + 1)]
        ucols = [uf[:, m - j] for j in range(m + 1)]
        phi = np.column_stack(ycols + ucols)
        zeta = None
        if xf is not None:
            zeta = np.column_stack([-xf[:, n - i] for i in range(1, n + 1)] + ucols)
        return phi, zeta, yf[:, n]

    def _check_data(self, u, y):
        u = check_1d_finite("u", u)
        y = check_1d_finite("y", y)
        if u.size != y.size:
            raise ValueError(f"y: expected {u.size} samples like u, got {y.size}")
        k = delay_samples(self.delay, self.dt)
        need = k + 2 * self.n_params + 1
        if u.size < need:
            raise ValueError(f"u: too few samples for n_poles={self.n_poles}, n_zeros="
                             f"{self.n_zeros}: got {u.size}, need at least {need} "
                             f"({self.n_params} parameters)")
        if not np.any(u - u[0]):
            raise ValueError("u: constant input; the data do not determine a model")
        return u, y, k

    def _stage(self, name, theta, u, y, h, t0, wc, n_iter=0):
        num, den = self._unscale(theta, wc)
        with np.errstate(all="ignore"):
            yh = self._simulate_scaled(theta, u, h)
        ok = np.all(np.isfinite(yh))
        e = y - yh if ok else None
        cost = float(np.sqrt(e @ e)) if ok else float("inf")
        fit = fit_percent(y, yh) if ok else float("-inf")
        return TFStage(name, cost, fit, time.perf_counter() - t0, num, den, n_iter)

    def fit(self, u: ArrayLike, y: ArrayLike, *, dt: float | None = None) -> TFEst:
        """Estimate ``B/A`` from input ``u`` and output ``y`` sampled at ``dt``.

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
        u, y, k = self._check_data(u, y)
        ud = np.r_[np.zeros(k), u[:u.size - k]] if k else u
        n, m = self.n_poles, self.n_zeros
        wc = self.cutoff if self.cutoff is not None else cutoff_from_data(ud, y, self.dt)
        h = wc * self.dt
        stages = []
        t0 = time.perf_counter()
        # 1. SVF least squares, filter (sigma + 1)^n
        svf = _ZOHBasis(np.real(np.poly(-np.ones(n))), h)
        uf = _filter_bank(ud, svf, m)
        yf = _filter_bank(y, svf, n)
        phi, _, rhs = self._regression(uf, yf)
        theta = _scaled_lstsq(phi, rhs)
        self._check_rank(phi)
        stages.append(self._stage("svf", theta, ud, y, h, t0, wc))
        # 2. SRIVC iterations
        t1 = time.perf_counter()
        it = 0
        for it in range(1, self.max_iter + 1):  # noqa: B007 - the count is reported
            den, num = self._split(theta)
            basis = _ZOHBasis(_stable_poly(den), h)
            with np.errstate(all="ignore"):
                x = basis.filter(num, ud)
            if not np.all(np.isfinite(x)):
                break
            uf = _filter_bank(ud, basis, m)
            yf = _filter_bank(y, basis, n)
            xf = _filter_bank(x, basis, n)
            phi, zeta, rhs = self._regression(uf, yf, xf)
            new = _scaled_lstsq(phi, rhs, zeta)
            if not np.all(np.isfinite(new)):
                break
            change = np.linalg.norm(new - theta) / max(np.linalg.norm(new), 1e-300)
            theta = new
            if change < self.tol:
                break
        stages.append(self._stage("srivc", theta, ud, y, h, t1, wc, it))
        self.n_iter_ = it
        # 3. simulation-error refinement with the exact sampled Jacobian
        if self.refine:
            t2 = time.perf_counter()
            start = theta
            den0 = np.r_[1.0, start[:n]]
            if np.any(np.roots(den0).real >= 0):
                start = np.r_[_stable_poly(den0)[1:], start[n:]]
            ls = least_squares(self._residual(ud, y, h), start, jac=self._jacobian(ud, h),
                               method="lm", xtol=1e-13, ftol=1e-13, gtol=1e-13,
                               max_nfev=100 * self.n_params)
            stages.append(self._stage("refine", ls.x, ud, y, h, t2, wc, int(ls.nfev)))
        best = min(stages[1:], key=lambda s: s.cost) if stages[-1].cost < np.inf else stages[1]
        self._set(best.num, best.den, wc, stages, best.cost)
        return self

    def _check_rank(self, phi):
        s = np.linalg.svd(phi / np.maximum(np.linalg.norm(phi, axis=0), 1e-300),
                          compute_uv=False)
        if s[-1] < s[0] * 1e-10:
            raise ValueError(f"u: the data do not determine a model with n_poles="
                             f"{self.n_poles}, n_zeros={self.n_zeros} (regressor rank "
                             f"deficient: order too high or input not exciting enough)")

    def _residual(self, u, y, h):
        n = self.n_poles
        big = 1e3 * (float(np.sqrt(y @ y)) + 1.0) / np.sqrt(y.size)

        def res(theta):
            if np.any(np.roots(np.r_[1.0, theta[:n]]).real >= 0):
                return np.full(y.size, big)
            with np.errstate(all="ignore"):
                e = y - self._simulate_scaled(theta, u, h)
            return e if np.all(np.isfinite(e)) else np.full(y.size, big)
        return res

    def _jacobian(self, u, h):
        n, m = self.n_poles, self.n_zeros

        def jac(theta):
            den, num = self._split(theta)
            b2 = _ZOHBasis(np.polymul(den, den), h)
            b1 = _ZOHBasis(den, h)
            J = np.empty((u.size, n + m + 1))
            # d yhat / d a_i = -s^(n-i) B / A^2 u ;  d yhat / d b_j = s^(m-j) / A u
            for i in range(1, n + 1):
                # residual = y - yhat: the two signs cancel
                J[:, i - 1] = b2.filter(np.polymul(num, _monomial(n - i)), u)
            for j in range(m + 1):
                J[:, n + j] = -b1.filter(_monomial(m - j), u)
            return J
        return jac

    def _set(self, num, den, wc, stages, cost):
        self.num_ = np.asarray(num, float)
        self.den_ = np.asarray(den, float)
        self.cutoff_ = float(wc)
        self.stages_ = stages
        self.cost_ = float(cost)
        self.model_: ct.TransferFunction = ct.tf(self.num_, self.den_)
        self.poles_ = np.roots(self.den_)
        self.zeros_ = np.roots(self.num_) if self.num_.size > 1 else np.empty(0)
        self.stable_ = bool(np.all(self.poles_.real < 0))

    def _fitted(self) -> None:
        if not hasattr(self, "num_"):
            raise ValueError("TFEst: call fit() first")

    @property
    def sampled_model_(self) -> ct.TransferFunction:
        self._fitted()
        b, a = zoh_tf(self.num_, self.den_, self.dt)
        k = delay_samples(self.delay, self.dt)
        # lfilter coefficients are in powers of z^-1: as z-polynomials pad num to den's length
        num = np.r_[np.zeros(max(0, a.size - b.size)), b]
        return ct.tf(num, np.r_[a, np.zeros(k)], self.dt)

    def simulate(self, u: ArrayLike) -> np.ndarray:
        """Output of the ZOH-sampled model (with the delay) from rest.

        Parameters
        ----------
        u : array_like
            Input samples at ``dt``.

        Returns
        -------
        ndarray
        """
        self._fitted()
        u = check_1d_finite("u", u)
        k = delay_samples(self.delay, self.dt)
        ud = np.r_[np.zeros(k), u[:u.size - k]] if k else u
        b, a = zoh_tf(self.num_, self.den_, self.dt)
        return sig.lfilter(b, a, ud)

    def predict(self, u: ArrayLike, y: ArrayLike | None = None) -> np.ndarray:
        """For an output-error model the one-step prediction is the simulation.

        Parameters
        ----------
        u : array_like
            Input samples.
        y : array_like, optional
            Ignored (an output-error predictor does not use past outputs).

        Returns
        -------
        ndarray
        """
        return self.simulate(u)

    # -- frequency domain
    def fit_frf(self, frf: FRF, *, dt: float | None = None) -> TFEst:
        """Fit ``B/A`` (times ``exp(-s delay)``) to a measured frequency response.

        Weighted least squares on the complex error with weights
        :math:`w_k = \\gamma_k^2 / ((1 - \\gamma_k^2) |H_k|^2)` (inverse variance of the H1
        estimate up to a constant; coherence capped at 0.9999); lines with coherence 0 are
        ignored. A Levy linearized start, Sanathanan-Koerner re-weighting, then
        ``least_squares``.

        Parameters
        ----------
        frf : FRF
            Measured response (:mod:`servotune.ident.frf`, or :func:`read_frf`).
        dt : float, optional
            Sampling period of the records behind the FRF (below).

        Returns
        -------
        self

        Notes
        -----
        ``dt`` (default: ``frf.dt``; 0 or None: none): the FRF was measured on data
        sampled at ``dt`` behind a zero-order hold, so the model's response is taken as
        that of its ZOH-sampled version, :math:`G_{zoh}(e^{j\\omega T})` (the hold adds
        half a sample of delay and a sinc roll-off, 18 degrees at a tenth of the sampling
        rate); the linear start uses the half-sample correction only.
        """
        n, m = self.n_poles, self.n_zeros
        if dt is None:
            dt = float(getattr(frf, "dt", 0.0) or 0.0)
        dt = check_nonneg_float("dt", dt)
        if dt:
            self.dt = dt
        w = np.asarray(frf.f, float) * 2 * np.pi
        H = np.asarray(frf.h, complex)
        g2 = np.clip(np.asarray(frf.coherence, float), 0.0, 0.9999)
        with np.errstate(divide="ignore", invalid="ignore"):
            wt = np.where((g2 > 0) & (np.abs(H) > 0), g2 / (1 - g2) / np.abs(H) ** 2, 0.0)
        keep = (wt > 0) & (w > 0)
        if np.count_nonzero(keep) * 2 < self.n_params + 1:
            raise ValueError(f"frf: {int(keep.sum())} usable lines (coherence > 0) for "
                             f"{self.n_params} parameters; need at least "
                             f"{(self.n_params + 2) // 2}")
        w, H, wt = w[keep], H[keep], wt[keep] / wt[keep].max()
        H = H * np.exp(1j * w * self.delay)  # fit the delay-free part
        if dt and w[-1] * dt >= np.pi:
            raise ValueError(f"frf: frequencies up to {w[-1] / (2 * np.pi):g} Hz reach the "
                             f"Nyquist frequency of dt = {dt:g} s")
        # linear start: the hold is about half a sample of delay
        Hc = H * np.exp(0.5j * w * dt) if dt else H
        wc = self.cutoff if self.cutoff is not None else float(np.sqrt(w[0] * w[-1]))
        sj = 1j * w / wc
        t0 = time.perf_counter()
        # Levy / Sanathanan-Koerner: A(s) H - B(s) = 0 linear in the coefficients
        Vd = np.column_stack([sj ** (n - i) for i in range(1, n + 1)])
        Vn = np.column_stack([sj ** (m - j) for j in range(m + 1)])
        weight = np.sqrt(wt)
        theta = None
        for it in range(1, 21):  # noqa: B007 - the count is reported
            if theta is not None:
                den = np.r_[1.0, theta[:n]]
                weight = np.sqrt(wt) / np.abs(np.polyval(den, sj))
            M = np.column_stack([Vd * Hc[:, None], -Vn]) * weight[:, None]
            rhs = -(sj ** n) * Hc * weight
            Mr = np.vstack([M.real, M.imag])
            new = _scaled_lstsq(Mr, np.r_[rhs.real, rhs.imag])
            if theta is not None and np.linalg.norm(new - theta) < 1e-12 * np.linalg.norm(new):
                theta = new
                break
            theta = new
        self.n_iter_ = it
        sw = np.sqrt(wt)

        zinv = np.exp(-1j * w * dt) if dt else None

        def res(th):
            den, num = self._split(th)
            if dt:
                b, a = zoh_tf(num, den, wc * dt)
                g = np.polyval(b[::-1], zinv) / np.polyval(a[::-1], zinv)
            else:
                g = np.polyval(num, sj) / np.polyval(den, sj)
            e = (g - H) * sw
            return np.r_[e.real, e.imag]

        def cost_of(th):
            r = res(th)
            return float(np.sqrt(r @ r))

        stages = [TFStage("sk", cost_of(theta), float("nan"), time.perf_counter() - t0,
                          *self._unscale(theta, wc)[::1], it)]
        if self.refine:
            t1 = time.perf_counter()
            ls = least_squares(res, theta, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14,
                               max_nfev=200 * self.n_params)
            if cost_of(ls.x) <= cost_of(theta):
                theta = ls.x
            stages.append(TFStage("refine", cost_of(theta), float("nan"),
                                  time.perf_counter() - t1, *self._unscale(theta, wc),
                                  int(ls.nfev)))
        num, den = self._unscale(theta, wc)
        self._set(num, den, wc, stages, cost_of(theta))
        return self

    def summary(self) -> str:
        """Stages, poles and stability."""
        self._fitted()
        d = f", delay {self.delay:g} s" if self.delay else ""
        lines = [f"continuous-time transfer function, {self.n_poles} poles, {self.n_zeros} "
                 f"zeros{d}; SRIVC cut-off {self.cutoff_:.4g} rad/s"]
        lines += ["  " + s.line() for s in self.stages_]
        if not self.stable_:
            lines.append("  WARNING: the estimate is NOT stable (poles in the right half "
                         "plane); check the orders and the data")
        return "\n".join(lines)

    def __repr__(self) -> str:
        return (f"TFEst(n_poles={self.n_poles}, n_zeros={self.n_zeros}, delay={self.delay}, "
                f"dt={self.dt})")


def _scaled_lstsq(A: np.ndarray, rhs: np.ndarray, Z: np.ndarray | None = None) -> np.ndarray:
    """Least squares (or IV with instruments ``Z``) after scaling columns to unit norm."""
    s = np.linalg.norm(A, axis=0)
    s[s == 0] = 1.0
    As = A / s
    if Z is None:
        th, *_ = np.linalg.lstsq(As, rhs, rcond=None)
    else:
        Zs = Z / s
        th, *_ = np.linalg.lstsq(Zs.T @ As, Zs.T @ rhs, rcond=None)
    return th / s
