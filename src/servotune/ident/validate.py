"""Model validation (the pneumatic thesis sections 5.3-5.5, Figs. 5.4-5.12).

- :func:`~servotune.ident.metrics.fit_percent`, :func:`~servotune.ident.metrics.mse`
  (in :mod:`servotune.ident.metrics`, re-exported here).
- :func:`residual_test`: residual whiteness and input cross-correlation with confidence
  bounds, as MATLAB's ``resid``.
- :func:`validate`: simulation and one-step fits on held-out data, MSE, poles/zeros,
  margins, residual tests, in one :class:`ValidationReport` (``summary()``, ``plot()``).
- :func:`model_fits` / :func:`plot_model_fits`: several models' fits on one record.

Order selection is in :mod:`servotune.ident.selection`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import control as ct
import numpy as np
import scipy.signal as sig
from numpy.typing import ArrayLike
from scipy import stats

from servotune._checks import check_1d_finite, check_positive_int
from servotune._plotting import axes_for
from servotune.ident.arx import n_start
from servotune.ident.metrics import fit_percent, mse
from servotune.lti import margins

if TYPE_CHECKING:
    from collections.abc import Sequence

    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["fit_percent", "mse", "residual_test", "ResidualTest", "validate",
           "ValidationReport", "simulate_ic", "margins", "pole_zero_table", "model_fits",
           "plot_model_fits"]


def _xcorr(a: np.ndarray, b: np.ndarray, max_lag: int) -> np.ndarray:
    """Normalized cross-correlation r_ab(k) = sum a(t+k) b(t) / (N sa sb), k = 0..max_lag."""
    n = a.size
    a = a - a.mean()
    b = b - b.mean()
    norm = n * a.std() * b.std()
    if norm == 0:
        return np.zeros(max_lag + 1)
    return np.array([a[k:] @ b[:n - k] for k in range(max_lag + 1)]) / norm


@dataclass(frozen=True)
class ResidualTest:
    """Residual analysis as MATLAB ``resid``: whiteness and independence from the input.

    Attributes
    ----------
    lags : ndarray
        0..max_lag.
    acf : ndarray
        Residual autocorrelation (``acf[0] = 1``).
    ccf : ndarray
        Cross-correlation between input (leading) and residual, lags ``0..max_lag``.
    bound : float
        Confidence bound ``z / sqrt(N)`` (99 % by default).
    white, independent : bool
        No acf lag >= 1 / no ccf lag outside the bound.
    """

    lags: np.ndarray
    acf: np.ndarray
    ccf: np.ndarray
    bound: float
    confidence: float
    white: bool
    independent: bool

    def summary(self) -> str:
        out_a = int(np.sum(np.abs(self.acf[1:]) > self.bound))
        out_c = int(np.sum(np.abs(self.ccf) > self.bound))
        return (f"residuals: {'white' if self.white else 'NOT white'} ({out_a} of "
                f"{self.acf.size - 1} autocorrelation lags outside +/-{self.bound:.3g}), "
                f"{'independent of u' if self.independent else 'correlated with u'} "
                f"({out_c} of {self.ccf.size} cross-correlation lags outside), "
                f"{100 * self.confidence:g} % bounds")

    def plot(self, ax: Sequence[Axes] | None = None) -> Figure:
        """Residual autocorrelation and input cross-correlation with their bounds (two axes).

        Parameters
        ----------
        ax : Axes or sequence of Axes, optional
            Axes to draw on (as many as the plot has); a new figure by default.

        Returns
        -------
        matplotlib.figure.Figure
        """
        fig, axes = axes_for(ax, 2, figsize=(6, 5), sharex=True)
        for ax, r, title in ((axes[0], self.acf, "residual autocorrelation"),
                             (axes[1], self.ccf, "input-residual cross-correlation")):
            ax.stem(self.lags, r, basefmt=" ")
            ax.axhspan(-self.bound, self.bound, color="C1", alpha=0.2)
            ax.set_title(title)
            ax.grid(True, alpha=0.3)
        axes[1].set_xlabel("lag (samples)")
        return fig


def residual_test(e: ArrayLike, u: ArrayLike, *, max_lag: int = 25,
                  confidence: float = 0.99) -> ResidualTest:
    """Whiteness and input-independence tests of residuals ``e`` (MATLAB ``resid``).

    Under the null hypothesis each normalized correlation is approximately
    N(0, 1/N) (Ljung 1999 section 16.6), so the bound is ``z_{(1+c)/2} / sqrt(N)``.
    """
    e = check_1d_finite("e", e, min_len=3)
    u = check_1d_finite("u", u, min_len=3)
    if e.size != u.size:
        raise ValueError(f"u: expected {e.size} samples like e, got {u.size}")
    max_lag = check_positive_int("max_lag", max_lag)
    max_lag = min(max_lag, e.size - 2)
    if not 0 < confidence < 1:
        raise ValueError(f"confidence: expected a number in (0, 1), got {confidence!r}")
    bound = float(stats.norm.ppf(0.5 + confidence / 2) / np.sqrt(e.size))
    acf = _xcorr(e, e, max_lag)
    ccf = _xcorr(e, u, max_lag)
    return ResidualTest(np.arange(max_lag + 1), acf, ccf, bound, confidence,
                        bool(np.all(np.abs(acf[1:]) <= bound)),
                        bool(np.all(np.abs(ccf) <= bound)))


def pole_zero_table(sys: ct.LTI, decimals: int = 4) -> str:
    """Poles and zeros as the pneumatic thesis' Table 5.2 prints them."""
    def fmt(v):
        v = np.sort_complex(np.asarray(v))[::-1]
        out = []
        for z in v:
            if abs(z.imag) < 10 ** -(decimals + 2):
                out.append(f"{z.real:.{decimals}f}")
            else:
                out.append(f"{z.real:.{decimals}f} {'+' if z.imag > 0 else '-'} "
                           f"{abs(z.imag):.{decimals}f}i")
        return ", ".join(out) if out else "-"
    return f"poles: {fmt(sys.poles())}\nzeros: {fmt(sys.zeros())}"


def simulate_ic(sys: ct.TransferFunction, u: ArrayLike,
                y: ArrayLike | None = None) -> np.ndarray:
    """Free-run output of the discrete SISO ``sys`` for input ``u``.

    With ``y`` given, the initial state is the least-squares fit of the free response to
    ``y - forced response`` (MATLAB ``compare`` with estimated initial conditions): a
    validation segment cut from a running record does not start at rest, and a zero
    initial state would charge the model for the cut (the "high error at the beginning"
    of the pneumatic thesis' Fig. 5.7).
    """
    num = np.asarray(sys.num[0][0], float)
    den = np.asarray(sys.den[0][0], float)
    # python-control drops leading zeros of num; lfilter reads both in powers of z^-1
    if num.size < den.size:
        num = np.concatenate([np.zeros(den.size - num.size), num])
    u = np.asarray(u, float)
    y_forced = sig.lfilter(num, den, u)
    n = max(den.size, num.size) - 1
    if y is None or n == 0:
        return y_forced
    zero = np.zeros(u.size)
    free = np.column_stack([sig.lfilter(num, den, zero, zi=np.eye(n)[i])[0] for i in range(n)])
    x0, *_ = np.linalg.lstsq(free, np.asarray(y, float) - y_forced, rcond=None)
    return y_forced + free @ x0


@dataclass(frozen=True)
class ValidationReport:
    """How well a model explains a (held-out) record (the pneumatic thesis' Figs. 5.4-5.12).

    ``fit_sim``/``mse_sim`` compare the free-run simulation (what a controller designer
    relies on); ``fit_pred``/``mse_pred`` the one-step prediction (what ARX minimizes, and
    what the pneumatic thesis' Fig. 5.2 shows), which is always flattering at 1 ms sampling.
    """

    fit_sim: float
    fit_pred: float
    mse_sim: float
    mse_pred: float
    poles: np.ndarray
    zeros: np.ndarray
    gm_db: float
    pm_deg: float
    wg: float
    wp: float
    residuals: ResidualTest
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    y_sim: np.ndarray
    y_pred: np.ndarray
    model: object

    def summary(self) -> str:
        return "\n".join([
            f"fit (simulation)      {self.fit_sim:8.3f} %   mse {self.mse_sim:.6g}",
            f"fit (1-step predict.) {self.fit_pred:8.3f} %   mse {self.mse_pred:.6g}",
            f"gain margin {self.gm_db:.2f} dB at {self.wg:.4g} rad/s, phase margin "
            f"{self.pm_deg:.1f} deg at {self.wp:.4g} rad/s",
            pole_zero_table(self.model),
            self.residuals.summary(),
        ])

    def plot(self, ax: Sequence[Axes] | None = None, *, y_unit: str = "") -> Figure:
        """Measured vs simulated and predicted, error, residual tests, Bode, pole-zero map.

        Parameters
        ----------
        ax : sequence of six Axes, optional
            Axes to draw on (three rows of two, row-major); a new figure by default.
        y_unit : str, optional
            Unit of the output ``y`` for the axis labels (e.g. ``"cm"``); none by default.

        Returns
        -------
        matplotlib.figure.Figure
            Six panels: validation data, simulation error, Bode with margins, pole-zero
            map, residual autocorrelation and input cross-correlation.
        """
        fig, flat = axes_for(ax, 6, nrows=3, ncols=2, figsize=(11, 9))
        ax = np.array(flat, dtype=object).reshape(3, 2)
        ax[0, 0].plot(self.t, self.y, "k", lw=1, label="measured")
        ax[0, 0].plot(self.t, self.y_sim, "C0", lw=1, label=f"simulated ({self.fit_sim:.1f} %)")
        ax[0, 0].plot(self.t, self.y_pred, "C1--", lw=0.8,
                      label=f"1-step ({self.fit_pred:.1f} %)")
        unit = f" ({y_unit})" if y_unit else ""
        ax[0, 0].set_title("validation data")
        ax[0, 0].set_ylabel(f"output y{unit}")
        ax[0, 0].legend(fontsize=8)
        ax[1, 0].plot(self.t, self.y - self.y_sim, "C3", lw=0.8)
        ax[1, 0].set_title("simulation error")
        ax[1, 0].set_ylabel(f"y - simulated{unit}")
        ax[1, 0].set_xlabel("t (s)")
        self.residuals.plot(ax=[ax[2, 0], ax[2, 1]])
        dt = self.model.dt or float(self.t[1] - self.t[0])  # continuous: the data's rate
        w = np.logspace(np.log10(2 * np.pi * 0.01), np.log10(np.pi / dt), 400)
        mag, ph, w = ct.frequency_response(self.model, w)
        ax01 = ax[0, 1]
        ax01.semilogx(w, 20 * np.log10(np.abs(mag).ravel()), "C0")
        ax01.set_ylabel("|G| (dB)", color="C0")
        ax01b = ax01.twinx()
        ax01b.semilogx(w, np.degrees(np.unwrap(np.asarray(ph).ravel())), "C2")
        ax01b.axhline(-180.0, color="C2", lw=0.5, ls="--")
        ax01b.set_ylabel("phase (deg)", color="C2")
        for wx, style in ((self.wg, "C3:"), (self.wp, "C1:")):
            if np.isfinite(wx) and wx > 0:
                ax01.axvline(wx, color=style[:2], ls=":", lw=1)
        ax01.axhline(0.0, color="k", lw=0.5)
        ax01.set_title(f"Bode: GM {self.gm_db:.1f} dB at {self.wg:.3g} rad/s, "
                       f"PM {self.pm_deg:.0f} deg at {self.wp:.3g} rad/s", fontsize=9)
        ax01.set_xlabel("rad/s")
        th = np.linspace(0, 2 * np.pi, 200)
        ax[1, 1].plot(np.cos(th), np.sin(th), "k:", lw=0.8)
        ax[1, 1].plot(self.poles.real, self.poles.imag, "x", ms=8, label="poles")
        ax[1, 1].plot(self.zeros.real, self.zeros.imag, "o", mfc="none", label="zeros")
        ax[1, 1].set_aspect("equal")
        ax[1, 1].set_title("pole-zero map")
        ax[1, 1].set_xlabel("Re z")
        ax[1, 1].set_ylabel("Im z")
        # outside the axes: inside, the legend box hides zeros near the unit circle
        ax[1, 1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                        borderaxespad=0.0)
        for a in ax.flat:
            a.grid(True, alpha=0.3)
        fig.tight_layout()
        return fig


def validate(model: Any, u: ArrayLike, y: ArrayLike, *, t: ArrayLike | None = None,
             max_lag: int = 25, initial: str = "estimate") -> ValidationReport:
    """Validate ``model`` (an ident estimator or a discrete python-control system) on u, y.

    For an ARX/RLS estimator the one-step prediction uses its ``predict``; for an
    output-error model or a bare transfer function the one-step prediction of an OE
    structure is the simulation itself. Residuals are those of the criterion the model
    was fitted with (one-step for ARX, simulation for output error).
    ``initial="estimate"`` (default) fits the initial state of the simulation to the data
    (:func:`simulate_ic`); ``"zero"`` simulates from rest.
    """
    if initial not in ("estimate", "zero"):
        raise ValueError(f"initial: expected 'estimate' or 'zero', got {initial!r}")
    u = check_1d_finite("u", u, min_len=3)
    y = check_1d_finite("y", y, min_len=3)
    if u.size != y.size:
        raise ValueError(f"y: expected {u.size} samples like u, got {y.size}")
    sys = model.model_ if hasattr(model, "model_") else model
    # a continuous estimate (tfest) is simulated as the data saw it: ZOH-sampled, delayed
    sim_sys = getattr(model, "sampled_model_", sys)
    if sim_sys.dt in (None, 0):
        raise ValueError("model: continuous (dt = 0); validate it through its estimator "
                         "(which knows the sampling period) or sample it first (c2d)")
    y_sim = simulate_ic(sim_sys, u, y if initial == "estimate" else None)
    is_arx = hasattr(model, "predict") and hasattr(model, "na")
    if is_arx:
        # the first samples have no complete regressor: taken as measured, not scored
        s = n_start(model.na, model.nb, model.nk)
        y_pred = model.predict(u, y)
        y_pred[:s] = y[:s]
        res = residual_test((y - y_pred)[s:], u[s:], max_lag=max_lag)
    else:
        y_pred = y_sim
        res = residual_test(y - y_sim, u, max_lag=max_lag)
    gm, pm, wg, wp = margins(sys)
    dt = float(sim_sys.dt) if sim_sys.dt not in (None, True) else 1.0
    tt = np.arange(u.size) * dt if t is None else np.asarray(t, float)
    return ValidationReport(fit_percent(y, y_sim), fit_percent(y, y_pred), mse(y, y_sim),
                            mse(y, y_pred), np.asarray(sys.poles()), np.asarray(sys.zeros()),
                            gm, pm, wg, wp, res, tt, u, y, y_sim, y_pred, sys)


def _systems(models: dict) -> dict:
    if not models:
        raise ValueError("models: expected at least one model")
    return {k: (m.model_ if hasattr(m, "model_") else m) for k, m in models.items()}


def _check_uy(u: ArrayLike, y: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    u = check_1d_finite("u", u)
    y = check_1d_finite("y", y)
    if u.size != y.size:
        raise ValueError(f"y: expected {u.size} samples like u, got {y.size}")
    return u, y


def model_fits(models: dict, u: ArrayLike, y: ArrayLike, *,
               initial: str = "estimate") -> dict[str, float]:
    """Each model's simulated-output fit % on ``u, y`` (MATLAB ``compare``'s numbers).

    Parameters
    ----------
    models : dict
        Label -> ident estimator or discrete python-control system, e.g.
        ``{"RLS": g1, "PSO": g2}`` for the pneumatic thesis Fig. 5.12.
    u, y : array_like
        Input and measured output.
    initial : {"estimate", "zero"}
        Initial state of each simulation (:func:`simulate_ic`).

    Returns
    -------
    dict
        Label -> fit % (:func:`~servotune.ident.metrics.fit_percent`).
    """
    u, y = _check_uy(u, y)
    return {label: fit_percent(y, simulate_ic(sys, u, y if initial == "estimate" else None))
            for label, sys in _systems(models).items()}


def plot_model_fits(models: dict, u: ArrayLike, y: ArrayLike, *, t: ArrayLike | None = None,
                    initial: str = "estimate", ax: Axes | None = None) -> Figure:
    """Measured output and each model's simulated output with its fit % (MATLAB ``compare``).

    Parameters
    ----------
    models : dict
        Label -> ident estimator or discrete python-control system.
    u, y : array_like
        Input and measured output.
    t : array_like, optional
        Time axis (default ``k dt`` of the first model).
    initial : {"estimate", "zero"}
        Initial state of each simulation (:func:`simulate_ic`).
    ax : Axes, optional
        Axes to draw on; a new figure by default.

    Returns
    -------
    matplotlib.figure.Figure
    """
    u, y = _check_uy(u, y)
    systems = _systems(models)
    _, (ax,) = axes_for(ax, figsize=(7, 4))
    first = next(iter(systems.values()))
    dt = float(first.dt) if first.dt not in (None, True) else 1.0
    tt = np.arange(u.size) * dt if t is None else np.asarray(t, float)
    ax.plot(tt, y, "k", lw=1.2, label="measured", zorder=0)
    for label, sys in systems.items():
        ys = simulate_ic(sys, u, y if initial == "estimate" else None)
        ax.plot(tt, ys, lw=1, label=f"{label} ({fit_percent(y, ys):.1f} %)")
    ax.set_xlabel("t (s)")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    return ax.figure
