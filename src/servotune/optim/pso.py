"""Particle swarm optimization with a vectorized cost, after both source documents.

One public function, :func:`minimize`, in the style of
``scipy.optimize.differential_evolution``: options are checked up front, a private
solver class does the work, and a small frozen :class:`SwarmResult` comes back.
"""

from __future__ import annotations

import logging
import multiprocessing
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from servotune._checks import check_alloc, check_nonneg_float, check_positive_int

if TYPE_CHECKING:
    from collections.abc import Iterator

    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from numpy.typing import ArrayLike

#: progress lines (``progress=True``) go to this logger at INFO level
log = logging.getLogger(__name__)

__all__ = ["SwarmResult", "SwarmState", "minimize", "as_bounds", "params_at_bounds",
           "MAX_SWARM_COORDINATES"]

#: most particles x dimensions of one swarm: positions, velocities and personal bests are
#: arrays of this size, and the cost is called on all particles at once (10 million: 240 MB
#: for the three; the studies use at most a few thousand)
MAX_SWARM_COORDINATES = 10_000_000


@dataclass(frozen=True)
class SwarmState:
    """What ``callback`` sees after every iteration."""

    iteration: int
    x: np.ndarray
    fun: float
    positions: np.ndarray
    costs: np.ndarray
    nfev: int


@dataclass(frozen=True)
class SwarmResult:
    """Outcome of :func:`minimize`.

    Attributes
    ----------
    x : ndarray, shape (n_dims,)
        Best position found.
    fun : float
        Cost at ``x``.
    nit : int
        Iterations performed (initial evaluation not counted).
    nfev : int
        Cost evaluations (particles evaluated), including the initial swarm.
    history : ndarray, shape (nit + 1,)
        Best cost after the initial evaluation and after every iteration (the EHS paper's Fig. 6).
    elapsed : float
        Wall time in seconds.
    seed : int or None
        The seed the swarm was started from.
    message : str
        Why the swarm stopped.
    success : bool
        True when a finite best cost was found.
    """

    x: np.ndarray
    fun: float
    nit: int
    nfev: int
    history: np.ndarray
    elapsed: float
    seed: int | None
    message: str
    success: bool
    names: tuple[str, ...] | None = field(default=None)

    def __iter__(self) -> Iterator[np.ndarray | float]:
        # unpack like python-control's results: ``x, fun = minimize(...)``
        return iter((self.x, self.fun))

    def summary(self) -> str:
        names = self.names or tuple(f"x{i}" for i in range(len(self.x)))
        width = max(len(n) for n in names) if names else 2
        lines = [
            f"particle swarm: {self.message}",
            f"  best cost  {self.fun:.6g}",
            f"  iterations {self.nit}, evaluations {self.nfev}, {self.elapsed:.3f} s"
            f", seed {self.seed}",
        ]
        lines += [f"  {n:<{width}} = {v:.6g}" for n, v in zip(names, self.x, strict=True)]
        return "\n".join(lines)

    def plot(self, ax: Axes | None = None, *, maximize: bool = False,
             label: str | None = None) -> Figure:
        """Best cost versus iteration; ``maximize=True`` plots ``-history`` (e.g. eps)."""
        import matplotlib.pyplot as plt  # matplotlib loads only when a figure is drawn

        if ax is None:
            fig, ax = plt.subplots(figsize=(6, 3.5))
        else:
            fig = ax.figure
        h = -self.history if maximize else self.history
        ax.plot(np.arange(len(h)), h, label=label)
        ax.set_xlabel("iteration")
        ax.set_ylabel("best fitness" if maximize else "best cost")
        ax.grid(True, alpha=0.3)
        if label:
            ax.legend()
        return fig


def as_bounds(bounds: Any, names: Sequence[str] | None = None) -> np.ndarray:
    """Validate ``bounds`` and return them as a float ``(n_dims, 2)`` array."""
    try:
        b = np.asarray(bounds, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("bounds: expected a sequence of (lower, upper) pairs") from None
    if b.ndim != 2 or b.shape[1] != 2 or b.shape[0] < 1:
        raise ValueError(f"bounds: expected shape (n_dims, 2), got {b.shape}")
    if names is not None and len(names) != b.shape[0]:
        raise ValueError(f"names: expected {b.shape[0]} names, got {len(names)}")
    for i, (lo, hi) in enumerate(b):
        label = f"parameter {i}" + (f" ({names[i]})" if names is not None else "")
        if not (np.isfinite(lo) and np.isfinite(hi)):
            raise ValueError(f"bounds: non-finite bound for {label}")
        if lo >= hi:
            raise ValueError(f"bounds: lower >= upper for {label} ({lo:g} >= {hi:g})")
    return b


def params_at_bounds(x: ArrayLike, bounds: ArrayLike, names: Sequence[str] | None = None, *,
                     rel: float = 1e-2, skip_zero: bool = False) -> tuple[str, ...]:
    """Names of the parameters of ``x`` that lie on a bound of the box (within ``rel`` of
    its span): a sign that the optimum may lie outside the search box.

    Parameters
    ----------
    x : array_like (n_dims,)
        A solution.
    bounds : array_like (n_dims, 2)
        The search box.
    names : sequence of str, optional
        Parameter names (default ``x0, x1, ...``).
    rel : float
        Tolerance as a fraction of each parameter's span.
    skip_zero : bool
        Do not report bounds equal to 0 (a sign constraint such as ``kd >= 0`` rather than
        a limit of the search).

    Returns
    -------
    tuple of str
        ``"name = value (lower|upper bound b)"`` for each parameter on a bound.
    """
    x = np.asarray(x, dtype=float).ravel()
    b = np.asarray(bounds, dtype=float)
    names = list(names) if names else [f"x{i}" for i in range(x.size)]
    out = []
    for i, (v, (lo, hi)) in enumerate(zip(x, b, strict=True)):
        tol = rel * (hi - lo)
        if v <= lo + tol and not (skip_zero and lo == 0):
            out.append(f"{names[i]} = {v:.4g} (lower bound {lo:g})")
        elif v >= hi - tol and not (skip_zero and hi == 0):
            out.append(f"{names[i]} = {v:.4g} (upper bound {hi:g})")
    return tuple(out)


def _inertia_schedule(inertia: Any, max_iter: int) -> np.ndarray:
    """Inertia weight per iteration: the EHS paper's eq. (9), or a constant."""
    if np.isscalar(inertia):
        w = check_nonneg_float("inertia", inertia)
        return np.full(max_iter, w)
    try:
        w0, w1 = (float(v) for v in inertia)
    except (TypeError, ValueError):
        raise ValueError("inertia: expected a float or a (start, end) pair") from None
    for v in (w0, w1):
        if not np.isfinite(v) or v < 0:
            raise ValueError(f"inertia: expected non-negative finite values, got {inertia!r}")
    # eq. (9): Q_i = Qmax - (Qmax - Qmin) i / imax, for i = 0 .. imax-1
    i = np.arange(max_iter)
    return w0 - (w0 - w1) * i / max_iter


def _gathering(map_fn):
    """A Dask client's ``map`` returns futures: gather them, in order, as one map call."""
    client = getattr(map_fn, "__self__", None)
    gather = getattr(client, "gather", None)
    if callable(gather) and callable(getattr(client, "submit", None)):
        return lambda fn, xs: gather(map_fn(fn, list(xs), pure=False))
    return map_fn


class _Evaluator:
    """Maps an (n, d) population to n finite-or-inf costs."""

    def __init__(self, cost, vectorized: bool, workers, n: int):
        self.cost = cost
        self.vectorized = vectorized
        self.n = n
        self._pool = None
        if vectorized:
            if workers not in (None, 1):
                raise ValueError("workers: only used with vectorized=False")
            self.map = None
        elif workers is None or workers == 1:
            self.map = map
        elif isinstance(workers, int | np.integer):
            if workers == -1:
                workers = multiprocessing.cpu_count()
            if workers < 1:
                raise ValueError(f"workers: expected a positive int, -1 or a map, got {workers}")
            self._pool = multiprocessing.Pool(int(workers))
            self.map = self._pool.map
        elif callable(workers):
            self.map = _gathering(workers)
        else:
            raise ValueError("workers: expected an int or a map-like callable")

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self.vectorized:
            f = np.asarray(self.cost(x), dtype=float)
            if f.shape != (self.n,) and f.size == self.n:
                f = f.reshape(self.n)
        else:
            f = np.asarray(list(self.map(self.cost, list(x))), dtype=float)
            if f.ndim > 1 and f.size == self.n:
                f = f.reshape(self.n)
        if f.shape != (self.n,):
            raise ValueError(
                f"cost: expected {self.n} values for {self.n} particles, got shape {f.shape}"
            )
        return np.where(np.isfinite(f), f, np.inf)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool.join()
            self._pool = None


class _Swarm:
    """The solver behind :func:`minimize`; one instance per run."""

    def __init__(self, evaluate, bounds, *, n_particles, max_iter, inertia, c1, c2, v_max,
                 v_min, init, rng, tol, patience, callback, progress):
        self.evaluate = evaluate
        self.lo, self.hi = bounds[:, 0], bounds[:, 1]
        self.span = self.hi - self.lo
        self.n, self.d = n_particles, bounds.shape[0]
        self.max_iter = max_iter
        self.w = _inertia_schedule(inertia, max_iter)
        self.c1, self.c2 = c1, c2
        self.vhi = None if v_max is None else v_max * self.span
        self.vlo = v_min * self.span
        self.rng = rng
        self.tol, self.patience = tol, patience
        self.callback, self.progress = callback, progress
        self.x = self._initial_positions(init)
        vscale = self.span if self.vhi is None else self.vhi
        self.v = rng.uniform(-1.0, 1.0, (self.n, self.d)) * vscale

    def _initial_positions(self, init) -> np.ndarray:
        x = self.lo + self.rng.random((self.n, self.d)) * self.span
        if init is not None:
            seeds = np.atleast_2d(np.asarray(init, dtype=float))
            if seeds.shape[1] != self.d:
                raise ValueError(f"init: expected rows of length {self.d}, got {seeds.shape[1]}")
            if seeds.shape[0] > self.n:
                raise ValueError(
                    f"init: {seeds.shape[0]} rows for only {self.n} particles"
                )
            if not np.all(np.isfinite(seeds)):
                raise ValueError("init: non-finite values")
            x[: seeds.shape[0]] = np.clip(seeds, self.lo, self.hi)
        return x

    def _clamp_velocity(self, v: np.ndarray) -> np.ndarray:
        if self.vhi is None and not np.any(self.vlo):
            return v
        speed = np.abs(v)
        if self.vhi is not None:
            speed = np.minimum(speed, self.vhi)
        speed = np.maximum(speed, self.vlo)
        return np.where(v < 0, -speed, speed)

    def _enforce_bounds(self) -> None:
        # Absorbing walls: a coordinate that leaves the box is put on the wall and that
        # velocity component is zeroed, so the particle does not keep pushing outward.
        below, above = self.x < self.lo, self.x > self.hi
        out = below | above
        if out.any():
            self.x = np.clip(self.x, self.lo, self.hi)
            self.v[out] = 0.0

    def run(self) -> tuple[np.ndarray, float, int, int, np.ndarray, str]:
        f = self.evaluate(self.x)
        nfev = self.n
        pbest_x, pbest_f = self.x.copy(), f.copy()
        g = int(np.argmin(pbest_f))
        history = [pbest_f[g]]
        message = "maximum number of iterations reached"
        nit = 0
        for it in range(self.max_iter):
            r1 = self.rng.random((self.n, self.d))
            r2 = self.rng.random((self.n, self.d))
            gbest = pbest_x[g]
            # the EHS paper's eq. (10) / thesis eq. (3.2)
            self.v = (self.w[it] * self.v + self.c1 * r1 * (pbest_x - self.x)
                      + self.c2 * r2 * (gbest - self.x))
            self.v = self._clamp_velocity(self.v)
            # the EHS paper's eq. (11) / thesis eq. (3.3)
            self.x = self.x + self.v
            self._enforce_bounds()
            f = self.evaluate(self.x)
            nfev += self.n
            nit = it + 1
            better = f < pbest_f
            pbest_x[better] = self.x[better]
            pbest_f[better] = f[better]
            g = int(np.argmin(pbest_f))
            history.append(pbest_f[g])
            if self.progress and (nit % self.progress == 0 or nit == self.max_iter):
                log.info("  pso iter %5d/%d  best %.6g", nit, self.max_iter, pbest_f[g])
            if self.callback is not None:
                state = SwarmState(nit, pbest_x[g].copy(), float(pbest_f[g]), self.x.copy(),
                                   f.copy(), nfev)
                if self.callback(state):
                    message = "stopped by callback"
                    break
            if self._stalled(history):
                message = (f"best cost improved by less than tol={self.tol:g} (relative) "
                           f"over {self.patience} iterations")
                break
        return pbest_x[g].copy(), float(pbest_f[g]), nit, nfev, np.asarray(history), message

    def _stalled(self, history: list[float]) -> bool:
        if self.patience is None or len(history) <= self.patience:
            return False
        old, new = history[-1 - self.patience], history[-1]
        if not np.isfinite(old):
            return False
        return (old - new) <= self.tol * max(abs(old), 1e-300)


def minimize(
    cost: Callable[[np.ndarray], Any],
    bounds: Any,
    *,
    n_particles: int = 50,
    max_iter: int = 200,
    inertia: float | tuple[float, float] = (0.9, 0.4),
    c1: float = 2.0,
    c2: float = 2.0,
    v_max: float | None = 0.2,
    v_min: float = 0.0,
    init: Any = None,
    vectorized: bool = True,
    workers: int | Callable[[Callable, Iterable], Iterable] | None = None,
    seed: int | np.random.Generator | None = None,
    tol: float = 1e-6,
    patience: int | None = None,
    callback: Callable[[SwarmState], bool | None] | None = None,
    progress: bool | int = False,
    names: Sequence[str] | None = None,
) -> SwarmResult:
    r"""Minimize ``cost`` over a box with a global-best particle swarm.

    Parameters
    ----------
    cost : callable
        With ``vectorized=True`` (default) ``cost(X)`` gets the whole swarm, an
        ``(n_particles, n_dims)`` array, and returns ``(n_particles,)`` costs. With
        ``vectorized=False`` it gets one ``(n_dims,)`` vector and returns a float.
        Non-finite costs (nan, inf) count as ``+inf``: such particles never become a best.
    bounds : sequence of (lower, upper) pairs, shape (n_dims, 2)
        The search box; enforced every iteration.
    n_particles : int, default 50
        Swarm size (the EHS paper's Table 1 uses 500; the pneumatic thesis' Tables 5.1/5.3/5.5 use
        500/200/500).
    max_iter : int, default 200
        Iterations after the initial evaluation.
    inertia : float or (start, end), default (0.9, 0.4)
        A pair gives the linearly decreasing weight of the EHS paper's eq. (9),
        ``Q_i = Q_start - (Q_start - Q_end) i / max_iter``; a float is constant
        (1.0 gives the thesis' plain update, the pneumatic thesis' eqs. (3.2)-(3.3)).
    c1, c2 : float, default 2.0
        Cognitive and social acceleration coefficients (the EHS paper's Table 1: 2.1).
    v_max, v_min : float
        Speed limits per coordinate as fractions of that parameter's range
        (the EHS paper's Table 1: 0.2 and 0). ``v_max=None`` leaves speed unlimited.
    init : array_like, shape (k, n_dims), optional
        Positions for the first ``k`` particles (e.g. a known controller); clipped to the box.
        The others are uniform in the box.
    vectorized : bool, default True
        See ``cost``.
    workers : int or map-like callable, optional
        Only with ``vectorized=False``: an int runs a process pool of that size (-1: all
        cores; ``cost`` must be picklable), a callable such as ``Pool.map`` is used as is,
        and a Dask ``Client.map`` (``workers=client.map``) has its futures gathered in
        particle order.
    seed : int or numpy Generator, optional
        Same seed, same inputs: bit-identical result, whatever ``workers`` is.
    tol, patience : float, int
        Stop early when the best cost improved by no more than ``tol`` (relative to its
        value ``patience`` iterations ago) over the last ``patience`` iterations.
        ``patience=None`` (default) disables the early stop.
    callback : callable, optional
        ``callback(state: SwarmState)`` after every iteration; returning True stops.
    progress : bool or int
        Report the best cost every iteration (True) or every ``progress`` iterations, as
        INFO records of the ``servotune.optim.pso`` logger (``logging``; nothing is
        printed). For a value per iteration use ``callback``.
    names : sequence of str, optional
        Parameter names, used in error messages and ``summary()``.

    Returns
    -------
    SwarmResult
        ``x``, ``fun``, ``nit``, ``nfev``, ``history``, ``elapsed``, ``seed``, ``message``,
        ``success``; unpacks as ``x, fun``.

    Notes
    -----
    Each iteration ``i`` updates every particle ``p`` with velocity ``v``
    (the EHS paper's eqs. (10)-(11), thesis eqs. (3.2)-(3.3)):

    .. math::

        v_{i+1} = Q_i v_i + c_1 r_1 (P_{best} - p_i) + c_2 r_2 (G_{best} - p_i),\qquad
        p_{i+1} = p_i + v_{i+1}

    with ``r1, r2`` uniform in (0, 1) per coordinate. Each speed ``|v|`` is clamped to
    ``[v_min, v_max]`` times the parameter's range. Bounds policy: absorbing walls, a
    coordinate that leaves the box is set on the wall and its velocity component is zeroed.
    Initial velocities are uniform in ``±v_max`` times the range.

    Examples
    --------
    >>> import numpy as np
    >>> from servotune.optim.pso import minimize
    >>> res = minimize(lambda X: np.sum(X**2, axis=1), [(-5, 5)] * 3, seed=1)
    >>> bool(res.fun < 1e-6)
    True
    """
    b = as_bounds(bounds, names)
    n_particles = check_positive_int("n_particles", n_particles, minimum=2)
    check_alloc("n_particles", n_particles * b.shape[0], MAX_SWARM_COORDINATES,
                what=f"swarm coordinates ({n_particles:,} particles x {b.shape[0]} dimensions)")
    max_iter = check_positive_int("max_iter", max_iter)
    c1 = check_nonneg_float("c1", c1)
    c2 = check_nonneg_float("c2", c2)
    v_min = check_nonneg_float("v_min", v_min)
    if v_max is not None:
        v_max = check_nonneg_float("v_max", v_max)
        if v_max <= 0 or v_max < v_min:
            raise ValueError(f"v_max: expected > 0 and >= v_min, got {v_max}")
    tol = check_nonneg_float("tol", tol)
    if patience is not None:
        patience = check_positive_int("patience", patience)
    if callback is not None and not callable(callback):
        raise TypeError("callback: expected a callable")
    if not callable(cost):
        raise TypeError("cost: expected a callable")
    progress = int(progress) if progress not in (True,) else 1
    if isinstance(seed, np.random.Generator):
        rng, seed_value = seed, None
    else:
        if seed is not None:
            seed = check_nonneg_float("seed", seed)
            if seed != int(seed):
                raise ValueError(f"seed: expected an integer, got {seed}")
            seed = int(seed)
        rng, seed_value = np.random.default_rng(seed), seed

    evaluate = _Evaluator(cost, vectorized, workers, n_particles)
    t0 = time.perf_counter()
    try:
        swarm = _Swarm(evaluate, b, n_particles=n_particles, max_iter=max_iter, inertia=inertia,
                       c1=c1, c2=c2, v_max=v_max, v_min=v_min, init=init, rng=rng, tol=tol,
                       patience=patience, callback=callback, progress=progress)
        x, fun, nit, nfev, history, message = swarm.run()
    finally:
        evaluate.close()
    elapsed = time.perf_counter() - t0
    success = bool(np.isfinite(fun))
    if not success:
        message = "no particle had a finite cost; " + message
    return SwarmResult(x=x, fun=fun, nit=nit, nfev=nfev, history=history, elapsed=elapsed,
                       seed=seed_value, message=message, success=success,
                       names=tuple(names) if names is not None else None)
