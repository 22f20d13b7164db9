"""The one rule of every ``plot(ax=None) -> Figure`` method: draw on given axes or new ones.

A leaf helper: pyplot loads only when a method is asked to create its own figure (library
code never selects a backend; the application does, e.g. the CLI's Agg).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["axes_for"]


def axes_for(ax: Any, n: int = 1, *, nrows: int | None = None, ncols: int = 1,
             **subplots_kw: Any) -> tuple[Figure, list]:
    """The figure and ``n`` axes to draw on.

    Parameters
    ----------
    ax : Axes, sequence of Axes or None
        The caller's axes (one, or ``n`` of them); None creates a figure with
        ``pyplot.subplots(nrows, ncols, **subplots_kw)``.
    n : int
        Number of axes the plot draws on.
    nrows, ncols : int
        Grid of a new figure (default ``n`` rows, one column).

    Returns
    -------
    fig : matplotlib.figure.Figure
    axes : list of Axes
        ``n`` axes in row-major order.
    """
    if ax is None:
        import matplotlib.pyplot as plt  # pyplot loads only when a figure is created

        fig, axes = plt.subplots(n if nrows is None else nrows, ncols, squeeze=False,
                                 **subplots_kw)
        return fig, list(axes.flat)
    axes = list(ax.flat) if hasattr(ax, "flat") else (
        list(ax) if isinstance(ax, list | tuple) else [ax])
    if len(axes) != n:
        raise ValueError(f"ax: expected {n} axes for this plot, got {len(axes)}")
    return axes[0].figure, axes
