"""The swarm's batched cost of fixed-structure loop shaping: stability by batched
eigenvalues, the margin estimate of :mod:`~servotune.robust.structured.kernels`, exact
checks by AB13DD (see :mod:`servotune.robust.structured`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import control as ct
import numpy as np
import scipy.linalg as sla

from servotune._checks import check_positive_int
from servotune.robust.hinf import balance, default_grid, hinf_norm, is_stable, ss_data
from servotune.robust.ncf import (
    _inverse,
    _minreal,
    _ss,
    four_block,
    shape_plant,
)
from servotune.robust.structured.kernels import estimate_kernel
from servotune.robust.structured.structures import Structure

if TYPE_CHECKING:

    from numpy.typing import ArrayLike

__all__ = ["ShapedLoopCost"]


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
    """Batched margin of fixed-structure controllers in the shaped loop (the EHS paper's eq. (12)).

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
            best = estimate_kernel(self.w_grid, Gs_g, W1_g, W2_g, *self._kernel, *km, wp,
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
