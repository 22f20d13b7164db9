r"""Conversion between continuous and discrete models, and a model's key figures.

- :func:`c2d`: continuous -> discrete by zero-order hold, Tustin or pole-zero matching
  (python-control ``sample_system`` for ``zoh`` and ``tustin``).
- :func:`d2c`: discrete -> continuous, the inverse of each of those.

  ``zoh``: the sampled system of :math:`\dot x = A x + B u` with ``u`` held over a period is
  :math:`\exp\left(\begin{smallmatrix} A & B\\ 0 & 0\end{smallmatrix}\right) T =
  \left(\begin{smallmatrix} A_d & B_d\\ 0 & I\end{smallmatrix}\right)`, so ``A, B`` are the
  principal matrix logarithm of the augmented discrete matrix divided by ``T``
  (``scipy.linalg.logm``, after diagonal balancing). A real logarithm exists only when no
  eigenvalue of :math:`A_d` lies on the closed negative real axis: a pole at ``z = 0`` (a
  pure sample delay) or at a negative real ``z`` (the sampled image of no real
  continuous system) is refused with a message saying so; Tustin exists for both.

  ``tustin``: :math:`s = \frac{2}{T}\frac{z - 1}{z + 1}` inverted in state space,
  :math:`A = \frac{2}{T}(A_d + I)^{-1}(A_d - I)`, refused for a pole at ``z = -1``.

  ``matched``: every pole and zero mapped by :math:`s = \ln(z)/T`, the gain matched at low
  frequency (SISO only).
- :func:`model_info`: order, poles, zeros, DC gain, stability and margins in a
  :class:`ModelInfo` with ``summary()``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import control as ct
import numpy as np
import scipy.linalg as la

from servotune._checks import check_positive_float

__all__ = ["c2d", "d2c", "model_info", "ModelInfo", "METHODS", "is_discrete"]

#: conversion methods understood by :func:`c2d` and :func:`d2c`
METHODS = ("zoh", "tustin", "matched")

# relative tolerance below which a pole counts as sitting on the negative real axis / at 0
_AXIS_TOL = 1e-9


def is_discrete(sys: ct.LTI) -> bool:
    """True for a sampled system (``dt`` > 0 or True).

    Parameters
    ----------
    sys : control.LTI

    Returns
    -------
    bool
    """
    return sys.dt not in (None, 0)


def _check_method(method: str) -> str:
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    return method


def _like(sys: ct.LTI, out: ct.StateSpace) -> ct.LTI:
    """Return ``out`` as a transfer function when ``sys`` was one."""
    if isinstance(sys, ct.TransferFunction):
        return ct.tf(out)
    return out


def _zpk(sys: ct.LTI) -> tuple[np.ndarray, np.ndarray, float]:
    """Zeros, poles and leading-coefficient gain of a SISO system."""
    g = ct.tf(sys)
    num = np.trim_zeros(np.asarray(g.num[0][0], float), "f")
    den = np.trim_zeros(np.asarray(g.den[0][0], float), "f")
    return np.roots(num), np.roots(den), float(num[0] / den[0])


def _from_zpk(zeros: np.ndarray, poles: np.ndarray, k: float, dt: float) -> ct.TransferFunction:
    return ct.tf(k * np.real(np.poly(zeros)), np.real(np.poly(poles)), dt)


def _near_unit_product(roots: np.ndarray, at: complex) -> tuple[complex, int]:
    """Product of ``(at - r)`` over the roots not equal to ``at``, and how many were equal."""
    same = np.abs(roots - at) <= 1e-9 * max(1.0, abs(at))
    return complex(np.prod(at - roots[~same])), int(np.count_nonzero(same))


def c2d(sys: ct.LTI, dt: float, method: str = "zoh") -> ct.LTI:
    """Sample a continuous model at period ``dt``.

    Parameters
    ----------
    sys : control.TransferFunction or control.StateSpace
        Continuous (``dt`` = 0) model, SISO or MIMO (``matched``: SISO).
    dt : float
        Sampling period (s), > 0.
    method : {"zoh", "tustin", "matched"}, default "zoh"
        Zero-order hold (exact for piecewise-constant inputs), bilinear, or pole-zero
        matching with the low-frequency gain kept.

    Returns
    -------
    control.TransferFunction or control.StateSpace
        Same kind as ``sys``, ``dt`` set.
    """
    dt = check_positive_float("dt", dt)
    _check_method(method)
    if is_discrete(sys):
        raise ValueError(f"model: already discrete (dt = {sys.dt:g}); c2d needs a continuous "
                         f"model")
    if method == "matched":
        _siso("matched", sys)
        z, p, k = _zpk(sys)
        zd, pd = np.exp(z * dt), np.exp(p * dt)
        # low-frequency match: a factor (s - 0) corresponds to (z - 1) / T
        kc_num, m0 = _near_unit_product(z, 0.0)
        kc_den, n0 = _near_unit_product(p, 0.0)
        kd_num, _ = _near_unit_product(zd, 1.0)
        kd_den, _ = _near_unit_product(pd, 1.0)
        kd = k * (kc_num / kc_den) / (kd_num / kd_den) * dt ** (n0 - m0)
        return _from_zpk(zd, pd, float(np.real(kd)), dt)
    sd = ct.sample_system(ct.ss(sys), dt, method="zoh" if method == "zoh" else "tustin")
    return _like(sys, sd)


def _siso(method: str, sys: ct.LTI) -> None:
    if sys.ninputs != 1 or sys.noutputs != 1:
        raise ValueError(f"method: {method!r} is for SISO models; this one has "
                         f"{sys.ninputs} inputs and {sys.noutputs} outputs (use zoh or tustin)")


def _refuse_log(eigs: np.ndarray, method: str) -> None:
    """ValueError when an eigenvalue of A_d has no real logarithm (0 or negative real)."""
    scale = max(1.0, float(np.max(np.abs(eigs)))) if eigs.size else 1.0
    at_zero = eigs[np.abs(eigs) <= _AXIS_TOL * scale]
    if at_zero.size:
        raise ValueError(
            f"d2c: {at_zero.size} pole(s) at z = 0 (a pure sample delay) have no continuous-"
            f"time image under {method}; use --method tustin, or remove the delay")
    neg = eigs[(np.abs(eigs.imag) <= _AXIS_TOL * scale) & (eigs.real < 0)]
    if neg.size:
        raise ValueError(
            f"d2c: pole at z = {neg.real.min():.6g} on the negative real axis has no "
            f"continuous-time image under {method} (no real s with exp(s T) < 0); use "
            f"--method tustin")


def _balanced_logm(M: np.ndarray) -> np.ndarray:
    """Principal logarithm of a real matrix, computed on its diagonally balanced form."""
    # the EHS realization spans 1e-5 .. 1e10: balancing first keeps logm accurate
    _, (scale, _) = la.matrix_balance(M, permute=False, separate=True)
    Mb = M / scale[:, None] * scale[None, :]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        L = la.logm(Mb)
    if np.iscomplexobj(L):
        if np.max(np.abs(L.imag)) > 1e-8 * max(1.0, np.max(np.abs(L.real))):
            raise ValueError("d2c: the matrix logarithm is not real (a pole on the negative "
                             "real axis?); use --method tustin")
        L = L.real
    return L * scale[:, None] / scale[None, :]


def d2c(sys: ct.LTI, method: str = "zoh") -> ct.LTI:
    """Continuous model whose sampling by ``method`` at ``sys.dt`` gives ``sys``.

    Parameters
    ----------
    sys : control.TransferFunction or control.StateSpace
        Discrete model (``dt`` > 0).
    method : {"zoh", "tustin", "matched"}, default "zoh"
        Inverse of the same-named :func:`c2d`.

    Returns
    -------
    control.TransferFunction or control.StateSpace
        Same kind as ``sys``, ``dt`` = 0.

    Raises
    ------
    ValueError
        ``zoh``/``matched``: a pole (``matched``: or zero) at ``z = 0`` or on the negative
        real axis, where no real continuous model exists; ``tustin``: a pole at ``z = -1``.
    """
    _check_method(method)
    if not is_discrete(sys):
        raise ValueError("model: already continuous (dt = 0); d2c needs a discrete model")
    if sys.dt is True:
        raise ValueError("model: dt is unspecified (True); give the sampling period")
    T = float(sys.dt)
    if method == "matched":
        _siso("matched", sys)
        z, p, k = _zpk(sys)
        _refuse_log(p, method)
        _refuse_log(z, method + " (a zero)")
        zc, pc = np.log(z.astype(complex)) / T, np.log(p.astype(complex)) / T
        kd_num, m0 = _near_unit_product(z, 1.0)
        kd_den, n0 = _near_unit_product(p, 1.0)
        kc_num, _ = _near_unit_product(zc, 0.0)
        kc_den, _ = _near_unit_product(pc, 0.0)
        kc = k * (kd_num / kd_den) / (kc_num / kc_den) / T ** (n0 - m0)
        return _from_zpk(zc, pc, float(np.real(kc)), 0)
    s = ct.ss(sys)
    Ad, Bd, Cd, Dd = (np.asarray(m, float) for m in (s.A, s.B, s.C, s.D))
    n, m = Bd.shape
    eigs = np.linalg.eigvals(Ad) if n else np.empty(0)
    if method == "zoh":
        _refuse_log(eigs, "zoh")
        M = np.block([[Ad, Bd], [np.zeros((m, n)), np.eye(m)]])
        L = _balanced_logm(M) / T
        A, B, C, D = L[:n, :n], L[:n, n:], Cd, Dd
    else:
        if eigs.size and np.min(np.abs(eigs + 1.0)) <= _AXIS_TOL:
            raise ValueError("d2c: pole at z = -1 has no continuous-time image under tustin "
                             "(it maps to s = infinity)")
        P = Ad + np.eye(n)
        A = (2.0 / T) * np.linalg.solve(P, Ad - np.eye(n))
        PiB = np.linalg.solve(P, Bd)
        B = (2.0 / T) * PiB
        C = 2.0 * np.linalg.solve(P.T, Cd.T).T
        D = Dd - Cd @ PiB
    return _like(sys, ct.ss(A, B, C, D, 0))


@dataclass(frozen=True)
class ModelInfo:
    """Key figures of a linear model, as ``servotune model info`` prints them.

    Attributes
    ----------
    kind : str
        ``"tf"`` or ``"ss"``.
    dt : float
        0 for continuous, else the sampling period (s).
    order : int
        Number of states of a minimal realization.
    n_inputs, n_outputs : int
    poles, zeros : ndarray
        Zeros for SISO models only (empty otherwise).
    dc_gain : ndarray
        Steady-state gain matrix (``inf`` entries for integrators).
    stable : bool
        All poles in the open left half plane / inside the unit circle.
    gm_db, pm_deg, wg, wp : float
        Gain and phase margins of ``sys`` as a loop gain and their frequencies (rad/s);
        NaN for MIMO models.
    """

    kind: str
    dt: float
    order: int
    n_inputs: int
    n_outputs: int
    poles: np.ndarray
    zeros: np.ndarray
    dc_gain: np.ndarray
    stable: bool
    gm_db: float
    pm_deg: float
    wg: float
    wp: float

    def summary(self) -> str:
        dom = "continuous" if self.dt == 0 else f"discrete, dt = {self.dt:g} s"
        lines = [f"{self.kind} model, {dom}, order {self.order}, {self.n_inputs} input(s), "
                 f"{self.n_outputs} output(s), {'stable' if self.stable else 'NOT stable'}"]
        lines.append("poles: " + _fmt_roots(self.poles, self.dt))
        if self.n_inputs == 1 and self.n_outputs == 1:
            lines.append("zeros: " + _fmt_roots(self.zeros, self.dt))
        g = np.atleast_2d(self.dc_gain)
        lines.append("DC gain: " + ("; ".join(", ".join(f"{v:.6g}" for v in r) for r in g)))
        if np.isfinite(self.pm_deg) or np.isfinite(self.gm_db):
            lines.append(f"margins: gain {self.gm_db:.2f} dB at {self.wg:.4g} rad/s, phase "
                         f"{self.pm_deg:.1f} deg at {self.wp:.4g} rad/s (unity negative "
                         f"feedback)")
        return "\n".join(lines)


def _fmt_roots(r: np.ndarray, dt: float) -> str:
    if r.size == 0:
        return "-"
    out = []
    for v in np.sort_complex(np.asarray(r, complex)):
        if v.imag < -1e-12 * max(1.0, abs(v)):
            continue  # shown with its conjugate
        s = f"{v.real:.6g}" if abs(v.imag) <= 1e-12 * max(1.0, abs(v)) else \
            f"{v.real:.6g} +/- {abs(v.imag):.6g}j"
        # natural frequency and damping of the continuous-time equivalent
        sc = v if dt == 0 else (np.log(complex(v)) / dt if abs(v) > 0 else None)
        if sc is not None and abs(sc) > 0:
            s += f" (wn {abs(sc):.4g} rad/s, zeta {-sc.real / abs(sc):.3g})"
        out.append(s)
    return ", ".join(out)


def _margins(sys: ct.LTI) -> tuple[float, float, float, float]:
    with warnings.catch_warnings():
        # python-control falls back to a frequency grid near z = 1 and says so
        warnings.simplefilter("ignore")
        gm, pm, wg, wp = ct.margin(sys)
    gm_db = float(20 * np.log10(gm)) if np.isfinite(gm) and gm > 0 else float("inf")
    return gm_db, float(pm), float(wg), float(wp)


def model_info(sys: ct.LTI) -> ModelInfo:
    """Order, poles, zeros, DC gain, stability and (SISO) margins of ``sys``.

    Parameters
    ----------
    sys : control.TransferFunction or control.StateSpace

    Returns
    -------
    ModelInfo
    """
    dt = 0.0 if not is_discrete(sys) else float(sys.dt)
    kind = "tf" if isinstance(sys, ct.TransferFunction) else "ss"
    poles = np.asarray(sys.poles(), complex)
    siso = sys.ninputs == 1 and sys.noutputs == 1
    zeros = np.asarray(sys.zeros(), complex) if siso else np.empty(0, complex)
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        warnings.simplefilter("ignore")
        dc = np.real(np.atleast_2d(np.asarray(sys.dcgain(), complex)))
    stable = bool(np.all(np.abs(poles) < 1) if dt else np.all(poles.real < 0))
    gm = pm = wg = wp = float("nan")
    if siso:
        gm, pm, wg, wp = _margins(sys)
    order = int(ct.ss(sys).nstates) if kind == "ss" else int(poles.size)
    return ModelInfo(kind, dt, order, sys.ninputs, sys.noutputs, poles, zeros, dc, stable,
                     gm, pm, wg, wp)
