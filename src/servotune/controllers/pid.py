"""Discrete PID and cascaded PID, the runtime laws of the pneumatic thesis (ch. 2.4-2.5, 5.6).

Both follow the Controller protocol (``controllers/base.py``): ``u = step(r, y)`` once per
period ``dt``; ``u`` is the valve command as a deviation from the valve's closed centre in
volts, ``y`` the measured position (cm on the rig; the thesis' identified models map volts to
sensor units directly).

Discretization (one rule everywhere: :mod:`servotune.controllers.discretization`)
---------------------------------------------------------------------------------
Parallel form, the pneumatic thesis' eq. (2.6), with set-point weights ``b`` (proportional) and
``c`` (derivative) and a first-order derivative filter of coefficient ``n`` (rad/s, as the
``N`` of Simulink's PID block, ``D(s) = kd n s / (s + n)``)::

    e_k   = r_k - y_k,   ep_k = b r_k - y_k,   ed_k = c r_k - y_k
    P_k   = kp ep_k
    D_k   = (D_{k-1} + kd n (ed_k - ed_{k-1})) / (1 + n dt)     backward Euler filter
          = kd (ed_k - ed_{k-1}) / dt                           n = None: pure difference
    I_k   = I_{k-1} + ki dt e_k                                 backward Euler integral
    u_k   = sat(P_k + I_k + D_k + bias)

so ``C(z) = kp + ki dt z/(z-1) + kd n (z-1) / ((1 + n dt) z - 1)`` from ``-y`` to ``u``.
On the first step after ``reset()`` the previous derivative input is taken equal to the
current one (no derivative kick at switch-on).

Anti-windup (with ``umin``/``umax`` set): ``"clamping"`` (default) lets the integrator move
in the direction of its increment only as far as the output stays inside the limits, and
never pushes it further out; the output is then exactly ``sat(P + I + D + bias)``, a
continuous, piecewise-affine function of ``y``, which keeps the algebraic loop of a plant
with direct feedthrough solvable exactly (``sim.loop``). ``"backcalc"`` adds
``kt dt (u_k - v_k)`` to the stored integrator after the output is formed (tracking gain
``kt`` in 1/s, default ``0.1/dt``), ``"none"`` integrates freely.
"""

from __future__ import annotations

import difflib
import math
from typing import Any

import control as ct
import numpy as np

from servotune._checks import check_finite_float, check_nonneg_float, check_positive_float
from servotune.controllers.discretization import (
    derivative_coeffs,
    derived_velocity,
    filter_code,
    integral_coeff,
    velocity_coeffs,
)

__all__ = ["PID", "CascadePID"]

_ANTIWINDUP = ("clamping", "backcalc", "none")
_DERIVATIVE = ("error", "measurement")


def _limit(name: str, value: Any) -> float | None:
    return None if value is None else check_finite_float(name, value)


#: the keys of a pid controller file (other keys are metadata: criterion, ms, source, ...)
PID_KEYS = ("type", "kp", "ki", "kd", "n", "dt", "umin", "umax", "b", "c", "derivative",
            "antiwindup", "kt", "bias")
#: the keys of a cascade controller file
CASCADE_KEYS = ("type", "outer", "inner", "dt", "velocity", "nv")


def _refuse_misspelt_keys(d: dict, known: tuple[str, ...], where: str) -> None:
    """Refuse a key that is almost a known one ("kP", "Ki", "umax ", "antiwindp").

    Controller files carry metadata keys that are ignored, so an unknown key alone is not an
    error; one that differs from a parameter only by case, spaces or a typo is, because it
    would be ignored and the parameter would silently keep its default.
    """
    for k in d:
        if not isinstance(k, str) or k in known:
            continue
        norm = k.strip().lower().replace("-", "_")
        near = [c for c in known if c == norm] or \
            difflib.get_close_matches(norm, known, n=1, cutoff=0.8)
        if near:
            raise ValueError(f"{where}: unknown key {k!r} (did you mean {near[0]!r}?)")


class _Discretized:
    """A PID attribute the cached discretization depends on: setting it recomputes that."""

    def __init__(self, slot: str, doc: str) -> None:
        self.slot = slot
        self.__doc__ = doc

    def __get__(self, obj: Any, owner: Any = None) -> Any:
        return self if obj is None else getattr(obj, self.slot)

    def __set__(self, obj: Any, value: Any) -> None:
        setattr(obj, self.slot, value)
        obj._discretize()


class PID:
    """Discrete parallel-form PID, the pneumatic thesis' eq. (2.6) (discretization: module doc).

    Parameters
    ----------
    kp, ki, kd : float
        Proportional, integral (1/s) and derivative (s) gains of ``kp + ki/s + kd s``.
    dt : float
        Control period in seconds (the pneumatic thesis: 1 ms).
    n : float or None
        Derivative filter coefficient in rad/s (``kd n s/(s + n)``); ``None`` (default) is
        the pure backward difference.
    b, c : float
        Set-point weights on the proportional and derivative terms (1 = act on the error).
    derivative : {"error", "measurement"}
        ``"measurement"`` is ``c = 0``: no derivative kick on reference steps.
    umin, umax : float or None
        Output limits (volts); ``None`` is unlimited.
    antiwindup : {"clamping", "backcalc", "none"}
        How the integrator behaves while the output is limited (module doc).
    kt : float or None
        Back-calculation tracking gain in 1/s (default ``1/(10 dt)``, a tracking time of
        ten periods).
    bias : float
        Constant output offset, the ``b`` of the pneumatic thesis' eq. (2.1).

    Examples
    --------
    >>> # the pneumatic thesis' Table 5.4
    >>> pid = PID(1.5, 4.7568, 0.00062219, dt=0.001, umin=-5, umax=5)
    >>> round(pid.step(1.0, 0.0), 6)
    1.504757
    """

    def __init__(self, kp: float = 1.0, ki: float = 0.0, kd: float = 0.0, *, dt: float,
                 n: float | None = None, b: float = 1.0, c: float | None = None,
                 derivative: str = "error", umin: float | None = None,
                 umax: float | None = None, antiwindup: str = "clamping",
                 kt: float | None = None, bias: float = 0.0) -> None:
        self._dt = check_positive_float("dt", dt)
        self.kp = check_finite_float("kp", kp)
        self._ki = check_finite_float("ki", ki)
        self._kd = check_finite_float("kd", kd)
        self._n = None if n is None or n == math.inf else check_positive_float("n", n)
        self._discretize()
        self.b = check_finite_float("b", b)
        if derivative not in _DERIVATIVE:
            raise ValueError(f"derivative: expected one of {_DERIVATIVE}, got {derivative!r}")
        if derivative == "measurement":
            if c not in (None, 0, 0.0):
                raise ValueError(f"c: derivative='measurement' means c = 0, got c = {c!r}")
            c = 0.0
        self.derivative = derivative
        self.c = 1.0 if c is None else check_finite_float("c", c)
        self.umin = _limit("umin", umin)
        self.umax = _limit("umax", umax)
        if self.umin is not None and self.umax is not None and self.umin >= self.umax:
            raise ValueError(f"umin: expected < umax ({self.umax}), got {self.umin}")
        if antiwindup not in _ANTIWINDUP:
            raise ValueError(f"antiwindup: expected one of {_ANTIWINDUP}, got {antiwindup!r}")
        self.antiwindup = antiwindup
        self.kt = 0.1 / self.dt if kt is None else check_nonneg_float("kt", kt)
        self.bias = check_finite_float("bias", bias)
        self.reset()

    # -- state -------------------------------------------------------------------------
    def reset(self) -> None:
        """Zero the integrator and derivative states; the next step is a fresh start."""
        self.i_state = 0.0
        self.d_state = 0.0
        self._ed_prev: float | None = None
        # (ep, P, D, r, y) of the last step, for bumpless changes (r, y None before one)
        self._last: tuple = (0.0, 0.0, 0.0, None, None)

    # -- the gains the discretization depends on: each change recomputes the coefficients
    # once, so that step() does not (three calls, about 0.4 us of a 1 kHz tick)
    def _discretize(self) -> None:
        self._alpha, self._beta = derivative_coeffs(self._kd, filter_code(self._n), self._dt)
        self._ki_dt = integral_coeff(self._ki, self._dt)

    dt = _Discretized("_dt", "Control period (s).")
    ki = _Discretized("_ki", "Integral gain (1/s).")
    kd = _Discretized("_kd", "Derivative gain (s).")
    n = _Discretized("_n", "Derivative filter coefficient (rad/s), None for the pure backward "
                           "difference.")

    def _coeffs(self) -> tuple[float, float]:
        """(alpha, beta) of ``D_k = alpha D_{k-1} + beta (ed_k - ed_{k-1})``."""
        return self._alpha, self._beta

    def _compute(self, r: float, y: float) -> tuple[float, float, float, float, float, float]:
        """(u, v, I_new, D_new, ep, P) for measurement ``y``, without touching the state."""
        e = r - y
        ep = self.b * r - y
        ed = self.c * r - y
        ed_prev = ed if self._ed_prev is None else self._ed_prev
        d = self._alpha * self.d_state + self._beta * (ed - ed_prev)
        p = self.kp * ep
        inc = self._ki_dt * e
        rest = p + d + self.bias
        i_new = self.i_state + inc
        if self.antiwindup == "clamping":
            # move the integrator toward its increment only while the output has headroom
            if inc > 0.0 and self.umax is not None:
                i_new = max(self.i_state, min(i_new, self.umax - rest))
            elif inc < 0.0 and self.umin is not None:
                i_new = min(self.i_state, max(i_new, self.umin - rest))
        v = rest + i_new
        u = v
        if self.umax is not None and u > self.umax:
            u = self.umax
        if self.umin is not None and u < self.umin:
            u = self.umin
        return u, v, i_new, d, ep, p

    def peek(self, r: float, y: float) -> float:
        """The command ``step(r, y)`` would return, leaving the state untouched.

        ``sim.loop`` uses it to solve the algebraic loop of a plant with direct feedthrough.
        """
        return self._compute(float(r), float(y))[0]

    def step(self, r: float, y: float) -> float:
        """One period: reference ``r`` and measurement ``y`` in, command ``u`` (volts) out.

        Raises ValueError for a non-finite ``r`` or ``y`` (a NaN would stay in the
        integrator for ever; the state is left unchanged).
        """
        r = float(r)
        y = float(y)
        if not (math.isfinite(r) and math.isfinite(y)):
            raise ValueError(f"pid.step: expected finite r and y, got r = {r}, y = {y}")
        u, v, i_new, d, ep, p = self._compute(r, y)
        if self.antiwindup == "backcalc":
            i_new += self.kt * self.dt * (u - v)
        self.i_state = i_new
        self.d_state = d
        self._ed_prev = self.c * r - y
        self._last = (ep, p, d, r, y)
        return u

    def set_gains(self, kp: float | None = None, ki: float | None = None,
                  kd: float | None = None, n: float | None = None, b: float | None = None,
                  c: float | None = None) -> None:
        """Change gains without a bump: the integrator absorbs the change of ``P + D``.

        The last output is kept: ``I += (P_old + D_old) - (P_new + D_new)`` evaluated at
        the last sample, with the derivative state rescaled by ``kd_new / kd_old``. A new
        set-point weight ``b`` changes ``P`` at the last sample (absorbed the same way), a
        new ``c`` the derivative's previous input (no kick on the next step), a new filter
        coefficient ``n`` (rad/s, > 0) only the filter's future dynamics. ``None`` keeps a
        value; ``c`` must stay 0 with ``derivative="measurement"``.
        """
        ep, p_old, d_old, r_last, y_last = self._last
        kp = self.kp if kp is None else check_finite_float("kp", kp)
        ki = self.ki if ki is None else check_finite_float("ki", ki)
        kd = self.kd if kd is None else check_finite_float("kd", kd)
        n = self.n if n is None else (None if n == math.inf else check_positive_float("n", n))
        b = self.b if b is None else check_finite_float("b", b)
        c = self.c if c is None else check_finite_float("c", c)
        if self.derivative == "measurement" and c != 0.0:
            raise ValueError(f"c: derivative='measurement' means c = 0, got c = {c!r}")
        if r_last is not None:  # the weights act on the last sample's reference
            ep = b * r_last - y_last
            if self._ed_prev is not None:
                self._ed_prev = c * r_last - y_last
        d_new = d_old * kd / self.kd if self.kd != 0 else 0.0
        p_new = kp * ep
        self.i_state += (p_old + d_old) - (p_new + d_new)
        self.d_state = d_new if self.kd != 0 else 0.0
        self.kp, self.ki, self.kd, self.n, self.b, self.c = kp, ki, kd, n, b, c
        self._last = (ep, p_new, d_new, r_last, y_last)

    def bumpless_init(self, r: float, y: float, u: float) -> None:
        """Take over a running loop: the next ``step`` continues the command ``u``.

        The integrator is set to ``u - P - bias`` at ``(r, y)``, the derivative filter to
        rest with no kick (its previous input is this one), so a first step at the same
        ``(r, y)`` returns ``u`` (within the output limits) and a new sample changes it by
        the proportional, integral and derivative action on the change only.

        Parameters
        ----------
        r, y : float
            Reference and measurement of the tick before the takeover.
        u : float
            The command that was applied (volts of deviation).
        """
        r, y, u = float(r), float(y), float(u)
        if self.umax is not None:
            u = min(u, self.umax)
        if self.umin is not None:
            u = max(u, self.umin)
        ep = self.b * r - y
        p = self.kp * ep
        self.d_state = 0.0
        self._ed_prev = self.c * r - y
        # the integral of the next step adds ki dt e: take it out so u continues exactly
        self.i_state = u - p - self.bias - self.ki * self.dt * (r - y)
        self._last = (ep, p, 0.0, r, y)

    # -- forms -------------------------------------------------------------------------
    @classmethod
    def from_standard(cls, kc: float, ti: float | None, td: float = 0.0, **kw: Any) -> PID:
        """Standard (non-interacting) form ``Kc (1 + 1/(Ti s) + Td s)``, the thesis' eq. (2.4).

        ``ti=None`` (or inf) means no integral action.
        """
        kc = check_finite_float("kc", kc)
        ki = 0.0 if ti is None or ti == math.inf else kc / check_positive_float("ti", ti)
        return cls(kc, ki, kc * check_nonneg_float("td", td), **kw)

    @classmethod
    def from_series(cls, kc: float, ti: float | None, td: float = 0.0, **kw: Any) -> PID:
        """Series (interacting) form ``Kc (1 + 1/(Ti s)) (1 + Td s)``, the thesis' eq. (2.5).

        The extracted text of eq. (2.5) shows a sum; the interacting form named there is the
        product (Astrom and Hagglund 1995), which is what this implements:
        ``kp = Kc (1 + Td/Ti)``, ``ki = Kc/Ti``, ``kd = Kc Td``.
        """
        kc = check_finite_float("kc", kc)
        td = check_nonneg_float("td", td)
        if ti is None or ti == math.inf:
            return cls(kc, 0.0, kc * td, **kw)
        ti = check_positive_float("ti", ti)
        return cls(kc * (1.0 + td / ti), kc / ti, kc * td, **kw)

    def to_standard(self) -> tuple[float, float, float]:
        """``(Kc, Ti, Td)`` of eq. (2.4); ``Ti = inf`` without integral action."""
        if self.kp == 0:
            raise ValueError("kp: the standard form needs kp != 0")
        ti = math.inf if self.ki == 0 else self.kp / self.ki
        return self.kp, ti, self.kd / self.kp

    def to_series(self) -> tuple[float, float, float]:
        """``(Kc, Ti, Td)`` of the interacting form; needs ``kp**2 >= 4 ki kd``."""
        if self.ki == 0:
            if self.kp == 0:
                raise ValueError("kp: the series form needs kp != 0")
            return self.kp, math.inf, self.kd / self.kp
        disc = self.kp**2 - 4.0 * self.ki * self.kd
        if disc < 0:
            raise ValueError(
                f"gains: no real series form (kp^2 = {self.kp**2:g} < 4 ki kd = "
                f"{4 * self.ki * self.kd:g}; complex zeros)"
            )
        # Ti = Kc/ki, Td = kd/Kc in kp = Kc (1 + Td/Ti) gives Kc^2 - kp Kc + ki kd = 0;
        # the larger root is the one that tends to kp as kd -> 0
        kc = 0.5 * (self.kp + math.sqrt(disc))
        return kc, kc / self.ki, self.kd / kc

    def tf(self) -> ct.TransferFunction:
        """Discrete ``C(z)`` from ``-y`` to ``u`` (the feedback path; limits ignored)."""
        dt = self.dt
        z = ct.tf([1.0, 0.0], [1.0], dt)
        alpha, beta = self._coeffs()
        if self.ki != 0:
            c = self.kp + integral_coeff(self.ki, dt) * z / (z - 1)
        else:
            c = ct.tf([self.kp], [1], dt)
        if self.kd != 0:
            c = c + beta * (z - 1) / (z - alpha)
        return ct.minreal(c, verbose=False) if self.ki != 0 and self.kd != 0 else c

    @property
    def gains(self) -> tuple[float, float, float]:
        return self.kp, self.ki, self.kd

    # -- files -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """``{"type": "pid", "kp", "ki", "kd", "n", "dt", "umin", "umax", ...}``."""
        return {"type": "pid", "kp": self.kp, "ki": self.ki, "kd": self.kd, "n": self.n,
                "dt": self.dt, "umin": self.umin, "umax": self.umax, "b": self.b,
                "c": self.c, "derivative": self.derivative, "antiwindup": self.antiwindup,
                "kt": self.kt, "bias": self.bias}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PID:
        """Inverse of :meth:`to_dict`; unknown keys (criterion, ms, ...) are ignored."""
        if not isinstance(d, dict):
            raise ValueError("pid: expected a JSON object")
        if d.get("type", "pid") != "pid":
            raise ValueError(f"pid: type must be 'pid', got {d.get('type')!r}")
        _refuse_misspelt_keys(d, PID_KEYS, "pid")
        if "dt" not in d:
            raise ValueError("pid: missing key 'dt'")
        if "kp" not in d:
            # a missing kp would default to 0: a controller that does much less than meant,
            # silently (write "kp": 0 for pure I or D control)
            raise ValueError("pid: missing key 'kp' (the proportional gain; write \"kp\": 0 "
                             "for none)")
        kw = {k: d[k] for k in ("n", "b", "umin", "umax", "antiwindup", "kt", "bias",
                                 "derivative") if k in d}
        if d.get("derivative", "error") != "measurement" and "c" in d:
            kw["c"] = d["c"]
        return cls(d.get("kp", 0.0), d.get("ki", 0.0), d.get("kd", 0.0), dt=d["dt"], **kw)

    def __repr__(self) -> str:
        lim = "" if self.umin is None and self.umax is None else \
            f", umin={self.umin}, umax={self.umax}"
        return (f"PID(kp={self.kp:.6g}, ki={self.ki:.6g}, kd={self.kd:.6g}, dt={self.dt:g}, "
                f"n={self.n}{lim})")


class CascadePID:
    """Outer position PID -> inner velocity PID, the pneumatic thesis' Fig. 2.1 / Fig. 5.16.

    The outer PID turns the position error into a velocity reference (its ``umin``/``umax``
    are the velocity limits, cm/s); the inner PID turns the velocity error into the valve
    command (its limits are the valve limits, volts).

    Parameters
    ----------
    outer, inner : PID
        Both with the same ``dt``.
    velocity : {"derivative", "measured"}
        Where the inner measurement comes from. ``"derivative"`` (default): ``step(r, y)``
        takes the position ``y`` (scalar) and the velocity is its filtered derivative
        ``v_k = (v_{k-1} + nv (y_k - y_{k-1})) / (1 + nv dt)`` (backward Euler of
        ``nv s/(s + nv)``; ``nv=None`` is the pure difference). ``"measured"``: ``y`` is a
        pair ``[position, velocity]`` from two sensor channels (a plant with two outputs).
    nv : float or None
        Velocity filter coefficient in rad/s for ``velocity="derivative"``.
    """

    def __init__(self, outer: PID, inner: PID, *, velocity: str = "derivative",
                 nv: float | None = None) -> None:
        if not isinstance(outer, PID) or not isinstance(inner, PID):
            raise TypeError("outer, inner: expected PID objects")
        if abs(outer.dt - inner.dt) > 1e-15:
            raise ValueError(f"inner: dt {inner.dt} differs from the outer dt {outer.dt}")
        if velocity not in ("derivative", "measured"):
            raise ValueError(f"velocity: expected 'derivative' or 'measured', got {velocity!r}")
        self.outer, self.inner = outer, inner
        self.dt = outer.dt
        self.velocity = velocity
        self.nv = None if nv is None or nv == math.inf else check_positive_float("nv", nv)
        self.reset()

    @property
    def umin(self) -> float | None:
        return self.inner.umin

    @property
    def umax(self) -> float | None:
        return self.inner.umax

    def reset(self) -> None:
        self.outer.reset()
        self.inner.reset()
        self.v_state = 0.0
        self._y_prev: float | None = None

    def _split(self, y: Any) -> tuple[float, float | None]:
        if self.velocity == "measured":
            arr = np.asarray(y, dtype=float).ravel()
            if arr.size != 2:
                raise ValueError("y: velocity='measured' expects [position, velocity]")
            return float(arr[0]), float(arr[1])
        arr = np.asarray(y, dtype=float).ravel()
        return float(arr[0]), None

    def _velocity(self, pos: float) -> float:
        prev = pos if self._y_prev is None else self._y_prev
        return derived_velocity(self.v_state, pos, prev, filter_code(self.nv), self.dt)

    def peek(self, r: float, y: Any) -> float:
        """The command ``step(r, y)`` would return, state untouched."""
        pos, vel = self._split(y)
        if vel is None:
            vel = self._velocity(pos)
        vref = self.outer.peek(r, pos)
        return self.inner.peek(vref, vel)

    def step(self, r: float, y: Any) -> float:
        """Position reference ``r`` (cm) and ``y`` (position, or [position, velocity])."""
        pos, vel = self._split(y)
        if vel is None:
            vel = self._velocity(pos)
            self.v_state = vel
            self._y_prev = pos
        vref = self.outer.step(float(r), pos)
        return self.inner.step(vref, vel)

    def bumpless_init(self, r: float, y: Any, u: float) -> None:
        """Take over a running loop: the next ``step`` continues the command ``u``.

        The derived velocity starts at rest at position ``y`` (or the measured velocity),
        the outer PID is initialised to ask for that velocity, the inner one to continue
        ``u`` (:meth:`PID.bumpless_init`).

        Parameters
        ----------
        r : float
            Position reference.
        y : float or pair
            Position, or ``[position, velocity]``.
        u : float
            The command that was applied (volts of deviation).
        """
        pos, vel = self._split(y)
        if vel is None:
            vel = 0.0
            self.v_state = 0.0
            self._y_prev = pos
        self.outer.bumpless_init(r, pos, vel)
        self.inner.bumpless_init(vel, vel, u)

    def set_gains(self, **gains: float) -> None:
        """Change gains without a bump: ``outer_kp=...``, ``inner_ki=...`` and so on.

        Parameters
        ----------
        **gains : float
            ``outer_`` or ``inner_`` followed by ``kp``, ``ki`` or ``kd``
            (:meth:`PID.set_gains` of that loop).

        Raises
        ------
        TypeError
            A name that is not ``outer_`` or ``inner_`` followed by ``kp``, ``ki``, ``kd``.
        """
        parts: dict[str, dict[str, float]] = {"outer": {}, "inner": {}}
        for key, val in gains.items():
            loop, _, name = key.partition("_")
            if loop not in parts or name not in ("kp", "ki", "kd"):
                raise TypeError(f"set_gains: unknown gain {key!r} (expected outer_kp, "
                                "outer_ki, outer_kd, inner_kp, inner_ki, inner_kd)")
            parts[loop][name] = check_finite_float(key, val)
        for loop, kw in parts.items():
            if kw:
                getattr(self, loop).set_gains(**kw)

    def velocity_tf(self) -> ct.TransferFunction:
        """Discrete ``Dv(z)`` from position to the derived velocity."""
        z = ct.tf([1.0, 0.0], [1.0], self.dt)
        a, g = velocity_coeffs(filter_code(self.nv), self.dt)
        return g * (z - 1) / (z - a)

    def to_dict(self) -> dict[str, Any]:
        """``{"type": "cascade", "outer": {...}, "inner": {...}, "velocity", "nv", "dt"}``."""
        o, i = self.outer.to_dict(), self.inner.to_dict()
        o.pop("type")
        i.pop("type")
        return {"type": "cascade", "dt": self.dt, "velocity": self.velocity, "nv": self.nv,
                "outer": o, "inner": i}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CascadePID:
        if not isinstance(d, dict):
            raise ValueError("cascade: expected a JSON object")
        _refuse_misspelt_keys(d, CASCADE_KEYS, "cascade")
        for key in ("outer", "inner"):
            if not isinstance(d.get(key), dict):
                raise ValueError(f"cascade: missing object {key!r}")
        loops = []
        for key in ("outer", "inner"):
            sub = dict(d[key])
            sub.setdefault("dt", d.get("dt"))
            sub["type"] = "pid"
            if sub["dt"] is None:
                raise ValueError(f"cascade: missing key 'dt' in {key!r}")
            try:
                loops.append(PID.from_dict(sub))
            except ValueError as e:
                raise ValueError(f"cascade: {key}: {e}") from None
        return cls(loops[0], loops[1], velocity=d.get("velocity", "derivative"),
                   nv=d.get("nv"))

    def __repr__(self) -> str:
        return f"CascadePID(outer={self.outer!r}, inner={self.inner!r}, velocity={self.velocity!r})"
