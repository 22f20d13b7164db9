"""Normalized coprime factors, the optimal stability margin and H-infinity loop shaping.

McFarlane-Glover loop shaping as in the EHS paper's section III.A and Skogestad & Postlethwaite,
*Multivariable Feedback Control*, 2nd ed. (S&P), sec. 4.1.5 and 9.4.

**Feedback convention.** Every controller that goes into or comes out of this package is
for *negative* feedback, ``u = K (r - y)``, the convention of python-control's ``feedback``
and of the runtime controllers. The EHS paper (eqs. (4)-(8)) and S&P write positive feedback,
``u = K y``; :func:`to_positive_feedback` and :func:`from_positive_feedback` convert
(``K_pos = -K_neg``), so a user never flips a sign by hand. :data:`FEEDBACK` records it.

All routines accept badly scaled realizations: they balance the state first
(:func:`servotune.robust.hinf.balance`), which leaves every transfer function unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import control as ct
import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike
from slycot import tb01pd

from servotune._checks import check_finite_float
from servotune._plotting import axes_for
from servotune.robust.hinf import (
    _freqresp_data,
    balance,
    default_grid,
    hinf_norm,
    is_stable,
    sigma,
    ss_data,
)

if TYPE_CHECKING:
    from collections.abc import Iterator

    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["FEEDBACK", "rncf", "lncf", "eps_max", "gamma_min", "ncfsyn", "NCFSynResult",
           "ncf_margin", "shaped_margin", "four_block", "nugap", "to_positive_feedback",
           "from_positive_feedback", "shape_plant"]

#: the feedback sign of every controller in the public API
FEEDBACK = "negative"


def to_positive_feedback(K: ct.LTI) -> ct.LTI:
    """Negative-feedback controller -> the same loop written with positive feedback."""
    return -K


def from_positive_feedback(K: ct.LTI) -> ct.LTI:
    """Positive-feedback controller (the EHS paper, S&P, MATLAB ``ncfsyn``) -> negative feedback."""
    return -K


def _continuous(sys, name: str):
    A, B, C, D, dt = ss_data(sys)
    if dt:
        raise ValueError(f"{name}: expected a continuous-time system (dt=0), got dt={dt}")
    return A, B, C, D


def _riccati(A, B, C, D):
    """X, Z of the normalized coprime factors (S&P eqs. (4.120)-(4.121), general D)."""
    p, m = D.shape
    R = np.eye(m) + D.T @ D
    Rt = np.eye(p) + D @ D.T
    try:
        # A'X + XA - (XB + C'D) R^-1 (B'X + D'C) + C'C = 0
        X = sla.solve_continuous_are(A, B, C.T @ C, R, s=C.T @ D)
        # AZ + ZA' - (ZC' + BD') Rt^-1 (CZ + DB') + BB' = 0
        Z = sla.solve_continuous_are(A.T, C.T, B @ B.T, Rt, s=B @ D.T)
    except (np.linalg.LinAlgError, ValueError) as e:
        raise ValueError(f"plant: no stabilizing Riccati solution ({e}); the plant must be "
                         f"stabilizable and detectable") from None
    return 0.5 * (X + X.T), 0.5 * (Z + Z.T), R, Rt


def _balanced(sys, name):
    A, B, C, D = _continuous(sys, name)
    if A.shape[0] == 0:
        raise ValueError(f"{name}: static gain, no dynamics to factor")
    Ab, Bb, Cb, _ = balance(A, B, C)
    return Ab, Bb, Cb, D


def rncf(G: ct.LTI) -> tuple[ct.StateSpace, ct.StateSpace]:
    """Normalized right coprime factors ``G = N M^-1`` with ``N~N + M~M = I``.

    S&P eq. (4.119) for general ``D``: with ``R = I + D'D`` and ``X`` the stabilizing
    solution of the control Riccati equation, ``F = -R^-1 (D'C + B'X)`` and

    ``[N; M] = [A + BF | B R^-1/2; C + DF | D R^-1/2; F | R^-1/2]``.
    """
    A, B, C, D = _balanced(G, "G")
    X, _, R, _ = _riccati(A, B, C, D)
    F = -np.linalg.solve(R, D.T @ C + B.T @ X)
    Rh = np.real(sla.inv(sla.sqrtm(R)))
    AF = A + B @ F
    N = ct.ss(AF, B @ Rh, C + D @ F, D @ Rh)
    M = ct.ss(AF, B @ Rh, F, Rh)
    return N, M


def lncf(G: ct.LTI) -> tuple[ct.StateSpace, ct.StateSpace]:
    """Normalized left coprime factors ``G = M~^-1 N~`` with ``N~N~* + M~M~* = I``.

    S&P eq. (4.122): ``H = -(BD' + ZC') Rt^-1``, ``Rt = I + DD'``,
    ``[N~ M~] = [A + HC | B + HD, H; Rt^-1/2 C | Rt^-1/2 D, Rt^-1/2]``.
    """
    A, B, C, D = _balanced(G, "G")
    _, Z, _, Rt = _riccati(A, B, C, D)
    H = -(B @ D.T + Z @ C.T) @ np.linalg.inv(Rt)
    Rh = np.real(sla.inv(sla.sqrtm(Rt)))
    AH = A + H @ C
    Nt = ct.ss(AH, B + H @ D, Rh @ C, Rh @ D)
    Mt = ct.ss(AH, H, Rh @ C, Rh)
    return Nt, Mt


def gamma_min(Gs: ct.LTI) -> float:
    """``gamma_min = sqrt(1 + rho(X Z))`` of the shaped plant (S&P eq. (9.66))."""
    A, B, C, D = _balanced(Gs, "Gs")
    X, Z, _, _ = _riccati(A, B, C, D)
    rho = float(np.max(np.abs(np.linalg.eigvals(X @ Z))))
    return float(np.sqrt(1.0 + rho))


def eps_max(Gs: ct.LTI) -> float:
    """Optimal stability margin ``eps_max = 1 / gamma_min`` (EHS paper eq. (4); S&P (9.66)).

    Parameters
    ----------
    Gs : continuous control.StateSpace or TransferFunction
        The shaped plant ``W2 G W1``; stabilizable and detectable.

    Returns
    -------
    float
        In (0, 1); values above about 0.25 say the weights suit robust stabilization.

    Examples
    --------
    S&P Example 9.3, ``gamma_min = 2.34``:

    >>> import control as ct
    >>> G = ct.tf(200, [1]) * ct.tf(1, [10, 1]) * ct.tf(1, [0.05, 1]) ** 2
    >>> round(1 / eps_max(shape_plant(G, ct.tf([1, 2], [1, 0]))), 2)
    2.34
    """
    return 1.0 / gamma_min(Gs)


def four_block(G: ct.LTI, K: ct.LTI) -> ct.StateSpace:
    """``[I; K] (I + G K)^-1 [I, G]`` (negative feedback), the T_zw of the EHS paper's eq. (7).

    Inputs ``[w1 (output disturbance), w2 (input disturbance)]``, outputs ``[v, K v]``; the
    realization has the states of G then those of K, both balanced first.
    """
    Ag, Bg, Cg, Dg, dtg = ss_data(G)
    Ak, Bk, Ck, Dk, dtk = ss_data(K)
    if dtg != dtk:
        raise ValueError(f"K: sampling period {dtk} differs from the plant's {dtg}")
    p, m = Dg.shape
    if Dk.shape != (m, p):
        raise ValueError(f"K: expected {m} outputs and {p} inputs for a {p}x{m} plant, "
                         f"got {Dk.shape[0]}x{Dk.shape[1]}")
    Ag, Bg, Cg, _ = balance(Ag, Bg, Cg)
    Ak, Bk, Ck, _ = balance(Ak, Bk, Ck)
    Ev = np.eye(p) + Dg @ Dk
    if np.linalg.cond(Ev) > 1e12:
        raise ValueError("K: I + D_G D_K is singular, the loop is ill-posed")
    E = np.linalg.inv(Ev)
    ng, nk = Ag.shape[0], Ak.shape[0]
    # v = E (Cg x - Dg Ck xi + w1 + Dg w2), uk = Ck xi + Dk v, ug = w2 - uk
    Cv = np.hstack([E @ Cg, -E @ Dg @ Ck])
    Dv = np.hstack([E, E @ Dg])
    Cu = np.hstack([np.zeros((m, ng)), Ck]) + Dk @ Cv
    Du = Dk @ Dv
    A = np.block([[Ag, np.zeros((ng, nk))], [np.zeros((nk, ng)), Ak]])
    A = A + np.vstack([-Bg @ Cu, Bk @ Cv])
    Bw2 = np.hstack([np.zeros((m, p)), np.eye(m)])
    B = np.vstack([Bg @ (Bw2 - Du), Bk @ Dv])
    C = np.vstack([Cv, Cu])
    D = np.vstack([Dv, Du])
    return ct.ss(A, B, C, D, dtg)


def ncf_margin(G: ct.LTI, K: ct.LTI, *, feedback: str = FEEDBACK) -> float:
    """Stability margin ``b(G, K) = 1 / ||[I; K](I + GK)^-1 [I, G]||_inf``; 0 if unstable.

    The EHS paper's eqs. (7), (12) with ``Gs, Kinf``. ``feedback="positive"`` reads ``K`` as a
    positive-feedback controller (the EHS paper's, S&P's).
    """
    if feedback not in ("negative", "positive"):
        raise ValueError(f"feedback: expected 'negative' or 'positive', got {feedback!r}")
    if feedback == "positive":
        K = from_positive_feedback(K)
    T = four_block(G, K)
    if not is_stable(balance(*ss_data(T)[:3])[0], ss_data(T)[4]):
        return 0.0
    g = hinf_norm(T)
    return 0.0 if not np.isfinite(g) else float(1.0 / g)


def _ss(sys, name):
    if isinstance(sys, ct.LTI):
        return sys if isinstance(sys, ct.StateSpace) else ct.ss(sys)
    try:
        return ct.ss([], [], [], np.atleast_2d(np.asarray(sys, dtype=float)))
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a python-control system or a matrix") from None


def _minreal(sys, tol=1e-9) -> ct.StateSpace:
    A, B, C, D, dt = ss_data(sys)
    if A.shape[0] == 0:
        return ct.ss(A, B, C, D, dt)
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    Ab, Bb, Cb, _ = balance(A, B, C)
    w = max(m, p)
    Bp = np.zeros((n, w))
    Bp[:, :m] = Bb
    Cp = np.zeros((w, n))
    Cp[:p, :] = Cb
    Ar, Br, Cr, nr = tb01pd(n, m, p, Ab, Bp, Cp, job="M", equil="S", tol=tol)
    return ct.ss(Ar[:nr, :nr], Br[:nr, :m], Cr[:p, :nr], D, dt)


def shape_plant(G: ct.LTI | ArrayLike, W1: ct.LTI | ArrayLike,
                W2: ct.LTI | ArrayLike | None = None) -> ct.StateSpace:
    """``Gs = W2 G W1`` (the EHS paper's eq. (2)) as a minimal state space."""
    G = _ss(G, "G")
    W1 = _ss(W1, "W1")
    W2 = ct.ss([], [], [], np.eye(G.noutputs)) if W2 is None else _ss(W2, "W2")
    if W1.noutputs != G.ninputs or W1.ninputs != W1.noutputs:
        raise ValueError(f"W1: expected a square {G.ninputs}x{G.ninputs} weight, got "
                         f"{W1.noutputs}x{W1.ninputs}")
    if W2.ninputs != G.noutputs or W2.ninputs != W2.noutputs:
        raise ValueError(f"W2: expected a square {G.noutputs}x{G.noutputs} weight, got "
                         f"{W2.noutputs}x{W2.ninputs}")
    return _minreal(ct.series(W1, G, W2))


def _inverse(W, name) -> ct.StateSpace:
    A, B, C, D, dt = ss_data(W)
    if D.shape[0] != D.shape[1] or np.linalg.cond(D) > 1e12:
        raise ValueError(f"{name}: must be biproper (invertible D) to form W^-1")
    Di = np.linalg.inv(D)
    return ct.ss(A - B @ Di @ C, B @ Di, -Di @ C, Di, dt)


def shaped_margin(G: ct.LTI | ArrayLike, K: ct.LTI | ArrayLike, W1: ct.LTI | ArrayLike,
                  W2: ct.LTI | ArrayLike | None = None) -> float:
    """Margin of a final controller ``K`` in the shaped loop: ``b(Gs, W1^-1 K W2^-1)``.

    The EHS paper's eq. (12); ``K`` negative feedback. Cancellations between ``W1^-1`` and ``K``
    (the PI of eq. (14) shares the pole of W1) are removed by a minimal realization.
    """
    K = _ss(K, "K")
    Gs = shape_plant(G, W1, W2)
    if (K.noutputs, K.ninputs) != (Gs.ninputs, Gs.noutputs):
        # python-control would broadcast a SISO K to K * I and report the margin of a
        # controller nobody designed
        raise ValueError(f"K: a {K.noutputs}x{K.ninputs} controller (outputs x inputs) for "
                         f"a plant with {Gs.noutputs} outputs and {Gs.ninputs} inputs; "
                         f"expected {Gs.ninputs}x{Gs.noutputs}")
    W2 = ct.ss([], [], [], np.eye(Gs.noutputs)) if W2 is None else _ss(W2, "W2")
    Kinf = _minreal(ct.series(_inverse(W2, "W2"), K, _inverse(_ss(W1, "W1"), "W1")))
    return ncf_margin(Gs, Kinf)


@dataclass(frozen=True)
class NCFSynResult:
    """Outcome of :func:`ncfsyn` (negative-feedback matrices).

    Attributes
    ----------
    K : control.StateSpace
        Final controller ``W1 Kinf W2`` (the EHS paper's eq. (6)), minimal.
    Kinf : control.StateSpace
        Central controller for the shaped plant.
    Gs : control.StateSpace
        Shaped plant ``W2 G W1``.
    gamma : float
        The gamma the controller was built for (``factor * gamma_min``).
    gamma_min : float
    eps_max : float
        ``1 / gamma_min``.
    eps : float
        Achieved margin ``b(Gs, Kinf)``, computed exactly (>= ``1/gamma``).
    order : int
        States of ``K``.
    """

    K: ct.StateSpace
    Kinf: ct.StateSpace
    Gs: ct.StateSpace
    gamma: float
    gamma_min: float
    eps_max: float
    eps: float
    order: int
    feedback: str = FEEDBACK

    def __iter__(self) -> Iterator[ct.StateSpace | float]:
        return iter((self.K, self.Kinf, self.gamma, self.eps))

    def summary(self) -> str:
        return "\n".join([
            "H-infinity loop shaping (McFarlane-Glover central controller)",
            f"  gamma_min {self.gamma_min:.6g}  (eps_max {self.eps_max:.6g})",
            f"  gamma     {self.gamma:.6g}  (1/gamma {1 / self.gamma:.6g})",
            f"  achieved margin b(Gs, Kinf) {self.eps:.6g}",
            f"  controller order {self.order}, {self.feedback} feedback",
        ])

    def plot(self, ax: Axes | None = None, *, G: ct.LTI | None = None,
             w: ArrayLike | None = None) -> Figure:
        """Singular values of ``Gs`` and of the loop ``Gs Kinf`` (and ``G`` if given).

        Parameters
        ----------
        ax : Axes or sequence of Axes, optional
            Axes to draw on (as many as the plot has); a new figure by default.
        G : control.LTI, optional
            The unshaped plant, drawn dashed.
        w : array_like, optional
            Frequencies (rad/s).

        Returns
        -------
        matplotlib.figure.Figure
        """
        w = default_grid(self.Gs, 500) if w is None else w
        fig, (ax,) = axes_for(ax, figsize=(6, 4))
        if G is not None:
            ax.semilogx(w, 20 * np.log10(sigma(G, w)), "k--", lw=1)
        ax.semilogx(w, 20 * np.log10(sigma(self.Gs, w)), "b", lw=1)
        ax.semilogx(w, 20 * np.log10(sigma(ct.series(self.Kinf, self.Gs), w)), "r:", lw=1)
        ax.set_xlabel("frequency (rad/s)")
        ax.set_ylabel("singular values (dB)")
        ax.grid(True, which="both", alpha=0.3)
        return fig


def ncfsyn(G: ct.LTI | ArrayLike, W1: ct.LTI | ArrayLike | None = None,
           W2: ct.LTI | ArrayLike | None = None, factor: float = 1.1) -> NCFSynResult:
    """McFarlane-Glover H-infinity loop-shaping controller (the EHS paper's eqs. (2)-(6)).

    Parameters
    ----------
    G : continuous control.StateSpace or TransferFunction
        The plant, any units (balanced internally).
    W1, W2 : control system or matrix, optional
        Pre- and post-compensator (default identity); ``W1`` must be invertible for the
        final controller to be ``W1 Kinf W2``.
    factor : float, default 1.1
        ``gamma = factor * gamma_min``; must be > 1 (the central controller at gamma_min
        itself is singular). The EHS paper designs at margin 0.5217 for eps_max 0.5522, i.e.
        ``factor = 0.5522 / 0.5217 = 1.0585``.

    Returns
    -------
    NCFSynResult
        Unpacks as ``K, Kinf, gamma, eps``. Negative-feedback matrices.

    Notes
    -----
    The central controller of S&P eq. (9.70) for ``Gs = (A, B, C, D)``, with
    ``L = (1 - gamma^2) I + X Z``, ``F = -R^-1 (D'C + B'X)``:
    ``Kinf_pos = [A + BF + gamma^2 L'^-1 Z C'(C + DF) | gamma^2 L'^-1 Z C'; B'X | -D']``,
    a positive-feedback controller; it is returned as ``-Kinf_pos``. It guarantees
    ``b(Gs, Kinf) >= 1/gamma``; the exact achieved margin is reported.
    """
    factor = check_finite_float("factor", factor)
    if factor <= 1.0:
        raise ValueError(f"factor: expected > 1 (gamma = factor * gamma_min), got {factor}")
    G = _ss(G, "G")
    W1 = ct.ss([], [], [], np.eye(G.ninputs)) if W1 is None else _ss(W1, "W1")
    W2 = ct.ss([], [], [], np.eye(G.noutputs)) if W2 is None else _ss(W2, "W2")
    Gs = shape_plant(G, W1, W2)
    A, B, C, D = _balanced(Gs, "Gs")
    X, Z, R, _ = _riccati(A, B, C, D)
    gmin = float(np.sqrt(1.0 + np.max(np.abs(np.linalg.eigvals(X @ Z)))))
    gamma = factor * gmin
    n = A.shape[0]
    L = (1.0 - gamma**2) * np.eye(n) + X @ Z
    F = -np.linalg.solve(R, D.T @ C + B.T @ X)
    LZC = gamma**2 * np.linalg.solve(L.T, Z @ C.T)
    Kpos = ct.ss(A + B @ F + LZC @ (C + D @ F), LZC, B.T @ X, -D.T)
    Kinf = from_positive_feedback(Kpos)
    Gs_b = ct.ss(A, B, C, D)
    K = _minreal(ct.series(W2, Kinf, W1))
    eps = ncf_margin(Gs_b, Kinf)
    return NCFSynResult(K=K, Kinf=Kinf, Gs=Gs_b, gamma=float(gamma), gamma_min=gmin,
                        eps_max=1.0 / gmin, eps=eps, order=int(K.nstates))


def nugap(G1: ct.LTI | ArrayLike, G2: ct.LTI | ArrayLike, *, n_grid: int = 4000) -> float:
    """Vinnicombe nu-gap ``delta_nu(G1, G2)`` in [0, 1].

    ``delta_nu = ||G~2 G1||_inf`` (exact, :func:`hinf_norm`) with ``G1 = [N1; M1]`` the
    normalized right graph symbol of G1 and ``G~2 = [-M~2, N~2]`` the left one of G2,
    provided ``det(G2* G1)(jw) != 0`` on the axis and its winding number is 0; otherwise 1.
    A controller with ``b(G1, K) > delta_nu(G1, G2)`` stabilizes G2 (Vinnicombe 1993).

    The winding number is counted on a dense grid (``n_grid`` points, both plants' poles
    and zeros covered, conjugate symmetry for ``w < 0``).
    """
    G1, G2 = _ss(G1, "G1"), _ss(G2, "G2")
    if (G1.noutputs, G1.ninputs) != (G2.noutputs, G2.ninputs):
        raise ValueError(f"G2: expected {G1.noutputs}x{G1.ninputs} like G1, got "
                         f"{G2.noutputs}x{G2.ninputs}")
    N1, M1 = rncf(G1)
    N2, M2 = rncf(G2)
    Nt2, Mt2 = lncf(G2)
    # Psi = -M~2 N1 + N~2 M1 as one state space: [N1; M1] stacked, then [-M~2, N~2]
    R1 = ct.ss(N1.A, N1.B, np.vstack([N1.C, M1.C]), np.vstack([N1.D, M1.D]))
    L2 = ct.ss(Nt2.A, np.hstack([-Mt2.B, Nt2.B]), Nt2.C, np.hstack([-Mt2.D, Nt2.D]))
    psi = hinf_norm(ct.series(R1, L2))
    w = np.unique(np.concatenate([[0.0], default_grid(N1, n_grid // 2),
                                  default_grid(N2, n_grid // 2)]))

    def graph(N, M):
        An, Bn, Cn, Dn, _ = ss_data(N)
        Cm, Dm = np.asarray(M.C), np.asarray(M.D)
        return _freqresp_data(An, Bn, np.vstack([Cn, Cm]), np.vstack([Dn, Dm]), 0.0, w)

    g1, g2 = graph(N1, M1), graph(N2, M2)
    f = np.linalg.det(np.conj(np.swapaxes(g2, 1, 2)) @ g1)
    if np.min(np.abs(f)) < 1e-10:
        return 1.0
    wno = 2.0 * (np.unwrap(np.angle(f))[-1] - np.angle(f[0])) / (2 * np.pi)
    if abs(wno) > 0.5:
        return 1.0
    return float(min(psi, 1.0))
