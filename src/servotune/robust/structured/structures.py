"""Controller structures ``K(p)`` for fixed-structure loop shaping: the MIMO PI of the EHS
paper eq. (14), decentralized PI, PID with derivative filter, lead-lag, any callable.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import control as ct
import numpy as np

from servotune._checks import check_nonneg_float, check_positive_int
from servotune.robust.hinf import freqresp
from servotune.robust.ncf import (
    _ss,
)

if TYPE_CHECKING:

    from numpy.typing import ArrayLike

__all__ = ["Structure", "MIMOPI", "DecentralizedPI", "PIDF", "LeadLag",
           "CallableStructure"]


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
    """Full MIMO PI with a common pole: ``K_ij = (a_ij s + b_ij) / (s + pole)`` (EHS eq. (14)).

    Parameters in the EHS paper's order, row by row: ``[a_11, b_11, a_12, b_12, ..., a_mp, b_mp]``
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
