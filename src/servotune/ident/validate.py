"""Model validation and order selection (seed 001 sections 5.3-5.5, Figs. 5.4-5.12).

- :func:`fit_percent`: normalized RMSE fit, as MATLAB's ``compare``.
- :func:`residual_test`: residual whiteness and input cross-correlation with confidence
  bounds, as MATLAB's ``resid``.
- :func:`validate`: simulation and one-step fits on held-out data, MSE, poles/zeros,
  margins, residual tests, in one :class:`ValidationReport` (``summary()``, ``plot()``).
- :func:`order_scan`: na = nb = 1..8 ranked by validation fit, AIC and FPE (the seed's
  future-work item "detecting the system's order", section 6).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats

from servotune._checks import check_1d_finite, check_positive_int

if TYPE_CHECKING:
    from collections.abc import Sequence

    import control as ct
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["fit_percent", "mse", "residual_test", "ResidualTest", "validate",
           "ValidationReport", "simulate_ic", "order_scan", "OrderScan", "margins",
           "pole_zero_table", "parse_orders", "compare"]


def fit_percent(y: ArrayLike, yhat: ArrayLike) -> float:
    r"""Normalized RMSE fit in percent, MATLAB ``compare``:
    :math:`100\,(1 - \|y - \hat y\| / \|y - \bar y\|)`.

    100 is a perfect fit, 0 is no better than the mean, negative is worse.
    """
    y = check_1d_finite("y", y)
    yhat = check_1d_finite("yhat", yhat)
    if y.size != yhat.size:
        raise ValueError(f"yhat: expected {y.size} samples like y, got {yhat.size}")
    den = np.linalg.norm(y - y.mean())
    if den == 0:
        raise ValueError("y: constant output, fit percent is undefined")
    return float(100.0 * (1.0 - np.linalg.norm(y - yhat) / den))


def mse(y: ArrayLike, yhat: ArrayLike) -> float:
    """Mean squared error."""
    e = check_1d_finite("y", y) - check_1d_finite("yhat", yhat)
    return float(e @ e / e.size)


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

    def plot(self, axes: Sequence[Axes] | None = None) -> Figure:
        import matplotlib.pyplot as plt

        if axes is None:
            fig, axes = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
        fig = axes[0].figure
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


def margins(sys: ct.LTI) -> tuple[float, float, float, float]:
    """Gain margin (dB), phase margin (deg) and their crossover frequencies (rad/s).

    Of the loop gain ``sys`` itself under unity negative feedback (python-control
    ``margin``); ``inf`` when there is no crossover.
    """
    import warnings

    import control as ct

    with warnings.catch_warnings():
        # python-control falls back to a frequency grid near z = 1 and says so
        warnings.simplefilter("ignore", UserWarning)
        gm, pm, wg, wp = ct.margin(sys)
    gm_db = float(20 * np.log10(gm)) if np.isfinite(gm) and gm > 0 else float("inf")
    return gm_db, float(pm), float(wg), float(wp)


def pole_zero_table(sys: ct.LTI, decimals: int = 4) -> str:
    """Poles and zeros as seed 001 Table 5.2 prints them."""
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
    of seed 001 Fig. 5.7).
    """
    import scipy.signal as sig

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
    """How well a model explains a (held-out) record; seed 001 Figs. 5.4-5.12 in one place.

    ``fit_sim``/``mse_sim`` compare the free-run simulation (what a controller designer
    relies on); ``fit_pred``/``mse_pred`` the one-step prediction (what ARX minimizes, and
    what seed 001 Fig. 5.2 shows), which is always flattering at 1 ms sampling.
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

    def plot(self) -> Figure:
        """Measured vs simulated and predicted, error, residual tests, Bode, pole-zero map."""
        import control as ct
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(3, 2, figsize=(11, 9))
        ax[0, 0].plot(self.t, self.y, "k", lw=1, label="measured")
        ax[0, 0].plot(self.t, self.y_sim, "C0", lw=1, label=f"simulated ({self.fit_sim:.1f} %)")
        ax[0, 0].plot(self.t, self.y_pred, "C1--", lw=0.8,
                      label=f"1-step ({self.fit_pred:.1f} %)")
        ax[0, 0].set_title("validation data")
        ax[0, 0].legend(fontsize=8)
        ax[1, 0].plot(self.t, self.y - self.y_sim, "C3", lw=0.8)
        ax[1, 0].set_title("simulation error")
        ax[1, 0].set_xlabel("t (s)")
        self.residuals.plot(axes=[ax[2, 0], ax[2, 1]])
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
        ax[1, 1].legend(fontsize=8)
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
        from servotune.ident.arx import n_start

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


def compare(models: dict, u: ArrayLike, y: ArrayLike, *, t: ArrayLike | None = None,
            initial: str = "estimate",
            ax: Axes | None = None) -> tuple[Figure, dict[str, float]]:
    """Measured output and each model's simulated output with its fit %, MATLAB ``compare``.

    ``models`` maps a label to an ident estimator or a discrete python-control system, e.g.
    ``{"RLS": g1, "PSO": g2}`` for seed 001 Fig. 5.12. Returns ``(figure, {label: fit %})``.
    """
    import matplotlib.pyplot as plt

    u = check_1d_finite("u", u)
    y = check_1d_finite("y", y)
    if u.size != y.size:
        raise ValueError(f"y: expected {u.size} samples like u, got {y.size}")
    if not models:
        raise ValueError("models: expected at least one model")
    if ax is None:
        fig, ax = plt.subplots(figsize=(7, 4))
    fig = ax.figure
    systems = {k: (m.model_ if hasattr(m, "model_") else m) for k, m in models.items()}
    first = next(iter(systems.values()))
    dt = float(first.dt) if first.dt not in (None, True) else 1.0
    tt = np.arange(u.size) * dt if t is None else np.asarray(t, float)
    ax.plot(tt, y, "k", lw=1.2, label="measured", zorder=0)
    fits = {}
    for label, sys in systems.items():
        ys = simulate_ic(sys, u, y if initial == "estimate" else None)
        fits[label] = fit_percent(y, ys)
        ax.plot(tt, ys, lw=1, label=f"{label} ({fits[label]:.1f} %)")
    ax.set_xlabel("t (s)")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    return fig, fits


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

    def plot(self) -> Figure:
        import matplotlib.pyplot as plt

        n = [r["n"] for r in self.rows]
        fig, ax = plt.subplots(figsize=(6, 3.5))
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
    from servotune.ident.arx import ARX, RLS, n_start
    from servotune.ident.oe import OutputErrorPSO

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
