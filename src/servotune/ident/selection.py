"""Model order selection (the pneumatic thesis' future-work item "detecting the system's
order", section 6): na = nb = 1..8 ranked by validation fit, AIC and FPE.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from servotune._checks import check_1d_finite
from servotune._plotting import axes_for
from servotune.ident.arx import ARX, RLS, n_start
from servotune.ident.metrics import fit_percent
from servotune.ident.oe import OutputErrorPSO
from servotune.ident.validate import simulate_ic

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["parse_orders", "OrderScan", "order_scan"]


def parse_orders(spec: Iterable[int] | str | int) -> list[int]:
    """``"1..8"``, ``"2,4,6"``, an int or an iterable of ints -> sorted unique orders >= 1."""
    if isinstance(spec, str):
        s = spec.strip()
        try:
            if ".." in s:
                lo, hi = (int(v) for v in s.split(".."))
                orders = list(range(lo, hi + 1))
            else:
                orders = [int(v) for v in s.split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"orders: expected 'LO..HI' or a comma list, got {spec!r}") from None
    elif isinstance(spec, int | np.integer):
        orders = [int(spec)]
    else:
        orders = [int(v) for v in spec]
    if not orders or min(orders) < 1:
        raise ValueError(f"orders: expected orders >= 1, got {spec!r}")
    return sorted(set(orders))


@dataclass(frozen=True)
class OrderScan:
    """Candidate orders ranked by validation fit (simulation), with AIC and FPE.

    ``rows``: one dict per order, keys ``n`` (na = nb), ``n_params``, ``fit_val``,
    ``fit_est``, ``loss`` (estimation MSE of the fitted criterion), ``aic``, ``fpe``.
    ``best``: the order with the highest validation fit; ``best_aic``: lowest AIC.
    """

    rows: tuple[dict, ...]
    method: str
    nk: int
    best: int
    best_aic: int
    best_fpe: int

    def summary(self) -> str:
        lines = [f"order scan ({self.method}, na = nb = n, nk = {self.nk}); ranked by "
                 f"validation fit (simulation)",
                 "   n  params   fit_val %   fit_est %        loss         AIC         FPE"]
        for r in sorted(self.rows, key=lambda r: -r["fit_val"]):
            lines.append(f"  {r['n']:2d}  {r['n_params']:6d}  {r['fit_val']:10.3f}  "
                         f"{r['fit_est']:10.3f}  {r['loss']:10.4g}  {r['aic']:10.4f}  "
                         f"{r['fpe']:10.4g}")
        lines.append(f"best by validation fit: n = {self.best}; by AIC: n = {self.best_aic}; "
                     f"by FPE: n = {self.best_fpe}")
        return "\n".join(lines)

    def plot(self, ax: Axes | None = None) -> Figure:
        """Validation fit and AIC versus order.

        Parameters
        ----------
        ax : Axes or sequence of Axes, optional
            Axes to draw on (as many as the plot has); a new figure by default.

        Returns
        -------
        matplotlib.figure.Figure
        """
        n = [r["n"] for r in self.rows]
        fig, (ax,) = axes_for(ax, figsize=(6, 3.5))
        ax.plot(n, [r["fit_val"] for r in self.rows], "o-", label="validation fit %")
        ax.set_xlabel("order n (na = nb)")
        ax.set_ylabel("fit %")
        ax2 = ax.twinx()
        ax2.plot(n, [r["aic"] for r in self.rows], "s--C1", label="AIC")
        ax2.set_ylabel("AIC")
        ax.grid(True, alpha=0.3)
        fig.legend(loc="lower right", fontsize=8)
        return fig


def order_scan(u: ArrayLike, y: ArrayLike, orders: Iterable[int] | str = "1..8", *,
               nk: int = 1, dt: float = 1.0, method: str = "arx",
               validate_fraction: float = 0.3, u_val: ArrayLike | None = None,
               y_val: ArrayLike | None = None, oe_options: dict | None = None) -> OrderScan:
    r"""Fit na = nb = n for each order and rank them.

    Parameters
    ----------
    u, y : array_like
        Estimation data (or the whole record when ``u_val``/``y_val`` are not given; the
        last ``validate_fraction`` is then held out).
    orders : iterable of int or str, default "1..8"
    nk : int
        Input delay.
    method : {"arx", "rls", "oe"}
        Estimator for every candidate; ``"oe"`` runs :class:`OutputErrorPSO`
        (``oe_options`` passed through, e.g. a smaller swarm).

    Returns
    -------
    OrderScan

    Notes
    -----
    With ``d`` parameters, ``N`` estimation equations and loss ``V`` (mean squared error of
    the fitted criterion): :math:`AIC = \log V + 2d/N` (MATLAB ``aic(..., 'nAIC')``) and
    :math:`FPE = V (1 + d/N)/(1 - d/N)` (Akaike's final prediction error).
    """
    u = check_1d_finite("u", u)
    y = check_1d_finite("y", y)
    if method not in ("arx", "rls", "oe"):
        raise ValueError(f"method: expected 'arx', 'rls' or 'oe', got {method!r}")
    if (u_val is None) != (y_val is None):
        raise ValueError("y_val: give both u_val and y_val, or neither")
    if u_val is None:
        f = float(validate_fraction)
        if not 0 < f < 1:
            raise ValueError(f"validate_fraction: expected a number in (0, 1), got {f!r}")
        n_est = u.size - int(round(f * u.size))
        u, u_val, y, y_val = u[:n_est], u[n_est:], y[:n_est], y[n_est:]
    u_val = check_1d_finite("u_val", u_val)
    y_val = check_1d_finite("y_val", y_val)
    rows = []
    candidates = list(parse_orders(orders))
    # refuse up front an order the record cannot determine (instead of fitting every
    # order below it first, which for a typo like 1..3000 takes minutes)
    hi = max(candidates)
    need = n_start(hi, hi, nk) + 2 * hi
    if u.size < need:
        fit_ok = [k for k in candidates if u.size >= n_start(k, k, nk) + 2 * k]
        top = f"; orders up to {max(fit_ok)} fit" if fit_ok else ""
        raise ValueError(f"orders: order {hi} needs at least {need} estimation samples, got "
                         f"{u.size}{top}")
    for n in candidates:
        if method == "oe":
            m = OutputErrorPSO(n, n, nk, dt=dt, **(oe_options or {})).fit(u, y)
            e = y - m.simulate(u)
            loss, n_eq = float(e @ e / e.size), e.size
        else:
            m = (ARX(n, n, nk, dt=dt) if method == "arx" else RLS(n, n, nk, dt=dt)).fit(u, y)
            loss, n_eq = m.loss_, u.size - n_start(n, n, nk)
        d = 2 * n
        rows.append({
            "n": n, "n_params": d, "loss": loss,
            "fit_val": fit_percent(y_val, simulate_ic(m.model_, u_val, y_val)),
            "fit_est": fit_percent(y, m.simulate(u)),
            "aic": float(np.log(loss) + 2 * d / n_eq) if loss > 0 else -np.inf,
            "fpe": float(loss * (1 + d / n_eq) / (1 - d / n_eq)),
        })
    best = max(rows, key=lambda r: r["fit_val"])["n"]
    best_aic = min(rows, key=lambda r: r["aic"])["n"]
    best_fpe = min(rows, key=lambda r: r["fpe"])["n"]
    return OrderScan(tuple(rows), method, nk, best, best_aic, best_fpe)
