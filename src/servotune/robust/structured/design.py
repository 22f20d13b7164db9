"""The public function of fixed-structure loop shaping, :func:`loopsyn_structured`, and its
result (see :mod:`servotune.robust.structured` for the method).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import control as ct
import numpy as np

from servotune._checks import check_nonneg_float, check_positive_int
from servotune.optim.neldermead import lockstep_nelder_mead
from servotune.optim.pso import as_bounds, params_at_bounds
from servotune.optim.pso import minimize as pso_minimize
from servotune.robust.hinf import ss_data
from servotune.robust.ncf import (
    FEEDBACK,
    _ss,
    ncfsyn,
)
from servotune.robust.structured.cost import ShapedLoopCost
from servotune.robust.structured.structures import MIMOPI, Structure

if TYPE_CHECKING:
    from collections.abc import Iterator

    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from numpy.typing import ArrayLike

__all__ = ["StructuredResult", "loopsyn_structured"]


@dataclass(frozen=True)
class StructuredResult:
    """Outcome of :func:`loopsyn_structured`.

    Field names follow scipy's ``OptimizeResult`` (``x``, ``fun``, ``nit``, ``nfev``) like
    :class:`~servotune.optim.pso.SwarmResult`; the EHS paper's names are aliases: ``params``
    for ``x``, ``eps`` the margin (``fun = -eps``, the cost the swarm minimized),
    ``iterations``/``evaluations``/``seconds`` for ``nit``/``nfev``/``elapsed``.

    Attributes
    ----------
    x : ndarray
        Best parameters (e.g. p1..p8 of the EHS paper eq. (14)); negative feedback.
    eps : float
        Exact margin of ``K(x)`` in the shaped loop (AB13DD).
    K, Kinf : control.StateSpace
        Final controller ``K(x)`` and ``W1^-1 K W2^-1``.
    history : ndarray
        Exact best eps after the initial swarm and after every iteration (EHS paper Fig. 6).
    nit, nfev : int
        Swarm iterations; all margin evaluations (swarm, refinement and exact checks).
    elapsed : float
        Wall time (s).
    stages : dict
        eps contributed by each stage: ``init`` (best initial particle), ``swarm``,
        ``refine`` (local search on the swarm's best), each exact.
    at_bounds : tuple of str
        Parameters that ended on a bound of the search box (within 1 % of its span): the
        optimum may lie outside the box (widen it, or accept the constraint).
    """

    x: np.ndarray
    eps: float
    K: ct.StateSpace
    Kinf: ct.StateSpace
    history: np.ndarray
    nit: int
    nfev: int
    elapsed: float
    stages: dict = field(default_factory=dict)
    seed: int | None = None
    names: tuple[str, ...] = ()
    feedback: str = FEEDBACK
    exact_checks: int = 0
    at_bounds: tuple[str, ...] = ()

    @property
    def fun(self) -> float:
        """The minimized cost, ``-eps``."""
        return -self.eps

    @property
    def params(self) -> np.ndarray:
        """Alias of ``x`` (the EHS paper's p1..p8)."""
        return self.x

    @property
    def iterations(self) -> int:
        """Alias of ``nit``."""
        return self.nit

    @property
    def evaluations(self) -> int:
        """Alias of ``nfev``."""
        return self.nfev

    @property
    def seconds(self) -> float:
        """Alias of ``elapsed``."""
        return self.elapsed

    def __iter__(self) -> Iterator[np.ndarray | float]:
        return iter((self.x, self.eps))

    def summary(self) -> str:
        lines = [f"fixed-structure loop shaping: eps = {self.eps:.6g} (exact)",
                 f"  iterations {self.nit}, evaluations {self.nfev} "
                 f"({self.exact_checks} exact), {self.elapsed:.2f} s, seed {self.seed}",
                 "  stages: " + ", ".join(f"{k} {v:.4f}" for k, v in self.stages.items())]
        lines += [f"  {n} = {v:.6g}" for n, v in zip(self.names, self.x, strict=True)]
        if self.at_bounds:
            lines.append(f"  WARNING: {', '.join(self.at_bounds)} ended on a bound of the search "
                         "box; the optimum may lie outside it")
        lines.append(f"  ({self.feedback} feedback)")
        return "\n".join(lines)

    def plot(self, ax: Axes | None = None, label: str | None = None) -> Figure:
        """Best eps versus iteration (the EHS paper's Fig. 6).

        Parameters
        ----------
        ax : Axes or sequence of Axes, optional
            Axes to draw on (as many as the plot has); a new figure by default.
        label : str, optional
            Legend label of the curve.

        Returns
        -------
        matplotlib.figure.Figure
        """
        import matplotlib.pyplot as plt  # matplotlib loads only when a figure is drawn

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
    """Fixed-structure H-infinity loop shaping by PSO (the EHS paper's sec. III.B, eqs. (7)-(12)).

    Parameters
    ----------
    G : continuous control system
        The plant (any units).
    W1, W2 : control systems or matrices, optional
        Loop-shaping weights (stable, minimum phase, biproper); default identity.
    structure : Structure, default MIMOPI for the plant's size (the EHS paper's eq. (14))
    bounds : (n_params, 2), default ``[-60, 60]`` for every parameter (the EHS paper's Table 1)
    n_particles, max_iter, c, inertia, v_max, v_min :
        Swarm options, defaults from the EHS paper's Table 1 (500 particles, 100 iterations,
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
    The EHS paper's eq. (12) maximizes ``eps = 1/||T_zw||``; the swarm minimizes ``-eps`` (stable)
    or the graded instability penalty. On the EHS stand-in with the EHS paper's weights and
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
            xr, fr, used = lockstep_nelder_mead(cost, starts, fstarts, bounds, budget)
            evaluations += used
            eps_r = cost.eps_exact(xr)
            if eps_r > eps:
                x, eps = xr, eps_r
        stages["refine"] = eps
    evaluations += cost.n_exact
    x = np.asarray(x, float)
    return StructuredResult(x=x, eps=float(eps), K=structure.to_ss(x), Kinf=cost.kinf(x),
                            history=history, nit=res.nit, nfev=int(evaluations),
                            elapsed=time.perf_counter() - t0, stages=stages,
                            seed=seed, names=structure.names, exact_checks=cost.n_exact,
                            at_bounds=params_at_bounds(x, bounds, structure.names))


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
