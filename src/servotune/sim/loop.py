"""Closed-loop simulation of any Controller against any plant: the object path.

This is the reference the batched kernels of :mod:`servotune.sim.batch` are checked
against (to 1e-9), and what verifies a controller before it runs in the HIL loop: the same
object, stepped the same way (ARCHITECTURE.md, "Controller protocol").
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from servotune._checks import check_nonneg_float, check_positive_float
from servotune._plotting import axes_for
from servotune.controllers.pid import PID
from servotune.lti import discrete_ss, is_lti
from servotune.metrics import performance

if TYPE_CHECKING:
    from collections.abc import Iterator, Sequence

    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from numpy.typing import ArrayLike

    from servotune.controllers.base import Controller

__all__ = ["SimResult", "simulate", "discrete_ss", "is_lti"]


@dataclass(frozen=True)
class SimResult:
    """One closed-loop run.

    Attributes
    ----------
    t : ndarray (n,)
        Sample times (s).
    r : ndarray (n,) or (n, nr)
        Reference.
    y : ndarray (n,) or (n, ny)
        Plant output including the output disturbance, without measurement noise.
    u : ndarray (n,) or (n, nu)
        Command applied to the plant (after the actuator limits), without load disturbance.
    e : ndarray (n,) or (n, nr)
        Tracking error ``r - y`` on the controlled output(s) (the first ``nr`` outputs).
    ym : ndarray
        What the controller measured (``y`` plus noise).
    dt : float
        Sample period.
    diverged : bool
        True when the output left ``±1e12`` and the run was cut short (rest is nan).
    """

    t: np.ndarray
    r: np.ndarray
    y: np.ndarray
    u: np.ndarray
    e: np.ndarray
    ym: np.ndarray
    dt: float
    diverged: bool = False
    label: str = field(default="")

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter((self.t, self.y, self.u))

    def summary(self) -> str:
        perf = performance(self)
        head = f"closed loop {self.label}".rstrip() + f": {len(self.t)} samples, dt {self.dt:g} s"
        if self.diverged:
            head += " (DIVERGED)"
        return head + "\n" + perf.summary()

    def plot(self, ax: Sequence[Axes] | None = None, *, title: str | None = None) -> Figure:
        """Output and reference, command, error: three stacked axes; returns the Figure.

        Parameters
        ----------
        ax : Axes or sequence of Axes, optional
            Axes to draw on (as many as the plot has); a new figure by default.
        title : str, optional
            Title of the first axes (default: the result's label).

        Returns
        -------
        matplotlib.figure.Figure
        """
        fig, axes = axes_for(ax, 3, figsize=(7, 6.5), sharex=True)
        y = self.y if self.y.ndim == 1 else self.y[:, : (1 if self.r.ndim == 1 else
                                                         self.r.shape[1])]
        axes[0].plot(self.t, self.r, "k--", lw=1, label="reference")
        axes[0].plot(self.t, y, lw=1.2, label="output")
        axes[0].set_ylabel("y")
        axes[0].legend(loc="best")
        axes[1].plot(self.t, self.u, lw=1)
        axes[1].set_ylabel("u (V)")
        axes[2].plot(self.t, self.e, lw=1)
        axes[2].set_ylabel("e = r - y")
        axes[2].set_xlabel("time (s)")
        for ax in axes:
            ax.grid(True, alpha=0.3)
        if title or self.label:
            axes[0].set_title(title or self.label)
        fig.tight_layout()
        return fig


def _signal(name: str, value: Any, n: int, width: int | None) -> np.ndarray | None:
    """A per-sample signal: None, a scalar (constant), an array, or a (t, values) pair."""
    if value is None:
        return None
    if isinstance(value, tuple) and len(value) == 2:
        value = value[1]
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape[0] != n:
        raise ValueError(f"{name}: expected {n} samples (one per reference sample), "
                         f"got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: non-finite values")
    if width is not None and a.ndim == 2 and a.shape[1] != width:
        raise ValueError(f"{name}: expected {width} columns, got {a.shape[1]}")
    return a


def _peek_fn(controller):
    peek = getattr(controller, "peek", None)
    if callable(peek):
        return peek
    return lambda r, y: copy.deepcopy(controller).step(r, y)


def _solve_feedthrough(peek, r_k, cx, D, d_k, od_k, n_k, u_guess, umin, umax, scalar_y):
    """Solve ``u = sat(U(y))``, ``y = C x + D (u + d) + od`` exactly (algebraic loop).

    One input: safeguarded Newton on ``h(u) = u - sat(U(y(u)))`` with finite-difference
    slopes, exact on each affine piece of a PID (piecewise-affine in ``y``): the iterates
    keep a bracket of the root and bisect when a Newton step leaves it, so the cycling of
    plain Newton between saturated and linear pieces cannot happen. ``h`` is increasing when
    ``D dU/dy <= 0`` (a PID with positive gains on a plant with ``D > 0``): the root is
    unique. A discontinuous law (a relay) may have none: the law then sees the output that
    the previous command produces and its decision is applied. Several inputs: Newton with a
    finite-difference Jacobian.
    """
    m = D.shape[1]

    def F(u):
        y = cx + D @ (u + d_k) + od_k
        ym = y + n_k
        v = np.atleast_1d(np.asarray(peek(r_k, float(ym[0]) if scalar_y else ym),
                                     dtype=float)).ravel()
        if umin is not None or umax is not None:
            v = np.clip(v, umin, umax)
        return v

    u = np.array(u_guess, dtype=float).reshape(m)
    if m == 1:
        x = float(u[0])
        lo, hi = -np.inf, np.inf
        for _ in range(200):
            f = F(np.array([x]))[0]
            h = x - f
            if abs(h) <= 1e-14 * (1.0 + abs(x)):
                break
            step = 1e-6 * (1.0 + abs(x))
            dh = 1.0 - (F(np.array([x + step]))[0] - f) / step
            if h > 0:
                hi = min(hi, x)
            else:
                lo = max(lo, x)
            xn = x - h / dh if dh > 0 else np.nan
            if not (lo < xn < hi):
                if np.isfinite(lo) and np.isfinite(hi):
                    xn = 0.5 * (lo + hi)
                elif np.isfinite(lo):
                    xn = lo + 2.0 * (1.0 + abs(lo))
                else:
                    xn = hi - 2.0 * (1.0 + abs(hi))
            x = xn
            if hi - lo <= 1e-15 * (1.0 + abs(x)):
                if abs(h) > 1e-8 * (1.0 + abs(x) + abs(f)):
                    # no solution: the law jumps across the root (a relay). It then sees
                    # the output its previous command produces, and decides from that.
                    return np.array(u_guess, dtype=float).reshape(1)
                break
        return np.array([x])
    for _ in range(50):
        f = F(u)
        h = u - f
        scale = 1e-14 * (1.0 + np.max(np.abs(u)))
        if np.max(np.abs(h)) <= scale:
            return u
        jac = np.eye(m)
        for j in range(m):
            du = np.zeros(m)
            du[j] = 1e-6 * (1.0 + abs(u[j]))
            jac[:, j] -= (F(u + du) - f) / du[j]
        u_new = u - np.linalg.solve(jac, h)
        if np.max(np.abs(u_new - u)) <= scale:
            return u_new
        u = u_new
    raise RuntimeError("algebraic loop (plant feedthrough) did not converge")


def _check_sizes(controller: Any, nu: int, ny: int) -> None:
    """The plant's inputs must be the controller's outputs; a PID measures one output.

    Found here, before the loop, with the sizes in the message (otherwise the first
    ``step`` fails deep inside with numpy's "only 0-dimensional arrays ...").
    """
    n_out = int(getattr(controller, "n_outputs", 1))
    if nu != n_out:
        raise ValueError(f"plant: {nu} inputs, but the controller "
                         f"({type(controller).__name__}) has {n_out} output"
                         f"{'s' * (n_out != 1)}; expected a plant with {n_out} input"
                         f"{'s' * (n_out != 1)}")
    if isinstance(controller, PID) and ny != 1:
        raise ValueError(f"plant: {ny} outputs, but a PID measures one; expected a "
                         f"single-output plant")
    n_in = getattr(controller, "n_inputs", None)
    if n_in is not None and ny not in (1, int(n_in)):
        raise ValueError(f"plant: {ny} outputs, but the controller "
                         f"({type(controller).__name__}) takes {int(n_in)} measurements")


def _initial_state(x0: Any, nx: int) -> np.ndarray:
    """``x0`` as a finite state vector of the plant's ``nx`` states (any 1-D-like shape)."""
    try:
        x = np.asarray(x0, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("x0: expected an array of numbers") from None
    if x.size != nx or (x.ndim > 1 and max(x.shape) != x.size):
        raise ValueError(f"x0: expected {nx} initial state value{'s' * (nx != 1)} (the "
                         f"plant's state dimension), got shape {x.shape}")
    x = x.reshape(nx)
    if not np.all(np.isfinite(x)):
        raise ValueError("x0: non-finite initial state")
    return x


def simulate(controller: Controller, plant: Any,
             reference: ArrayLike | tuple[ArrayLike, ArrayLike], *, dt: float | None = None,
             umin: float | None = None, umax: float | None = None,
             load_disturbance: Any = None, output_disturbance: Any = None,
             noise_std: float = 0.0, seed: int | None = None, x0: Any = None,
             u_offset: float = 0.0, label: str = "") -> SimResult:
    """Run ``controller`` in closed loop with ``plant`` along ``reference``.

    Parameters
    ----------
    controller : Controller
        Any object with ``dt``, ``reset()``, ``step(r, y) -> u``; it is reset first.
    plant : python-control LTI or nonlinear plant object
        LTI: discrete at the controller period, or continuous (ZOH-discretized at ``dt``).
        Nonlinear: ``reset()`` returning the initial measurement (or None for 0) and
        ``step(u, dt) -> y`` returning the measurement one period later.
    reference : array_like (n,) or (n, nr), or a ``(t, r)`` pair from ``signals.reference``
        One sample per period; the run has ``n`` samples.
    dt : float, optional
        Period; default ``controller.dt`` (must agree).
    umin, umax : float, optional
        Actuator limits applied after the controller (the controller's own limits, if any,
        act first and drive its anti-windup).
    load_disturbance : scalar, array (n,) or (t, d), optional
        Added to the command at the plant input (volts): the thesis' "small disturbance".
    output_disturbance : scalar, array (n,) / (n, ny) or (t, d), optional
        Added to the plant output.
    noise_std : float
        Standard deviation of white measurement noise (controller sees it, ``y`` does not).
    seed : int, optional
        Seed of the noise generator.
    x0 : array_like, optional
        Initial state of an LTI plant (default zero).
    u_offset : float
        Added to the command handed to a nonlinear plant (e.g. 5.0 for a valve whose closed
        centre is 5 V); the recorded ``u`` stays the deviation.

    Returns
    -------
    SimResult

    Notes
    -----
    Sample ``k`` of an LTI plant ``x+ = A x + B u``, ``y = C x + D u``: the controller sees
    ``y_k`` and returns ``u_k``, then the state advances. With ``D != 0`` (the thesis' RLS
    model, ``b0 = 0.0070699``, the pneumatic thesis' section 5.5) ``y_k`` depends on ``u_k`` and
    ``u_k`` on ``y_k``: this algebraic loop is solved exactly at every sample
    (``_solve_feedthrough``) rather than broken by an extra delay. The root is unique when
    ``1 + D g > 0`` on every affine piece of the law (``g = -du/dy``): any PID with non-negative
    gains on a plant with ``D >= 0``.

    A cascade controller with ``velocity="measured"`` needs a plant with two outputs
    ``[position, velocity]``; with ``velocity="derivative"`` the plant's first output is the
    position and the controller differentiates it.
    """
    if not (callable(getattr(controller, "step", None))
            and callable(getattr(controller, "reset", None)) and hasattr(controller, "dt")):
        raise TypeError(f"controller: expected a controller with dt, reset() and step(r, y) "
                        f"(simulate(controller, plant, reference)), got "
                        f"{type(controller).__name__}")
    dt = controller.dt if dt is None else check_positive_float("dt", dt)
    if abs(dt - controller.dt) > 1e-12 * dt:
        raise ValueError(f"dt: {dt:g} differs from the controller's dt {controller.dt:g}")
    if isinstance(reference, tuple) and len(reference) == 2:
        n_t, n_r = np.shape(reference[0]), np.shape(reference[1])
        if len(n_t) != 1 or not n_r or n_r[0] != n_t[0]:
            raise ValueError(f"reference: a (t, r) pair needs t and r of the same length, "
                             f"got shapes {n_t} and {n_r}")
        reference = reference[1]
    if isinstance(reference, str):
        raise ValueError(f"reference: expected an array of samples (e.g. from "
                         f"signals.reference({reference!r}, ...)), got the string "
                         f"{reference!r}")
    try:
        r = np.asarray(reference, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("reference: expected an array of numbers") from None
    if r.ndim not in (1, 2) or r.shape[0] < 2:
        raise ValueError(f"reference: expected an array of >= 2 samples, got shape {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("reference: non-finite values")
    n = r.shape[0]
    nr = 1 if r.ndim == 1 else r.shape[1]
    noise_std = check_nonneg_float("noise_std", noise_std)
    umin = None if umin is None else float(umin)
    umax = None if umax is None else float(umax)
    if umin is not None and umax is not None and umin >= umax:
        raise ValueError(f"umin: expected < umax ({umax}), got {umin}")
    t = np.arange(n) * dt
    rng = np.random.default_rng(seed)
    controller.reset()

    if is_lti(plant):
        A, B, C, D = discrete_ss(plant, dt)
        nx, nu, ny = A.shape[0], B.shape[1], C.shape[0]
    elif callable(getattr(plant, "step", None)) and callable(getattr(plant, "reset", None)):
        nu = int(getattr(plant, "ninputs", 1))
        ny = int(getattr(plant, "noutputs", 1))
    else:
        raise TypeError("plant: expected a python-control LTI system or an object with "
                        "reset() and step(u, dt)")
    if nr > ny:
        raise ValueError(f"reference: {nr} channels for a plant with {ny} outputs")
    _check_sizes(controller, nu, ny)
    dload = _signal("load_disturbance", load_disturbance, n, nu)
    dout = _signal("output_disturbance", output_disturbance, n, ny)
    noise = rng.normal(0.0, noise_std, (n, ny)) if noise_std > 0 else np.zeros((n, ny))
    scalar_y = ny == 1
    scalar_r = r.ndim == 1

    Y = np.full((n, ny), np.nan)
    U = np.full((n, nu), np.nan)
    diverged = False

    def dk(arr, k, width):
        if arr is None:
            return np.zeros(width)
        return np.broadcast_to(np.asarray(arr[k], dtype=float), (width,)).astype(float)

    def apply_limits(u):
        if umin is not None or umax is not None:
            return np.clip(u, umin, umax)
        return u

    if is_lti(plant):
        x = np.zeros(nx) if x0 is None else _initial_state(x0, nx)
        feedthrough = bool(np.any(D != 0))
        peek = _peek_fn(controller) if feedthrough else None
        u_prev = np.zeros(nu)
        for k in range(n):
            rk = float(r[k]) if scalar_r else r[k]
            d_k, od_k, n_k = dk(dload, k, nu), dk(dout, k, ny), noise[k]
            cx = C @ x
            if feedthrough:
                u = _solve_feedthrough(peek, rk, cx, D, d_k, od_k, n_k, u_prev, umin, umax,
                                       scalar_y)
            y = cx + D @ (u + d_k) + od_k if feedthrough else cx + od_k
            ym = y + n_k
            u_c = np.atleast_1d(np.asarray(
                controller.step(rk, float(ym[0]) if scalar_y else ym), dtype=float)).ravel()
            u = apply_limits(u_c)
            if feedthrough:
                y = cx + D @ (u + d_k) + od_k
            Y[k], U[k] = y, u
            x = A @ x + B @ (u + d_k)
            u_prev = u
            if not np.all(np.abs(y) < 1e12):
                diverged = True
                break
    else:
        y0 = plant.reset()
        y = np.zeros(ny) if y0 is None else np.asarray(y0, dtype=float).reshape(ny)
        for k in range(n):
            rk = float(r[k]) if scalar_r else r[k]
            d_k, od_k, n_k = dk(dload, k, nu), dk(dout, k, ny), noise[k]
            yk = y + od_k
            ym = yk + n_k
            u = apply_limits(np.atleast_1d(np.asarray(
                controller.step(rk, float(ym[0]) if scalar_y else ym), dtype=float)).ravel())
            Y[k], U[k] = yk, u
            arg = float(u[0] + d_k[0] + u_offset) if nu == 1 else u + d_k + u_offset
            y = np.asarray(plant.step(arg, dt), dtype=float).reshape(ny)
            if not np.all(np.isfinite(y)):
                diverged = True
                break

    ym_all = Y + noise
    rr = r if r.ndim == 2 else r[:, None]
    E = rr - Y[:, :nr]
    y_out = Y[:, 0] if ny == 1 else Y
    u_out = U[:, 0] if nu == 1 else U
    e_out = E[:, 0] if nr == 1 else E
    ym_out = ym_all[:, 0] if ny == 1 else ym_all
    return SimResult(t=t, r=r, y=y_out, u=u_out, e=e_out, ym=ym_out, dt=dt,
                     diverged=diverged, label=label)
