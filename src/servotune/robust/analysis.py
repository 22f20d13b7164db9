"""Robustness of given controllers: margins on perturbed plants next to their nu-gap, and
closed-loop time responses (the EHS paper's Figs. 7-10).

Controllers are negative feedback, ``u = K (r - y)`` (see :mod:`servotune.robust.ncf`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import control as ct
import numpy as np

from servotune._plotting import axes_for
from servotune.robust.hinf import balance, is_stable, ss_data
from servotune.robust.ncf import _ss, nugap, shape_plant, shaped_margin

if TYPE_CHECKING:
    from collections.abc import Sequence

    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from numpy.typing import ArrayLike

__all__ = ["closed_loop", "step_response", "StepResponse", "robustness_table",
           "RobustnessTable"]


def closed_loop(G: ct.LTI, K: ct.LTI) -> ct.StateSpace:
    """Loop ``u = K (r - y) + d``, ``y = G u``: inputs ``[r; d]``, outputs ``[y; u]``.

    Both realizations are balanced first, so SI-unit plants integrate accurately.
    """
    Ag, Bg, Cg, Dg, dt = ss_data(G)
    Ak, Bk, Ck, Dk, dtk = ss_data(K)
    if dt or dtk:
        raise ValueError("closed_loop: expected continuous G and K")
    p, m = Dg.shape
    if Dk.shape != (m, p):
        raise ValueError(f"K: expected {m}x{p}, got {Dk.shape[0]}x{Dk.shape[1]}")
    Ag, Bg, Cg, _ = balance(Ag, Bg, Cg)
    Ak, Bk, Ck, _ = balance(Ak, Bk, Ck)
    ng, nk = Ag.shape[0], Ak.shape[0]
    # y = Cg x + Dg u,  u = Ck xi + Dk (r - y) + d  ->  (I + Dk Dg) u = Ck xi + Dk r - Dk Cg x + d
    Ei = np.linalg.inv(np.eye(m) + Dk @ Dg)
    Cu = Ei @ np.hstack([-Dk @ Cg, Ck])
    Du = Ei @ np.hstack([Dk, np.eye(m)])
    Cy = np.hstack([Cg, np.zeros((p, nk))]) + Dg @ Cu
    Dy = Dg @ Du
    A = np.block([[Ag, np.zeros((ng, nk))], [-Bk @ Cg, Ak]])
    A = A + np.vstack([Bg @ Cu, -Bk @ Dg @ Cu])
    B = np.vstack([Bg @ Du, np.hstack([Bk, np.zeros((nk, m))]) - Bk @ Dg @ Du])
    return ct.ss(A, B, np.vstack([Cy, Cu]), np.vstack([Dy, Du]))


@dataclass(frozen=True)
class StepResponse:
    """Closed-loop response: ``t``, outputs ``y`` (p, N), commands ``u`` (m, N)."""

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    reference: np.ndarray
    disturbance: np.ndarray
    stable: bool
    label: str = ""

    def summary(self) -> str:
        lines = [f"step response {self.label} ({'stable' if self.stable else 'UNSTABLE'})"]
        for i, yi in enumerate(self.y):
            lines.append(f"  y{i + 1}: final {yi[-1]:.4g}, peak {yi[np.argmax(np.abs(yi))]:.4g}")
        return "\n".join(lines)

    def plot(self, ax: Axes | Sequence[Axes] | None = None,
             names: Sequence[str] | None = None, **kw: Any) -> Figure:
        """One axis per output, side by side (``ax``: that many axes to draw on).

        Parameters
        ----------
        ax : Axes or sequence of Axes, optional
            Axes to draw on (as many as the plot has); a new figure by default.
        names : sequence of str, optional
            Output names for the axis labels.
        **kw
            Passed to ``Axes.plot``.

        Returns
        -------
        matplotlib.figure.Figure
        """
        p = self.y.shape[0]
        _, axes = axes_for(ax, p, nrows=1, ncols=p, figsize=(4 * p, 3.2))
        for i in range(p):
            axes[i].plot(self.t, self.y[i], label=self.label or None, **kw)
            axes[i].set_xlabel("time (s)")
            axes[i].set_ylabel(names[i] if names else f"y{i + 1}")
            axes[i].grid(True, alpha=0.3)
        return axes[0].figure


def step_response(G: ct.LTI | ArrayLike, K: ct.LTI | ArrayLike, t: ArrayLike, *,
                  reference: ArrayLike | None = None, disturbance: ArrayLike | None = None,
                  t_disturbance: float = 0.0, label: str = "") -> StepResponse:
    """Response to step references and an input-disturbance step (the EHS paper's Figs. 7-10).

    Parameters
    ----------
    G, K : continuous plant and negative-feedback controller
    t : array of times (s)
    reference : length-p vector of step amplitudes (default: unit step on channel 1)
    disturbance : length-m vector added to the commands from ``t_disturbance`` on
        (the EHS paper's Figs. 9-10: 0.3 on each valve)
    """
    G, K = _ss(G, "G"), _ss(K, "K")
    t = np.asarray(t, dtype=float)
    p, m = G.noutputs, G.ninputs
    r = np.zeros(p) if reference is None else np.asarray(reference, float).reshape(p)
    if reference is None:
        r[0] = 1.0
    d = np.zeros(m) if disturbance is None else np.asarray(disturbance, float).reshape(m)
    cl = closed_loop(G, K)
    stable = is_stable(np.asarray(cl.A)) if cl.nstates else True
    U = np.vstack([np.outer(r, np.ones_like(t)), np.outer(d, (t >= t_disturbance))])
    resp = ct.forced_response(cl, T=t, U=U)
    out = np.asarray(resp.outputs).reshape(p + m, -1)
    return StepResponse(t=t, y=out[:p], u=out[p:], reference=r, disturbance=d, stable=stable,
                        label=label)


@dataclass(frozen=True)
class RobustnessTable:
    """Margin of each controller on each perturbed plant, next to the plants' nu-gap.

    ``rows``: ``(plant, nu_gap, {controller: margin})``; robust stability is guaranteed
    where ``nu_gap < b_nominal`` of that controller (Vinnicombe).
    """

    plants: tuple[str, ...]
    controllers: tuple[str, ...]
    nu_gap: np.ndarray
    margins: np.ndarray          # (n_plants, n_controllers)
    nominal: np.ndarray          # (n_controllers,) margin on the nominal shaped plant
    stable: np.ndarray           # (n_plants, n_controllers)

    def rows(self) -> list[list]:
        out = []
        for i, name in enumerate(self.plants):
            row = [name, round(float(self.nu_gap[i]), 4)]
            for j in range(len(self.controllers)):
                row += [round(float(self.margins[i, j]), 4),
                        "yes" if self.nu_gap[i] < self.nominal[j] else "no"]
            out.append(row)
        return out

    def columns(self) -> list[str]:
        cols = ["plant", "nu-gap to nominal"]
        for c in self.controllers:
            cols += [f"b ({c})", f"guaranteed by nu-gap ({c})"]
        return cols

    def summary(self) -> str:
        cols = self.columns()
        lines = [" | ".join(cols)]
        lines += [" | ".join(str(v) for v in row) for row in self.rows()]
        return "\n".join(lines)

    def plot(self, ax: Axes | None = None) -> Figure:
        """Margins and nu-gap of every plant of the table.

        Parameters
        ----------
        ax : Axes or sequence of Axes, optional
            Axes to draw on (as many as the plot has); a new figure by default.

        Returns
        -------
        matplotlib.figure.Figure
        """
        fig, (ax,) = axes_for(ax, figsize=(7, 3.5))
        x = np.arange(len(self.plants))
        ax.plot(x, self.nu_gap, "ks-", label="nu-gap to nominal")
        for j, c in enumerate(self.controllers):
            ax.plot(x, self.margins[:, j], "o-", label=f"b, {c}")
        ax.set_xticks(x, self.plants, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel("margin / gap")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        return fig


def robustness_table(G: ct.LTI | ArrayLike, plants: Mapping[str, object],
                     controllers: Mapping[str, object], W1: ct.LTI | ArrayLike | None = None,
                     W2: ct.LTI | ArrayLike | None = None) -> RobustnessTable:
    """Margins ``b(Gs_i, W1^-1 K W2^-1)`` of final controllers on perturbed plants ``G_i``
    and the nu-gap ``delta_nu(Gs, Gs_i)`` of the shaped plants (all exact norms)."""
    if not plants or not controllers:
        raise ValueError("plants, controllers: expected at least one of each")
    Gs = shape_plant(G, W1 if W1 is not None else np.eye(_ss(G, "G").ninputs), W2)
    names_p, names_c = tuple(plants), tuple(controllers)
    gaps = np.zeros(len(names_p))
    marg = np.zeros((len(names_p), len(names_c)))
    stab = np.zeros_like(marg, dtype=bool)
    W1_ = W1 if W1 is not None else np.eye(_ss(G, "G").ninputs)
    for i, name in enumerate(names_p):
        Gi = plants[name]
        gaps[i] = nugap(Gs, shape_plant(Gi, W1_, W2))
        for j, c in enumerate(names_c):
            marg[i, j] = shaped_margin(Gi, controllers[c], W1_, W2)
            stab[i, j] = marg[i, j] > 0
    nominal = np.array([shaped_margin(G, controllers[c], W1_, W2) for c in names_c])
    return RobustnessTable(plants=names_p, controllers=names_c, nu_gap=gaps, margins=marg,
                           nominal=nominal, stable=stab)
