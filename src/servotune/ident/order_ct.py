"""Order selection for continuous-time transfer functions: a scan over (poles, zeros).

Every pair ``n_poles`` in the given range, ``n_zeros = 0 .. n_poles - 1``, is fitted by
:class:`servotune.ident.tfest.TFEst` on the estimation data and scored by the simulation
fit on the validation data, with AIC on the estimation loss. Unstable estimates are kept
in the table but never chosen as best.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from servotune._checks import check_1d_finite, check_positive_float
from servotune.ident.metrics import fit_percent
from servotune.ident.selection import parse_orders
from servotune.ident.tfest import TFEst
from servotune.ident.validate import simulate_ic

__all__ = ["TFOrderScan", "tf_order_scan"]


@dataclass(frozen=True)
class TFOrderScan:
    """Candidates ranked by validation fit (simulation).

    Attributes
    ----------
    rows : tuple of dict
        One per candidate: ``np``, ``nz``, ``n_params``, ``fit_val``, ``fit_est``, ``loss``,
        ``aic``, ``stable``.
    best : tuple of int
        ``(np, nz)`` of the stable candidate with the highest validation fit.
    best_aic : tuple of int
        ``(np, nz)`` with the lowest AIC among the stable ones.
    """

    rows: tuple[dict, ...]
    best: tuple[int, int]
    best_aic: tuple[int, int]

    def summary(self) -> str:
        lines = ["order scan (tfest, continuous); ranked by validation fit (simulation)",
                 "  np  nz  params   fit_val %   fit_est %        loss         AIC  stable"]
        for r in sorted(self.rows, key=lambda r: -r["fit_val"]):
            lines.append(f"  {r['np']:2d}  {r['nz']:2d}  {r['n_params']:6d}  "
                         f"{r['fit_val']:10.3f}  {r['fit_est']:10.3f}  {r['loss']:10.4g}  "
                         f"{r['aic']:10.4f}  {'yes' if r['stable'] else 'NO'}")
        lines.append(f"best by validation fit: np = {self.best[0]}, nz = {self.best[1]}; "
                     f"by AIC: np = {self.best_aic[0]}, nz = {self.best_aic[1]}")
        return "\n".join(lines)


def tf_order_scan(u: ArrayLike, y: ArrayLike, u_val: ArrayLike, y_val: ArrayLike,
                  poles: Iterable[int] | str = "1..4", *, dt: float, delay: float = 0.0,
                  cutoff: float | None = None) -> TFOrderScan:
    """Fit every ``(np, nz)`` with ``np`` in ``poles`` and ``nz < np``, and rank them.

    Parameters
    ----------
    u, y : array_like
        Estimation data.
    u_val, y_val : array_like
        Validation data.
    poles : iterable of int or str, default "1..4"
        Numbers of poles (``"LO..HI"`` or a comma list).
    dt : float
        Sampling period (s).
    delay, cutoff
        Passed to :class:`~servotune.ident.tfest.TFEst`.

    Returns
    -------
    TFOrderScan

    Notes
    -----
    :math:`AIC = \\log V + 2d/N` with ``V`` the estimation mean squared simulation error,
    ``d = np + nz + 1`` parameters and ``N`` samples.
    """
    dt = check_positive_float("dt", dt)
    u, y = check_1d_finite("u", u), check_1d_finite("y", y)
    u_val, y_val = check_1d_finite("u_val", u_val), check_1d_finite("y_val", y_val)
    candidates = parse_orders(poles)
    rows = []
    for n in candidates:
        for m in range(n):
            est = TFEst(n, m, delay=delay, cutoff=cutoff, dt=dt).fit(u, y)
            e = y - est.simulate(u)
            loss = float(e @ e / e.size)
            d = n + m + 1
            rows.append({
                "np": n, "nz": m, "n_params": d, "loss": loss,
                "fit_val": fit_percent(y_val, simulate_ic(est.sampled_model_, u_val, y_val)),
                "fit_est": fit_percent(y, y - e),
                "aic": float(np.log(loss) + 2 * d / e.size) if loss > 0 else -np.inf,
                "stable": est.stable_,
            })
    ok = [r for r in rows if r["stable"]] or rows
    best = max(ok, key=lambda r: r["fit_val"])
    best_aic = min(ok, key=lambda r: r["aic"])
    return TFOrderScan(tuple(rows), (best["np"], best["nz"]), (best_aic["np"], best_aic["nz"]))
