"""Bounded Nelder-Mead, several searches in lockstep on a batched cost.

The local refinement after a swarm (:func:`servotune.robust.loopsyn_structured` uses it): each
search is a generator (:func:`nelder_mead_steps`) that yields the next point and receives its
cost, so :func:`lockstep_nelder_mead` can advance many searches with one batched call per
round, restart a collapsed simplex and drop the worse half of the searches at each quarter
of the budget.
"""

from __future__ import annotations

from collections.abc import Callable, Generator

import numpy as np

__all__ = ["nelder_mead_steps", "lockstep_nelder_mead"]


def nelder_mead_steps(x0: np.ndarray, f0: float, lo: np.ndarray, hi: np.ndarray,
                      step: float = 0.05) -> Generator[np.ndarray, float, None]:
    """Bounded Nelder-Mead as a generator: yields points to evaluate, receives their costs.

    Adaptive coefficients (Gao & Han 2012); vertices projected on the box. Written as a
    generator so that several searches advance in lockstep and share one batched call.
    Returns (by StopIteration) when the simplex has collapsed.

    Parameters
    ----------
    x0 : ndarray (d,)
        Start, inside ``[lo, hi]``.
    f0 : float
        Its cost.
    lo, hi : ndarray (d,)
        The box.
    step : float
        Initial simplex edge relative to ``|x0_i|`` (a fraction of the span for zeros).

    Yields
    ------
    ndarray (d,)
        The next point to evaluate; send its cost back.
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


def lockstep_nelder_mead(cost: Callable[[np.ndarray], np.ndarray], starts: np.ndarray,
                         fstarts: np.ndarray, bounds: np.ndarray,
                         budget: int) -> tuple[np.ndarray, float, int]:
    """Nelder-Mead from several starts in lockstep, restarted on collapse, with halving.

    Every round asks each live search for its next point and evaluates them all in one
    batched call. After each quarter of the budget the worse half of the searches is
    dropped (successive halving), so the budget flows to the most promising basins.

    Parameters
    ----------
    cost : callable
        Batched cost: ``(k, d)`` points to ``(k,)`` values.
    starts : ndarray (k, d)
        Starting points.
    fstarts : ndarray (k,)
        Their costs.
    bounds : ndarray (d, 2)
        Lower and upper bound per parameter.
    budget : int
        Most cost evaluations (points) to spend.

    Returns
    -------
    x : ndarray (d,)
        The best point found.
    fun : float
        Its cost.
    nfev : int
        Evaluations used.
    """
    lo, hi = bounds[:, 0], bounds[:, 1]
    k = len(starts)
    best_x = [np.asarray(s, float).copy() for s in starts]
    best_f = [float(f) for f in fstarts]
    gens = [nelder_mead_steps(best_x[i], best_f[i], lo, hi) for i in range(k)]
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
                gens[i] = nelder_mead_steps(best_x[i], best_f[i], lo, hi)
                pending[i] = next(gens[i])
        if checkpoints and used >= checkpoints[0] and len(live) > 1:
            checkpoints.pop(0)
            live = sorted(live, key=lambda i: best_f[i])[: max(1, len(live) // 2)]
    j = int(np.argmin(best_f))
    return best_x[j], best_f[j], used
