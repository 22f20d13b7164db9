"""Fixed-structure H-infinity loop shaping by particle swarm (seed 000 sec. III.B).

The swarm chooses the parameters ``p`` of a controller of given structure ``K(p)`` (the
MIMO PI of seed 000 eq. (14), decentralized PI, PID with derivative filter, lead-lag, or any
user callable) to maximize the stability margin of the shaped loop,

    eps(p) = 1 / || [I; Kinf] (I + Gs Kinf)^-1 [I, Gs] ||_inf,  Kinf = W1^-1 K(p) W2^-1

(seed 000 eqs. (7), (8), (12), written here for negative feedback, see
:mod:`servotune.robust.ncf`).

How the swarm's cost is made fast without being fooled:

1. closed-loop stability of the loop (G, K(p)) by the eigenvalues of one batched
   ``(n_particles, n, n)`` array; unstable particles get a graded penalty, the spectral
   abscissa, so the swarm is pulled towards stability instead of stalling on a flat value;
2. for stable particles the largest singular value of T_zw on a fixed log grid *plus the
   imaginary parts of that particle's own closed-loop poles* (where resonance peaks sit, so
   a peak cannot hide between grid points), then a golden-section refinement of the peak.
   At each frequency ``sigma_max(T_zw)^2 = lambda_max((I + Gs Gs^H) S^H (I + Kinf^H Kinf) S)``
   with ``S = (I + Gs Kinf)^-1``: T_zw has rank p, so a p x p eigenvalue suffices;
3. every particle whose estimate would become the swarm's best is re-evaluated exactly
   (SLICOT ``AB13DD``) before the swarm sees it, so the swarm's best is always exact, and
   the reported ``eps`` is exact;
4. after the swarm, bounded Nelder-Mead searches from the best distinct particles it saw
   run in lockstep (one batched call per round) with successive halving; the winner is
   checked exactly. ``StructuredResult.stages`` says what each stage contributed.

The per-particle work of steps 1-2 is one fused numba kernel (``cache=True``): the first
call in a fresh environment compiles it (tens of seconds), later runs load it from cache.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import control as ct
import numba
import numpy as np
import scipy.linalg as sla

from servotune._checks import check_nonneg_float, check_positive_int
from servotune.optim.pso import as_bounds
from servotune.optim.pso import minimize as pso_minimize
from servotune.robust.hinf import balance, default_grid, hinf_norm, is_stable, ss_data
from servotune.robust.ncf import (
    FEEDBACK,
    _inverse,
    _minreal,
    _ss,
    four_block,
    ncfsyn,
    shape_plant,
)

if TYPE_CHECKING:
    from collections.abc import Iterator

    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from numpy.typing import ArrayLike

__all__ = ["Structure", "MIMOPI", "DecentralizedPI", "PIDF", "LeadLag", "CallableStructure",
           "StructuredResult", "ShapedLoopCost", "loopsyn_structured"]


# --------------------------------------------------------------------------- structures

class Structure:
    """A parametrization ``p -> K(p)`` of a controller with ``m`` outputs and ``p`` inputs.

    Subclasses implement :meth:`ss_batch` (state space of a whole swarm at once) and may
    override :meth:`freqresp` with a closed form. ``names`` label the parameters.
    """

    names: tuple[str, ...] = ()
    n_in: int = 1
    n_out: int = 1

    @property
    def n_params(self) -> int:
        return len(self.names)

    def ss_batch(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(Ak, Bk, Ck, Dk)`` with leading dimension ``len(P)``."""
        raise NotImplementedError

    def freqresp(self, P: np.ndarray, s: np.ndarray) -> np.ndarray:
        """``K(s)`` per particle at points ``s`` of shape ``(n, F)`` -> ``(n, F, m, p)``."""
        Ak, Bk, Ck, Dk = self.ss_batch(P)
        nk = Ak.shape[1]
        if nk == 0:
            return np.broadcast_to(Dk[:, None], (*s.shape, *Dk.shape[1:])).astype(complex)
        M = s[..., None, None] * np.eye(nk) - Ak[:, None]
        X = np.linalg.solve(M, np.broadcast_to(Bk[:, None], (*s.shape, *Bk.shape[1:])))
        return Ck[:, None] @ X + Dk[:, None]

    def modal_batch(
        self, P: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """``(mu, C V, V^-1 B, D)`` of every particle's controller, or None if defective."""
        Ak, Bk, Ck, Dk = self.ss_batch(P)
        n = Ak.shape[0]
        if Ak.shape[1] == 0:
            return (np.zeros((n, 0), complex), np.zeros((n, Dk.shape[1], 0), complex),
                    np.zeros((n, 0, Dk.shape[2]), complex), Dk.astype(complex))
        mu, V = np.linalg.eig(Ak)
        if np.max(np.linalg.cond(V)) > 1e8:
            return None
        return (mu, Ck @ V, np.linalg.solve(V, Bk.astype(complex)), Dk.astype(complex))

    def to_ss(self, p: Sequence[float]) -> ct.StateSpace:
        """The controller for one parameter vector."""
        P = np.atleast_2d(np.asarray(p, dtype=float))
        if P.shape != (1, self.n_params):
            raise ValueError(f"p: expected {self.n_params} parameters, got {P.size}")
        Ak, Bk, Ck, Dk = self.ss_batch(P)
        return ct.ss(Ak[0], Bk[0], Ck[0], Dk[0])

    def basis(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """For structures linear in ``p``: ``s -> Phi(s)`` of shape ``(F, n_params, m, p)``."""
        return None

    def fit(self, K: ct.LTI, w: np.ndarray) -> np.ndarray | None:
        """Least-squares fit of ``p`` to the frequency response of ``K`` on ``w`` (rad/s).

        Used to seed the swarm with the structure closest to the full-order controller;
        ``None`` when the structure is not linear in its parameters.
        """
        phi = self.basis()
        if phi is None:
            return None
        from servotune.robust.hinf import freqresp

        s = 1j * np.asarray(w, dtype=float)
        Kw = freqresp(K, w)                       # (F, m, p)
        Phi = phi(s)                              # (F, d, m, p)
        # relative weighting: each frequency counts by the size of the target there
        scale = 1.0 / np.maximum(np.linalg.norm(Kw, axis=(1, 2)), 1e-12)
        Amat = (Phi * scale[:, None, None, None]).transpose(0, 2, 3, 1).reshape(-1, self.n_params)
        b = (Kw * scale[:, None, None]).reshape(-1)
        Ar = np.vstack([Amat.real, Amat.imag])
        br = np.concatenate([b.real, b.imag])
        p, *_ = np.linalg.lstsq(Ar, br, rcond=None)
        return p


class MIMOPI(Structure):
    """Full MIMO PI with a common pole: ``K_ij = (a_ij s + b_ij) / (s + pole)`` (seed 000 eq. (14)).

    Parameters in the seed's order, row by row: ``[a_11, b_11, a_12, b_12, ..., a_mp, b_mp]``
    (for 2 x 2: p1..p8 of eq. (14)). ``pole = 0.001`` as in the seed (a pure integrator
    with ``pole = 0``). ``mask`` (m x p booleans) keeps only some entries (decentralized).
    """

    def __init__(self, n_out: int = 2, n_in: int = 2, pole: float = 0.001,
                 mask: ArrayLike | None = None) -> None:
        self.n_out = check_positive_int("n_out", n_out)
        self.n_in = check_positive_int("n_in", n_in)
        self.pole = check_nonneg_float("pole", pole)
        mask = np.ones((n_out, n_in), bool) if mask is None else np.asarray(mask, bool)
        if mask.shape != (n_out, n_in):
            raise ValueError(f"mask: expected shape {(n_out, n_in)}, got {mask.shape}")
        self.mask = mask
        self.entries = [(i, j) for i in range(n_out) for j in range(n_in) if mask[i, j]]
        self.names = tuple(n for k, (i, j) in enumerate(self.entries)
                           for n in (f"p{2 * k + 1}", f"p{2 * k + 2}"))
        self._ii = np.array([e[0] for e in self.entries])
        self._jj = np.array([e[1] for e in self.entries])

    def _gains(self, P):
        P = np.asarray(P, dtype=float)
        n = P.shape[0]
        a = np.zeros((n, self.n_out, self.n_in))
        b = np.zeros((n, self.n_out, self.n_in))
        a[:, self._ii, self._jj] = P[:, 0::2]
        b[:, self._ii, self._jj] = P[:, 1::2]
        return a, b

    def ss_batch(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        a, b = self._gains(P)
        n = a.shape[0]
        # one state per input channel: x_j' = -pole x_j + e_j; K = a + (b - pole a)/(s + pole)
        Ak = np.broadcast_to(-self.pole * np.eye(self.n_in), (n, self.n_in, self.n_in)).copy()
        Bk = np.broadcast_to(np.eye(self.n_in), (n, self.n_in, self.n_in)).copy()
        return Ak, Bk, b - self.pole * a, a

    def freqresp(self, P: np.ndarray, s: np.ndarray) -> np.ndarray:
        a, b = self._gains(P)
        return (a[:, None] * s[..., None, None] + b[:, None]) / (s + self.pole)[..., None, None]

    def modal_batch(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        # already modal: K = a + (b - pole a) I (s + pole)^-1
        a, b = self._gains(P)
        n = a.shape[0]
        mu = np.full((n, self.n_in), -self.pole, complex)
        Bv = np.broadcast_to(np.eye(self.n_in, dtype=complex), (n, self.n_in, self.n_in))
        return (mu, (b - self.pole * a).astype(complex), np.ascontiguousarray(Bv),
                a.astype(complex))

    def basis(self) -> Callable[[np.ndarray], np.ndarray]:
        d, m, p = self.n_params, self.n_out, self.n_in

        def phi(s):
            out = np.zeros((s.size, d, m, p), complex)
            for k, (i, j) in enumerate(self.entries):
                out[:, 2 * k, i, j] = s / (s + self.pole)
                out[:, 2 * k + 1, i, j] = 1.0 / (s + self.pole)
            return out

        return phi


class DecentralizedPI(MIMOPI):
    """Diagonal PI ``K_ii = (a_i s + b_i)/(s + pole)``: parameters ``[a_1, b_1, a_2, b_2, ...]``."""

    def __init__(self, n: int = 2, pole: float = 0.001) -> None:
        n = check_positive_int("n", n)
        super().__init__(n, n, pole, mask=np.eye(n, dtype=bool))
        self.names = tuple(x for i in range(n) for x in (f"kp{i + 1}", f"ki{i + 1}"))


class PIDF(Structure):
    """Diagonal PID with derivative filter: ``kp + ki/(s + pole) + kd s/(tf s + 1)``.

    Parameters ``[kp_1, ki_1, kd_1, kp_2, ...]``; ``tf`` fixed (seconds).
    """

    def __init__(self, n: int = 2, tf: float = 1e-3, pole: float = 0.001) -> None:
        self.n_in = self.n_out = check_positive_int("n", n)
        self.tf = check_nonneg_float("tf", tf)
        if self.tf <= 0:
            raise ValueError("tf: expected a positive filter time constant")
        self.pole = check_nonneg_float("pole", pole)
        self.names = tuple(x for i in range(n) for x in (f"kp{i + 1}", f"ki{i + 1}",
                                                       f"kd{i + 1}"))

    def ss_batch(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        P = np.asarray(P, dtype=float)
        n, c = P.shape[0], self.n_in
        kp, ki, kd = P[:, 0::3], P[:, 1::3], P[:, 2::3]
        # per channel: integrator state and filter state; kd s/(tf s+1) = kd/tf - kd/tf^2/(s+1/tf)
        Ak = np.zeros((n, 2 * c, 2 * c))
        Bk = np.zeros((n, 2 * c, c))
        Ck = np.zeros((n, c, 2 * c))
        Dk = np.zeros((n, c, c))
        for i in range(c):
            Ak[:, 2 * i, 2 * i] = -self.pole
            Ak[:, 2 * i + 1, 2 * i + 1] = -1.0 / self.tf
            Bk[:, 2 * i, i] = 1.0
            Bk[:, 2 * i + 1, i] = 1.0
            Ck[:, i, 2 * i] = ki[:, i]
            Ck[:, i, 2 * i + 1] = -kd[:, i] / self.tf**2
            Dk[:, i, i] = kp[:, i] + kd[:, i] / self.tf
        return Ak, Bk, Ck, Dk

    def freqresp(self, P: np.ndarray, s: np.ndarray) -> np.ndarray:
        P = np.asarray(P, dtype=float)
        kp, ki, kd = (P[:, k::3][:, None, :] for k in range(3))
        sv = s[..., None]
        diag = kp + ki / (sv + self.pole) + kd * sv / (self.tf * sv + 1.0)
        out = np.zeros((*s.shape, self.n_in, self.n_in), complex)
        idx = np.arange(self.n_in)
        out[..., idx, idx] = diag
        return out

    def basis(self) -> Callable[[np.ndarray], np.ndarray]:
        def phi(s):
            c = self.n_in
            out = np.zeros((s.size, 3 * c, c, c), complex)
            for i in range(c):
                out[:, 3 * i, i, i] = 1.0
                out[:, 3 * i + 1, i, i] = 1.0 / (s + self.pole)
                out[:, 3 * i + 2, i, i] = s / (self.tf * s + 1.0)
            return out

        return phi


class LeadLag(Structure):
    """Diagonal lead-lag ``k (s + z)/(s + p)``: parameters ``[k_1, z_1, p_1, k_2, ...]``.

    ``p`` must stay positive (bounds) for a stable controller.
    """

    def __init__(self, n: int = 1) -> None:
        self.n_in = self.n_out = check_positive_int("n", n)
        self.names = tuple(x for i in range(n) for x in (f"k{i + 1}", f"z{i + 1}",
                                                       f"p{i + 1}"))

    def ss_batch(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        P = np.asarray(P, dtype=float)
        n, c = P.shape[0], self.n_in
        k, z, p = P[:, 0::3], P[:, 1::3], P[:, 2::3]
        Ak = np.zeros((n, c, c))
        Bk = np.zeros((n, c, c))
        Ck = np.zeros((n, c, c))
        Dk = np.zeros((n, c, c))
        idx = np.arange(c)
        # k (s+z)/(s+p) = k + k (z - p)/(s + p)
        Ak[:, idx, idx] = -p
        Bk[:, idx, idx] = 1.0
        Ck[:, idx, idx] = k * (z - p)
        Dk[:, idx, idx] = k
        return Ak, Bk, Ck, Dk


class CallableStructure(Structure):
    """Any ``fn(p) -> control.StateSpace`` (or TransferFunction); evaluated particle by particle."""

    def __init__(self, fn: Callable[[np.ndarray], Any], names: Sequence[str]) -> None:
        if not callable(fn):
            raise TypeError("fn: expected a callable p -> control system")
        self.fn = fn
        self.names = tuple(names)
        if not self.names:
            raise ValueError("names: expected at least one parameter name")
        # ones, not zeros: a zero gain can realize with fewer states
        K0 = _ss(fn(np.ones(len(self.names))), "fn(p)")
        self.n_out, self.n_in = K0.noutputs, K0.ninputs
        self._nk = K0.nstates

    def ss_batch(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        mats = []
        for p in np.asarray(P, dtype=float):
            K = _ss(self.fn(p), "fn(p)")
            if K.nstates != self._nk or (K.noutputs, K.ninputs) != (self.n_out, self.n_in):
                raise ValueError("fn: the controller's size must not depend on p")
            mats.append([np.asarray(K.A, float).reshape(self._nk, self._nk),
                         np.asarray(K.B, float).reshape(self._nk, self.n_in),
                         np.asarray(K.C, float).reshape(self.n_out, self._nk),
                         np.asarray(K.D, float).reshape(self.n_out, self.n_in)])
        return tuple(np.stack([m[k] for m in mats]) for k in range(4))



# --------------------------------------------------------------------------- numba kernels
# One fused pass per particle (grid, pole frequencies, golden-section refinement) instead of
# ~20 numpy calls on tiny stacked matrices, where numpy's per-call overhead dominates.

@numba.njit(cache=True)
def _modal_eval(s, lam, Cv, Bv, D):
    p, m = D.shape
    out = D.copy()
    for k in range(lam.shape[0]):
        r = 1.0 / (s - lam[k])
        for i in range(p):
            ci = Cv[i, k] * r
            for j in range(m):
                out[i, j] += ci * Bv[k, j]
    return out


@numba.njit(cache=True)
def _inv_small(A):
    n = A.shape[0]
    if n == 1:
        out = np.empty((1, 1), np.complex128)
        out[0, 0] = 1.0 / A[0, 0]
        return out
    if n == 2:
        det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
        out = np.empty((2, 2), np.complex128)
        out[0, 0] = A[1, 1] / det
        out[0, 1] = -A[0, 1] / det
        out[1, 0] = -A[1, 0] / det
        out[1, 1] = A[0, 0] / det
        return out
    return np.linalg.inv(A)


@numba.njit(cache=True)
def _lam_max_small(M):
    p = M.shape[0]
    if p == 1:
        return M[0, 0].real
    if p == 2:
        tr = (M[0, 0] + M[1, 1]).real
        det = (M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]).real
        disc = tr * tr - 4.0 * det
        return 0.5 * (tr + np.sqrt(max(disc, 0.0)))
    return np.max(np.linalg.eigvals(M).real)


@numba.njit(cache=True)
def _mm(A, B):
    # explicit loops: BLAS calls on 2 x 2 matrices cost more than the arithmetic
    n, k = A.shape
    m = B.shape[1]
    out = np.zeros((n, m), np.complex128)
    for i in range(n):
        for q in range(k):
            a = A[i, q]
            for j in range(m):
                out[i, j] += a * B[q, j]
    return out


@numba.njit(cache=True)
def _gram(A):
    # A^H A
    n, m = A.shape
    out = np.zeros((m, m), np.complex128)
    for i in range(m):
        for j in range(m):
            acc = 0j
            for q in range(n):
                acc += np.conj(A[q, i]) * A[q, j]
            out[i, j] = acc
    return out


@numba.njit(cache=True)
def _s2_point(Gs, W1i, W2i, K):
    p, m = Gs.shape
    Kinf = _mm(_mm(W1i, K), W2i)
    IL = _mm(Gs, Kinf)
    for i in range(p):
        IL[i, i] += 1.0
    S = _inv_small(IL)
    KS = _mm(Kinf, S)
    A1 = np.zeros((p, p), np.complex128)
    for i in range(p):
        for j in range(p):
            acc = 0j
            for q in range(m):
                acc += Gs[i, q] * np.conj(Gs[j, q])
            A1[i, j] = acc
        A1[i, i] += 1.0
    A2 = _gram(S) + _gram(KS)
    return _lam_max_small(_mm(A1, A2))


@numba.njit(cache=True)
def _modal22(s, lam, Cv, Bv, D):
    a, b, c, d = D[0, 0], D[0, 1], D[1, 0], D[1, 1]
    for k in range(lam.shape[0]):
        r = 1.0 / (s - lam[k])
        c0, c1 = Cv[0, k] * r, Cv[1, k] * r
        b0, b1 = Bv[k, 0], Bv[k, 1]
        a += c0 * b0
        b += c0 * b1
        c += c1 * b0
        d += c1 * b1
    return a, b, c, d


@numba.njit(cache=True)
def _s2_22(g, w1, w2, k):
    # the 2 x 2 case of _s2_point in scalars: no allocation in the innermost loop
    g0, g1, g2, g3 = g
    # X = W1i K, Kinf = X W2i
    x0 = w1[0] * k[0] + w1[1] * k[2]
    x1 = w1[0] * k[1] + w1[1] * k[3]
    x2 = w1[2] * k[0] + w1[3] * k[2]
    x3 = w1[2] * k[1] + w1[3] * k[3]
    q0 = x0 * w2[0] + x1 * w2[2]
    q1 = x0 * w2[1] + x1 * w2[3]
    q2 = x2 * w2[0] + x3 * w2[2]
    q3 = x2 * w2[1] + x3 * w2[3]
    l0 = 1.0 + g0 * q0 + g1 * q2
    l1 = g0 * q1 + g1 * q3
    l2 = g2 * q0 + g3 * q2
    l3 = 1.0 + g2 * q1 + g3 * q3
    det = l0 * l3 - l1 * l2
    s0, s1, s2, s3 = l3 / det, -l1 / det, -l2 / det, l0 / det
    t0 = q0 * s0 + q1 * s2
    t1 = q0 * s1 + q1 * s3
    t2 = q2 * s0 + q3 * s2
    t3 = q2 * s1 + q3 * s3
    # A1 = I + G G^H (Hermitian), A2 = S^H S + T^H T (Hermitian)
    a00 = 1.0 + abs(g0) ** 2 + abs(g1) ** 2
    a11 = 1.0 + abs(g2) ** 2 + abs(g3) ** 2
    a01 = g0 * np.conj(g2) + g1 * np.conj(g3)
    b00 = abs(s0) ** 2 + abs(s2) ** 2 + abs(t0) ** 2 + abs(t2) ** 2
    b11 = abs(s1) ** 2 + abs(s3) ** 2 + abs(t1) ** 2 + abs(t3) ** 2
    b01 = (np.conj(s0) * s1 + np.conj(s2) * s3 + np.conj(t0) * t1 + np.conj(t2) * t3)
    # M = A1 A2; trace and determinant
    tr = (a00 * b00 + a11 * b11 + 2.0 * (a01 * np.conj(b01)).real)
    dt = (a00 * a11 - abs(a01) ** 2) * (b00 * b11 - abs(b01) ** 2)
    disc = tr * tr - 4.0 * dt
    return 0.5 * (tr + np.sqrt(max(disc, 0.0)))


@numba.njit(cache=True)
def _sys_eval(s, sd):
    """Fixed system at ``s``: modal sum, or a Hessenberg solve when not diagonalizable."""
    if sd[0] == 0:
        return _modal_eval(s, sd[1], sd[2], sd[3], sd[4])
    H, Bh, Ch = sd[5], sd[6], sd[7]
    n = H.shape[0]
    M = -H.astype(np.complex128)
    for i in range(n):
        M[i, i] += s
    return _mm(Ch, np.linalg.solve(M, Bh)) + sd[4]


@numba.njit(cache=True)
def _sys_eval22(s, sd):
    if sd[0] == 0:
        return _modal22(s, sd[1], sd[2], sd[3], sd[4])
    M = _sys_eval(s, sd)
    return M[0, 0], M[0, 1], M[1, 0], M[1, 1]


@numba.njit(cache=True)
def _s2_at(w, gs, w1, w2, mu, Ckv, Bkv, Dk):
    s = 1j * w
    if gs[4].shape[0] == 2 and gs[4].shape[1] == 2:
        return _s2_22(_sys_eval22(s, gs), _sys_eval22(s, w1), _sys_eval22(s, w2),
                      _modal22(s, mu, Ckv, Bkv, Dk))
    return _s2_point(_sys_eval(s, gs), _sys_eval(s, w1), _sys_eval(s, w2),
                     _modal_eval(s, mu, Ckv, Bkv, Dk))


@numba.njit(cache=True)
def _brent_peak(a, b, x, fx0, maxiter, gs, w1, w2, mu, Ckv, Bkv, Dk):
    """Brent's parabolic/golden search for the peak in log-frequency ``(a, b)`` around the
    sample ``x`` (value ``fx0`` known). Returns the largest value seen."""
    cg = 0.3819660112501051
    best = fx0
    fx = -fx0
    w = v = x
    fw = fv = fx
    d = 0.0
    e = 0.0
    for _ in range(maxiter):
        xm = 0.5 * (a + b)
        tol1 = 1e-5 * abs(x) + 1e-6
        tol2 = 2.0 * tol1
        if abs(x - xm) <= tol2 - 0.5 * (b - a):
            break
        golden = True
        if abs(e) > tol1:
            r = (x - w) * (fx - fv)
            q = (x - v) * (fx - fw)
            p = (x - v) * q - (x - w) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = abs(q)
            etemp = e
            e = d
            if not (abs(p) >= abs(0.5 * q * etemp) or p <= q * (a - x) or p >= q * (b - x)):
                d = p / q
                u = x + d
                if u - a < tol2 or b - u < tol2:
                    d = tol1 if xm >= x else -tol1
                golden = False
        if golden:
            e = (a - x) if x >= xm else (b - x)
            d = cg * e
        u = x + (d if abs(d) >= tol1 else (tol1 if d > 0 else -tol1))
        fu = -_s2_at(np.exp(u), gs, w1, w2, mu, Ckv, Bkv, Dk)
        best = max(best, -fu)
        if fu <= fx:
            if u >= x:
                a = x
            else:
                b = x
            v, w, x = w, x, u
            fv, fw, fx = fw, fx, fu
        else:
            if u < x:
                a = u
            else:
                b = u
            if fu <= fw or w == x:
                v, w = w, u
                fv, fw = fw, fu
            elif fu <= fv or v == x or v == w:
                v = u
                fv = fu
    return best


@numba.njit(cache=True)
def _estimate_kernel(w_grid, Gs_g, W1_g, W2_g, gs, w1, w2, MU, CKV, BKV, DK, WP, w_lo, w_hi,
                     n_golden, n_peaks, peak_ratio):
    n = MU.shape[0]
    F = w_grid.shape[0]
    npole = WP.shape[1]
    out = np.empty(n)
    ws = np.empty(F + npole)
    vs = np.empty(F + npole)
    sep = np.log(3.0)
    for i in range(n):
        mu, Ckv, Bkv, Dk = MU[i], CKV[i], BKV[i], DK[i]
        two = Gs_g.shape[1] == 2 and Gs_g.shape[2] == 2
        for f in range(F):
            ws[f] = w_grid[f]
            if two:
                G, A, B = Gs_g[f], W1_g[f], W2_g[f]
                vs[f] = _s2_22((G[0, 0], G[0, 1], G[1, 0], G[1, 1]),
                               (A[0, 0], A[0, 1], A[1, 0], A[1, 1]),
                               (B[0, 0], B[0, 1], B[1, 0], B[1, 1]),
                               _modal22(1j * w_grid[f], mu, Ckv, Bkv, Dk))
            else:
                K = _modal_eval(1j * w_grid[f], mu, Ckv, Bkv, Dk)
                vs[f] = _s2_point(Gs_g[f], W1_g[f], W2_g[f], K)
        for f in range(npole):
            ws[F + f] = WP[i, f]
            vs[F + f] = _s2_at(WP[i, f], gs, w1, w2, mu, Ckv, Bkv, Dk)
        order = np.argsort(ws)
        wsort = ws[order]
        vsort = vs[order]
        best = np.max(vsort)
        # refine the n_peaks highest local maxima: when the optimizer equalizes two peaks,
        # refining only the higher sample would under-read the other one
        cand = np.empty(n_peaks, np.int64)
        cval = np.full(n_peaks, -1.0)
        N = F + npole
        for q in range(N):
            v = vsort[q]
            if (q > 0 and vsort[q - 1] > v) or (q < N - 1 and vsort[q + 1] > v):
                continue
            if v < peak_ratio * best:
                continue
            # one candidate per region: a flat plateau gives many numerically-local maxima
            close = -1
            for r in range(n_peaks):
                if cval[r] >= 0 and abs(np.log(wsort[q] / wsort[cand[r]])) < sep:
                    close = r
                    break
            if close >= 0:
                if v <= cval[close]:
                    continue
                for t in range(close, n_peaks - 1):
                    cval[t] = cval[t + 1]
                    cand[t] = cand[t + 1]
                cval[n_peaks - 1] = -1.0
            for r in range(n_peaks):
                if v > cval[r]:
                    for t in range(n_peaks - 1, r, -1):
                        cval[t] = cval[t - 1]
                        cand[t] = cand[t - 1]
                    cval[r] = v
                    cand[r] = q
                    break
        for r in range(n_peaks):
            if cval[r] < 0:
                break
            kbest = cand[r]
            if kbest == 0 or kbest == N - 1:
                # rising towards w -> 0 or w -> inf: the end samples are the limits already
                continue
            wk = wsort[kbest]
            a = np.log(w_lo)
            for q in range(kbest - 1, -1, -1):
                if wsort[q] < wk * (1 - 1e-9):
                    a = np.log(wsort[q])
                    break
            b = np.log(w_hi)
            for q in range(kbest + 1, N):
                if wsort[q] > wk * (1 + 1e-9):
                    b = np.log(wsort[q])
                    break
            best = max(best, _brent_peak(a, b, np.log(wk), cval[r], n_golden, gs, w1, w2,
                                         mu, Ckv, Bkv, Dk))
        # s = infinity: T_zw(inf) from the feedthrough terms alone, exactly
        if two:
            G, A, B = gs[4], w1[4], w2[4]
            vinf = _s2_22((G[0, 0], G[0, 1], G[1, 0], G[1, 1]),
                          (A[0, 0], A[0, 1], A[1, 0], A[1, 1]),
                          (B[0, 0], B[0, 1], B[1, 0], B[1, 1]),
                          (Dk[0, 0], Dk[0, 1], Dk[1, 0], Dk[1, 1]))
        else:
            vinf = _s2_point(gs[4], w1[4], w2[4], Dk)
        out[i] = max(best, vinf)
    return out


# --------------------------------------------------------------------------- batched cost

class _Modal:
    """Frequency response of a fixed LTI system at arbitrary points, vectorized.

    Modal form ``D + sum_k r_k l_k / (s - lambda_k)`` when the eigenvectors are well
    conditioned (the usual case after balancing), a batched Hessenberg solve otherwise.
    """

    def __init__(self, A, B, C, D):
        self.D = D.astype(complex)
        self.n = A.shape[0]
        if self.n == 0:
            self.mode = "static"
            return
        lam, V = np.linalg.eig(A)
        if np.linalg.cond(V) < 1e8:
            self.mode = "modal"
            self.lam = lam
            self.Cv = C @ V
            self.Bv = np.linalg.solve(V, B.astype(complex))
        else:
            self.mode = "hess"
            H, Q = sla.hessenberg(A, calc_q=True)
            self.H, self.Bh, self.Ch = H, Q.T @ B, C @ Q

    def data(self):
        """``(mode, lam, Cv, Bv, D, H, Bh, Ch)`` for the numba kernel (mode 0 modal/static,
        1 Hessenberg); the unused half holds empty arrays of the right types."""
        p, m = self.D.shape
        e1, e2 = np.zeros(0, complex), np.zeros((0, 0), complex)
        if self.mode == "static":
            return (0, e1, np.zeros((p, 0), complex), np.zeros((0, m), complex), self.D,
                    e2, e2, e2)
        if self.mode == "modal":
            return (0, self.lam.astype(complex), self.Cv.astype(complex), self.Bv, self.D,
                    e2, e2, e2)
        return (1, e1, np.zeros((p, 0), complex), np.zeros((0, m), complex), self.D,
                self.H.astype(complex), self.Bh.astype(complex), self.Ch.astype(complex))

    def __call__(self, s: np.ndarray) -> np.ndarray:
        shape = s.shape
        if self.mode == "static":
            return np.broadcast_to(self.D, (*shape, *self.D.shape)).copy()
        if self.mode == "modal":
            r = 1.0 / (s[..., None] - self.lam)
            return np.einsum("...k,pk,km->...pm", r, self.Cv, self.Bv) + self.D
        sf = s.reshape(-1)
        M = sf[:, None, None] * np.eye(self.n) - self.H
        X = np.linalg.solve(M, np.broadcast_to(self.Bh.astype(complex), (sf.size,
                                                                          *self.Bh.shape)))
        return (self.Ch @ X + self.D).reshape(*shape, *self.D.shape)


def _lam_max_psd_product(A1, A2):
    """Largest eigenvalue of ``A1 A2`` for Hermitian PSD ``A1, A2`` (real, >= 0)."""
    p = A1.shape[-1]
    if p == 1:
        return (A1[..., 0, 0] * A2[..., 0, 0]).real
    M = A1 @ A2
    if p == 2:
        tr = (M[..., 0, 0] + M[..., 1, 1]).real
        det = (M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0]).real
        return 0.5 * (tr + np.sqrt(np.maximum(tr * tr - 4.0 * det, 0.0)))
    return np.max(np.linalg.eigvals(M).real, axis=-1)


class ShapedLoopCost:
    """Batched margin of fixed-structure controllers in the shaped loop (seed 000 eq. (12)).

    ``cost(P)`` returns ``-eps`` for stable particles and ``log1p(alpha)`` (alpha the
    closed-loop spectral abscissa in units of the plant's bandwidth) for unstable ones.
    ``eps_estimate`` gives the refined estimate, ``eps_exact`` the AB13DD value.

    Parameters
    ----------
    G, W1, W2 : plant and weights (continuous)
    structure : Structure
    n_grid : int
        Log-spaced frequencies of the fixed grid, to which each particle's pole
        frequencies are added.
    refine_iter : int
        At most this many Brent (parabolic / golden) steps on each refined peak; it
        usually stops after 5-10 at a relative frequency tolerance of 1e-7.
    n_peaks : int
        How many of the highest local maxima of the samples are refined (one per region
        a factor 3 wide in frequency), so equalized peaks are all read accurately.

    Notes
    -----
    Samples: the fixed grid (from far below the plant's slowest mode, to catch a peak at
    w = 0, to far above its fastest), each particle's damped and natural closed-loop pole
    frequencies, and ``s = inf`` exactly (feedthrough terms). Fixed systems (Gs, W1^-1,
    W2^-1) are evaluated in modal form, or by a Hessenberg solve when their eigenvectors
    are ill conditioned (repeated poles). The estimate is a lower bound on the norm, so
    ``eps_estimate >= eps_exact``; tests check it is tight to about 1e-6.
    """

    def __init__(self, G: ct.LTI | ArrayLike, W1: ct.LTI | ArrayLike | None,
                 W2: ct.LTI | ArrayLike | None, structure: Structure, *, n_grid: int = 48,
                 refine_iter: int = 30, n_peaks: int = 4) -> None:
        G = _ss(G, "G")
        p, m = G.noutputs, G.ninputs
        if (structure.n_out, structure.n_in) != (m, p):
            raise ValueError(f"structure: expected a {m}x{p} controller for a {p}x{m} plant, "
                             f"got {structure.n_out}x{structure.n_in}")
        A, B, C, D, dt = ss_data(G)
        if dt:
            raise ValueError("G: expected a continuous-time plant")
        self.structure = structure
        self.p, self.m = p, m
        self.Ag, self.Bg, self.Cg, _ = balance(A, B, C)
        self.Dg = D
        self.W1 = _ss(W1, "W1") if W1 is not None else ct.ss([], [], [], np.eye(m))
        self.W2 = _ss(W2, "W2") if W2 is not None else ct.ss([], [], [], np.eye(p))
        self.Gs = shape_plant(G, self.W1, self.W2)
        self.W1inv = _minreal(_inverse(self.W1, "W1"))
        self.W2inv = _minreal(_inverse(self.W2, "W2"))
        for name, W in (("W1", self.W1), ("W2", self.W2), ("W1^-1", self.W1inv),
                        ("W2^-1", self.W2inv)):
            Aw = ss_data(W)[0]
            if Aw.size and np.max(np.linalg.eigvals(Aw).real) >= 0:
                raise ValueError(f"{name}: must be stable (W1, W2 stable and minimum phase)")
        self._gs = _Modal(*ss_data(self.Gs)[:4])
        self._w1i = _Modal(*ss_data(self.W1inv)[:4])
        self._w2i = _Modal(*ss_data(self.W2inv)[:4])
        w = default_grid(ct.ss(self.Ag, self.Bg, self.Cg, self.Dg), 200)
        self._w_lo, self._w_hi = w[0] / 100, w[-1] * 100
        # the band ends are samples too: the peak can sit at very low or very high frequency
        # (a peak at w = 0 is approached from far below the band: the shaped plant may have
        # poles at the origin, so the limit itself is not evaluated)
        self.w_grid = np.concatenate([self._w_lo * np.array([1e-6, 1e-4, 1e-2, 1.0]),
                                      np.logspace(np.log10(w[0]), np.log10(w[-1]), n_grid),
                                      [self._w_hi]])
        self.bandwidth = float(np.max(np.abs(np.linalg.eigvals(self.Ag)))) if A.size else 1.0
        self.refine_iter = check_positive_int("refine_iter", refine_iter)
        self.n_peaks = check_positive_int("n_peaks", n_peaks)
        sg = 1j * self.w_grid
        self._grid = self._fixed(sg[None, :])
        self._grid_k = tuple(np.ascontiguousarray(g[0]) for g in self._grid[:3])
        modal = (self._gs, self._w1i, self._w2i)
        self._kernel = tuple(md.data() for md in modal)
        self.n_exact = 0

    # -- frequency-domain pieces -------------------------------------------------------
    def _fixed(self, s):
        Gs = self._gs(s)
        W1i, W2i = self._w1i(s), self._w2i(s)
        A1 = np.eye(self.p) + Gs @ np.conj(np.swapaxes(Gs, -1, -2))
        return Gs, W1i, W2i, A1

    def _sigma2(self, P, s, fixed=None):
        """``sigma_max(T_zw(s))^2`` for particles ``P`` at points ``s`` of shape (n, F)."""
        Gs, W1i, W2i, A1 = self._fixed(s) if fixed is None else fixed
        K = self.structure.freqresp(P, s)
        Kinf = W1i @ K @ W2i
        S = np.linalg.inv(np.eye(self.p) + Gs @ Kinf)
        KS = Kinf @ S
        A2 = np.conj(np.swapaxes(S, -1, -2)) @ S + np.conj(np.swapaxes(KS, -1, -2)) @ KS
        return _lam_max_psd_product(A1, A2)

    def _sigma2_inf(self, P):
        Dk = self.structure.ss_batch(P)[3].astype(complex)
        Gs, W1i, W2i = (md.D[None] for md in (self._gs, self._w1i, self._w2i))
        Kinf = W1i @ Dk @ W2i
        S = np.linalg.inv(np.eye(self.p) + Gs @ Kinf)
        KS = Kinf @ S
        A1 = np.eye(self.p) + Gs @ np.conj(np.swapaxes(Gs, -1, -2))
        A2 = np.conj(np.swapaxes(S, -1, -2)) @ S + np.conj(np.swapaxes(KS, -1, -2)) @ KS
        return _lam_max_psd_product(np.broadcast_to(A1, A2.shape), A2)

    def closed_loop_poles(self, P: np.ndarray) -> np.ndarray:
        """Eigenvalues of the loop (G, K(p)), negative feedback, shape ``(n, ng + nk)``."""
        Ak, Bk, Ck, Dk = self.structure.ss_batch(P)
        Ag, Bg, Cg, Dg = self.Ag, self.Bg, self.Cg, self.Dg
        n = Ak.shape[0]
        if np.any(Dg):
            E = np.linalg.inv(np.eye(self.p) + Dg @ Dk)
            ECg, EDgCk = E @ Cg, E @ Dg @ Ck
        else:
            ECg, EDgCk = np.broadcast_to(Cg, (n, *Cg.shape)), np.zeros((n, self.p, Ak.shape[1]))
        top = np.concatenate([Ag - Bg @ Dk @ ECg, -Bg @ (Ck - Dk @ EDgCk)], axis=2)
        bot = np.concatenate([Bk @ ECg, Ak - Bk @ EDgCk], axis=2)
        return np.linalg.eigvals(np.concatenate([top, bot], axis=1))

    def _pole_frequencies(self, ev):
        # resonance frequencies: damped (Im > 0) and natural (|lambda|, for the conjugate)
        wp = np.where(ev.imag > 0, ev.imag, np.abs(ev))
        wp = np.where(ev.imag != 0, wp, self.w_grid[0])
        return np.clip(wp, self._w_lo, self._w_hi)


    def eps_estimate(self, P: ArrayLike, poles: np.ndarray | None = None) -> np.ndarray:
        """Refined lower bound on ``||T_zw||`` turned into eps (an upper bound) per particle.

        Unstable particles get 0.
        """
        P = np.atleast_2d(np.asarray(P, dtype=float))
        n = P.shape[0]
        poles = self.closed_loop_poles(P) if poles is None else poles
        stable = np.all(poles.real < 0, axis=1)
        eps = np.zeros(n)
        if not stable.any():
            return eps
        Ps, ev = P[stable], poles[stable]
        wp = self._pole_frequencies(ev)
        km = self.structure.modal_batch(Ps) if self._kernel is not None else None
        if km is not None:
            Gs_g, W1_g, W2_g = self._grid_k
            best = _estimate_kernel(self.w_grid, Gs_g, W1_g, W2_g, *self._kernel, *km, wp,
                                    self._w_lo, self._w_hi, self.refine_iter, self.n_peaks,
                                    0.9)
        else:
            # s = infinity: T_zw(inf) from the feedthrough terms alone, exactly
            best = np.maximum(self._estimate_numpy(Ps, wp), self._sigma2_inf(Ps))
        eps[stable] = 1.0 / np.sqrt(np.maximum(best, 1.0))
        return eps

    def _estimate_numpy(self, Ps, wp):
        ns = Ps.shape[0]
        g2 = self._sigma2(Ps, np.broadcast_to(1j * self.w_grid, (ns, self.w_grid.size)),
                          fixed=self._grid)
        gp = self._sigma2(Ps, 1j * wp)
        W = np.concatenate([np.broadcast_to(self.w_grid, (ns, self.w_grid.size)), wp], axis=1)
        S2 = np.concatenate([g2, gp], axis=1)
        order = np.argsort(W, axis=1)
        W = np.take_along_axis(W, order, 1)
        S2 = np.take_along_axis(S2, order, 1)
        k = np.argmax(S2, axis=1)
        rows = np.arange(ns)
        best = S2[rows, k]
        wk = W[rows, k][:, None]
        cols = np.arange(W.shape[1])[None, :]
        below = np.where((W < wk * (1 - 1e-9)) & (cols < k[:, None]), W, 0.0)
        above = np.where((W > wk * (1 + 1e-9)) & (cols > k[:, None]), W, np.inf)
        lo = np.max(below, axis=1)
        hi = np.min(above, axis=1)
        lo = np.log(np.where(lo > 0, lo, self._w_lo))
        hi = np.log(np.where(np.isfinite(hi), hi, self._w_hi))
        return np.maximum(best, self._golden(Ps, lo, hi))

    def _golden(self, P, lo, hi):
        r = 0.5 * (np.sqrt(5.0) - 1.0)
        a, b = lo.copy(), hi.copy()
        c, d = b - r * (b - a), a + r * (b - a)
        fc = self._sigma2(P, 1j * np.exp(c)[:, None])[:, 0]
        fd = self._sigma2(P, 1j * np.exp(d)[:, None])[:, 0]
        best = np.maximum(fc, fd)
        for _ in range(self.refine_iter):
            left = fc > fd   # maximum is in [a, d]
            b = np.where(left, d, b)
            a = np.where(left, a, c)
            newc = np.where(left, b - r * (b - a), d)
            newd = np.where(left, c, a + r * (b - a))
            x = np.where(left, newc, newd)
            fx = self._sigma2(P, 1j * np.exp(x)[:, None])[:, 0]
            fd = np.where(left, fc, fx)
            fc = np.where(left, fx, fc)
            c, d = newc, newd
            best = np.maximum(best, fx)
        return best

    def kinf(self, p: ArrayLike) -> ct.StateSpace:
        """``Kinf = W1^-1 K(p) W2^-1`` (minimal) for one parameter vector."""
        K = self.structure.to_ss(p)
        return _minreal(ct.series(self.W2inv, K, self.W1inv))

    def eps_exact(self, p: ArrayLike) -> float:
        """Exact margin of one parameter vector (AB13DD on the balanced four-block)."""
        self.n_exact += 1
        P = np.atleast_2d(np.asarray(p, dtype=float))
        if not np.all(self.closed_loop_poles(P).real < 0):
            return 0.0
        T = four_block(self.Gs, self.kinf(P[0]))
        if not is_stable(balance(*ss_data(T)[:3])[0]):
            return 0.0
        g = hinf_norm(T)
        return float(1.0 / g) if np.isfinite(g) and g > 0 else 0.0

    def penalty(self, poles: np.ndarray) -> np.ndarray:
        alpha = np.max(poles.real, axis=1) / self.bandwidth
        return np.log1p(np.maximum(alpha, 0.0) * 1e3) + 1e-12

    def __call__(self, P: ArrayLike) -> np.ndarray:
        P = np.atleast_2d(np.asarray(P, dtype=float))
        poles = self.closed_loop_poles(P)
        eps = self.eps_estimate(P, poles)
        cost = -eps
        unstable = eps <= 0
        cost[unstable] = self.penalty(poles[unstable])
        return cost


# --------------------------------------------------------------------------- result

@dataclass(frozen=True)
class StructuredResult:
    """Outcome of :func:`loopsyn_structured`.

    Attributes
    ----------
    params : ndarray
        Best parameters (e.g. p1..p8 of seed 000 eq. (14)); negative feedback.
    eps : float
        Exact margin of ``K(params)`` in the shaped loop (AB13DD).
    K, Kinf : control.StateSpace
        Final controller ``K(params)`` and ``W1^-1 K W2^-1``.
    history : ndarray
        Exact best eps after the initial swarm and after every iteration (seed 000 Fig. 6).
    iterations, evaluations : int
        Swarm iterations; all margin evaluations (swarm, refinement and exact checks).
    seconds : float
    stages : dict
        eps contributed by each stage: ``init`` (best initial particle), ``swarm``,
        ``refine`` (local search on the swarm's best), each exact.
    """

    params: np.ndarray
    eps: float
    K: ct.StateSpace
    Kinf: ct.StateSpace
    history: np.ndarray
    iterations: int
    evaluations: int
    seconds: float
    stages: dict = field(default_factory=dict)
    seed: int | None = None
    names: tuple[str, ...] = ()
    feedback: str = FEEDBACK
    exact_checks: int = 0

    def __iter__(self) -> Iterator[np.ndarray | float]:
        return iter((self.params, self.eps))

    def summary(self) -> str:
        lines = [f"fixed-structure loop shaping: eps = {self.eps:.6g} (exact)",
                 f"  iterations {self.iterations}, evaluations {self.evaluations} "
                 f"({self.exact_checks} exact), {self.seconds:.2f} s, seed {self.seed}",
                 "  stages: " + ", ".join(f"{k} {v:.4f}" for k, v in self.stages.items())]
        lines += [f"  {n} = {v:.6g}" for n, v in zip(self.names, self.params, strict=True)]
        lines.append(f"  ({self.feedback} feedback)")
        return "\n".join(lines)

    def plot(self, ax: Axes | None = None, label: str | None = None) -> Figure:
        """Best eps versus iteration (seed 000 Fig. 6)."""
        import matplotlib.pyplot as plt

        if ax is None:
            fig, ax = plt.subplots(figsize=(6, 3.5))
        else:
            fig = ax.figure
        ax.plot(np.arange(len(self.history)), self.history, label=label)
        ax.set_xlabel("iteration")
        ax.set_ylabel("stability margin eps")
        ax.grid(True, alpha=0.3)
        if label:
            ax.legend()
        return fig


# --------------------------------------------------------------------------- design

def _nelder_mead(x0, f0, lo, hi, step=0.05):
    """Bounded Nelder-Mead as a generator: yields points to evaluate, receives their costs.

    Adaptive coefficients (Gao & Han 2012); vertices projected on the box. Written as a
    generator so that several searches advance in lockstep and share one batched call.
    Returns (by StopIteration) when the simplex has collapsed.
    """
    d = x0.size
    alpha, beta, gamma, delta = 1.0, 1.0 + 2.0 / d, 0.75 - 0.5 / d, 1.0 - 1.0 / d
    span = hi - lo
    X = np.empty((d + 1, d))
    X[0] = x0
    for i in range(d):
        y = x0.copy()
        h = step * abs(x0[i]) if x0[i] != 0 else 2.5e-4 * span[i]
        h = max(h, 1e-6 * span[i])
        y[i] = y[i] + h if y[i] + h <= hi[i] else y[i] - h
        X[i + 1] = y
    F = np.empty(d + 1)
    F[0] = f0
    for i in range(1, d + 1):
        F[i] = yield X[i]
    while True:
        order = np.argsort(F, kind="stable")
        X, F = X[order], F[order]
        if np.max(np.abs(X[1:] - X[0]) / span) < 1e-9 or F[-1] - F[0] <= 1e-12 * abs(F[0]):
            return
        c = X[:-1].mean(axis=0)
        xr = np.clip(c + alpha * (c - X[-1]), lo, hi)
        fr = yield xr
        if fr < F[0]:
            xe = np.clip(c + beta * (xr - c), lo, hi)
            fe = yield xe
            X[-1], F[-1] = (xe, fe) if fe < fr else (xr, fr)
        elif fr < F[-2]:
            X[-1], F[-1] = xr, fr
        else:
            outside = fr < F[-1]
            xc = np.clip(c + gamma * ((xr if outside else X[-1]) - c), lo, hi)
            fc = yield xc
            if fc < (fr if outside else F[-1]):
                X[-1], F[-1] = xc, fc
            else:
                for i in range(1, d + 1):
                    X[i] = X[0] + delta * (X[i] - X[0])
                    F[i] = yield X[i]


def _local_search(cost, starts, fstarts, bounds, budget):
    """Nelder-Mead from several starts in lockstep, restarted on collapse, with halving.

    Every round asks each live search for its next point and evaluates them all in one
    batched call. After each quarter of the budget the worse half of the searches is
    dropped (successive halving), so the budget flows to the most promising basins.
    """
    lo, hi = bounds[:, 0], bounds[:, 1]
    k = len(starts)
    best_x = [np.asarray(s, float).copy() for s in starts]
    best_f = [float(f) for f in fstarts]
    gens = [_nelder_mead(best_x[i], best_f[i], lo, hi) for i in range(k)]
    pending = [next(g) for g in gens]
    live = list(range(k))
    used = 0
    checkpoints = [budget * q // 4 for q in (1, 2, 3)]
    while live and used + len(live) <= budget:
        Y = np.array([pending[i] for i in live])
        fy = cost(Y)
        used += len(live)
        for i, y, f in zip(live, Y, fy, strict=True):
            if f < best_f[i]:
                best_x[i], best_f[i] = y.copy(), float(f)
            try:
                pending[i] = gens[i].send(float(f))
            except StopIteration:
                # collapsed: restart around the best point with a fresh simplex
                gens[i] = _nelder_mead(best_x[i], best_f[i], lo, hi)
                pending[i] = next(gens[i])
        if checkpoints and used >= checkpoints[0] and len(live) > 1:
            checkpoints.pop(0)
            live = sorted(live, key=lambda i: best_f[i])[: max(1, len(live) // 2)]
    j = int(np.argmin(best_f))
    return best_x[j], best_f[j], used


def loopsyn_structured(
    G: ct.LTI | ArrayLike,
    W1: ct.LTI | ArrayLike | None = None,
    W2: ct.LTI | ArrayLike | None = None,
    structure: Structure | None = None,
    bounds: Any = None,
    *,
    n_particles: int = 500,
    max_iter: int = 100,
    c: float = 2.1,
    inertia: tuple[float, float] = (0.9, 0.6),
    v_max: float = 0.2,
    v_min: float = 0.0,
    max_evaluations: int | None = 50_000,
    init: Any = "auto",
    refine: bool = True,
    refine_fraction: float = 0.5,
    n_starts: int = 12,
    norm: str = "refined",
    seed: int | None = None,
    progress: bool | int = False,
) -> StructuredResult:
    """Fixed-structure H-infinity loop shaping by PSO (seed 000 sec. III.B, eqs. (7)-(12)).

    Parameters
    ----------
    G : continuous control system
        The plant (any units).
    W1, W2 : control systems or matrices, optional
        Loop-shaping weights (stable, minimum phase, biproper); default identity.
    structure : Structure, default MIMOPI for the plant's size (seed 000 eq. (14))
    bounds : (n_params, 2), default ``[-60, 60]`` for every parameter (seed 000 Table 1)
    n_particles, max_iter, c, inertia, v_max, v_min :
        Swarm options, defaults from seed 000 Table 1 (500 particles, 100 iterations,
        c1 = c2 = 2.1, inertia 0.9 -> 0.6, speed 0 .. 0.2 of the range).
    max_evaluations : int or None, default 50_000
        Total budget of margin evaluations (swarm + refinement + exact checks); the swarm's
        iterations are cut so that this holds (``None``: ``max_iter`` decides and the local
        search gets ``refine_fraction / (1 - refine_fraction)`` times the swarm's count).
    init : "auto", None or array (k, n_params)
        "auto" seeds the swarm with the structure's least-squares fit to the full-order
        loop-shaping controller (:func:`servotune.robust.ncf.ncfsyn`) over several bands.
    refine : bool
        After the swarm, Nelder-Mead searches from the ``n_starts`` best distinct particles
        seen, in lockstep (one batched call per round) with successive halving, on the
        refined estimate; the winner is checked exactly.
    refine_fraction : float, default 0.5
        Share of ``max_evaluations`` kept for the local search.
    n_starts : int, default 12
        Local searches started (successive halving keeps the better half at each quarter
        of their budget).
    norm : "refined" or "exact"
        The swarm's per-particle estimate: refined grid (fast, see module docstring) or
        AB13DD per stable particle (about 20x slower). The reported eps is exact either way.
    seed : int, optional
        Same seed, same result.
    progress : bool or int
        Print the swarm's progress (see :func:`servotune.optim.pso.minimize`).

    Notes
    -----
    Seed 000 eq. (12) maximizes ``eps = 1/||T_zw||``; the swarm minimizes ``-eps`` (stable)
    or the graded instability penalty. On the EHS stand-in with the seed's weights and
    bounds, 10 seeds give eps best 0.3157, median 0.3144 (README); a 900,000-evaluation
    differential evolution reaches 0.3160.

    Examples
    --------
    >>> from servotune.models.hydraulic import ehs_plant, ehs_weights
    >>> G = ehs_plant(); W1, W2 = ehs_weights()
    >>> r = loopsyn_structured(G, W1, W2, MIMOPI(), n_particles=40, max_evaluations=2000,
    ...                        seed=1)
    >>> bool(r.eps > 0.2 and r.evaluations <= 2000)
    True

    Returns
    -------
    StructuredResult
        Negative-feedback parameters; unpacks as ``params, eps``.
    """
    G = _ss(G, "G")
    structure = MIMOPI(G.ninputs, G.noutputs) if structure is None else structure
    if not isinstance(structure, Structure):
        raise TypeError("structure: expected a servotune.robust.structured.Structure")
    d = structure.n_params
    if bounds is not None and np.ndim(bounds) == 2 and np.shape(bounds)[0] != d:
        raise ValueError(f"bounds: expected {d} rows for {d} parameters, got "
                         f"{np.shape(bounds)[0]}")
    bounds = as_bounds([(-60.0, 60.0)] * d if bounds is None else bounds, structure.names)
    n_particles = check_positive_int("n_particles", n_particles, minimum=2)
    max_iter = check_positive_int("max_iter", max_iter)
    if norm not in ("refined", "exact"):
        raise ValueError(f"norm: expected 'refined' or 'exact', got {norm!r}")
    t0 = time.perf_counter()
    cost = ShapedLoopCost(G, W1, W2, structure)
    rng = np.random.default_rng(seed)

    init_rows = None
    if isinstance(init, str):
        if init != "auto":
            raise ValueError(f"init: expected 'auto', None or an array, got {init!r}")
        init_rows = _auto_init(G, cost, structure, bounds)
    elif init is not None:
        init_rows = np.atleast_2d(np.asarray(init, dtype=float))
        if init_rows.shape[1] != d:
            raise ValueError(f"init: expected rows of {d} parameters, got {init_rows.shape[1]}")
    if init_rows is not None and init_rows.shape[0] > n_particles:
        init_rows = init_rows[:n_particles]

    refine_fraction = check_nonneg_float("refine_fraction", refine_fraction)
    if refine and not 0 < refine_fraction < 1:
        raise ValueError(f"refine_fraction: expected a value in (0, 1), got {refine_fraction}")
    n_starts = check_positive_int("n_starts", n_starts)
    if max_evaluations is not None:
        max_evaluations = check_positive_int("max_evaluations", max_evaluations,
                                             minimum=2 * n_particles)
        share = refine_fraction if refine else 0.01
        swarm_budget = int(max_evaluations * (1.0 - share))
        max_iter = max(1, min(max_iter, swarm_budget // n_particles - 1))

    best = {"f": np.inf, "x": None}
    hist: list[float] = []
    archive = _Archive(bounds, size=max(4 * n_starts, 16))

    def swarm_cost(P):
        f = _swarm_cost(P)
        archive.add(P, f)
        if not hist:  # the initial swarm, before the first iteration's callback
            hist.append(-best["f"] if best["f"] < 0 else 0.0)
        return f

    def _swarm_cost(P):
        if norm == "exact":
            poles = cost.closed_loop_poles(P)
            f = np.array([-cost.eps_exact(p) for p in P])
            bad = f >= 0
            f[bad] = cost.penalty(poles[bad])
            k = int(np.argmin(f))
            if f[k] < best["f"]:
                best["f"], best["x"] = f[k], P[k].copy()
            return f
        f = cost(P)
        # exact re-evaluation of every particle that would become the best
        for k in np.argsort(f):
            if f[k] >= best["f"]:
                break
            f[k] = -cost.eps_exact(P[k]) if f[k] < 0 else f[k]
            if f[k] < best["f"]:
                best["f"], best["x"] = f[k], P[k].copy()
        return f

    def on_iter(state):
        hist.append(-best["f"] if best["f"] < 0 else 0.0)

    res = pso_minimize(swarm_cost, bounds, n_particles=n_particles, max_iter=max_iter, c1=c,
                       c2=c, inertia=inertia, v_max=v_max, v_min=v_min, init=init_rows,
                       seed=rng, callback=on_iter, progress=progress,
                       names=structure.names)
    evaluations = res.nfev
    init_eps = 0.0
    if init_rows is not None:
        init_eps = max(cost.eps_exact(r) for r in np.clip(init_rows, bounds[:, 0], bounds[:, 1]))
    x_sw = best["x"] if best["x"] is not None else res.x
    eps_sw = cost.eps_exact(x_sw)
    history = np.asarray(hist)
    x, eps = x_sw, eps_sw
    stages = {"init": init_eps, "swarm": eps_sw}
    if refine:
        starts, fstarts = archive.starts(n_starts, x_sw, -eps_sw)
        if max_evaluations is not None:
            budget = max_evaluations - evaluations - cost.n_exact - 2
        else:
            budget = int(res.nfev * refine_fraction / (1 - refine_fraction))
        if budget > len(starts) and eps_sw > 0:
            xr, fr, used = _local_search(cost, starts, fstarts, bounds, budget)
            evaluations += used
            eps_r = cost.eps_exact(xr)
            if eps_r > eps:
                x, eps = xr, eps_r
        stages["refine"] = eps
    evaluations += cost.n_exact
    return StructuredResult(params=np.asarray(x, float), eps=float(eps),
                            K=structure.to_ss(x), Kinf=cost.kinf(x), history=history,
                            iterations=res.nit, evaluations=int(evaluations),
                            seconds=time.perf_counter() - t0, stages=stages,
                            seed=seed, names=structure.names, exact_checks=cost.n_exact)


class _Archive:
    """The best distinct stable particles the swarm has seen (starts for the local search)."""

    def __init__(self, bounds, size: int, radius: float = 0.02):
        self.lo, self.span = bounds[:, 0], bounds[:, 1] - bounds[:, 0]
        self.size, self.radius = size, radius
        self.X = np.empty((0, bounds.shape[0]))
        self.F = np.empty(0)

    def add(self, P, f):
        ok = f < 0
        if not ok.any():
            return
        X = np.vstack([self.X, P[ok]])
        F = np.concatenate([self.F, f[ok]])
        order = np.argsort(F)
        keep: list[int] = []
        Z = (X - self.lo) / self.span
        for i in order:
            if all(np.linalg.norm(Z[i] - Z[j]) > self.radius for j in keep):
                keep.append(i)
                if len(keep) == self.size:
                    break
        self.X, self.F = X[keep], F[keep]

    def starts(self, k, x_best, f_best):
        X = np.vstack([x_best[None], self.X])
        F = np.concatenate([[f_best], self.F])
        Z = (X - self.lo) / self.span
        keep: list[int] = []
        for i in range(len(F)):
            if all(np.linalg.norm(Z[i] - Z[j]) > 5 * self.radius for j in keep):
                keep.append(i)
                if len(keep) == k:
                    break
        return X[keep], F[keep]


def _auto_init(G, cost: ShapedLoopCost, structure: Structure, bounds) -> np.ndarray | None:
    """Fits of the structure to the full-order controller over several frequency bands."""
    try:
        full = ncfsyn(G, cost.W1, cost.W2, factor=1.1)
    except ValueError:
        return None
    Ab = ss_data(cost.Gs)[0]
    ev = np.abs(np.linalg.eigvals(Ab))
    ev = ev[ev > 0]
    w_lo, w_hi = np.min(ev) / 10, np.max(ev) * 10
    rows = []
    # bands from the slowest mode (and 1, 2 decades higher) up to 30x the bottom .. 10x the
    # fastest mode. On the EHS, fits starting higher (about 1 rad/s) reach eps 0.21 but pull
    # the swarm into a poorer basin (10 seeds: best 0.3152, median 0.3116, against 0.3157
    # and 0.3144 with these), so they are not used.
    for bottom in (w_lo, w_lo * 10, w_lo * 100):
        for top in np.logspace(np.log10(bottom * 30), np.log10(w_hi), 6):
            if top <= bottom * 3:
                continue
            p = structure.fit(full.K, np.logspace(np.log10(bottom), np.log10(top), 60))
            if p is not None and np.all(np.isfinite(p)):
                rows.append(np.clip(p, bounds[:, 0], bounds[:, 1]))
    return np.array(rows) if rows else None
