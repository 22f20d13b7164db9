"""H-infinity norms, exactly and well scaled.

Three independent ways to the same number, so each checks the others (tests):

- :func:`hinf_norm` — SLICOT ``AB13DD`` (Bruinsma-Steinbuch two-step algorithm) on a
  realization balanced by ``TB01ID``; the reference.
- :func:`hinf_norm_bisection` — bisection on the imaginary-axis eigenvalues of the
  Hamiltonian (Boyd, Balakrishnan, Kabamba 1989), written here in numpy.
- :func:`hinf_norm_grid` — the largest singular value on a dense frequency grid (a lower
  bound; exploitable by an optimizer, never reported as a margin).

Why balance: realizations in SI units (the EHS plant of the EHS paper, eq. (1), spans 1e-2 .. 1e10)
make ``AB13DD`` and the Riccati solvers return silently wrong answers. A diagonal state
similarity does not change the transfer function, so every routine here and in
:mod:`servotune.robust.ncf` balances first.
"""

from __future__ import annotations

import control as ct
import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike
from slycot import ab13dd, tb01id

__all__ = ["balance", "ss_data", "hinf_norm", "hinf_norm_bisection", "hinf_norm_grid",
           "freqresp", "sigma", "is_stable", "default_grid"]


def ss_data(sys: ct.LTI) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """``(A, B, C, D, dt)`` of a python-control LTI object (``dt`` = 0 for continuous)."""
    if not isinstance(sys, ct.LTI):
        raise TypeError(f"sys: expected a python-control StateSpace or TransferFunction, "
                        f"got {type(sys).__name__}")
    s = sys if isinstance(sys, ct.StateSpace) else ct.ss(sys)
    A, B, C, D = (np.array(m, dtype=float) for m in (s.A, s.B, s.C, s.D))
    for name, m in zip("ABCD", (A, B, C, D), strict=True):
        if not np.all(np.isfinite(m)):
            raise ValueError(f"sys: {name} has non-finite entries")
    dt = 0.0 if s.dt in (None, 0) else float(s.dt)
    if dt is True:
        raise ValueError("sys: discrete system without a sampling period (dt=True)")
    D = D.reshape(s.noutputs, s.ninputs)
    n = A.shape[0] if A.size else 0
    A = A.reshape(n, n)
    return A, B.reshape(n, s.ninputs), C.reshape(s.noutputs, n), D, dt


def balance(A: np.ndarray, B: np.ndarray, C: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Diagonally balance ``[[A, B], [C, 0]]`` with SLICOT ``TB01ID``.

    Returns ``(Ab, Bb, Cb, t)`` with ``Ab = T^-1 A T``, ``Bb = T^-1 B``, ``Cb = C T`` and
    ``T = diag(t)``: the same transfer function, rows and columns of comparable norm.
    """
    n = A.shape[0]
    if n == 0:
        return A, B, C, np.ones(0)
    m, p = B.shape[1], C.shape[0]
    # TB01ID needs m, p >= 1; pad with a zero column / row, which does not affect scaling
    Bp = B if m else np.zeros((n, 1))
    Cp = C if p else np.zeros((1, n))
    _, Ab, Bb, Cb, t = tb01id(n, max(m, 1), max(p, 1), 0.0, A.copy(), Bp.copy(), Cp.copy(),
                              job="A")
    return Ab, Bb[:, :m], Cb[:p, :], np.asarray(t)


def is_stable(A: np.ndarray, dt: float = 0.0, *, margin: float = 0.0) -> bool:
    """All eigenvalues strictly inside the stability region (``Re < -margin`` or ``|z| < 1``)."""
    if A.shape[0] == 0:
        return True
    ev = np.linalg.eigvals(A)
    if dt:
        return bool(np.all(np.abs(ev) < 1.0 - margin))
    return bool(np.all(ev.real < -margin))


def hinf_norm(sys: ct.LTI, *, tol: float = 1e-10,
              return_frequency: bool = False) -> float | tuple[float, float]:
    """Exact H-infinity norm by SLICOT ``AB13DD`` on a balanced realization.

    Parameters
    ----------
    sys : control.StateSpace or control.TransferFunction
        Continuous or discrete, any size.
    tol : float, default 1e-10
        Relative accuracy of ``AB13DD``.
    return_frequency : bool
        Also return the peak frequency (rad/s; for discrete systems rad/s too, i.e. the
        normalized peak divided by ``dt``).

    Returns
    -------
    float or (float, float)
        ``inf`` when ``sys`` is unstable (H-infinity, not L-infinity), with frequency nan;
        also when a mode lies within rounding of the stability boundary (a non-minimal
        realization with a hidden integrator is not internally stable: minimize it first).

    Notes
    -----
    The realization is balanced by ``TB01ID`` first (see module docstring); ``AB13DD``'s
    own equilibration is kept on as well.

    Examples
    --------
    >>> import control as ct
    >>> round(hinf_norm(ct.tf([100.0], [1.0, 2.0, 100.0])), 6)   # 1 / (2 zeta sqrt(1-zeta^2))
    5.025189
    """
    A, B, C, D, dt = ss_data(sys)
    if not 0 <= tol < 1:
        raise ValueError(f"tol: expected 0 <= tol < 1, got {tol}")
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    if m == 0 or p == 0:
        return (0.0, 0.0) if return_frequency else 0.0
    Ab, Bb, Cb, _ = balance(A, B, C)
    # a mode within rounding of the stability boundary (e.g. a plant integrator left in a
    # non-minimal realization of a stable product) makes AB13DD return garbage: say inf
    margin = 1e-12 if dt else 1e-12 * max(1.0, float(np.max(np.abs(Ab)))) if n else 0.0
    if n and not is_stable(Ab, dt, margin=margin):
        return (np.inf, np.nan) if return_frequency else np.inf
    if n == 0:
        g, f = float(np.linalg.norm(D, 2)), 0.0
    else:
        g, f = ab13dd("D" if dt else "C", "I", "S", "D" if np.any(D) else "Z", n, m, p,
                      Ab, np.eye(n), Bb, Cb, D, tol)
        g, f = float(g), float(f)
        if dt:
            f = f / dt
    return (g, f) if return_frequency else g


def freqresp(sys: ct.LTI, w: ArrayLike) -> np.ndarray:
    """Frequency response ``G(j w)`` (or ``G(e^{j w dt})``), shape ``(len(w), p, m)``.

    Evaluated on the balanced realization through a Hessenberg reduction, so a badly
    scaled model is evaluated as accurately as a well scaled one.
    """
    A, B, C, D, dt = ss_data(sys)
    w = np.atleast_1d(np.asarray(w, dtype=float))
    Ab, Bb, Cb, _ = balance(A, B, C)
    return _freqresp_data(Ab, Bb, Cb, D, dt, w)


def _freqresp_data(A, B, C, D, dt, w) -> np.ndarray:
    n = A.shape[0]
    s = np.exp(1j * w * dt) if dt else 1j * w
    if n == 0:
        return np.broadcast_to(D.astype(complex), (w.size, *D.shape)).copy()
    H, Q = sla.hessenberg(A, calc_q=True)
    Bh, Ch = Q.T @ B, C @ Q
    M = s[:, None, None] * np.eye(n) - H[None]
    X = np.linalg.solve(M, np.broadcast_to(Bh.astype(complex), (w.size, *Bh.shape)))
    return Ch[None] @ X + D[None]


def sigma(sys: ct.LTI, w: ArrayLike) -> np.ndarray:
    """Singular values of ``G(jw)``, shape ``(len(w), min(p, m))``, largest first."""
    return np.linalg.svd(freqresp(sys, w), compute_uv=False)


def default_grid(sys: ct.LTI, n: int = 2000) -> np.ndarray:
    """Log grid covering the poles and zeros of ``sys`` two decades either side."""
    A, B, C, D, dt = ss_data(sys)
    Ab, _, _, _ = balance(A, B, C)
    ev = np.abs(np.linalg.eigvals(Ab)) if Ab.size else np.array([1.0])
    if dt:
        ev = np.abs(np.log(np.maximum(ev, 1e-300) + 0j)) / dt
    ev = ev[ev > 0]
    lo = np.min(ev) / 100 if ev.size else 1e-3
    hi = np.max(ev) * 100 if ev.size else 1e3
    if dt:
        hi = min(hi, np.pi / dt)
    return np.logspace(np.log10(lo), np.log10(hi), n)


def hinf_norm_grid(sys: ct.LTI, w: ArrayLike | None = None, *,
                   n: int = 2000) -> tuple[float, float]:
    """Largest singular value on a frequency grid: ``(peak, frequency)``, a lower bound.

    Use only to check :func:`hinf_norm`; a grid can miss a sharp resonance.
    """
    w = default_grid(sys, n) if w is None else np.asarray(w, dtype=float)
    s = sigma(sys, w)[:, 0]
    k = int(np.argmax(s))
    return float(s[k]), float(w[k])


def _hamiltonian(A, B, C, D, gamma):
    # Boyd-Balakrishnan-Kabamba: gamma is a singular value of G(jw) iff jw is an
    # eigenvalue of H(gamma), for gamma > sigma_max(D) and A without imaginary eigenvalues.
    m = B.shape[1]
    R = gamma**2 * np.eye(m) - D.T @ D
    Ri = np.linalg.inv(R)
    Ah = A + B @ Ri @ D.T @ C
    return np.block([[Ah, B @ Ri @ B.T],
                     [-C.T @ (np.eye(C.shape[0]) + D @ Ri @ D.T) @ C, -Ah.T]])


#: eigenvalues of the Hamiltonian with ``|Re| < CANDIDATE_TOL * max|lambda|`` are candidate
#: imaginary-axis crossings; loose on purpose, each one is confirmed by evaluating G(jw)
CANDIDATE_TOL = 1e-5


def _candidate_frequencies(H: np.ndarray, tol: float = CANDIDATE_TOL) -> np.ndarray:
    """Frequencies of the eigenvalues of ``H`` that may lie on the imaginary axis (sorted).

    Rounding moves eigenvalues on the axis off it, and near a lightly damped mode the
    eigenvalues off the axis (the mirrored poles, ``Re = +/- zeta w``) come within any
    fixed tolerance of it: the tolerance cannot tell them apart, so it only nominates and
    :func:`_crossing_above` decides.
    """
    ev = np.linalg.eigvals(H)
    if not np.all(np.isfinite(ev)):
        return np.zeros(0)
    scale = max(1.0, float(np.max(np.abs(ev))))
    on = np.abs(ev.real) < tol * scale
    return np.unique(np.abs(ev[on].imag))


def _sigma_max(A, B, C, D, w: np.ndarray) -> np.ndarray:
    """Largest singular value of ``G(jw)`` at each frequency in ``w``."""
    if w.size == 0:
        return np.zeros(0)
    G = _freqresp_data(A, B, C, D, 0.0, w)
    return np.linalg.svd(G, compute_uv=False)[:, 0]


def _crossing_above(A, B, C, D, gamma: float) -> float:
    """A certified value of ``sigma_max(G(jw)) >= gamma`` if one is found, else 0.

    The candidate crossings of the level ``gamma`` (imaginary-axis eigenvalues of the
    Hamiltonian) are checked as Bruinsma and Steinbuch do: between two consecutive
    crossings ``sigma_max`` lies above ``gamma`` or below it, so it is evaluated at the
    midpoints (and at the candidates themselves). A spurious candidate only adds a point
    to evaluate; a true crossing pair always has a midpoint where ``sigma_max > gamma``.
    """
    w = _candidate_frequencies(_hamiltonian(A, B, C, D, gamma))
    if w.size == 0:
        return 0.0
    pts = np.r_[w, 0.5 * (w[1:] + w[:-1]), 0.0]
    s = _sigma_max(A, B, C, D, pts)
    best = float(np.max(s))
    return best if best >= gamma else 0.0


def _pole_frequencies(A: np.ndarray) -> np.ndarray:
    """|Im p| and |p| of the poles: where a lightly damped resonance peaks."""
    if A.shape[0] == 0:
        return np.zeros(0)
    p = np.linalg.eigvals(A)
    return np.unique(np.r_[np.abs(p.imag), np.abs(p)])


def hinf_norm_bisection(sys: ct.LTI, *, rtol: float = 1e-9, max_iter: int = 200) -> float:
    """H-infinity norm of a stable continuous system by Hamiltonian bisection.

    An implementation independent of SLICOT, used to cross-check :func:`hinf_norm`.
    ``gamma`` is below the norm iff the Hamiltonian ``H(gamma)`` has an eigenvalue on the
    imaginary axis (Boyd, Balakrishnan, Kabamba 1989); numerically "on the axis" cannot be
    decided near a lightly damped mode (a pole at ``-1e-7 + 1j`` is as close to the axis as
    rounding), so every candidate is confirmed by evaluating ``sigma_max(G(jw))`` at it and
    between candidates (Bruinsma and Steinbuch 1990): the lower end of the bracket is
    always a value of ``sigma_max`` actually attained, and the start includes the pole
    frequencies, so a sharp resonance is found at once.

    Parameters
    ----------
    sys : continuous control.StateSpace or TransferFunction, stable
    rtol : float
        Relative width of the final bracket.
    max_iter : int
        Bisection steps at most.

    Returns
    -------
    float
        Midpoint of the final bracket; ``inf`` when ``sys`` is unstable.
    """
    A, B, C, D, dt = ss_data(sys)
    if dt:
        raise ValueError("sys: hinf_norm_bisection handles continuous systems only")
    A, B, C, _ = balance(A, B, C)
    if A.shape[0] and not is_stable(A):
        return np.inf
    lo = float(np.linalg.norm(D, 2)) if D.size else 0.0
    if B.shape[1] == 0 or C.shape[0] == 0:
        return 0.0
    lo = max(lo, float(np.max(_sigma_max(A, B, C, D, np.r_[0.0, _pole_frequencies(A)]))))
    if A.shape[0] == 0:
        return lo
    hi = max(2.0 * lo, 1e-12)
    for _ in range(200):
        found = _crossing_above(A, B, C, D, hi)
        if not found:
            break
        lo, hi = max(hi, found), 2.0 * max(hi, found)
    for _ in range(max_iter):
        if hi - lo <= rtol * hi:
            break
        mid = 0.5 * (lo + hi)
        found = _crossing_above(A, B, C, D, mid)
        if found:
            lo = min(max(mid, found), hi)
        else:
            hi = mid
    return 0.5 * (lo + hi)
