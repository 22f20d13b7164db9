"""The pneumatic thesis end to end on the virtual servo-pneumatic rig (thesis chapter 5).

:func:`run` repeats the thesis' case study with servotune's pieces, on the virtual rig of
:mod:`servotune.models.pneumatic` instead of the thesis' hardware:

1. ``record``: identification data from the rig (PRBS valve excitation around mid-stroke
   under a low-gain stabilizing loop, ``servotune rig record``), plus a step and a ramp
   experiment for validation (the pneumatic thesis' sec. 5.4, Figs. 5.4-5.7).
2. ``ident_rls``: 4th-order ARX by recursive least squares (sec. 5.3, Fig. 5.2).
3. ``ident_oe``: 4th-order output-error model by PSO (sec. 5.4, Table 5.1, eq. (3.1)).
4. ``models``: poles and zeros (Table 5.2), root loci and Bode plots with margins
   (Figs. 5.8-5.11), step comparison (Fig. 5.12), next to the printed models.
5. ``tune_pid``: single PID by PSO on the identified model (sec. 5.6.1, Tables 5.3-5.4,
   Figs. 5.14-5.15), and the thesis' gains evaluated on the same model.
6. ``tune_cascade``: cascaded PID by PSO, sequential and simultaneous (sec. 5.6.2,
   Tables 5.5-5.6, Figs. 5.17-5.18).
7. ``zn``: Ziegler-Nichols tuning on the identified model (sec. 5.7.3, Table 5.8) and the
   seed's ZN gains on it.
8. ``loop``: each PSO controller in the real-time 1 kHz loop against the rig with step,
   speed and multi-speed profiles, with and without a load disturbance (sec. 5.7,
   Figs. 5.20-5.34).
9. ``table57``: the thesis' Table 5.7 (min, max, mean, std of the position) of the loop runs
   next to the off-line simulation on the identified model.

Every stage is isolated: one that fails (or needs a piece missing from this build) is
recorded with its reason and the stages that do not depend on it still run. Modelling
choices where the thesis is vague are in the module-level constants below and in
``readme_report.md``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
import traceback
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import control as ct
import numpy as np

from servotune.controllers.base import save_controller
from servotune.controllers.pid import PID, CascadePID
from servotune.hil import runner
from servotune.hil.io import open_backend
from servotune.hil.io.virtual import VirtualRig
from servotune.hil.record import RecordResult, record
from servotune.hil.runner import profile_reference
from servotune.ident import RLS, OutputErrorPSO, validate
from servotune.ident.metrics import fit_percent
from servotune.lti import margins
from servotune.models.catalog import seed001_pso_model, seed001_rls_model
from servotune.models.io import save_plant
from servotune.models.pneumatic import RIG_CALIBRATION, PneumaticRig
from servotune.report.figures import (
    mark_event,
    plot_bode,
    plot_convergence,
    plot_pzmap,
    plot_time_series,
    save_figure,
)
from servotune.report.results import to_jsonable
from servotune.signals import reference
from servotune.sim.loop import simulate
from servotune.tune import rules
from servotune.tune.criteria import performance, robustness
from servotune.tune.pid import TuningResult, tune_cascade, tune_pid

__all__ = ["run", "PUBLISHED"]

#: sampling period of the rig and of every model (the pneumatic thesis' sec. 5.3: 1 ms)
DT = 0.001
#: model orders (the pneumatic thesis' sec. 5.3-5.4: 4th order; nk = 1 sample, the ZOH delay)
NA = NB = 4
NK = 1
#: fraction of the PRBS record held out for validation
VALIDATE_FRACTION = 0.3
#: a loop run stopped by the overrun fault (the machine was late, not the controller) is run
#: again this many times in real time, then once on the simulated clock (lockstep); every
#: attempt's fault is kept in the results and the report says which clock each run used
LOOP_RETRIES = 3
#: seconds to wait before such a repeat
LOOP_RETRY_PAUSE = 0.5
#: "small disturbance" of the pneumatic thesis' Figs. 5.22, 5.26, 5.31, 5.33 (no size given): a load
#: step of 0.5 V at the valve (10 % of its half range) during the run
DISTURBANCE_V = 0.5

#: the numbers the pneumatic thesis prints that this study recomputes (chapter 5)
PUBLISHED: dict[str, Any] = {
    "table_5_1": {"population": 500, "iterations": 100, "c1": 2, "c2": 2, "bounds": [-5, 10]},
    "table_5_2": {
        "rls": {"poles": [0.9682, 0.8193, complex(0.0976, 0.3837), complex(0.0976, -0.3837)],
                "zeros": [0.0, complex(1.2615, 1.1060), complex(1.2615, -1.1060), -0.0140]},
        "pso": {"poles": [0.9637, complex(-0.2673, 0.6528), complex(-0.2673, -0.6528), -0.6041],
                "zeros": [0.0, 2.3090, complex(-0.5508, 1.0625), complex(-0.5508, -1.0625)]},
    },
    "margins": {"rls": {"gm_db": 23.9, "pm_deg": 112.0}, "pso": {"gm_db": 20.2, "pm_deg": 128.0}},
    "table_5_3": {"population": 200, "iterations": 5000, "c1": 2, "c2": 2},
    "table_5_4": {"kp": 1.5, "ki": 4.7568, "kd": 0.00062219},
    "table_5_5": {"population": 500, "iterations": 6000, "c1": 2, "c2": 2},
    "table_5_6": {"inner": {"kp": 0.321653, "ki": 0.5442, "kd": 5.9563e-4},
                  "outer": {"kp": 37.993, "ki": 7.993, "kd": 0.03777}},
    "table_5_7": {  # (single PID, cascaded PID) x (min, max, mean, std)
        "speed": {"single": [0.01831, 7.173, 6.209, 2.116],
                  "cascade": [0.01734, 7.236, 6.130, 2.213]},
        "speed+disturbance": {"single": [0.01953, 9.436, 6.601, 1.711],
                              "cascade": [0.0177, 11.18, 6.245, 2.181]},
        "multi-speed": {"single": [0.01831, 7.592, 4.662, 2.191],
                        "cascade": [0.0177, 7.567, 4.651, 2.201]},
        "multi-speed+disturbance": {"single": [0.01953, 8.965, 4.701, 2.204],
                                    "cascade": [0.01709, 9.011, 4.693, 2.232]},
    },
    "table_5_8": {"kp": 14.0, "ki": 6.0, "kd": 0.2},
}

_VIRTUAL = "virtual rig (servotune's nonlinear model), not the thesis' hardware"
#: PID gain columns with their units: the error is in cm, the command in valve volts
_PID_GAIN_COLUMNS = ("Kp (V/cm)", "Ki (V/(cm s))", "Kd (V s/cm)")
#: what a negative gain margin of a stable loop means, for the tables that print one
_NEGATIVE_GM = ("A negative GM (dB) of a stable loop is a gain-reduction margin: the phase "
                "crosses -180 deg where the loop gain is above 1, so lowering the gain by that "
                "many dB would make the loop unstable (raising it is what the PM and Ms cover).")
_GM_NOTE = ("; GM < 0 dB: the loop is conditionally stable (integrating plant with PI "
            "action, phase -180 deg at low frequency) and would go unstable if its gain "
            "dropped by that factor")


# --------------------------------------------------------------------------------------
# budgets


def _budgets(quick: bool) -> dict[str, Any]:
    """Swarm budgets and run lengths; ``quick`` keeps ``reproduce all --quick`` <= 3 min."""
    if quick:
        return {"record_s": 20.0, "oe": (100, 30), "pid": (40, 80, 25), "cascade": (40, 60, 20),
                "t_end": 1.0, "loop_step_s": 1.5, "loop_speed_s": 2.5, "loop_multi_s": 4.0,
                "multi_dwell": 0.3}
    return {"record_s": 30.0, "oe": (500, 100), "pid": (200, 5000, 200),
            "cascade": (500, 6000, 200), "t_end": 2.0, "loop_step_s": 3.0,
            "loop_speed_s": 4.0, "loop_multi_s": 6.0, "multi_dwell": 0.5}


# --------------------------------------------------------------------------------------
# stage machinery


class _ToLog(logging.Handler):
    """Forwards the swarms' progress records (``servotune.optim.pso`` at INFO) to ``log``."""
    def __init__(self, log: Callable[[str], None]) -> None:
        super().__init__(logging.INFO)
        self._log = log

    def emit(self, record: logging.LogRecord) -> None:
        self._log("    " + record.getMessage().strip())


@contextlib.contextmanager
def _progress_to(log: Callable[[str], None]) -> Iterator[None]:
    """The swarms' progress lines go to ``log`` while the block runs."""
    logger = logging.getLogger("servotune.optim.pso")
    handler, level = _ToLog(log), logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)


# --------------------------------------------------------------------------------------
# what each stage hands on (typed: a stage reads the fields it needs, never string keys)


@dataclass(frozen=True)
class Experiment:
    """A validation experiment in the record's stabilizing loop: excitation ``e`` added to
    the valve command ``u`` (deviation from the centre), position ``y`` (cm) at ``t``."""

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    e: np.ndarray


@dataclass(frozen=True)
class RecordOutput:
    """Stage ``record``: the identification record and the step/ramp experiments."""
    rec: RecordResult
    validation: dict[str, Experiment]


@dataclass(frozen=True)
class ModelOutput:
    """Stages ``ident_rls`` / ``ident_oe``: the identified model and its simulated outputs
    on the validation experiments (by experiment kind)."""

    model: ct.TransferFunction
    simulated: dict[str, np.ndarray]
    history: np.ndarray | None = None


@dataclass(frozen=True)
class PIDOutput:
    """Stage ``tune_pid``: the tuned single PID and the tuning that produced it."""

    controller: PID
    result: TuningResult | None = None


@dataclass(frozen=True)
class CascadeOutput:
    """Stage ``tune_cascade``: both modes' results and the better one's controller."""
    results: dict[str, TuningResult]
    best_mode: str

    @property
    def controller(self) -> CascadePID:
        return self.results[self.best_mode].controller


@dataclass(frozen=True)
class LoopOutput:
    """Stage ``loop``: the real-time runs by ``"<controller>/<case>"``, filled as they
    complete (a stage that fails half-way leaves the runs done so far)."""

    runs: dict[str, Any]


@dataclass
class _Outputs:
    """The stages' outputs so far; a field is None until its stage has succeeded."""
    rec: RecordOutput | None = None
    rls: ModelOutput | None = None
    oe: ModelOutput | None = None
    pid: PIDOutput | None = None
    cascade: CascadeOutput | None = None
    loop: LoopOutput | None = None

    def models(self) -> dict[str, ModelOutput]:
        """The identified models so far, RLS first."""
        return {k: m for k, m in (("rls", self.rls), ("oe", self.oe)) if m is not None}


class _Study:
    def __init__(self, out_dir: Path, quick: bool, seed: int, log: Callable[[str], None]):
        self.root = out_dir
        self.dir = out_dir / "pneumatic"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.quick, self.seed, self.log = quick, seed, log
        self.budget = _budgets(quick)
        self.out = _Outputs()
        self.stages: list[dict[str, Any]] = []
        self.figures: list[dict[str, str]] = []
        self.tables: list[dict[str, Any]] = []
        self.pvr: list[dict[str, Any]] = []
        self.numbers: dict[str, Any] = {}
        self.files: dict[str, str] = {}
        self.notes: list[str] = []

    # -- helpers used by the stages
    def fig(self, fig, name: str, caption: str) -> None:
        self.figures.append(save_figure(fig, self.root, f"pneumatic/{name}.png", caption))

    def table(self, title: str, columns: list[str], rows: list[list[Any]], note: str = ""):
        self.tables.append({"title": title, "columns": columns, "rows": rows, "note": note})

    def warn(self, message: str) -> None:
        """The running stage completes with a caveat (status "warning", ``message``)."""
        self._warnings.append(message)
        self.log(f"    WARNING: {message}")

    def versus(self, quantity: str, published: Any, this_run: Any, note: str = "") -> None:
        """One row of the published-versus-this-run table."""
        self.pvr.append({"quantity": quantity, "published": published, "this_run": this_run,
                         "note": note})

    def file(self, key: str, path: Path) -> None:
        self.files[key] = path.relative_to(self.root).as_posix()

    def stage(self, name: str, fn: Callable[[_Study], None], needs: tuple[str, ...] = ()):
        missing = [k for k in needs if getattr(self.out, k, None) is None]
        if missing:
            msg = f"skipped: needs {', '.join(missing)} from an earlier stage that failed"
            self.log(f"[pneumatic] {name}: {msg}")
            self.stages.append({"name": name, "status": "skipped", "seconds": 0.0,
                                "message": msg})
            return
        self.log(f"[pneumatic] {name} ...")
        t0 = time.perf_counter()
        status, msg = "ok", ""
        self._warnings: list[str] = []
        try:
            with _progress_to(self.log), warnings.catch_warnings():
                # python-control's margin falls back to a frequency grid near z = 1 and says
                # so on every call; the numbers are checked against the printed ones
                warnings.simplefilter("ignore", UserWarning)
                fn(self)
        except KeyboardInterrupt:
            raise
        except ImportError as e:
            status = "failed"
            msg = (f"needs {e.name or e}, not available in this build of servotune "
                   f"({type(e).__name__}: {e})")
        except Exception as e:  # a failed stage must not stop the others
            status = "failed"
            msg = f"{type(e).__name__}: {e}"
            with open(self.dir / "errors.txt", "a", encoding="utf-8") as fh:
                fh.write(f"--- stage {name}\n{traceback.format_exc()}\n")
        dt = time.perf_counter() - t0
        if status == "ok" and self._warnings:
            status, msg = "warning", "; ".join(self._warnings)
        self.stages.append({"name": name, "status": status, "seconds": round(dt, 2),
                            "message": msg})
        self.log(f"[pneumatic] {name}: {status} in {dt:.1f} s" + (f" -- {msg}" if msg else ""))


# --------------------------------------------------------------------------------------
# small numerical helpers (python-control, independent of the libraries under test)


def _pz(sys_) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(sys_.poles(), dtype=complex)
    z = np.asarray(sys_.zeros(), dtype=complex)
    return _sort(p), _sort(z)


def _sort(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=complex)
    return v[np.lexsort((-v.imag, -np.abs(v)))]


def _cstr(v) -> str:
    out = []
    for z in _sort(np.atleast_1d(v)):
        if abs(z.imag) < 5e-5:
            out.append(f"{z.real:.4f}")
        else:
            out.append(f"{z.real:.4f} {'+' if z.imag > 0 else '-'} {abs(z.imag):.4f}i")
    return ", ".join(out) if out else "-"


def _margins(sys_) -> tuple[float, float]:
    gm, pm, _, _ = margins(sys_)
    return gm, pm


def _rho(sys_) -> float:
    p = np.asarray(sys_.poles())
    return float(np.max(np.abs(p))) if p.size else 0.0


def _speed(y: np.ndarray, dt: float, window: int = 10) -> np.ndarray:
    """Velocity from sampled position: central difference smoothed over ``window`` samples
    (the potentiometer's 1 LSB steps would otherwise dominate at 1 ms)."""
    y = np.asarray(y, dtype=float)
    if y.size < 3:
        return np.zeros_like(y)
    v = np.gradient(y, dt)
    k = np.ones(window) / window
    return np.convolve(v, k, mode="same")


def _root_locus(sys_, gains: np.ndarray) -> np.ndarray:
    """Closed-loop poles of ``k sys`` under unity negative feedback for each gain."""
    num = np.asarray(sys_.num[0][0], float)
    den = np.asarray(sys_.den[0][0], float)
    n = den.size - 1
    num = np.concatenate([np.zeros(den.size - num.size), num])
    out = np.empty((gains.size, n), dtype=complex)
    for i, k in enumerate(gains):
        r = np.roots(den + k * num)
        out[i, : r.size] = _sort(r)
        out[i, r.size:] = np.nan
    return out


# --------------------------------------------------------------------------------------
# stages


def _stage_record(s: _Study) -> None:
    rec = record("virtual", "prbs", s.budget["record_s"], dt=DT, seed=s.seed)
    s.log(f"    {rec.summary().splitlines()[0]}")
    csv = s.dir / "ident_data.csv"
    rec.to_csv(csv)
    s.file("ident_data", csv)
    # validation experiments: the same stabilizing loop, a step and then a ramp in the valve
    # excitation (the pneumatic thesis' Figs. 5.4 and 5.6 use a step and a ramp input)
    rig = PneumaticRig(seed=s.seed + 1)
    s.out.rec = RecordOutput(rec, {kind: _excite(rig, kind, rec.kp, rec.reference)
                                   for kind in ("step", "ramp")})
    s.numbers["record"] = {"samples": int(rec.t.size), "duration_s": float(rec.t[-1] + DT),
                           "signal": rec.signal, "amplitude_v": rec.amplitude,
                           "kp_v_per_cm": rec.kp, "reference_cm": rec.reference,
                           "y_min_cm": float(rec.y.min()), "y_max_cm": float(rec.y.max()),
                           "u_rms_v": float(np.sqrt(np.mean(rec.u**2)))}

    fig = plot_time_series(rec.t, {"position y (cm)": rec.y}, ylabel="position (cm)",
                           lower={"valve deviation u (V)": rec.u}, lower_ylabel="u (V)",
                           title="Identification record (PRBS around mid-stroke)")
    s.fig(fig, "ident_record", "Identification data recorded from the virtual rig: PRBS "
          "valve excitation under a low-gain stabilizing P loop (the pneumatic thesis, sec. "
          "5.3, ran the rig open loop; an open-loop cylinder drifts into its stops).")


def _excite(rig, kind: str, kp: float, reference: float, duration: float = 3.0) -> Experiment:
    """Step or ramp valve excitation added to the stabilizing loop of ``rig record``
    (the same loop, :func:`servotune.hil.record.record`, with the excitation as an array)."""
    n = int(round(duration / DT))
    t = np.arange(n) * DT
    if kind == "step":
        e = np.where(t >= 0.5, 0.3, 0.0)
    else:
        e = np.clip((t - 0.5) / 2.0, 0.0, 1.0) * 0.4
    # 1 s of loop-only running first: pull-in to the reference
    rec = record(VirtualRig(rig, RIG_CALIBRATION, dt=DT, mode="lockstep"), e, None, dt=DT,
                 kp=kp, reference=reference, settle=1.0)
    return Experiment(t=t, u=rec.u, y=rec.y, e=e)


def _split(s: _Study):
    rec = s.out.rec.rec
    n = rec.u.size
    ntr = int(round((1 - VALIDATE_FRACTION) * n))
    u0, y0 = float(rec.u[:ntr].mean()), float(rec.y[:ntr].mean())
    return (rec.u[:ntr] - u0, rec.y[:ntr] - y0, rec.u[ntr:] - u0, rec.y[ntr:] - y0,
            rec.t[ntr:], u0, y0)


def _validation_rows(s: _Study, est, vrep) -> tuple[dict, dict[str, np.ndarray]]:
    """Numbers of one identified model: fit, poles/zeros, margins, step/ramp fits.

    The step and ramp experiments ran inside the stabilizing P loop of the record (an
    open-loop cylinder drifts into a stop), so the model is validated inside the same loop:
    ``y - y0 = G / (1 + kp G) e`` for the excitation ``e``. An open-loop simulation of an
    integrating model from the measured ``u`` would grow any small bias into a drift and
    measure that instead of the dynamics.
    """


    sys_ = est.model_
    p, z = _pz(sys_)
    gm, pm = _margins(sys_)
    out = {"fit_percent_sim": float(vrep.fit_sim), "fit_percent_pred": float(vrep.fit_pred),
           "mse_sim": float(vrep.mse_sim), "poles": p, "zeros": z, "gm_db": gm, "pm_deg": pm,
           "spectral_radius": _rho(sys_), "num": np.asarray(sys_.num[0][0], float),
           "den": np.asarray(sys_.den[0][0], float)}
    loop = ct.feedback(sys_, s.out.rec.rec.kp)
    simulated = {}
    for kind in ("step", "ramp"):
        v = s.out.rec.validation[kind]
        y0 = v.y[0]
        ysim = y0 + np.asarray(ct.forced_response(loop, T=v.t, U=v.e).outputs).ravel()
        out[f"fit_percent_{kind}"] = float(fit_percent(v.y, ysim))
        simulated[kind] = ysim
    return out, simulated


def _stage_ident_rls(s: _Study) -> None:
    ut, yt, uv, yv, tv, _, _ = _split(s)
    est = RLS(NA, NB, NK, dt=DT).fit(ut, yt)
    vrep = validate(est, uv, yv, t=tv)
    num, simulated = _validation_rows(s, est, vrep)
    s.numbers["rls"] = num
    s.out.rls = ModelOutput(est.model_, simulated)
    path = save_plant(est.model_, s.dir / "model_rls.json", method="rls", na=NA, nb=NB, nk=NK,
                      fit_percent=num["fit_percent_sim"], mse=num["mse_sim"],
                      source="servotune reproduce pneumatic: " + _VIRTUAL)
    s.file("model_rls", path)
    s.log(f"    RLS ARX({NA},{NB},{NK}): validation fit {num['fit_percent_sim']:.1f} % "
          f"(simulation), {num['fit_percent_pred']:.2f} % (one-step); max |pole| "
          f"{num['spectral_radius']:.5f}")
    fit_p, fit_s = num["fit_percent_pred"], num["fit_percent_sim"]
    fig = plot_time_series(tv, {f"simulation ({fit_s:.1f} % fit)": vrep.y_sim,
                                "actual (rig)": yv,
                                f"--one-step prediction ({fit_p:.1f} % fit)": vrep.y_pred},
                           ylabel="position deviation (cm)",
                           lower={"one-step error": yv - vrep.y_pred,
                                  "simulation error": yv - vrep.y_sim},
                           lower_ylabel="error (cm)",
                           title="RLS ARX(4,4) on validation data")
    s.fig(fig, "fig_5_2_rls_prediction", "Fig. 5.2: actual output of the rig, the 4th-order "
          f"RLS model's one-step prediction (dashed, {fit_p:.1f} % fit) and its free-run "
          f"simulation ({fit_s:.1f} % fit), and both errors (held-out 30 % of the record). "
          "At 1 ms sampling the one-step prediction follows the measurement closely whatever "
          "the model; the simulation fit is the one a controller design relies on.")


def _stage_ident_oe(s: _Study) -> None:
    ut, yt, uv, yv, tv, _, _ = _split(s)
    npart, nit = s.budget["oe"]
    est = OutputErrorPSO(NA, NB, NK, n_particles=npart, max_iter=nit, seed=s.seed,
                         dt=DT).fit(ut, yt)
    for line in est.summary().splitlines():
        s.log(f"    {line}")
    vrep = validate(est, uv, yv, t=tv)
    num, simulated = _validation_rows(s, est, vrep)
    num["swarm"] = {"n_particles": npart, "max_iter": nit, "nit": int(est.result_.nit),
                    "nfev": int(est.result_.nfev), "elapsed_s": float(est.result_.elapsed),
                    "parametrization": est.parametrization_,
                    "stages": [{"name": st.name, "cost": st.cost, "fit_percent": st.fit_percent,
                                "elapsed_s": st.elapsed} for st in est.stages_]}
    num["cost_eq_3_1"] = float(est.cost_)
    s.numbers["oe"] = num
    s.out.oe = ModelOutput(est.model_, simulated, np.asarray(est.result_.history, float))
    path = save_plant(est.model_, s.dir / "model_oe.json", method="oe", na=NA, nb=NB, nk=NK,
                      fit_percent=num["fit_percent_sim"], mse=num["mse_sim"],
                      source="servotune reproduce pneumatic: " + _VIRTUAL)
    s.file("model_oe", path)
    s.log(f"    PSO output-error: validation fit {num['fit_percent_sim']:.1f} %, step "
          f"{num['fit_percent_step']:.1f} %, ramp {num['fit_percent_ramp']:.1f} %")
    pub = PUBLISHED["table_5_1"]
    s.table("Table 5.1: PSO selection parameters (identification)",
            ["parameter", "the pneumatic thesis", "this run"],
            [["population size", pub["population"], npart],
             ["number of iterations", pub["iterations"], nit],
             ["c1, c2", "2, 2", "2, 2"],
             ["initialization bounds", "[-5, 10]", f"{est.parametrization_!r} coordinates "
              "around the SRIV start" if est.parametrization_ == "ct" else "[-5, 10]"],
             ["cost evaluations", None, int(est.result_.nfev)],
             ["eq. (3.1) cost on the estimation data", None, float(est.cost_)]],
            note="The swarm starts from a simplified refined instrumental-variable (SRIV) "
                 "estimate and searches continuous-time pole coordinates where they exist; "
                 "the raw-coefficient swarm of the thesis lands in wrong minima at 1 kHz "
                 "(servotune.ident.oe).")
    for kind, fig_no, err_no in (("step", "5.4", "5.5"), ("ramp", "5.6", "5.7")):
        v = s.out.rec.validation[kind]
        ysim = s.out.oe.simulated[kind]
        fig = plot_time_series(v.t, {"actual (rig)": v.y, "PSO OE model": ysim},
                               ylabel="position (cm)", lower={"error": v.y - ysim},
                               lower_ylabel="error (cm)",
                               title=f"{kind} input: PSO output-error model vs rig "
                                     f"(fit {num[f'fit_percent_{kind}']:.1f} %)")
        s.fig(fig, f"fig_{fig_no.replace('.', '_')}_oe_{kind}",
              f"Figs. {fig_no}-{err_no}: {kind} input (valve excitation inside the "
              f"stabilizing loop) response of the 4th-order PSO model against the rig's "
              f"output, and the error between them.")


def _stage_models(s: _Study) -> None:
    printed = {"rls": seed001_rls_model(), "pso": seed001_pso_model()}
    pub2, pubm = PUBLISHED["table_5_2"], PUBLISHED["margins"]
    rows = []
    recomputed: dict[str, Any] = {}
    for key, label in (("rls", "RLS"), ("pso", "PSO")):
        G = printed[key]
        p, z = _pz(G)
        gm, pm = _margins(G)
        recomputed[key] = {"poles": p, "zeros": z, "gm_db": gm, "pm_deg": pm}
        rows.append([f"the pneumatic thesis {label} (published)", _cstr(pub2[key]["poles"]),
                     _cstr(pub2[key]["zeros"]), pubm[key]["gm_db"], pubm[key]["pm_deg"]])
        rows.append([f"the pneumatic thesis {label} model, recomputed", _cstr(p), _cstr(z), gm, pm])
        s.versus(f"Table 5.2 {label} poles (printed model)", _cstr(pub2[key]["poles"]),
                  _cstr(p), "recomputed from the coefficients printed in sec. 5.5")
        s.versus(f"Table 5.2 {label} zeros (printed model)", _cstr(pub2[key]["zeros"]),
                  _cstr(z), "recomputed from the coefficients printed in sec. 5.5")
        s.versus(f"GM (dB), {label} model", pubm[key]["gm_db"], gm,
                  "printed model, recomputed (sec. 5.5 prints 23.9 and 20.2 without unit)")
        s.versus(f"PM (deg), {label} model", pubm[key]["pm_deg"], pm,
                  "printed model, recomputed")
    s.numbers["printed_models"] = recomputed
    ours = {k: m.model for k, m in s.out.models().items()}
    for key, label in (("rls", "RLS"), ("oe", "PSO output-error")):
        if key not in ours:
            continue
        n = s.numbers[key]
        rows.append([f"this run {label} (virtual rig)", _cstr(n["poles"]), _cstr(n["zeros"]),
                     n["gm_db"], n["pm_deg"]])
        pk = "rls" if key == "rls" else "pso"
        s.versus(f"{label} poles, identified", _cstr(pub2[pk]["poles"]), _cstr(n["poles"]),
                  f"identified on the {_VIRTUAL}: a different plant (an integrating cylinder "
                  "with a 2 ms delay), so the poles differ")
        s.versus(f"GM (dB) / PM (deg), {label} identified",
                  [pubm[pk]["gm_db"], pubm[pk]["pm_deg"]], [n["gm_db"], n["pm_deg"]],
                  _VIRTUAL)
        s.versus(f"validation fit (%), {label}", None, n["fit_percent_sim"],
                  "simulation fit on held-out data; the thesis prints no fit")
    if "oe" in s.numbers:
        s.versus("PSO iterations, identification", PUBLISHED["table_5_1"]["iterations"],
                  s.numbers["oe"]["swarm"]["nit"], "swarm started from the SRIV estimate; "
                  "early stop when the best cost stalls")
    s.table("Table 5.2: poles and zeros, gain and phase margins",
            ["model", "poles", "zeros", "GM (dB)", "PM (deg)"], rows,
            note="Margins of the model itself under unity negative feedback, as sec. 5.5 "
                 "reads them from the Bode plots (Figs. 5.10-5.11).")
    for key, G, label, fno in (("rls", ours.get("rls"), "RLS", ("5.8", "5.10")),
                               ("oe", ours.get("oe"), "PSO", ("5.9", "5.11"))):
        if G is None:
            continue
        p, z = _pz(G)
        gm, pm = _margins(G)
        # gains on the scale of the model: up to 10 x the ultimate gain (the gain margin)
        ku = 10.0 ** (gm / 20.0) if math.isfinite(gm) else 1.0 / max(
            float(np.max(np.abs(np.squeeze(ct.frequency_response(G, np.geomspace(
                0.1, math.pi / DT, 200)).complex)))), 1e-12)
        gains = ku * np.concatenate([[0.0], np.geomspace(1e-3, 10.0, 400)])
        fig = plot_pzmap(p, z, locus=_root_locus(G, gains),
                         title=f"Root locus, {label} model (this run), Ku = {ku:.3g}")
        s.fig(fig, f"fig_{fno[0].replace('.', '_')}_rootlocus_{key}",
              f"Fig. {fno[0]}: root locus of the {label} transfer function identified on the "
              "virtual rig (gray: closed-loop poles for gains 1e-3..1e3).")
        w = np.geomspace(0.1, math.pi / DT, 500)
        Gp = printed["rls" if key == "rls" else "pso"]
        mags, phs = [], []
        for sysx in (G, Gp):
            fr = ct.frequency_response(sysx, w)
            c = np.squeeze(fr.complex)
            mags.append(np.abs(c))
            phs.append(np.degrees(np.unwrap(np.angle(c))))
        fig = plot_bode(w, np.vstack(mags), np.vstack(phs), gm_db=gm, pm_deg=pm,
                        labels=[f"{label}, this run", f"{label}, the pneumatic thesis (printed)"],
                        title=f"Bode, {label} model")
        s.fig(fig, f"fig_{fno[1].replace('.', '_')}_bode_{key}",
              f"Fig. {fno[1]}: Bode plot of the 4th-order {label} model (this run, margins in "
              "the title) next to the thesis' printed model.")
    v = s.out.rec.validation.get("step") if s.out.rec is not None else None
    if v is not None and ours:
        series = {"actual (rig)": v.y}
        for key, label in (("rls", "RLS model"), ("oe", "PSO model")):
            if key in s.out.models():
                series[label] = s.out.models()[key].simulated["step"]
        fig = plot_time_series(v.t, series, ylabel="position (cm)",
                               title="Step input: rig and identified models")
        s.fig(fig, "fig_5_12_step_models", "Fig. 5.12: step responses of the rig (actual) and "
              "the models identified by RLS and PSO, same valve input.")
    if not ours:
        raise RuntimeError("no identified model (stages ident_rls and ident_oe failed); "
                           "only the printed models were checked")


def _design_model(s: _Study):
    """The identified model with the better validation fit: the plant for tuning."""
    models = s.out.models()
    cands = [(s.numbers[k]["fit_percent_sim"], k) for k in ("oe", "rls") if k in models
             and s.numbers[k]["spectral_radius"] < 1.0]
    if not cands:
        raise RuntimeError("no stable identified model to tune on")
    fit, key = max(cands)
    s.numbers["design_model"] = {"model": key, "fit_percent_sim": fit}
    return key, models[key].model


def _progress(nit: int) -> int:
    return max(1, nit // 8)


def _stage_tune_pid(s: _Study) -> None:
    key, G = _design_model(s)
    npart, nit, pat = s.budget["pid"]
    t_end = s.budget["t_end"]
    s.log(f"    tuning on the {key.upper()} model, unit step, ITAE, {t_end:g} s, |u| <= 5 V, "
          f"Ms <= 1.6, swarm {npart} x {nit} (patience {pat})")
    res = tune_pid(G, "step", criterion="itae", t_end=t_end, umin=-5, umax=5, ms_max=1.6,
                   n_particles=npart, max_iter=nit, patience=pat, seed=s.seed,
                   progress=_progress(nit))
    for line in res.summary().splitlines():
        s.log("    " + line)
    _warn_tuning(s, "single PID", res)
    path = save_controller(res.controller, s.dir / "pid.json", **res.report(),
                           plant=f"model_{key}.json",
                           source="servotune reproduce pneumatic")
    s.file("pid", path)
    s.out.pid = PIDOutput(res.controller, res)
    pub = PUBLISHED["table_5_4"]
    seed_pid = PID(pub["kp"], pub["ki"], pub["kd"], dt=DT, umin=-5, umax=5)
    _, r_step = reference("step", t_end, DT)
    rows = []
    evals = {}
    for label, ctrl in (("thesis Table 5.4 gains", seed_pid), ("servotune PSO", res.controller)):
        rb = robustness(ctrl, G)
        sim = simulate(ctrl, G, r_step, umin=-5, umax=5)
        pf = performance(sim)
        evals[label] = {"stable": rb.stable, "ms": rb.ms, "gm_db": rb.gm_db, "pm_deg": rb.pm_deg,
                        "itae": pf.itae, "overshoot_percent": pf.overshoot,
                        "settling_time_s": pf.settling_time}
        g = ctrl.gains
        rows.append([label, g[0], g[1], g[2], "yes" if rb.stable else "NO", rb.ms, rb.gm_db,
                     rb.pm_deg, pf.itae, pf.overshoot, pf.settling_time])
    cols = ["controller", *_PID_GAIN_COLUMNS, "stable", "Ms", "GM (dB)", "PM (deg)", "ITAE",
            "overshoot (%)", "settling 2 % (s)"]
    s.table(f"Table 5.4: single PID gains, evaluated on this run's {key.upper()} model "
            f"(unit step, {t_end:g} s, |u| <= 5 V)", cols, rows,
            note="Gains act on the position error in cm and give valve volts (this run's model "
                 "maps valve volts to cm); the thesis' gains were tuned for its own rig and "
                 "model and are shown on ours for comparison only. " + _NEGATIVE_GM)
    s.table("Table 5.3: PSO selection parameters (single PID)",
            ["parameter", "the pneumatic thesis", "this run"],
            [["population size", PUBLISHED["table_5_3"]["population"], npart],
             ["number of iterations", PUBLISHED["table_5_3"]["iterations"],
              f"{nit} (ran {res.swarm.nit}, early stop: {res.swarm.message})"],
             ["c1, c2", "2, 2", "2, 2"], ["criterion", "error criterion (ch. 4)",
                                          "ITAE with Ms <= 1.6"],
             ["cost evaluations", None, int(res.swarm.nfev)],
             ["swarm time (s)", None, float(res.swarm.elapsed)]])
    g = res.gains
    s.numbers["pid"] = {"gains": g, "report": res.report(), "model": key,
                        "swarm": {"n_particles": npart, "max_iter": nit, "nit": res.swarm.nit,
                                  "nfev": res.swarm.nfev, "elapsed_s": res.swarm.elapsed},
                        "evaluation": evals}
    s.versus("Table 5.4 PID gains (Kp, Ki, Kd)", [pub["kp"], pub["ki"], pub["kd"]],
              [g["kp"], g["ki"], g["kd"]], f"tuned on this run's model of the {_VIRTUAL}")
    s.versus("PID ITAE on this run's model: the thesis' Table 5.4 gains, servotune's", None,
              [evals["thesis Table 5.4 gains"]["itae"], evals["servotune PSO"]["itae"]],
              "both evaluated on this run's identified model (the thesis prints no ITAE)")
    s.versus("PID Ms / GM (dB) / PM (deg)", None,
              [res.ms, res.gm_db, res.pm_deg], "the thesis prints no robustness figures"
              + (_GM_NOTE if res.gm_db < 0 else ""))
    s.versus("PSO iterations, single PID", PUBLISHED["table_5_3"]["iterations"],
              int(res.swarm.nit), "early stop when the best cost stalls")
    _sim_figures(s, "pid", res.controller, G, "single PID", ("5.14", "5.15"))


def _sim_figures(s: _Study, key: str, ctrl, G, label: str, fnos: tuple[str, str]) -> None:
    t_end = s.budget["t_end"]
    t, r = reference("step", t_end, DT)
    sim = simulate(ctrl, G, r, umin=-5, umax=5)
    fig = plot_time_series(t, {"--reference": r, "y (model)": sim.y}, ylabel="position (cm)",
                           lower={"u (V)": sim.u}, lower_ylabel="valve deviation (V)",
                           title=f"{label} tuned off-line: unit step on the identified model")
    s.fig(fig, f"fig_{fnos[0].replace('.', '_')}_{key}_step",
          f"Fig. {fnos[0]}: step response of the {label} tuned off-line by PSO (simulation on "
          "the identified model).")
    t, r = reference("speed", s.budget["loop_speed_s"], DT)
    sim = simulate(ctrl, G, r - r[0], umin=-5, umax=5)
    y = sim.y + r[0]
    fig = plot_time_series(t, {"--demand": r, "y (model)": y}, ylabel="position (cm)",
                           lower={"--demand speed": _speed(r, DT), "speed (model)": _speed(y, DT)},
                           lower_ylabel="speed (cm/s)",
                           title=f"{label} tuned off-line: speed profile on the identified model")
    s.fig(fig, f"fig_{fnos[1].replace('.', '_')}_{key}_speed",
          f"Fig. {fnos[1]}: speed-profile response of the {label} tuned off-line (simulation "
          "on the identified model).")


def _warn_tuning(s: _Study, what: str, res: Any) -> None:
    """A tuned loop that violates its Ms constraint or ends on the search box: a caveat."""
    if res.stable and not res.feasible:
        s.warn(f"{what}: Ms {res.ms:.3g} violates the constraint Ms <= {res.ms_max:g}")
    if res.at_bounds:
        s.warn(f"{what}: {', '.join(res.at_bounds)} ended on a bound of the search box")


def _stable_cell(res: Any) -> str:
    """The tables' "stable" cell: a stable loop above its Ms limit is a violation, not a yes."""
    if not res.stable:
        return "NO"
    if not res.feasible:
        return f"yes, but Ms {res.ms:.3g} > {res.ms_max:g} (constraint violated)"
    return "yes"


def _stage_tune_cascade(s: _Study) -> None:
    key, G = _design_model(s)
    npart, nit, pat = s.budget["cascade"]
    t_end = s.budget["t_end"]
    results = {}
    opts = dict(criterion="itae", t_end=t_end, umin=-5, umax=5, ms_max=1.6,
                n_particles=npart, max_iter=nit, patience=pat, seed=s.seed,
                progress=_progress(nit))
    box_note = ""
    for mode in ("sequential", "simultaneous"):
        s.log(f"    cascade, {mode}: swarm {npart} x {nit} (patience {pat})")
        res = tune_cascade(G, "step", mode=mode, **opts)
        if mode == "simultaneous" and not (res.stable and res.feasible):
            # most of the default 6-D box is unstable: a small swarm may find no stable
            # point at all; search again in a box scaled on the sequential solution
            bo, bi = _box_around(results["sequential"].gains)
            box_note = (f"The simultaneous search in the default box ended "
                        f"{'unstable' if not res.stable else 'above Ms 1.6'}; it was repeated "
                        f"in the box [0, 3 x] the sequential gains: outer {bo}, inner {bi}.")
            s.log("    " + box_note)
            res = tune_cascade(G, "step", mode=mode, bounds_outer=bo, bounds_inner=bi, **opts)
        results[mode] = res
        for line in res.summary().splitlines():
            s.log("    " + line)
        _warn_tuning(s, f"{mode} cascade", res)
    if box_note:
        s.notes.append(box_note)
    ok = {m: r for m, r in results.items() if r.stable}
    if not ok:
        raise RuntimeError("neither cascade mode found a stable controller")
    best_mode = min(ok, key=lambda m: ok[m].value)
    best = ok[best_mode]
    path = save_controller(best.controller, s.dir / "cascade.json", **best.report(),
                           plant=f"model_{key}.json",
                           source="servotune reproduce pneumatic")
    s.file("cascade", path)
    s.out.cascade = CascadeOutput(results, best_mode)
    pub = PUBLISHED["table_5_6"]
    seed_c = CascadePID(PID(**pub["outer"], dt=DT), PID(**pub["inner"], dt=DT, umin=-5, umax=5))
    rb_seed = robustness(seed_c, G)
    rows = []
    for mode, r in results.items():
        for loop in ("inner", "outer"):
            g = r.gains[loop]
            rows.append([f"servotune PSO, {mode} ({loop} loop)", g["kp"], g["ki"], g["kd"],
                         r.value, r.ms, _stable_cell(r)])
    for loop in ("inner", "outer"):
        g = pub[loop]
        rows.append([f"thesis Table 5.6 ({loop} loop)", g["kp"], g["ki"], g["kd"], None,
                     rb_seed.ms, "yes" if rb_seed.stable else "NO"])
    s.table(f"Table 5.6: cascaded PID gains (inner: velocity loop, outer: position loop), "
            f"on this run's {key.upper()} model",
            ["controller", "Kp", "Ki", "Kd", "ITAE", "Ms", "stable"], rows,
            note=f"Mode with the lower ITAE: {best_mode} (saved as cascade.json). Units: outer "
                 "loop (position error in cm -> velocity reference in cm/s) Kp 1/s, Ki 1/s^2, "
                 "Kd dimensionless; inner loop (velocity error in cm/s -> valve V) Kp V s/cm, "
                 "Ki V/cm, Kd V s^2/cm. The thesis' gains were tuned on its own rig; on this "
                 "model they are shown for comparison only.")
    s.table("Table 5.5: PSO selection parameters (cascaded PID)",
            ["parameter", "the pneumatic thesis", "this run"],
            [["population size", PUBLISHED["table_5_5"]["population"], npart],
             ["number of iterations", PUBLISHED["table_5_5"]["iterations"],
              ", ".join(f"{m}: {r.swarm.nit}" + (f" (+ inner {r.inner_swarm.nit})"
                                                  if r.inner_swarm else "")
                        for m, r in results.items())],
             ["c1, c2", "2, 2", "2, 2"]])
    s.numbers["cascade"] = {
        "model": key, "best_mode": best_mode,
        "modes": {m: {"gains": r.gains, "report": r.report(), "nit": r.swarm.nit,
                      "nfev": r.swarm.nfev, "elapsed_s": r.elapsed} for m, r in results.items()},
        "seed_gains_on_model": {"stable": rb_seed.stable, "ms": rb_seed.ms}}
    for loop in ("inner", "outer"):
        g, p = best.gains[loop], pub[loop]
        s.versus(f"Table 5.6 cascade {loop} gains (Kp, Ki, Kd)", [p["kp"], p["ki"], p["kd"]],
                  [g["kp"], g["ki"], g["kd"]], f"{best_mode} mode; {_VIRTUAL}")
    s.versus("cascade ITAE, sequential vs simultaneous", None,
              [results["sequential"].value, results["simultaneous"].value],
              f"the thesis tunes sequentially only; {best_mode} wins here")
    s.versus("PSO iterations, cascade (sequential: inner + outer; simultaneous)",
              PUBLISHED["table_5_5"]["iterations"],
              [results["sequential"].inner_swarm.nit + results["sequential"].swarm.nit,
               results["simultaneous"].swarm.nit], "early stop when the best cost stalls")

    hist = {}
    if s.out.pid is not None and s.out.pid.result is not None:
        hist["single PID"] = s.out.pid.result.swarm.history
    hist["cascade, sequential (outer stage)"] = results["sequential"].swarm.history
    hist["cascade, simultaneous"] = results["simultaneous"].swarm.history
    hist = {k: np.asarray(v, float) for k, v in hist.items()
            if np.any(np.isfinite(np.asarray(v, float)))}
    if hist:
        finals = []
        if s.out.pid is not None and s.out.pid.result is not None:
            finals.append(("single PID", s.out.pid.result))
        finals += [("sequential cascade", results["sequential"]),
                   ("simultaneous cascade", results["simultaneous"])]
        explain = "; ".join(
            f"{lab}: final cost {np.asarray(r.swarm.history, float)[-1]:.3g}, ITAE "
            f"{r.value:.3g}, Ms {r.ms:.3g}" + ("" if r.feasible else " (Ms above 1.6, so "
                                                "the cost carries the penalty)")
            for lab, r in finals if np.size(r.swarm.history))
        s.fig(plot_convergence(hist, title="PSO tuning: best penalized ITAE per iteration",
                               ylabel="best cost = ITAE x Ms penalty factor"),
              "pso_convergence_tuning",
              "Convergence of the tuning swarms. The swarm minimizes ITAE x (1 + 100 max(0, "
              "Ms/1.6 - 1)): a curve that stays above the ITAE of the tables means the best "
              f"gains found still violate Ms <= 1.6 ({explain}). The sequential curve is the "
              "outer stage only (the inner loop is tuned first). The thesis prints its "
              "budgets (Tables 5.3, 5.5), not the convergence.")
    _sim_figures(s, "cascade", best.controller, G, f"cascaded PID ({best_mode})",
                 ("5.17", "5.18"))


def _box_around(gains: dict) -> tuple[dict, dict]:
    """Search boxes ``[0, 3 g]`` around cascade gains (with a floor for zero gains)."""
    floors = {"outer": {"kp": 1.0, "ki": 1.0, "kd": 0.01},
              "inner": {"kp": 0.01, "ki": 0.1, "kd": 1e-3}}
    return tuple({k: (0.0, float(max(3.0 * v, floors[loop][k])))
                  for k, v in gains[loop].items()} for loop in ("outer", "inner"))


def _stage_zn(s: _Study) -> None:
    key, G = _design_model(s)
    t_end = s.budget["t_end"]
    pub = PUBLISHED["table_5_8"]
    tuned = None if s.out.pid is None else s.out.pid.result
    cmp = rules.compare_rules(G, reference="step", t_end=t_end, criterion="itae", umin=-5,
                              umax=5,
                              extra={"thesis Table 5.8 (ZN)": (pub["kp"], pub["ki"], pub["kd"]),
                                     "thesis Table 5.4 (PSO)": tuple(
                                         PUBLISHED["table_5_4"][k] for k in ("kp", "ki", "kd"))},
                              tuned=tuned)
    for line in cmp.summary().splitlines():
        s.log("    " + line)
    rows = [[r.method, r.kp, r.ki, r.kd, "yes" if r.stable else "NO (unstable)",
             r.value if r.stable else None, r.ms if r.stable else None, r.gm_db, r.pm_deg,
             r.overshoot if r.stable else None, r.settling_time if r.stable else None, r.note]
            for r in cmp.rows]
    s.table(f"Table 5.8 and the classic rules on this run's {key.upper()} model (unit step, "
            f"{t_end:g} s, |u| <= 5 V, ITAE)",
            ["tuning", *_PID_GAIN_COLUMNS, "stable", "ITAE", "Ms", "GM (dB)", "PM (deg)",
             "overshoot (%)", "settling 2 % (s)", "note"], rows,
            note="Unstable rows are reported, not hidden: their saturated response is a limit "
                 "cycle, not a controller. " + _NEGATIVE_GM)
    s.numbers["rules"] = cmp.to_dict()

    stable = {r.method: cmp.simulations[r.method] for r in cmp.rows
              if r.stable and r.method in cmp.simulations}
    if stable:
        any_sim = next(iter(stable.values()))
        fig = plot_time_series(any_sim.t, {"--reference": any_sim.r,
                                           **{m: sim.y for m, sim in stable.items()}},
                               ylabel="position (cm)",
                               title="Step responses on the identified model: rules vs PSO")
        s.fig(fig, "rules_step", "Classic rules (Ziegler-Nichols closed and open loop, "
              "Cohen-Coon, AMIGO, SIMC), the thesis' gains and servotune's PSO PID: step "
              "responses of the stable rows on this run's model (the thesis' Figs. 5.35-5.36 "
              "show ZN on its real rig).")
    zn = cmp.row("ZN closed loop (Ku, Pu)")
    seed_zn = cmp.row("thesis Table 5.8 (ZN)")
    s.numbers["zn"] = {"gains": [zn.kp, zn.ki, zn.kd], "stable": zn.stable, "ms": zn.ms,
                       "seed_gains_stable_on_model": seed_zn.stable}
    s.versus("Table 5.8 ZN gains (Kp, Ki, Kd)", [pub["kp"], pub["ki"], pub["kd"]],
              [zn.kp, zn.ki, zn.kd], "ZN closed-loop rule (ultimate gain and period) on this "
              "run's identified model of the " + _VIRTUAL)
    s.versus("the thesis' ZN gains stable on this run's model", None, seed_zn.stable,
              "Table 5.8 gains (14, 6, 0.2) in closed loop with the identified model")
    if tuned is not None:
        pso = cmp.row(f"servotune PSO ({tuned.criterion})")
        s.versus("ITAE on this run's model: ZN-rule PID, servotune PSO PID", None,
                  [zn.value if zn.stable else None, pso.value],
                  "same model, reference, limits and criterion")


#: loop cases: (case key, profile, disturbance?)
_CASES = (("step", "step", False), ("speed", "speed", False),
          ("speed+disturbance", "speed", True), ("multi-speed", "multi-speed", False),
          ("multi-speed+disturbance", "multi-speed", True))

#: seed figure numbers of the loop runs (position, speed), by controller and case
_LOOP_FIGS = {
    ("pid", "speed"): ("5.20", "5.21"), ("pid", "speed+disturbance"): ("5.22", "5.23"),
    ("pid", "multi-speed"): ("5.24", "5.25"), ("pid", "multi-speed+disturbance"): ("5.26", "5.27"),
    ("cascade", "multi-speed"): ("5.29", "5.30"),
    ("cascade", "speed+disturbance"): ("5.31", "5.32"),
    ("cascade", "multi-speed+disturbance"): ("5.33", "5.34"),
}


def _profile(s: _Study, case: str, profile: str) -> tuple[np.ndarray, float]:
    """Reference samples (cm) and duration; each run starts with the rig at rest at r[0].

    The profiles of ``servotune hil run --profile`` (:func:`servotune.hil.runner.
    profile_reference`), so a user can repeat any run from the command line.
    """

    b = s.budget
    if profile == "step":
        dur = b["loop_step_s"]
        _, r = profile_reference("step", dur, DT)
    elif profile == "speed":
        dur = b["loop_speed_s"]
        _, r = profile_reference("speed", dur, DT)
    else:
        dur = b["loop_multi_s"]
        _, r = profile_reference("multi-speed", dur, DT, dwell=b["multi_dwell"])
    return r, dur


def _stage_loop(s: _Study) -> None:
    ctrls = {k: o.controller for k, o in (("pid", s.out.pid), ("cascade", s.out.cascade))
             if o is not None}
    if not ctrls:
        raise RuntimeError("no tuned controller to run")
    _, G = _design_model(s)
    logdir = s.dir / "loop"
    logdir.mkdir(exist_ok=True)
    runs: dict[str, Any] = {}
    s.out.loop = LoopOutput(runs)
    k = 0
    for ckey, ctrl in ctrls.items():
        for case, profile, dist in _CASES:
            r, dur = _profile(s, case, profile)
            # the load step comes after the move of the speed profile, mid-way through
            # the multi-speed one
            t_d = dur - 0.5 if profile == "speed" else 0.5 * dur
            d = f"step:{DISTURBANCE_V}@{t_d:g}" if dist else None
            log_path = logdir / f"{ckey}_{case.replace('+', '_')}.csv"
            retried = []
            clock = "real time"
            for attempt in range(2 + LOOP_RETRIES):
                lockstep = attempt > LOOP_RETRIES
                io = open_backend("virtual", rate_hz=1000.0, seed=s.seed + 10 + k,
                                  position=float(r[0]) / 100.0,
                                  mode="lockstep" if lockstep else "realtime")
                # real-time scheduling where permitted (the runner warns otherwise): on a
                # shared 2-core machine a plain sleep loop misses deadlines in bursts
                with warnings.catch_warnings():
                    # a refused SCHED_FIFO is recorded in the run's realtime status and
                    # reported once below, not warned ten times
                    warnings.simplefilter("ignore", RuntimeWarning)
                    res = runner.run(ctrl, io, r, rate_hz=1000.0, duration=dur,
                                     disturbance=d, log=log_path, realtime_mode=not lockstep,
                                     info={"study": "pneumatic", "case": case,
                                           "controller_file": f"{ckey}.json"})
                if res.exit_reason in ("interrupt", "terminate"):
                    raise KeyboardInterrupt
                if lockstep:
                    clock = "simulated (lockstep), after overruns in real time"
                if res.fault is None or res.fault.name != "overrun":
                    break
                # the safety layer did its job; the machine, not the controller, was late
                retried.append(res.fault.to_dict())
                s.log(f"    {ckey} {case}: {res.fault}; running it again"
                      + (" on the simulated clock" if attempt == LOOP_RETRIES else ""))
                time.sleep(LOOP_RETRY_PAUSE)  # let a burst of load on the machine pass
            k += 1
            st = res.stats()
            cols = {"t": res.t, "r": res.r, "y": res.y, "u": res.u, "d": res.d}
            cmp_lin = runner.compare(cols, ctrl, G)
            runs[f"{ckey}/{case}"] = {
                "controller": ckey, "case": case, "profile": profile,
                "disturbance": d, "duration_s": dur, "exit_reason": res.exit_reason,
                "fault": res.fault.to_dict() if res.fault else None,
                "samples": res.samples, "deadline_misses": res.missed,
                "lateness_us": st["lateness_us"], "work_us": st["work_us"],
                "clamped_ticks": res.clamped, "tracking": st["tracking"],
                "realtime": st["realtime"], "overrun_retries": retried, "clock": clock,
                "sim_model": cmp_lin.to_dict(), "log": log_path.relative_to(s.root).as_posix(),
                "y_sim": cmp_lin.y_sim}
            s.log(f"    {ckey:8s} {case:24s} {res.exit_reason}"
                  + (f" ({res.fault})" if res.fault else "")
                  + f"; |e| mean {st['tracking']['abs_e']['mean']:.3g} cm, lateness p99 "
                    f"{st['lateness_us']['p99']:.0f} us, misses {res.missed}")
            _loop_figure(s, ckey, case, res, cmp_lin.y_sim)
    faults = [k for k, v in runs.items() if v["fault"]]
    refused = sorted({w for v in runs.values() for w in v["realtime"].get("warnings", ())})
    if refused:
        s.notes.append("Real-time loop: " + "; ".join(refused) + ".")
    n_retry = sum(len(v["overrun_retries"]) for v in runs.values())
    if n_retry:
        s.notes.append(f"{n_retry} real-time loop run(s) stopped by the overrun fault (10 "
                       "consecutive missed deadlines) and were run again; see "
                       "loop[...].overrun_retries in results.json.")
    fallback = [k for k, v in runs.items() if v["clock"] != "real time"]
    if fallback:
        s.notes.append(f"Stopped by overruns {1 + LOOP_RETRIES} times in real time, "
                       f"{', '.join(fallback)} ran on the simulated clock (lockstep: the same "
                       "controller, rig model and profile, not paced by the wall clock): this "
                       "machine stalled the loop, the controller did not.")
    rows = [[k, v["exit_reason"] + (f" ({v['fault']['name']})" if v["fault"] else ""),
             v["clock"], len(v["overrun_retries"]), v["samples"], v["deadline_misses"],
             v["lateness_us"]["p50"], v["lateness_us"]["p99"], v["work_us"]["p50"],
             v["tracking"]["rms_e"], v["sim_model"]["rms_dy"]] for k, v in runs.items()]
    s.table("Real-time loop runs (1 kHz, virtual rig in wall-clock mode)",
            ["run", "exit", "clock", "repeats after overrun", "ticks", "missed",
             "lateness p50 (us)", "lateness p99 (us)", "work p50 (us)", "rms error (cm)",
             "rms(loop - model sim) (cm)"], rows,
            note="Logs (CSV) and summaries are in pneumatic/loop/. The rig is "
                 + _VIRTUAL + ".")
    for v in runs.values():
        v.pop("y_sim")
    s.numbers["loop"] = runs
    if faults:
        raise RuntimeError(f"safety fault in {', '.join(faults)}")


def _loop_figure(s: _Study, ckey: str, case: str, res, y_sim) -> None:
    fnos = _LOOP_FIGS.get((ckey, case))
    label = "single PID" if ckey == "pid" else "cascaded PID"
    fig = plot_time_series(res.t, {"--demand": res.r, "real (loop)": res.y,
                                   "simulated (model)": y_sim},
                           ylabel="position (cm)",
                           lower={"--demand speed": _speed(res.r, DT),
                                  "real speed": _speed(res.y, DT)},
                           lower_ylabel="speed (cm/s)",
                           title=f"{label}, {case}: real-time loop on the virtual rig")
    cap = (f"{label}, {case} profile, real-time loop against the virtual rig. Top: demand "
           "(dashed), real position and the simulation on the identified model (solid); "
           "bottom: demand (dashed) and real speed.")
    d = np.asarray(res.d, float) if res.d is not None else np.zeros(0)
    hit = np.flatnonzero(np.abs(d) > 0)
    if hit.size:
        t_d = float(np.asarray(res.t, float)[hit[0]])
        mark_event(fig, t_d, f"load step {d[hit[0]]:+g} V")
        cap += (f" The dotted vertical line marks the start of the {d[hit[0]]:g} V load "
                f"step at the valve, t = {t_d:g} s.")
    name = f"loop_{ckey}_{case.replace('+', '_').replace('-', '_')}"
    if fnos:
        cap = f"Figs. {fnos[0]}-{fnos[1]}: " + cap
        name = f"fig_{fnos[0].replace('.', '_')}_{name}"
    else:
        cap += " (no figure in the thesis; run for Table 5.7)"
    s.fig(fig, name, cap)


def _stage_table57(s: _Study) -> None:
    runs = s.out.loop.runs
    pub = PUBLISHED["table_5_7"]
    rows = []
    out: dict[str, Any] = {}
    for case in pub:
        row: list[Any] = [case]
        for ckey, pk in (("pid", "single"), ("cascade", "cascade")):
            run = runs.get(f"{ckey}/{case}")
            if run is None:
                row += [None] * 8
                continue
            loop = run["tracking"]["y"]
            sim = run["sim_model"]["sim"]["y"]
            lst = [loop[c] for c in ("min", "max", "mean", "std")]
            sst = [sim[c] for c in ("min", "max", "mean", "std")]
            out.setdefault(case, {})[ckey] = {"loop": lst, "sim": sst, "published": pub[case][pk]}
            row += [*sst, *lst]
            s.versus(f"Table 5.7 {case}, {'single' if ckey == 'pid' else 'cascaded'} PID "
                      "(min, max, mean, std of position, cm)", pub[case][pk], lst,
                      f"real-time loop on the {_VIRTUAL}; the thesis' rig and profile differ")
        rows.append(row)
    # one table per controller: 9 columns read at a glance, 17 do not fit a page
    cols = ["profile"] + [f"{w} {q}" for w in ("sim", "loop")
                          for q in ("min", "max", "mean", "std")]
    for i, (label, what) in enumerate((("single PID", "single"), ("cascaded PID", "cascade"))):
        part = [[row[0], *row[1 + 8 * i: 9 + 8 * i]] for row in rows]
        s.table(f"Table 5.7 ({label}): position statistics (cm), simulation on the identified "
                "model vs real-time loop", cols, part,
                note="Statistics of the position response over each run, as the thesis' "
                     "Table 5.7 (its sim columns are MATLAB's simulation, its loop columns the "
                     f"real rig); the published {what} values are in the next table.")
    pub_rows = [[case, *pub[case]["single"], *pub[case]["cascade"]] for case in pub]
    s.table("Table 5.7 as published (the pneumatic thesis; position in cm, real rig)",
            ["profile", "single min", "single max", "single mean", "single std",
             "cascade min", "cascade max", "cascade mean", "cascade std"], pub_rows)
    s.numbers["table_5_7"] = out


# --------------------------------------------------------------------------------------


def _stage_robustness(s: _Study) -> None:
    # nominal vs robust-tuned PID over perturbed models, the PID on perturbed rigs
    from servotune.studies.robustness.reproduce import pneumatic_stage

    key, G = _design_model(s)
    pneumatic_stage(s, G, s.out.pid.controller, key)


def run(out_dir: Path, *, quick: bool = False, seed: int = 0,
        log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the pneumatic thesis' case study on the virtual rig and return its result dict.

    Parameters
    ----------
    out_dir : pathlib.Path
        Output directory of ``servotune reproduce``; this study writes under
        ``out_dir/pneumatic/``: ``model_rls.json``, ``model_oe.json`` (plant files for
        ``load_plant``), ``pid.json``, ``cascade.json`` (for ``load_controller`` and
        ``servotune hil run --controller``), ``ident_data.csv``, the loop logs in
        ``loop/`` and the figures.
    quick : bool
        Reduced swarm budgets and short real-time runs (``reproduce --quick``).
    seed : int
        Seeds the excitation, the rig's sensor noise and every swarm.
    log : callable
        Progress lines (stage starts and ends, swarm iterations).

    Returns
    -------
    dict
        JSON-able: ``title``, ``summary``, ``notes``, ``stages``, ``figures``, ``tables``,
        ``published_vs_run``, ``files`` and the study's numbers (``record``, ``rls``,
        ``oe``, ``printed_models``, ``pid``, ``cascade``, ``zn``, ``loop``, ``table_5_7``).
    """
    out_dir = Path(out_dir)
    s = _Study(out_dir, bool(quick), int(seed), log)
    s.stage("record", _stage_record)
    s.stage("ident_rls", _stage_ident_rls, needs=("rec",))
    s.stage("ident_oe", _stage_ident_oe, needs=("rec",))
    s.stage("models", _stage_models)
    s.stage("tune_pid", _stage_tune_pid, needs=("rec",))
    s.stage("tune_cascade", _stage_tune_cascade, needs=("rec",))
    s.stage("zn", _stage_zn, needs=("rec",))
    s.stage("loop", _stage_loop, needs=("rec",))
    s.stage("table57", _stage_table57, needs=("loop",))
    s.stage("robustness", _stage_robustness, needs=("pid",))

    failed = [st["name"] for st in s.stages if st["status"] not in ("ok", "warning")]
    design = s.numbers.get("design_model", {}).get("model")
    summary = (
        "The pneumatic thesis (chapter 5) repeated end to end on servotune's "
        "virtual rig: identification data recorded from the rig, 4th-order models identified "
        "by RLS and by PSO output-error, single and cascaded PID tuned by PSO on the "
        f"identified model{f' ({design.upper()}, the better validation fit)' if design else ''}"
        " and compared with Ziegler-Nichols, then each PSO controller run in the real-time "
        "1 kHz loop against the rig. The rig is a simulation, not the thesis' hardware: "
        "numbers identified or measured here describe that virtual plant.")
    return to_jsonable({
        "title": "The pneumatic thesis: servo-pneumatic rig, identification, PID tuning, "
                 "real-time loop",
        "summary": summary,
        "notes": [
            "Plant: " + _VIRTUAL + " (27 mm bore, 100 mm stroke, 5/3 valve 0-10 V, 2 ms "
            "transport delay, stiction, 16-bit DAQ).",
            "Models map valve deviation (V) to position (cm); controllers output valve "
            "deviation from the 5 V centre (servotune.hil.runner convention).",
            f"Budgets: {'--quick (reduced swarms, short runs)' if quick else 'full'}; seed "
            f"{seed}.",
            *s.notes,
        ] + ([f"Stages not completed: {', '.join(failed)}."] if failed else []),
        "stages": s.stages,
        "figures": s.figures,
        "tables": s.tables,
        "published_vs_run": s.pvr,
        "files": s.files,
        "published": PUBLISHED,
        **s.numbers,
    })
