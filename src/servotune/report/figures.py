"""Figures for the case-study report: save a matplotlib Figure as PNG and describe it.

The studies draw with the helpers here so that every figure of the report looks alike
(size, grid, labels) and is saved the same way: a PNG under the study's own folder of the
output directory plus a ``{"file", "caption"}`` entry that :mod:`servotune.report.html`
embeds. pyplot is imported inside the functions (Agg-safe, no display needed).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure  # (the same)

__all__ = ["new_figure", "save_figure", "plot_time_series", "mark_event", "plot_pzmap",
           "plot_bode", "plot_convergence"]

#: default figure size (inches) and resolution of the report's PNGs
FIGSIZE = (7.0, 3.6)
DPI = 110


def agg_figure(figsize: tuple[float, float] | None = None) -> Figure:
    """An empty non-interactive Figure on an Agg canvas (pyplot's defaults, no GUI window).

    What library code draws on instead of ``pyplot.subplots``: no global backend switch
    (``matplotlib.use``) and no pyplot figure registry to close.
    """
    # matplotlib loads only when a figure is drawn
    from matplotlib.backends.backend_agg import (
        FigureCanvasAgg,  # matplotlib loads only when a figure is drawn
    )
    from matplotlib.figure import Figure  # (the same)

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def new_figure(nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float] | None = None,
               sharex: bool = False) -> tuple[Figure, Axes | np.ndarray]:
    """A non-interactive Figure and its axes (Agg canvas, never a GUI window)."""
    # matplotlib loads only when a figure is drawn
    from matplotlib.backends.backend_agg import (
        FigureCanvasAgg,  # matplotlib loads only when a figure is drawn
    )
    from matplotlib.figure import Figure  # (the same)

    if figsize is None:
        figsize = (FIGSIZE[0], FIGSIZE[1] * (1 + 0.55 * (nrows - 1)))
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    for ax in axes.flat:
        ax.grid(True, alpha=0.35)
    return fig, (axes[0, 0] if nrows * ncols == 1 else axes.ravel())


def save_figure(fig: Figure, out_dir: str | Path, rel_path: str,
                caption: str) -> dict[str, str]:
    """Write ``fig`` to ``out_dir/rel_path`` (PNG) and return its report entry.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure; it is not shown and can be discarded afterwards.
    out_dir : path
        The report's output directory (``--out``).
    rel_path : str
        Path relative to ``out_dir``, e.g. ``"pneumatic/fig_5_10_bode_rls.png"``; must end
        in ``.png`` and stay inside ``out_dir``.
    caption : str
        Caption printed under the figure, naming the seed figure it reproduces.

    Returns
    -------
    dict
        ``{"file": rel_path, "caption": caption}``, the entry a study lists in ``"figures"``.
    """
    rel = Path(rel_path)
    if rel.is_absolute() or ".." in rel.parts or rel.suffix.lower() != ".png":
        raise ValueError(
            f"rel_path: expected a relative .png path inside out_dir, got {rel_path!r}")
    path = Path(out_dir) / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, format="png")
    return {"file": rel.as_posix(), "caption": str(caption)}


def plot_time_series(t: np.ndarray, series: Mapping[str, np.ndarray], *, title: str = "",
                     xlabel: str = "time (s)", ylabel: str = "",
                     lower: Mapping[str, np.ndarray] | None = None,
                     lower_ylabel: str = "") -> Figure:
    """Signals against time; optional second panel (error, speed, command) below.

    ``series`` maps a legend label to samples on ``t``; a label starting with ``"--"`` is
    drawn dashed (references). Returns the Figure.
    """
    t = np.asarray(t, dtype=float)
    nrows = 2 if lower else 1
    fig, axes = new_figure(nrows, 1, sharex=True)
    axes = np.atleast_1d(axes)
    for panel, data, ylab in ((axes[0], series, ylabel),
                              *(((axes[1], lower, lower_ylabel),) if lower else ())):
        for label, y in data.items():
            style = "--" if label.startswith("--") else "-"
            panel.plot(t[: len(y)], np.asarray(y, dtype=float)[: len(t)], style,
                       label=label.lstrip("-"), lw=1.2)
        panel.set_ylabel(ylab)
        if len(data) > 1:
            panel.legend(fontsize="small", loc="best")
    axes[0].set_title(title)
    axes[-1].set_xlabel(xlabel)
    return fig


def mark_event(fig: Figure, t: float, label: str) -> None:
    """Mark an event (a disturbance starting) with a dotted vertical line on every panel.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        A figure of signals against time, e.g. from :func:`plot_time_series`.
    t : float
        Time of the event in the axes' time unit (s).
    label : str
        Text written next to the line on the top panel.
    """
    for i, ax in enumerate(fig.axes):
        ax.axvline(t, color="tab:red", ls=":", lw=1.2)
        if i == 0:
            ax.annotate(label, xy=(t, 1.0), xycoords=("data", "axes fraction"),
                        xytext=(3, -12), textcoords="offset points", color="tab:red",
                        fontsize="small")


def plot_pzmap(poles: Sequence[complex], zeros: Sequence[complex], *, title: str = "",
               locus: np.ndarray | None = None, view: float | None = 1.6) -> Figure:
    """Pole-zero map in the z-plane with the unit circle (the pneumatic thesis' Figs. 5.8-5.9).

    ``locus`` (optional, complex array of shape (n_gains, n_poles)) adds the root-locus
    branches of the closed loop under proportional feedback. ``view`` is the half-width of
    the square shown around the origin (at least the largest pole); zeros outside it are
    listed in the title. ``None`` shows everything.
    """
    fig, ax = new_figure(figsize=(4.6, 4.4))
    th = np.linspace(0, 2 * np.pi, 400)
    ax.plot(np.cos(th), np.sin(th), "k:", lw=0.8, label="unit circle")
    if locus is not None and np.size(locus):
        loc = np.asarray(locus)
        # dots, not lines: branches are not tracked across gains
        ax.plot(loc.real.ravel(), loc.imag.ravel(), ".", color="tab:gray", ms=1.5,
                label="closed-loop poles, k > 0")
    p = np.asarray(poles, dtype=complex)
    z = np.asarray(zeros, dtype=complex)
    ax.plot(p.real, p.imag, "x", color="tab:red", ms=9, mew=2, label="poles")
    ax.plot(z.real, z.imag, "o", mfc="none", color="tab:blue", ms=8, mew=1.5, label="zeros")
    if view is not None:
        # square view around the origin: the unit circle, every pole and the zeros within
        # 3x the view, with room for the marker (a zero on the edge would be cut in half)
        box = np.concatenate([p, z[np.maximum(abs(z.real), abs(z.imag)) <= 3 * view]])
        reach = float(np.max(np.maximum(abs(box.real), abs(box.imag)), initial=0.0))
        lim = max(float(view), 1.15 * reach)
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        far = z[np.maximum(abs(z.real), abs(z.imag)) > lim]
        if far.size:
            title = (title + "\n" if title else "") + "zeros outside the view: " + ", ".join(
                f"{c.real:.3g}" + (f"{c.imag:+.3g}j" if abs(c.imag) > 1e-9 else "")
                for c in far)
    else:
        ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("Re z")
    ax.set_ylabel("Im z")
    ax.set_title(title, fontsize="medium")
    ax.legend(fontsize="small", loc="best")
    return fig


def plot_bode(omega: np.ndarray, mag: np.ndarray, phase_deg: np.ndarray, *, title: str = "",
              gm_db: float | None = None, pm_deg: float | None = None,
              labels: Sequence[str] | None = None) -> Figure:
    """Bode magnitude (dB) and phase (deg) against rad/s, margins in the title.

    ``mag`` and ``phase_deg`` are 1-D (one system) or 2-D (one row per system, with
    ``labels``).
    """
    omega = np.asarray(omega, dtype=float)
    mag = np.atleast_2d(np.asarray(mag, dtype=float))
    ph = np.atleast_2d(np.asarray(phase_deg, dtype=float))
    fig, (a1, a2) = new_figure(2, 1, sharex=True)
    for i in range(mag.shape[0]):
        lab = labels[i] if labels else None
        a1.semilogx(omega, 20 * np.log10(np.maximum(mag[i], 1e-300)), label=lab)
        a2.semilogx(omega, ph[i], label=lab)
    a1.set_ylabel("magnitude (dB)")
    a2.set_ylabel("phase (deg)")
    a2.set_xlabel("frequency (rad/s)")
    parts = [title] if title else []
    if gm_db is not None:
        parts.append(f"GM = {_fmt_margin(gm_db)} dB")
    if pm_deg is not None:
        parts.append(f"PM = {_fmt_margin(pm_deg)} deg")
    a1.set_title(", ".join(parts))
    if labels:
        a1.legend(fontsize="small", loc="best")
    return fig


def plot_convergence(histories: Mapping[str, Sequence[float]], *, title: str = "",
                     ylabel: str = "best cost") -> Figure:
    """Best cost per swarm iteration, log scale where all values are positive."""
    fig, ax = new_figure()
    all_pos = True
    for label, h in histories.items():
        h = np.asarray(h, dtype=float)
        ax.plot(np.arange(h.size), h, label=label)
        all_pos &= bool(np.all(h[np.isfinite(h)] > 0))
    if all_pos:
        ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if len(histories) > 1:
        ax.legend(fontsize="small", loc="best")
    return fig


def _fmt_margin(x: Any) -> str:
    x = float(x)
    return "inf" if np.isinf(x) else f"{x:.3g}"
