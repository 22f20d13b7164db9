"""PSO tuning of single and cascaded PID loops, the pneumatic thesis' chapter 4 and section 5.6.

The thesis tunes off-line on the identified model with a particle swarm minimizing an error
criterion (Tables 5.3-5.6). servotune does the same with three differences that matter:

* the whole swarm is simulated at once by the batched kernels of :mod:`servotune.sim.batch`
  (the per-sample loop in numba over particles), with the exact feedthrough solution;
* every particle's linear closed loop is checked for stability (Schur-Cohn on the
  characteristic polynomial) and for robustness, ``Ms <= ms_max`` (default 1.6) as a graded
  penalty ``cost = J (1 + penalty max(0, Ms/ms_max - 1))``; an unstable loop costs inf,
  whatever its saturated response looks like;
* the swarm stops early when the best cost stalls (``patience``), and runs whose monotone
  criterion already exceeds their particle's best are cut short (``prune``): the swarm's
  decisions are unchanged because such a run could not have become a best.

The result always reports Ms, GM and PM, and says when the constraint is not met.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import control as ct
import numpy as np

from servotune import signals
from servotune._checks import (
    check_alloc,
    check_finite_float,
    check_positive_float,
    check_positive_int,
    check_samples,
)
from servotune._plotting import axes_for
from servotune.controllers.pid import PID, CascadePID
from servotune.lti import to_discrete
from servotune.optim.pso import SwarmResult, as_bounds, minimize, params_at_bounds
from servotune.sim.batch import FEATURES, simulate_batch
from servotune.sim.loop import SimResult, discrete_ss, is_lti, simulate
from servotune.tune import criteria as cr

if TYPE_CHECKING:
    from collections.abc import Iterator, Sequence

    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["TuningResult", "tune_pid", "tune_cascade", "DEFAULT_PID_BOUNDS",
           "DEFAULT_OUTER_BOUNDS", "DEFAULT_INNER_BOUNDS", "parse_bounds"]

#: default search box of ``tune_pid`` (the CLI's ``--bounds kp=0:50,ki=0:200,kd=0:0.05``)
DEFAULT_PID_BOUNDS = {"kp": (0.0, 50.0), "ki": (0.0, 200.0), "kd": (0.0, 0.05)}
#: cascade: outer position loop (cm -> cm/s) and inner velocity loop (cm/s -> V)
#: (sized for the pneumatic thesis' rig model with the default 100 rad/s velocity filter)
DEFAULT_OUTER_BOUNDS = {"kp": (0.0, 100.0), "ki": (0.0, 100.0), "kd": (0.0, 0.5)}
DEFAULT_INNER_BOUNDS = {"kp": (0.0, 0.5), "ki": (0.0, 20.0), "kd": (0.0, 0.001)}

_NAMES = ("kp", "ki", "kd")


@dataclass(frozen=True)
class TuningResult:
    """A tuned controller and the numbers to report with it.

    Attributes
    ----------
    controller : PID or CascadePID
        Ready to ``simulate`` or to run in the HIL loop; saved by ``save_controller``.
    gains : dict
        ``{"kp", "ki", "kd"}`` or ``{"outer": {...}, "inner": {...}}``.
    criterion : str
        The criterion minimized; ``value`` is its (unpenalized) value from the object-path
        simulation, ``cost`` the swarm's penalized best.
    ms, gm_db, pm_deg : float
        Robustness of the linear loop at the plant input (Ms inf when unstable).
    overshoot, settling_time, rise_time : float
        Percent, seconds (2 % band), seconds (10-90 %).
    stable, feasible : bool
        Linear closed loop stable; and ``ms <= ms_max`` (always True without a constraint).
    swarm : SwarmResult or None
        The swarm (the outer or simultaneous one for a cascade); ``inner_swarm`` for the
        sequential cascade's first stage.
    at_bounds : tuple of str
        Gains that ended on a bound of the search box (the optimum may lie outside it).
    x, fun, nit, nfev
        scipy ``OptimizeResult`` names (properties): the gain vector, the swarm's best cost,
        iterations and evaluations of all swarms.
    simulation : SimResult
        The response used for the figures.
    """

    controller: Any
    gains: dict
    criterion: str
    value: float
    cost: float
    ms: float
    gm_db: float
    pm_deg: float
    overshoot: float
    settling_time: float
    rise_time: float
    stable: bool
    feasible: bool
    ms_max: float | None
    swarm: SwarmResult | None
    simulation: SimResult
    elapsed: float
    mode: str = "single"
    inner_swarm: SwarmResult | None = field(default=None)
    at_bounds: tuple[str, ...] = ()

    @property
    def x(self) -> np.ndarray:
        """The gains as a vector: ``(kp, ki, kd)``, or outer then inner for a cascade."""
        return _gain_vector(self.controller)

    @property
    def fun(self) -> float:
        """The swarm's (penalized) best cost, the value it minimized (``cost``)."""
        return self.cost

    @property
    def nit(self) -> int:
        """Swarm iterations, both stages of a sequential cascade together."""
        return sum(sw.nit for sw in (self.inner_swarm, self.swarm) if sw is not None)

    @property
    def nfev(self) -> int:
        """Cost evaluations, both stages of a sequential cascade together."""
        return sum(sw.nfev for sw in (self.inner_swarm, self.swarm) if sw is not None)

    def __iter__(self) -> Iterator[Any]:
        return iter((self.controller, self.value))

    def report(self) -> dict[str, Any]:
        """The numbers written next to the controller in ``pid.json``."""
        def num(v):
            return None if v is None or not math.isfinite(v) else float(v)
        return {"criterion": self.criterion, "criterion_value": num(self.value),
                "ms": num(self.ms), "gm_db": num(self.gm_db), "pm_deg": num(self.pm_deg),
                "overshoot_percent": num(self.overshoot),
                "settling_time_s": num(self.settling_time), "rise_time_s": num(self.rise_time),
                "stable": self.stable, "ms_max": self.ms_max, "feasible": self.feasible,
                "mode": self.mode}

    def summary(self) -> str:
        lines = [f"PSO tuning ({self.mode}): {self.criterion} = {self.value:.6g}"
                 f"  [{self.elapsed:.2f} s]"]
        if isinstance(self.controller, CascadePID):
            for name in ("outer", "inner"):
                g = self.gains[name]
                lines.append(f"  {name:<5} kp {g['kp']:.6g}  ki {g['ki']:.6g}  kd {g['kd']:.6g}")
        else:
            g = self.gains
            lines.append(f"  kp {g['kp']:.6g}  ki {g['ki']:.6g}  kd {g['kd']:.6g}")
        if self.stable:
            lines.append(f"  Ms {self.ms:.4g}  GM {self.gm_db:.4g} dB  PM {self.pm_deg:.4g} deg"
                         f"  overshoot {self.overshoot:.3g} %  settling {self.settling_time:.4g} s"
                         f"  rise {self.rise_time:.4g} s")
        else:
            lines.append("  UNSTABLE linear closed loop: do not use this controller")
            for sw in (self.inner_swarm, self.swarm):
                if sw is not None and not sw.success:
                    lines.append("  no particle found a stabilizing controller in the search "
                                 "box: adjust the bounds or the limits")
                    break
        if self.ms_max is not None and not self.feasible and self.stable:
            lines.append(f"  WARNING: Ms {self.ms:.4g} exceeds the constraint {self.ms_max:g}")
        if self.at_bounds:
            lines.append(f"  WARNING: {', '.join(self.at_bounds)} ended on a bound of the "
                         "search box; the optimum may lie outside it (widen the bounds)")
        for sw, label in ((self.inner_swarm, "inner swarm"), (self.swarm, "swarm")):
            if sw is not None:
                lines.append(f"  {label}: {sw.nit} iterations, {sw.nfev} evaluations, "
                             f"{sw.elapsed:.2f} s ({sw.message})")
        return "\n".join(lines)

    def plot(self, ax: Sequence[Axes] | None = None) -> Figure:
        """Response (output, command) and the swarm's best cost per iteration (three axes).

        Parameters
        ----------
        ax : Axes or sequence of Axes, optional
            Axes to draw on (as many as the plot has); a new figure by default.

        Returns
        -------
        matplotlib.figure.Figure
        """
        fig, axes = axes_for(ax, 3, figsize=(7, 7.5))
        s = self.simulation
        axes[0].plot(s.t, s.r, "k--", lw=1, label="reference")
        axes[0].plot(s.t, s.y if s.y.ndim == 1 else s.y[:, 0], lw=1.2, label="output")
        axes[0].set_ylabel("y")
        axes[0].legend(loc="best")
        axes[0].set_title(f"{self.criterion} {self.value:.4g}, Ms {self.ms:.3g}, "
                          f"settling {self.settling_time:.3g} s")
        axes[1].plot(s.t, s.u, lw=1)
        axes[1].set_ylabel("u (V)")
        axes[1].set_xlabel("time (s)")
        if self.swarm is not None:
            self.swarm.plot(ax=axes[2], label="swarm")
            axes[2].set_yscale("log")
        for ax in axes:
            ax.grid(True, alpha=0.3)
        fig.tight_layout()
        return fig


def parse_bounds(bounds: Any, defaults: dict[str, tuple[float, float]]) -> np.ndarray:
    """``None``, ``{"kp": (lo, hi), ...}``, ``"kp=0:50,ki=0:200"`` or ``[(lo, hi)] * 3``."""
    if bounds is None:
        out = dict(defaults)
    elif isinstance(bounds, str):
        out = dict(defaults)
        for item in bounds.split(","):
            item = item.strip()
            if not item:
                continue
            if "=" not in item or ":" not in item:
                raise ValueError(f"bounds: expected name=lo:hi, got {item!r}")
            name, rng = item.split("=", 1)
            name = name.strip().lower()
            if name not in defaults:
                raise ValueError(f"bounds: unknown gain {name!r}; expected {tuple(defaults)}")
            lo, hi = rng.split(":", 1)
            out[name] = (check_finite_float(f"bounds {name} lower", lo),
                         check_finite_float(f"bounds {name} upper", hi))
    elif isinstance(bounds, dict):
        out = dict(defaults)
        for k, v in bounds.items():
            if k not in defaults:
                raise ValueError(f"bounds: unknown gain {k!r}; expected {tuple(defaults)}")
            out[k] = tuple(v)
    else:
        if hasattr(bounds, "__len__") and not isinstance(bounds, str) \
                and len(bounds) != len(defaults):
            raise ValueError(f"bounds: expected {len(defaults)} (lower, upper) pairs, one for "
                             f"each of {', '.join(defaults)}, got {len(bounds)}")
        return as_bounds(bounds, list(defaults))
    b = as_bounds([out[k] for k in defaults], list(defaults))
    for (lo, _), name in zip(b, defaults, strict=True):
        if lo < 0:
            raise ValueError(f"bounds: {name} must be >= 0 (negative gains destabilize), "
                             f"got lower {lo:g}")
    return b


#: shortest tuning horizon, in samples, for a named reference profile
_MIN_SAMPLES = 10
#: longest tuning horizon, in samples: every particle of every iteration simulates all of
#: it (1000 s at 1 ms is already hours of swarm; the thesis tunes over 1-2 s)
MAX_TUNE_SAMPLES = 1_000_000


def _reference(reference: Any, t_end: float, dt: float) -> np.ndarray:
    if isinstance(reference, str):
        n = check_samples(t_end, dt, names=("t_end", "dt"), limit=MAX_TUNE_SAMPLES)
        if n < _MIN_SAMPLES:
            raise ValueError(f"t_end: {t_end:g} s is {n} samples at dt = {dt:g} s; the "
                             f"criterion needs at least {_MIN_SAMPLES} (t_end >= "
                             f"{_MIN_SAMPLES * dt:g} s)")
        r = signals.reference(reference, t_end, dt)[1]
        # a linear model is a deviation model starting at rest at 0: profiles that start at a
        # position (speed, multi-speed) are tuned as moves from there
        return r - r[0] if reference in ("speed", "multi-speed") else r
    if isinstance(reference, tuple) and len(reference) == 2:
        reference = reference[1]
    r = np.asarray(reference, dtype=float)
    if r.ndim != 1 or r.size < 2 or not np.all(np.isfinite(r)):
        raise ValueError("reference: expected a name or a finite 1-D array of >= 2 samples")
    check_alloc("reference", r.size, MAX_TUNE_SAMPLES)
    return r


def _plant_dt(plant: Any, dt: float | None) -> float:
    if not is_lti(plant):
        raise TypeError("plant: tuning needs a python-control LTI model (identified or "
                        "linearized); nonlinear plants are for verification with simulate()")
    if plant.ninputs != 1:
        raise ValueError(f"plant: expected one input (valve command), got {plant.ninputs}")
    if plant.isdtime(strict=True):
        pdt = float(plant.dt)
        if dt is not None and abs(dt - pdt) > 1e-12:
            raise ValueError(f"dt: {dt:g} differs from the discrete plant's {pdt:g}")
        return pdt
    if dt is None:
        raise ValueError("dt: a continuous plant needs the controller period dt")
    return check_positive_float("dt", dt)


class _Cost:
    """Batched PSO cost with stability / Ms screening and pruning against each pbest."""

    def __init__(self, template, full_params, plant, r, weights, ms_max, penalty, n_grid,
                 load_disturbance, prune, nparticles, stage="pid"):
        self.template = template
        self.full = full_params          # maps swarm rows -> kernel gain rows
        self.plant = plant
        self.r = r
        self.weights = weights
        self.ms_max = ms_max
        self.penalty = penalty
        self.load = load_disturbance
        self.stage = stage
        dt = template.dt
        self.realization = discrete_ss(plant, dt)
        nums, den = cr.plant_polys(plant, dt)
        self.nums, self.den = nums, den
        w = cr.grid(dt, n_grid)
        self.z = np.exp(1j * w * dt)
        self.gz = np.polyval(nums[0], self.z) / np.polyval(den, self.z)
        self.basis = cr.pid_basis(self.gz, self.z, dt, template.n if stage != "cascade"
                                  else None)
        mono = {k: v for k, v in weights.items() if k in cr.MONOTONE}
        self.wvec = np.array([mono.get(k, 0.0) for k in cr.MONOTONE])
        self.prune = prune and cr.is_monotone(weights)
        self.best = np.full(nparticles, np.inf)
        if stage == "cascade" and template.velocity != "measured":
            # the velocity filter is fixed for the run: build its polynomials once, not per swarm
            vtf = template.velocity_tf()
            self.vnum, self.vden = np.ravel(vtf.num[0][0]), np.ravel(vtf.den[0][0])

    def screen(self, G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(stable mask, penalty factor) of kernel gain rows."""
        t = self.template
        dt = t.dt
        if self.stage in ("pid", "inner"):
            ch = cr.pid_char_polys(G, dt, t.n, self.nums[0], self.den)
            if self.stage == "inner":
                ch = _deflate_unit_root(ch)
            stable = cr.schur_stable(ch)
            if self.ms_max is None:
                return stable, np.ones(G.shape[0])
            ms = np.full(G.shape[0], np.inf)
            if stable.any():
                ms[stable] = cr.pid_ms_batch(G[stable], self.basis)
        else:
            measured = t.velocity == "measured"
            ch = cr.cascade_char_polys(G, dt, t.outer.n, t.inner.n, t.nv, self.nums, self.den,
                                       measured)
            stable = cr.schur_stable(ch)
            if self.ms_max is None:
                return stable, np.ones(G.shape[0])
            ms = np.full(G.shape[0], np.inf)
            if stable.any():
                ms[stable] = self._cascade_ms(G[stable])
        # the grid can miss the true peak by a hair: constrain 0.2 % inside the limit
        excess = np.maximum(0.0, ms / (self.ms_max * (1.0 - 2e-3)) - 1.0)
        return stable, 1.0 + self.penalty * np.where(np.isfinite(excess), excess, 0.0)

    def _cascade_ms(self, G):
        t = self.template
        dt = t.dt
        on, od = cr.pid_polys(G[:, :3], dt, t.outer.n)
        inn, ind = cr.pid_polys(G[:, 3:], dt, t.inner.n)
        if t.velocity == "measured":
            # L = Ci (Co Gp + Gv) = [inn (on Np + od Nv)] / [ind od den]
            num = cr._mul(inn, cr._add(cr._mul(on, self.nums[0]), cr._mul(od, self.nums[1])))
            den = cr._mul(cr._mul(ind, od), self.den)
            return cr.ms_batch(num, den, np.ones_like(self.z), self.z)
        vn, vd = self.vnum, self.vden
        num = cr._mul(inn, cr._add(cr._mul(on, vd), cr._mul(od, vn)))
        den = cr._mul(cr._mul(ind, od), vd)
        return cr.ms_batch(num, den, self.gz, self.z)

    def values(self, feats: np.ndarray) -> np.ndarray:
        """Criterion from the kernel features (weights may include non-monotone terms)."""
        dt = self.template.dt
        col = {name: feats[:, i] for i, name in enumerate(FEATURES)}
        n = self.r.size
        out = np.zeros(feats.shape[0])
        for k, w in self.weights.items():
            if k in cr.MONOTONE:
                out += w * col[k]
            elif k == "overshoot":
                amp = float(self.r[-1])   # runs start at rest at 0 (criteria module doc)
                peak = (col["ymax"] - self.r[-1]) if amp >= 0 else (self.r[-1] - col["ymin"])
                out += w * np.maximum(0.0, peak / max(abs(amp), 1e-300) * 100.0)
            elif k == "settling":
                ks = col["k_settle"]
                ts = np.where(ks < 0, 0.0, np.where(ks + 1 >= n, np.inf, (ks + 1) * dt))
                out += w * ts
            elif k == "rise":
                k10, k90 = col["k10"], col["k90"]
                out += w * np.where((k10 < 0) | (k90 < 0), np.inf, (k90 - k10) * dt)
        out[col["diverged"] > 0] = np.inf
        return out

    def __call__(self, X: np.ndarray) -> np.ndarray:
        G = self.full(X)
        stable, pen = self.screen(G)
        limit = self.best / pen if self.prune else None
        res = simulate_batch(self.template, G, self.plant, self.r, skip=~stable,
                             load_disturbance=self.load, weights=self.wvec, limit=limit,
                             realization=self.realization)
        f = self.values(res.features) * pen
        f[~stable] = np.inf
        if X.shape[0] == self.best.size:
            self.best = np.minimum(self.best, f)
        return f


class _RobustCost:
    """One particle's cost over a fixed set of plants, aggregated (robust tuning).

    Each plant gets its own :class:`_Cost` (its stability screen and Ms penalty, no
    pruning: a bound on one plant says nothing about the aggregate); ``aggregate`` maps the
    ``(n_particles, n_plants)`` costs to ``(n_particles,)``. ``map`` (e.g. a Dask engine's)
    spreads the plants over workers in ``chunks`` groups; results in plant order, so the
    swarm sees the same deterministic cost wherever it runs.
    """

    def __init__(self, costs, aggregate, map=None, chunks: int = 1):
        self.costs = list(costs)
        self.aggregate = aggregate
        self.map = map
        n = len(self.costs)
        k = max(1, min(int(chunks), n))
        self.groups = [self.costs[i * n // k:(i + 1) * n // k] for i in range(k)]

    def __call__(self, X: np.ndarray) -> np.ndarray:
        if self.map is None:
            F = np.column_stack([c(X) for c in self.costs])
        else:
            parts = self.map(_group_costs, [(g, X) for g in self.groups])
            F = np.hstack(list(parts))
        return self.aggregate(F)


def _group_costs(task) -> np.ndarray:
    group, X = task
    return np.column_stack([c(X) for c in group])


def _cost_for(robust, template, full, plant, r, weights, ms_max, penalty, n_grid, load,
              prune, n, stage="pid"):
    """The swarm's cost: on ``plant``, or with ``robust`` over its fixed plant set."""
    if robust is None:
        return _Cost(template, full, plant, r, weights, ms_max, penalty, n_grid, load, prune,
                     n, stage=stage)
    return _RobustCost([_Cost(template, full, P, r, weights, ms_max, penalty, n_grid, load,
                              False, n, stage=stage) for P in robust.plants],
                       robust.aggregate, getattr(robust, "map", None),
                       getattr(robust, "chunks", 1))


def _deflate_unit_root(polys: np.ndarray) -> np.ndarray:
    """Divide out a root at z = 1 where the polynomial vanishes there.

    Tuning the inner velocity loop alone, an integral term cancels the zero at z = 1 of the
    position-to-velocity derivative: a mode that the velocity does not see and that the
    outer loop stabilizes. The inner stage judges the loop without it.
    """
    out = np.array(polys, dtype=float)
    res = out.sum(axis=1)
    scale = np.abs(out).sum(axis=1)
    hit = np.abs(res) <= 1e-9 * scale
    if not hit.any():
        return out
    q = np.zeros((out.shape[0], out.shape[1] - 1))
    acc = np.zeros(out.shape[0])
    for j in range(out.shape[1] - 1):
        acc = acc + out[:, j]
        q[:, j] = acc
    result = np.zeros_like(out)
    result[:, 1:] = np.where(hit[:, None], q, out[:, 1:])
    result[:, 0] = np.where(hit, 0.0, out[:, 0])
    return result


def _swarm(cost, bounds, names, *, n_particles, max_iter, patience, tol, seed, init, c1, c2,
           inertia, progress, callback=None):
    return minimize(cost, bounds, n_particles=n_particles, max_iter=max_iter, c1=c1, c2=c2,
                    inertia=inertia, seed=seed, tol=tol, patience=patience, init=init,
                    progress=progress, names=names, callback=callback)


def _finish(controller, plant, r, weights, criterion, ms_max, swarm, elapsed, mode,
            load_disturbance, inner_swarm=None, bounds=None, names=()) -> TuningResult:
    sim = simulate(controller, plant, r, load_disturbance=load_disturbance, label=mode)
    perf = cr.performance(sim)
    rob = cr.robustness(controller, plant)
    value = perf.value(weights)
    feasible = rob.stable and (ms_max is None or rob.ms <= ms_max)
    if isinstance(controller, CascadePID):
        gains = {"outer": dict(zip(_NAMES, controller.outer.gains, strict=True)),
                 "inner": dict(zip(_NAMES, controller.inner.gains, strict=True))}
    else:
        gains = dict(zip(_NAMES, controller.gains, strict=True))
    return TuningResult(controller=controller, gains=gains, criterion=criterion, value=value,
                        cost=float(swarm.fun) if swarm is not None else value,
                        ms=rob.ms, gm_db=rob.gm_db, pm_deg=rob.pm_deg,
                        overshoot=perf.overshoot, settling_time=perf.settling_time,
                        rise_time=perf.rise_time, stable=rob.stable, feasible=feasible,
                        ms_max=ms_max, swarm=swarm, simulation=sim, elapsed=elapsed, mode=mode,
                        inner_swarm=inner_swarm,
                        # a zero lower bound is the gains' sign, not a search limit
                        at_bounds=() if bounds is None else params_at_bounds(
                            _gain_vector(controller), bounds, names, skip_zero=True))


def _gain_vector(controller) -> np.ndarray:
    if isinstance(controller, CascadePID):
        return np.array([*controller.outer.gains, *controller.inner.gains])
    return np.array(controller.gains)


def _common(criterion, ms_max, penalty, n_particles, max_iter, patience):
    weights = cr.parse_criterion(criterion)
    name = criterion if isinstance(criterion, str) else "+".join(
        f"{w:g}*{k}" for k, w in weights.items())
    if ms_max is not None:
        ms_max = check_finite_float("ms_max", ms_max)
        if ms_max <= 1.0:
            raise ValueError(f"ms_max: expected > 1 (Ms >= 1 for any loop), got {ms_max}")
    penalty = check_positive_float("penalty", penalty)
    n_particles = check_positive_int("n_particles", n_particles, minimum=2)
    max_iter = check_positive_int("max_iter", max_iter)
    if patience is not None:
        patience = check_positive_int("patience", patience)
    return weights, name, ms_max, penalty, n_particles, max_iter, patience


def tune_pid(plant: ct.LTI, reference: Any = "step", *, criterion: Any = "itae",
             t_end: float = 2.0, dt: float | None = None, bounds: Any = None,
             umin: float | None = -5.0, umax: float | None = 5.0,
             ms_max: float | None = 1.6, penalty: float = 100.0,
             n: float | None = None, derivative: str = "error", antiwindup: str = "clamping",
             load_disturbance: Any = None, n_particles: int = 200, max_iter: int = 5000,
             patience: int | None = 200, tol: float = 1e-6, c1: float = 2.0,
             c2: float = 2.0, inertia: Any = (0.9, 0.4), seed: int | None = None,
             init: Any = None, prune: bool = True, n_grid: int = 400,
             progress: bool | int = False, callback: Any = None,
             robust: Any = None) -> TuningResult:
    """Tune a PID on a linear plant model by particle swarm, the pneumatic thesis' section 5.6.1.

    Parameters
    ----------
    plant : python-control LTI, one input one output
        Discrete (its ``dt`` is the control period) or continuous (then give ``dt``).
    reference : str, array or (t, r)
        ``"step"`` (unit step, default), ``"ramp"``, ``"speed"``, ``"multi-speed"``
        (:func:`servotune.signals.reference` over ``t_end``; the profiles that start at a
        position are shifted to start at 0, the model being a deviation model) or samples
        at ``dt``.
    criterion : str or dict
        ``"itae"`` (default), ``"ise"``, ``"iae"``, ``"itse"``, or weighted sums such as
        ``"itae+1e-4*effort"`` / ``{"ise": 1, "overshoot": 0.01}`` (see
        :func:`~servotune.tune.criteria.parse_criterion`).
    t_end : float
        Horizon in seconds for a named reference (default 2 s, the thesis' case).
    bounds : dict, str or sequence
        Search box of ``(kp, ki, kd)``; default :data:`DEFAULT_PID_BOUNDS`.
    umin, umax : float or None
        Valve limits (default ±5 V): the PID's output limits with anti-windup.
    ms_max : float or None
        Robustness constraint ``Ms <= ms_max`` (default 1.6); None switches it off.
    penalty : float
        Weight of the graded Ms penalty (cost multiplied by ``1 + penalty excess``).
    n, derivative, antiwindup
        PID settings held fixed during the search (see :class:`~servotune.controllers.PID`).
    load_disturbance : scalar or array, optional
        Input disturbance present during the tuning runs.
    n_particles, max_iter : int
        Swarm budget; default the thesis' 200 x 5000 (Table 5.3).
    patience, tol : int or None, float
        Early stop when the best cost improved by less than ``tol`` (relative) over
        ``patience`` iterations (default 200); ``patience=None`` runs the full budget.
    c1, c2, inertia, seed, init
        Swarm options (see :func:`servotune.optim.pso.minimize`); ``init`` rows are
        ``[kp, ki, kd]`` starting points (e.g. a rule-based tuning).
    prune : bool
        Cut short runs that cannot beat their particle's best (monotone criteria only).
    n_grid : int
        Frequencies of the swarm's Ms grid (log-spaced to Nyquist; the final Ms is refined).
    progress, callback
        Passed to the swarm (``callback(state)`` after every iteration; True stops).
    robust : object, optional
        Robust tuning: each particle is costed on every plant of ``robust.plants`` (each
        with its own stability screen and Ms penalty) and ``robust.aggregate`` maps the
        ``(n_particles, n_plants)`` costs to one per particle; ``robust.map`` (optional)
        spreads the plants over workers in ``robust.chunks`` groups. ``plant`` stays the
        nominal model of the reported figures. Built by
        :func:`servotune.studies.robustness.tuning.robust_set`.

    Returns
    -------
    TuningResult
    """
    weights, name, ms_max, penalty, n_particles, max_iter, patience = _common(
        criterion, ms_max, penalty, n_particles, max_iter, patience)
    dt = _plant_dt(plant, dt)
    if plant.noutputs != 1:
        raise ValueError(f"plant: tune_pid needs one output, got {plant.noutputs}")
    t_end = check_positive_float("t_end", t_end)
    r = _reference(reference, t_end, dt)
    b = parse_bounds(bounds, DEFAULT_PID_BOUNDS)
    template = PID(1.0, 0.0, 0.0, dt=dt, n=n, derivative=derivative, umin=umin, umax=umax,
                   antiwindup=antiwindup)
    t0 = time.perf_counter()
    cost = _cost_for(robust, template, lambda X: X, plant, r, weights, ms_max, penalty,
                     n_grid, load_disturbance, prune, n_particles)
    sw = _swarm(cost, b, list(_NAMES), n_particles=n_particles, max_iter=max_iter,
                patience=patience, tol=tol, seed=seed, init=init, c1=c1, c2=c2,
                inertia=inertia, progress=progress, callback=callback)
    pid = PID(*sw.x, dt=dt, n=n, derivative=derivative, umin=umin, umax=umax,
              antiwindup=antiwindup)
    return _finish(pid, plant, r, weights, name, ms_max, sw, time.perf_counter() - t0,
                   "single", load_disturbance, bounds=b, names=_NAMES)


def tune_cascade(plant: ct.LTI, reference: Any = "step", *, mode: str = "sequential",
                 criterion: Any = "itae", t_end: float = 2.0, dt: float | None = None,
                 bounds_outer: Any = None, bounds_inner: Any = None,
                 umin: float | None = -5.0, umax: float | None = 5.0,
                 vmax: float | None = None, velocity: str = "derivative",
                 nv: float | None = 100.0, n_outer: float | None = None,
                 n_inner: float | None = None, velocity_step: float = 1.0,
                 ms_max: float | None = 1.6, penalty: float = 100.0,
                 load_disturbance: Any = None, n_particles: int = 500, max_iter: int = 6000,
                 patience: int | None = 200, tol: float = 1e-6, c1: float = 2.0,
                 c2: float = 2.0, inertia: Any = (0.9, 0.4), seed: int | None = None,
                 prune: bool = True, n_grid: int = 400,
                 progress: bool | int = False, robust: Any = None) -> TuningResult:
    """Tune a cascade (outer position PID -> inner velocity PID), the pneumatic thesis' 5.6.2.

    ``mode="sequential"`` is the thesis' procedure (and the usual practice, 2.5.2): the inner
    loop first, alone, on a velocity step of ``velocity_step`` (plant units/s) through the
    velocity channel (filtered derivative of position, or the plant's second output with
    ``velocity="measured"``); then the outer loop with the inner one fixed.
    ``mode="simultaneous"`` searches all six gains at once on the position reference,
    the tuning the pneumatic thesis' section 2.5.3 calls an open challenge. Both stages use the same
    criterion, Ms constraint (inner stage: on the inner loop; final: at the plant input)
    and budget. Default budget the thesis' Table 5.5, 500 x 6000 with early stop.

    ``vmax`` limits the velocity reference (the outer PID's output, with anti-windup).
    ``nv`` is the velocity filter (rad/s, default 100: a pure difference at 1 kHz multiplies
    sensor noise and the model's feedthrough by up to 2/dt, which leaves almost no stable
    inner gains). ``robust`` as in :func:`tune_pid`; in sequential mode the inner loop is
    tuned on the nominal plant and the outer loop over the plant set. Other parameters as
    in :func:`tune_pid`.
    """
    if mode not in ("sequential", "simultaneous"):
        raise ValueError(f"mode: expected 'sequential' or 'simultaneous', got {mode!r}")
    weights, name, ms_max, penalty, n_particles, max_iter, patience = _common(
        criterion, ms_max, penalty, n_particles, max_iter, patience)
    dt = _plant_dt(plant, dt)
    if velocity == "measured" and plant.noutputs < 2:
        raise ValueError("plant: velocity='measured' needs outputs [position, velocity]")
    t_end = check_positive_float("t_end", t_end)
    r = _reference(reference, t_end, dt)
    bo = parse_bounds(bounds_outer, DEFAULT_OUTER_BOUNDS)
    bi = parse_bounds(bounds_inner, DEFAULT_INNER_BOUNDS)
    vlim = None if vmax is None else check_positive_float("vmax", vmax)

    def make(g):
        outer = PID(*g[:3], dt=dt, n=n_outer, umin=None if vlim is None else -vlim, umax=vlim)
        inner = PID(*g[3:], dt=dt, n=n_inner, umin=umin, umax=umax)
        return CascadePID(outer, inner, velocity=velocity, nv=nv)

    template = make(np.ones(6))
    opts = dict(n_particles=n_particles, max_iter=max_iter, patience=patience, tol=tol,
                seed=seed, c1=c1, c2=c2, inertia=inertia, progress=progress)
    t0 = time.perf_counter()
    inner_sw = None
    if mode == "sequential":
        if velocity == "measured":
            gv = ct.ss(plant)[1, 0]
        else:
            gv = template.velocity_tf() * ct.tf(to_discrete(plant, dt))
        inner_template = PID(1.0, 0.0, 0.0, dt=dt, n=n_inner, umin=umin, umax=umax)
        rv = np.full(r.size, check_finite_float("velocity_step", velocity_step))
        icost = _Cost(inner_template, lambda X: X, gv, rv, weights, ms_max, penalty, n_grid,
                      load_disturbance, prune, n_particles, stage="inner")
        inner_sw = _swarm(icost, bi, [f"inner_{k}" for k in _NAMES], init=None, **opts)
        gi = inner_sw.x

        def full(X):
            return np.hstack([X, np.tile(gi, (X.shape[0], 1))])

        cost = _cost_for(robust, template, full, plant, r, weights, ms_max, penalty, n_grid,
                         load_disturbance, prune, n_particles, stage="cascade")
        sw = _swarm(cost, bo, [f"outer_{k}" for k in _NAMES], init=None, **opts)
        g = np.concatenate([sw.x, gi])
    else:
        cost = _cost_for(robust, template, lambda X: X, plant, r, weights, ms_max, penalty,
                         n_grid, load_disturbance, prune, n_particles, stage="cascade")
        names = [f"outer_{k}" for k in _NAMES] + [f"inner_{k}" for k in _NAMES]
        sw = _swarm(cost, np.vstack([bo, bi]), names, init=None, **opts)
        g = sw.x
    names6 = [f"outer {k}" for k in _NAMES] + [f"inner {k}" for k in _NAMES]
    return _finish(make(g), plant, r, weights, name, ms_max, sw, time.perf_counter() - t0,
                   mode, load_disturbance, inner_swarm=inner_sw, bounds=np.vstack([bo, bi]),
                   names=names6)
