"""Classic PID tuning rules and a comparison table, the pneumatic thesis' sections 2.4.3 and 5.7.3.

* Ziegler-Nichols closed loop (ultimate sensitivity) from the model's ultimate gain and
  period (gain margin and phase-crossover frequency of the discrete model), and from a
  simulated relay experiment (Astrom-Hagglund 1984, the pneumatic thesis, sec. 2.4.3.3):
  ``Kp = 0.6 Ku, Ti = Pu/2, Td = Pu/8``.
* Ziegler-Nichols open loop (reaction curve) and Cohen-Coon from a first-order-plus-dead-time
  fit ``K e^{-Ls}/(T s + 1)`` of the model's step response (the pneumatic thesis' eq. (2.7): the
  controllability ratio ``L/T``).
* AMIGO (Astrom and Hagglund 2006, PID for FOPDT) and SIMC (Skogestad 2003, PI for FOPDT
  with ``tau_c = L``).

:func:`compare_rules` puts every rule, any extra gains (the thesis' Table 5.4 PSO and Table 5.8 ZN
values) and optionally a PSO tuning on the same plant, reference, saturation and criterion,
with Ms, GM, PM, overshoot and settling time. Unstable rows stay in the table, marked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import control as ct
import numpy as np
from scipy.optimize import least_squares

from servotune._checks import check_nonneg_float, check_positive_float
from servotune._plotting import axes_for
from servotune.controllers.pid import PID
from servotune.lti import loop_margins, to_discrete
from servotune.sim.loop import simulate
from servotune.tune import criteria as cr
from servotune.tune.pid import _reference

if TYPE_CHECKING:
    from collections.abc import Sequence

    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from servotune.tune.pid import TuningResult

__all__ = ["ultimate_gain", "RelayResult", "relay_experiment", "FOPDT", "fit_fopdt",
           "zn_closed_loop", "zn_open_loop", "cohen_coon", "amigo", "simc", "Comparison",
           "ComparisonRow", "compare_rules", "SEED001_GAINS"]

# : gains printed in the pneumatic thesis: Table 5.4 (PSO, single PID) and Table 5.8 (ZN, Saleem
# 2009)
SEED001_GAINS = {"thesis PSO (Table 5.4)": (1.5, 4.7568, 0.00062219),
                 "thesis ZN (Table 5.8)": (14.0, 6.0, 0.2)}


def _discrete(plant: ct.LTI, dt: float | None) -> ct.LTI:
    if plant.isdtime(strict=True):
        return plant
    if dt is None:
        raise ValueError("dt: a continuous plant needs the controller period dt")
    return to_discrete(plant, check_positive_float("dt", dt))


def ultimate_gain(plant: ct.LTI, dt: float | None = None) -> tuple[float, float]:
    """``(Ku, Pu)``: the proportional gain that puts the loop on the stability limit, and
    the period of the resulting oscillation (gain margin and phase crossover of ``plant``).
    """
    G = _discrete(plant, dt)
    gm, _, wpc, _ = loop_margins(G)
    if not np.isfinite(gm) or not np.isfinite(wpc) or wpc <= 0:
        raise ValueError("plant: no phase crossover, the ultimate gain is not defined")
    return float(gm), float(2 * math.pi / wpc)


class _Relay:
    """Relay with hysteresis, as a Controller (``u = d`` or ``-d`` around ``bias``)."""

    def __init__(self, d: float, eps: float, dt: float, bias: float = 0.0):
        self.d, self.eps, self.dt, self.bias = d, eps, dt, bias
        self.reset()

    def reset(self) -> None:
        self.state = 1.0

    def _next(self, r: float, y: float) -> float:
        e = r - y
        if e > self.eps:
            return 1.0
        if e < -self.eps:
            return -1.0
        return self.state

    def peek(self, r: float, y: float) -> float:
        return self.bias + self.d * self._next(r, y)

    def step(self, r: float, y: float) -> float:
        self.state = self._next(r, y)
        return self.bias + self.d * self.state

    def to_dict(self) -> dict[str, Any]:
        return {"type": "relay", "d": self.d, "eps": self.eps, "dt": self.dt}


@dataclass(frozen=True)
class RelayResult:
    """Outcome of :func:`relay_experiment`: ``ku = 4 d / (pi sqrt(a^2 - eps^2))``, ``pu``."""

    ku: float
    pu: float
    amplitude: float
    d: float
    eps: float
    periods: int
    t: np.ndarray = field(repr=False)
    y: np.ndarray = field(repr=False)
    u: np.ndarray = field(repr=False)

    def summary(self) -> str:
        return (f"relay experiment: d {self.d:g}, hysteresis {self.eps:g}, output amplitude "
                f"{self.amplitude:.4g}, period {self.pu:.4g} s over {self.periods} periods "
                f"-> Ku {self.ku:.4g}")

    def plot(self, ax: Sequence[Axes] | None = None) -> Figure:
        """Output and command of the relay experiment (``ax``: two axes to draw on).

        Parameters
        ----------
        ax : Axes or sequence of Axes, optional
            Axes to draw on (as many as the plot has); a new figure by default.

        Returns
        -------
        matplotlib.figure.Figure
        """
        fig, (a0, a1) = axes_for(ax, 2, sharex=True, figsize=(7, 4.5))
        a0.plot(self.t, self.y)
        a0.set_ylabel("y")
        a1.step(self.t, self.u, where="post")
        a1.set_ylabel("u (V)")
        a1.set_xlabel("time (s)")
        for ax in (a0, a1):
            ax.grid(True, alpha=0.3)
        fig.tight_layout()
        return fig


def relay_experiment(plant: Any, *, d: float = 1.0, eps: float = 0.0,
                     duration: float | None = None, dt: float | None = None,
                     setpoint: float = 0.0) -> RelayResult:
    """Simulate the Astrom-Hagglund relay test and estimate ``Ku`` and ``Pu``.

    The relay (amplitude ``d`` volts, hysteresis ``eps``) replaces the controller; after
    the transient the loop oscillates near the phase crossover. The amplitude and period
    are averaged over the last half of the run; the describing function gives
    ``Ku = 4 d / (pi sqrt(a^2 - eps^2))``. Works with LTI and nonlinear plants.
    """
    d = check_positive_float("d", d)
    eps = check_nonneg_float("eps", eps)
    if hasattr(plant, "isdtime") and plant.isdtime(strict=True):
        dt = float(plant.dt)
    if dt is None:
        raise ValueError("dt: a continuous or nonlinear plant needs the sample period dt")
    dt = check_positive_float("dt", dt)
    if duration is None:
        duration = 2000 * dt
    duration = check_positive_float("duration", duration)
    n = int(round(duration / dt)) + 1
    res = simulate(_Relay(d, eps, dt), plant, np.full(n, float(setpoint)))
    u = res.u
    # upward switches of the relay mark whole periods
    ups = np.flatnonzero(u[1:] > u[:-1])
    ups = ups[ups >= n // 2]
    if ups.size < 3:
        raise ValueError("relay_experiment: no sustained oscillation; lengthen duration or "
                         "check that the plant has a phase crossover")
    k0, k1 = ups[0], ups[-1]
    pu = (k1 - k0) * dt / (ups.size - 1)
    seg = res.y[k0:k1 + 1]
    a = 0.5 * (np.max(seg) - np.min(seg))
    if a <= eps:
        raise ValueError("relay_experiment: oscillation smaller than the hysteresis")
    ku = 4 * d / (math.pi * math.sqrt(a * a - eps * eps))
    return RelayResult(ku, pu, a, d, eps, int(ups.size - 1), res.t, res.y, res.u)


@dataclass(frozen=True)
class FOPDT:
    """First order plus dead time ``K e^{-L s} / (T s + 1)`` fitted to a step response."""

    K: float
    T: float
    L: float
    rms: float

    @property
    def ratio(self) -> float:
        """Controllability ratio ``L/T``, the pneumatic thesis' eq. (2.7)."""
        return self.L / self.T


def fit_fopdt(plant: ct.LTI, dt: float | None = None, t_end: float | None = None) -> FOPDT:
    """Least-squares FOPDT fit of the model's unit-step response.

    Initial guess by the two-point method (28.3 % and 63.2 % of the final value); ``L`` is
    kept >= one sample period, the delay the sampled loop has anyway (the rules below
    divide by ``L``).
    """
    G = _discrete(plant, dt)
    ts = float(G.dt)
    K = float(np.real(ct.dcgain(G)))
    if not np.isfinite(K) or K == 0:
        raise ValueError("plant: FOPDT fit needs a stable plant with a finite, non-zero DC gain")
    poles = G.poles()
    rho = float(np.max(np.abs(poles))) if poles.size else 0.0
    if rho >= 1:
        raise ValueError("plant: FOPDT fit needs an open-loop stable plant")
    if t_end is None:
        tau = -ts / math.log(rho) if rho > 0 else ts
        t_end = max(50 * ts, 8 * tau)
    t = np.arange(int(round(t_end / ts)) + 1) * ts
    y = np.asarray(ct.step_response(G, t).outputs, dtype=float).ravel()
    yn = y / K
    t28 = t[np.argmax(yn >= 0.283)]
    t63 = t[np.argmax(yn >= 0.632)]
    T0 = max(1.5 * (t63 - t28), ts)
    L0 = max(t63 - T0, ts)

    def model(p):
        k, T, L = p
        return np.where(t > L, k * (1 - np.exp(-(t - L) / T)), 0.0)

    fit = least_squares(lambda p: model(p) - y, [K, T0, L0],
                        bounds=([-np.inf, ts / 10, ts], [np.inf, 100 * t_end, t_end]))
    k, T, L = fit.x
    return FOPDT(float(k), float(T), float(L), float(np.sqrt(np.mean(fit.fun**2))))


def zn_closed_loop(ku: float, pu: float) -> tuple[float, float, float]:
    """Ziegler-Nichols ultimate-sensitivity PID: ``Kp 0.6 Ku, Ti Pu/2, Td Pu/8`` -> (kp, ki, kd)."""
    kp = 0.6 * ku
    return kp, kp / (pu / 2), kp * pu / 8


def zn_open_loop(m: FOPDT) -> tuple[float, float, float]:
    """Ziegler-Nichols reaction-curve PID: ``Kp 1.2 T/(K L), Ti 2L, Td L/2``."""
    kp = 1.2 * m.T / (m.K * m.L)
    return kp, kp / (2 * m.L), kp * 0.5 * m.L


def cohen_coon(m: FOPDT) -> tuple[float, float, float]:
    """Cohen-Coon PID (1953) for FOPDT, in terms of the ratio ``r = L/T`` (eq. (2.7))."""
    r = m.L / m.T
    kp = (1 / m.K) * (1 / r) * (4 / 3 + r / 4)
    ti = m.L * (32 + 6 * r) / (13 + 8 * r)
    td = m.L * 4 / (11 + 2 * r)
    return kp, kp / ti, kp * td


def amigo(m: FOPDT) -> tuple[float, float, float]:
    """AMIGO PID for FOPDT (Astrom and Hagglund 2006)."""
    L, T, K = m.L, m.T, m.K
    kp = (0.2 + 0.45 * T / L) / K
    ti = L * (0.4 * L + 0.8 * T) / (L + 0.1 * T)
    td = 0.5 * L * T / (0.3 * L + T)
    return kp, kp / ti, kp * td


def simc(m: FOPDT, tau_c: float | None = None) -> tuple[float, float, float]:
    """SIMC PI for FOPDT (Skogestad 2003): ``Kc = T / (K (tau_c + L))``,
    ``Ti = min(T, 4 (tau_c + L))``; ``tau_c = L`` by default (tight but robust)."""
    tc = m.L if tau_c is None else check_positive_float("tau_c", tau_c)
    kp = m.T / (m.K * (tc + m.L))
    ti = min(m.T, 4 * (tc + m.L))
    return kp, kp / ti, 0.0


@dataclass(frozen=True)
class ComparisonRow:
    method: str
    kp: float
    ki: float
    kd: float
    stable: bool
    value: float
    ms: float
    gm_db: float
    pm_deg: float
    overshoot: float
    settling_time: float
    note: str = ""
    applicable: bool = True


@dataclass(frozen=True)
class Comparison:
    """Every method on the same plant, reference, saturation and criterion."""

    rows: tuple[ComparisonRow, ...]
    criterion: str
    umin: float | None
    umax: float | None
    t_end: float
    simulations: dict = field(repr=False, default_factory=dict)

    def row(self, method: str) -> ComparisonRow:
        for r in self.rows:
            if r.method == method:
                return r
        raise KeyError(method)

    def summary(self) -> str:
        lim = "none" if self.umin is None and self.umax is None else \
            f"[{self.umin}, {self.umax}] V"
        head = (f"{'method':<24} {'kp':>9} {'ki':>9} {'kd':>9} {self.criterion:>10} "
                f"{'Ms':>6} {'GM dB':>7} {'PM deg':>7} {'OS %':>7} {'ts2% s':>7}  note")
        lines = [f"PID tuning comparison: criterion {self.criterion}, horizon {self.t_end:g} s, "
                 f"valve limits {lim}", head, "-" * len(head)]

        def f(v, fmt):
            return "inf" if not math.isfinite(v) else format(v, fmt)
        for r in self.rows:
            if not r.applicable:
                tail = f"{'n/a':>10} {'-':>6} {'-':>7} {'-':>7} {'-':>7} {'-':>7}"
            elif r.stable:
                tail = (f"{f(r.value, '10.4g')} {f(r.ms, '6.3f')} {f(r.gm_db, '7.2f')} "
                        f"{f(r.pm_deg, '7.1f')} {f(r.overshoot, '7.2f')} "
                        f"{f(r.settling_time, '7.3f')}")
            else:
                tail = f"{'UNSTABLE':>10} {'-':>6} {f(r.gm_db, '7.2f')} {'-':>7} {'-':>7} {'-':>7}"
            gains = f"{r.kp:9.4g} {r.ki:9.4g} {r.kd:9.4g}" if r.applicable else \
                f"{'-':>9} {'-':>9} {'-':>9}"
            lines.append(f"{r.method:<24} {gains} {tail}  {r.note}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        def num(v):
            return None if not math.isfinite(v) else float(v)
        return {"criterion": self.criterion, "t_end": self.t_end,
                "rows": [{k: (num(v) if isinstance(v, float) else v)
                          for k, v in r.__dict__.items()} for r in self.rows]}

    def plot(self, ax: Axes | None = None) -> Figure:
        """Step responses of the stable rows.

        Parameters
        ----------
        ax : Axes or sequence of Axes, optional
            Axes to draw on (as many as the plot has); a new figure by default.

        Returns
        -------
        matplotlib.figure.Figure
        """
        fig, (ax,) = axes_for(ax, figsize=(7, 4))
        for r in self.rows:
            sim = self.simulations.get(r.method)
            if sim is not None and r.stable:
                ax.plot(sim.t, sim.y, lw=1.1, label=r.method)
        if self.simulations:
            any_sim = next(iter(self.simulations.values()))
            ax.plot(any_sim.t, any_sim.r, "k--", lw=1, label="reference")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("y")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        return fig


def compare_rules(plant: ct.LTI, *, reference: Any = "step", t_end: float = 2.0,
                  criterion: Any = "itae", umin: float | None = -5.0, umax: float | None = 5.0,
                  n: float | None = None,
                  extra: dict[str, tuple[float, float, float]] | None = None,
                  tuned: TuningResult | None = None, relay: dict | None = None,
                  dt: float | None = None, load_disturbance: Any = None) -> Comparison:
    """Tune ``plant`` by every rule and evaluate all of them, plus ``extra`` gains and a
    ``tuned`` :class:`~servotune.tune.pid.TuningResult`, in one table.

    Each row: the closed loop with a PID (output limits ``umin``/``umax``, clamping
    anti-windup, derivative filter ``n``) simulated along ``reference``; the criterion,
    overshoot and 2 % settling time of that run; Ms, GM, PM of the linear loop. A row whose
    linear closed loop is unstable is kept and marked UNSTABLE (its saturated response may
    look bounded: it is a limit cycle, not a controller). ``load_disturbance`` (volts at the
    plant input, per sample) is present in every run.
    """
    G = _discrete(plant, dt)
    ts = float(G.dt)
    r = _reference(reference, check_positive_float("t_end", t_end), ts)
    weights = cr.parse_criterion(criterion)
    name = criterion if isinstance(criterion, str) else "+".join(weights)
    methods: list[tuple[str, tuple[float, float, float] | None, str]] = []
    try:
        ku, pu = ultimate_gain(G)
        methods.append(("ZN closed loop (Ku, Pu)", zn_closed_loop(ku, pu),
                        f"Ku {ku:.4g}, Pu {pu * 1e3:.4g} ms"))
    except ValueError as e:
        methods.append(("ZN closed loop (Ku, Pu)", None, str(e)))
    try:
        rr = relay_experiment(G, **(relay or {}))
        methods.append(("ZN closed loop (relay)", zn_closed_loop(rr.ku, rr.pu),
                        f"Ku {rr.ku:.4g}, Pu {rr.pu * 1e3:.4g} ms"))
    except ValueError as e:
        methods.append(("ZN closed loop (relay)", None, str(e)))
    try:
        m = fit_fopdt(G)
        note = f"FOPDT K {m.K:.4g}, T {m.T * 1e3:.4g} ms, L {m.L * 1e3:.4g} ms"
        methods += [("ZN open loop", zn_open_loop(m), note), ("Cohen-Coon", cohen_coon(m), note),
                    ("AMIGO", amigo(m), note), ("SIMC (PI)", simc(m), note)]
    except ValueError as e:
        for meth in ("ZN open loop", "Cohen-Coon", "AMIGO", "SIMC (PI)"):
            methods.append((meth, None, str(e)))
    for label, g in (extra or {}).items():
        methods.append((label, tuple(float(v) for v in g), "given"))
    if tuned is not None:
        g = tuned.gains
        methods.append((f"servotune PSO ({tuned.criterion})", (g["kp"], g["ki"], g["kd"]),
                        f"Ms <= {tuned.ms_max}" if tuned.ms_max else "no Ms constraint"))
    rows, sims = [], {}
    for label, g, note in methods:
        if g is None:
            rows.append(ComparisonRow(label, math.nan, math.nan, math.nan, False, math.inf,
                                      math.inf, math.nan, math.nan, math.inf, math.inf, note,
                                      applicable=False))
            continue
        pid = PID(*g, dt=ts, n=n, umin=umin, umax=umax)
        sim = simulate(pid, G, r, label=label, load_disturbance=load_disturbance)
        perf = cr.performance(sim)
        rob = cr.robustness(pid, G)
        sims[label] = sim
        rows.append(ComparisonRow(label, *map(float, g), rob.stable, perf.value(weights),
                                  rob.ms, rob.gm_db, rob.pm_deg, perf.overshoot,
                                  perf.settling_time, note))
    return Comparison(tuple(rows), name, umin, umax, float(t_end), sims)
