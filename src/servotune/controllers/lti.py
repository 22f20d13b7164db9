"""A linear time-invariant controller in discrete state space, for any number of channels.

The runtime form of the H-infinity loop-shaping controllers of the EHS paper (the full-order
McFarlane-Glover controller, Appendix A, and the fixed-structure PI of eq. (14)): the same
object runs in ``sim.loop`` and in the HIL runner.

Discretization (documented choice): a continuous controller is discretized at its period
``dt`` by the bilinear (Tustin) rule by default, which maps the stable half-plane onto the
unit disc so a stable controller stays stable at any ``dt``; ``method="zoh"`` is the
zero-order-hold alternative. Each ``step`` computes the output from the current state and
error first (direct feedthrough included), then advances the state:
``u_k = Cd x_k + Dd e_k``, ``x_{k+1} = Ad x_k + Bd e_k``.

Feedback convention: ``feedback="negative"`` (default, servotune's) uses ``e = r - y``;
``feedback="positive"`` uses ``e = y - r`` (matrices written for ``u = K y``, as in the seed
and MATLAB's ``ncfsyn``).
"""

from __future__ import annotations

from typing import Any

import control as ct
import numpy as np
from numpy.typing import ArrayLike
from scipy.signal import cont2discrete

from servotune._checks import check_positive_float

__all__ = ["LTIController"]

_METHODS = {"tustin": "bilinear", "zoh": "zoh"}


def _mat(name: str, v: Any) -> np.ndarray:
    try:
        m = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a matrix of numbers") from None
    if m.ndim == 0:
        m = m.reshape(1, 1)
    elif m.ndim == 1:
        m = m.reshape(1, -1) if m.size else m.reshape(0, 0)
    if m.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D matrix, got {m.ndim} dimensions")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name}: non-finite entries")
    return m


class LTIController:
    """Discrete state-space controller ``u = K(z) e`` stepped at period ``dt``.

    Parameters
    ----------
    A, B, C, D : array_like
        Discrete-time matrices at period ``dt`` (use :meth:`from_continuous` or
        :meth:`from_system` for a continuous controller). ``D`` sets the sizes: ``m x p``
        for ``m`` commands and ``p`` measurements.
    dt : float
        Period in seconds.
    feedback : {"negative", "positive"}
        ``e = r - y`` or ``e = y - r``.
    method : str, optional
        How the matrices were obtained ("tustin", "zoh", or None if given discrete);
        recorded in :meth:`to_dict`.

    Examples
    --------
    >>> import control as ct
    >>> k = LTIController.from_system(ct.tf([2.0, 10.0], [1.0, 0.0]), dt=0.001)
    >>> round(k.step(1.0, 0.0), 6)
    2.005
    """

    def __init__(self, A: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike, dt: float, *,
                 feedback: str = "negative", method: str | None = None) -> None:
        self.dt = check_positive_float("dt", dt)
        D = _mat("D", D)
        m, p = D.shape
        n = 0 if np.asarray(A).size == 0 else _mat("A", A).shape[0]
        try:
            A_, B_, C_ = (_mat("A", A), _mat("B", B), _mat("C", C)) if n else (None,) * 3
            A = A_.reshape(n, n) if n else np.zeros((0, 0))
            B = B_.reshape(n, p) if n else np.zeros((0, p))
            C = C_.reshape(m, n) if n else np.zeros((m, 0))
        except ValueError as e:
            if "reshape" not in str(e):
                raise
            raise ValueError(f"A, B, C: sizes A{A_.shape} B{B_.shape} C{C_.shape} do not fit "
                             f"D{D.shape}; expected A {n}x{n}, B {n}x{p}, C {m}x{n}") from None
        if A.shape != (n, n):
            raise ValueError(f"A: expected a square matrix, got {A.shape}")
        if feedback not in ("negative", "positive"):
            raise ValueError(f"feedback: expected 'negative' or 'positive', got {feedback!r}")
        self.A, self.B, self.C, self.D = A, B, C, D
        self.feedback = feedback
        self.method = method
        self.n_states, self.n_outputs, self.n_inputs = n, m, p
        self._sign = 1.0 if feedback == "negative" else -1.0
        self.x = np.zeros(n)

    # -- construction ------------------------------------------------------------------
    @classmethod
    def from_continuous(cls, A: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike,
                        dt: float, *, method: str = "tustin",
                        feedback: str = "negative") -> LTIController:
        """Discretize continuous matrices at ``dt`` (``method`` "tustin" or "zoh")."""
        dt = check_positive_float("dt", dt)
        if method not in _METHODS:
            raise ValueError(f"method: expected one of {sorted(_METHODS)}, got {method!r}")
        D = _mat("D", D)
        m, p = D.shape
        if np.asarray(A).size == 0:
            return cls([], [], [], D, dt, feedback=feedback, method=method)
        A, B, C = _mat("A", A), _mat("B", B), _mat("C", C)
        Ad, Bd, Cd, Dd, _ = cont2discrete((A, B.reshape(A.shape[0], p),
                                           C.reshape(m, A.shape[0]), D), dt,
                                          method=_METHODS[method])
        return cls(Ad, Bd, Cd, Dd, dt, feedback=feedback, method=method)

    @classmethod
    def from_system(cls, sys: ct.LTI, dt: float | None = None, *, method: str = "tustin",
                    feedback: str = "negative") -> LTIController:
        """From a python-control system: continuous ones are discretized at ``dt``;
        discrete ones are used as they are (``dt`` must then match or be None)."""
        if not isinstance(sys, ct.LTI):
            raise TypeError(f"sys: expected a python-control system, got {type(sys).__name__}")
        s = sys if isinstance(sys, ct.StateSpace) else ct.ss(sys)
        if s.dt not in (None, 0):
            if s.dt is True:
                raise ValueError("sys: discrete system without a sampling period")
            if dt is not None and abs(float(dt) - float(s.dt)) > 1e-12 * float(s.dt):
                raise ValueError(f"dt: {dt} differs from the discrete system's {s.dt}")
            return cls(s.A, s.B, s.C, s.D, float(s.dt), feedback=feedback)
        if dt is None:
            raise ValueError("dt: required to discretize a continuous controller")
        return cls.from_continuous(s.A, s.B, s.C, s.D, dt, method=method, feedback=feedback)

    # -- runtime -----------------------------------------------------------------------
    def reset(self) -> None:
        """Zero the state."""
        self.x = np.zeros(self.n_states)

    def step(self, r: ArrayLike, y: ArrayLike) -> float | np.ndarray:
        """One period: ``u_k = Cd x_k + Dd e_k``, then ``x_{k+1} = Ad x_k + Bd e_k``.

        ``r`` and ``y`` are scalars for a single-input controller, length-``p`` vectors
        otherwise; returns a float for a single-output controller, else an array.
        """
        e = self._sign * (np.asarray(r, dtype=float).reshape(-1)
                          - np.asarray(y, dtype=float).reshape(-1))
        if e.size != self.n_inputs:
            if e.size == 1:
                e = np.full(self.n_inputs, e[0])
            else:
                raise ValueError(f"r, y: expected {self.n_inputs} values, got {e.size}")
        if self.n_states:
            u = self.C @ self.x + self.D @ e
            self.x = self.A @ self.x + self.B @ e
        else:
            u = self.D @ e
        return float(u[0]) if self.n_outputs == 1 else u

    def bumpless_init(self, r: ArrayLike, y: ArrayLike, u: float) -> None:
        """Take over a running loop: choose the state so that ``C x + D e = u`` now.

        ``x`` is the least-squares (minimum-norm) solution, exact whenever ``u - D e`` is in
        the range of ``C`` (a PI's integrator state, for example); a controller without
        states cannot be initialised and only its ``D e`` acts.

        Parameters
        ----------
        r, y : float or array
            Reference and measurement of the tick before the takeover.
        u : float
            The command that was applied.
        """
        if not self.n_states:
            return
        e = self._sign * (np.asarray(r, dtype=float).reshape(-1)
                          - np.asarray(y, dtype=float).reshape(-1))
        if e.size != self.n_inputs:
            e = np.full(self.n_inputs, e[0])
        target = np.full(self.n_outputs, float(u)) - self.D @ e
        self.x = np.linalg.lstsq(self.C, target, rcond=None)[0]

    # -- files -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """``{"type": "lti", "A", "B", "C", "D", "dt", "feedback", "method"}`` (discrete)."""
        return {"type": "lti", "A": self.A.tolist(), "B": self.B.tolist(),
                "C": self.C.tolist(), "D": self.D.tolist(), "dt": self.dt,
                "feedback": self.feedback, "method": self.method}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LTIController:
        """Inverse of :meth:`to_dict`. With ``"domain": "continuous"`` the matrices are
        continuous and are discretized at ``dt`` by ``method`` (default "tustin")."""
        if not isinstance(d, dict):
            raise ValueError("controller: expected a JSON object")
        if d.get("type", "lti") != "lti":
            raise ValueError(f"controller: expected type 'lti', got {d.get('type')!r}")
        for key in ("D", "dt"):
            if key not in d:
                raise ValueError(f"controller: missing key {key!r}")
        A, B, C = d.get("A", []), d.get("B", []), d.get("C", [])
        feedback = d.get("feedback", "negative")
        if d.get("domain", "discrete") == "continuous":
            return cls.from_continuous(A, B, C, d["D"], d["dt"],
                                       method=d.get("method") or "tustin", feedback=feedback)
        if d.get("domain", "discrete") != "discrete":
            raise ValueError(f"controller: domain must be 'discrete' or 'continuous', got "
                             f"{d.get('domain')!r}")
        return cls(A, B, C, d["D"], d["dt"], feedback=feedback, method=d.get("method"))

    def to_system(self) -> ct.StateSpace:
        """The discrete python-control ``StateSpace`` (negative-feedback sign applied)."""
        return ct.ss(self.A, self.B, self._sign * self.C, self._sign * self.D, self.dt) \
            if self.n_states else ct.ss([], [], [], self._sign * self.D, self.dt)

    def __repr__(self) -> str:
        return (f"LTIController(states={self.n_states}, outputs={self.n_outputs}, "
                f"inputs={self.n_inputs}, dt={self.dt:g}, feedback={self.feedback!r}, "
                f"method={self.method!r})")
