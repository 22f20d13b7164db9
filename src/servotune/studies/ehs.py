"""The EHS paper end to end: robust PI for the MIMO electro-hydraulic servo.

:func:`run` repeats the paper's case study on the documented stand-in plant of
:mod:`servotune.models.hydraulic` (the paper omits its numbers):

1. ``shaping``: plant and shaped plant singular values (Fig. 5), ``eps_max`` of the shaped
   plant with the paper's weights, eq. (13).
2. ``full_order``: the McFarlane-Glover central controller designed, as in the paper, at
   ``eps_max * 0.5217 / 0.5522`` (8th order, Appendix A).
3. ``structured``: the MIMO PI of eq. (14) by PSO (Table 1 settings, 50,000 evaluations),
   eps versus iteration (Fig. 6).
4. ``seeds``: the same design from 10 seeds (best / median / worst exact eps).
5. ``responses``: unit steps on each command, nominal (Figs. 7-8) and perturbed with the
   input disturbance 0.3 u(t) (Figs. 9-10), full order versus PI.
6. ``robustness``: margins of both designs on a set of perturbed plants next to the nu-gap
   of each from the nominal.
7. ``robustness_study``: the PI in a small robustness study over perturbed plants
   (:mod:`servotune.studies.robustness`).

Every controller and parameter written is for negative feedback, ``u = K (r - y)``.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from servotune.models.hydraulic import (
    SEED_DISTURBANCE,
    ehs_plant,
    ehs_weights,
    perturbed_plants,
)
from servotune.report.figures import agg_figure, save_figure
from servotune.report.results import write_json
from servotune.robust import (
    MIMOPI,
    closed_loop,
    eps_max,
    loopsyn_structured,
    ncfsyn,
    robustness_table,
    shape_plant,
    shaped_margin,
    sigma,
    step_response,
)

__all__ = ["run", "PUBLISHED", "SEED_PI"]

#: numbers printed in the EHS paper (its own plant)
PUBLISHED = {"eps_max": 0.5522, "eps_pi": 0.3905, "iterations": 56, "eps_full": 0.5217,
             "order": 8}
#: the EHS paper's eq. (15), the paper's PI (its plant, positive-feedback convention of eq. (8))
SEED_PI = np.array([-0.5284, 36.683, -0.0717, 8.0878, -0.0322, 3.2293, -0.8966, 38.441])
#: the perturbed plant of Figs. 9-10 (the paper: "mass increasing, torque motor gain
#: variation"; no numbers): mass x1.5 and valve gains x0.8
FIG9_CASE = "mass x1.5, valve x0.8"
#: swarm budgets and seed counts of the full and the quick study
FULL = {"swarm": {"n_particles": 500, "max_evaluations": 50_000}, "seeds": 10}
QUICK = {"swarm": {"n_particles": 200, "max_evaluations": 20_000}, "seeds": 3}


def _ssdict(sys) -> dict[str, Any]:
    return {"A": np.asarray(sys.A, float).tolist(), "B": np.asarray(sys.B, float).tolist(),
            "C": np.asarray(sys.C, float).tolist(), "D": np.asarray(sys.D, float).tolist()}


#: stage statuses of a stage that ran to the end ("warning": with a caveat)
_DONE = ("ok", "warning")


class _Stages:
    def __init__(self, log):
        self.log = log
        self.items: list[dict[str, Any]] = []

    def run(self, name: str, fn: Callable[[], Any], *, optional: bool = False):
        t0 = time.perf_counter()
        try:
            out = fn()
        except Exception as e:
            self.items.append({"name": name, "status": "failed",
                               "seconds": time.perf_counter() - t0,
                               "message": f"{type(e).__name__}: {e}"})
            self.log(f"  {name}: FAILED {type(e).__name__}: {e}")
            if not optional:
                raise
            self.log(traceback.format_exc(limit=3))
            return None
        dt = time.perf_counter() - t0
        self.items.append({"name": name, "status": "ok", "seconds": dt, "message": ""})
        self.log(f"  {name}: {dt:.1f} s")
        return out

    def warn(self, name: str, message: str) -> None:
        """Stage ``name`` completed, but its result needs a caveat (status "warning")."""
        for item in self.items:
            if item["name"] == name:
                item["status"] = "warning"
                item["message"] = "; ".join(m for m in (item["message"], message) if m)
        self.log(f"  {name}: WARNING {message}")


def run(out_dir: Path, *, quick: bool = False, seed: int = 0,
        log: Callable[[str], None] = print) -> dict:
    """Run the EHS study and write ``out_dir/ehs/results.json`` and the figures.

    Parameters
    ----------
    out_dir : Path
        Output directory; files go to ``out_dir/ehs/``.
    quick : bool
        Reduced swarm (200 particles, 20,000 evaluations) and 3 seeds instead of 10.
    seed : int
        Seed of the main structured design; the seed study uses ``seed .. seed + 9``.
    log : callable
        Progress lines.

    Returns
    -------
    dict
        Everything in results.json, plus ``figures``, ``tables``, ``published_vs_run``,
        ``stages``, ``title``, ``summary``, ``notes``, ``status``.
    """

    out_dir = Path(out_dir)
    root = out_dir / "ehs"
    root.mkdir(parents=True, exist_ok=True)
    st = _Stages(log)
    G = ehs_plant()
    W1, W2 = ehs_weights()
    structure = MIMOPI()
    budget = QUICK if quick else FULL
    swarm, n_seeds = dict(budget["swarm"]), int(budget["seeds"])
    res: dict[str, Any] = {}

    def shaping():
        Gs = shape_plant(G, W1, W2)
        res["Gs"] = Gs
        return eps_max(Gs)

    e_max = st.run("shaping", shaping)
    log(f"    eps_max of the shaped plant: {e_max:.4f}")
    factor = PUBLISHED["eps_max"] / PUBLISHED["eps_full"]
    full = st.run("full_order", lambda: ncfsyn(G, W1, W2, factor=factor))
    log(f"    full order: eps {full.eps:.4f}, order {full.order}")
    design = st.run("structured", lambda: loopsyn_structured(G, W1, W2, structure, seed=seed,
                                                             **swarm))
    log(f"    structured PI: eps {design.eps:.4f} ({design.nfev} evaluations, "
        f"{design.elapsed:.1f} s)")
    if design.at_bounds:
        st.warn("structured", f"{', '.join(design.at_bounds)} ended on a bound of the search "
                "box; the optimum may lie outside it")

    def seeds():
        rows = []
        for s in range(seed, seed + n_seeds):
            r = design if s == seed else loopsyn_structured(G, W1, W2, structure, seed=s,
                                                            **swarm)
            rows.append(r)
            log(f"    seed {s}: eps {r.eps:.4f} ({r.elapsed:.1f} s)")
        return rows

    runs = st.run("seeds", seeds, optional=True) or [design]
    eps_runs = np.array([r.eps for r in runs])

    plants = perturbed_plants()
    controllers = {"full order": full.K, "PI": design.K}
    table = st.run("robustness", lambda: robustness_table(G, plants, controllers, W1, W2),
                   optional=True)

    # the paper's own PI on the stand-in, both sign readings (it is not designed for it)
    Kseed = structure.to_ss(SEED_PI)
    seed_pi = {"as printed (positive feedback)": shaped_margin(G, -Kseed, W1, W2),
               "sign flipped (negative feedback)": shaped_margin(G, Kseed, W1, W2)}

    # the fastest closed-loop pole of each design says how fast it must be sampled

    fastest = {name: float(np.max(np.abs(np.linalg.eigvals(np.asarray(
        closed_loop(G, K).A))))) for name, K in controllers.items()}

    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from servotune.studies.robustness.reproduce import ehs_stage

    rstudy = st.run("robustness_study", lambda: ehs_stage(out_dir, design.K, quick=quick,
                                                          seed=seed), optional=True)

    figures: list[dict[str, str]] = []
    st.run("figures", lambda: figures.extend(_figures(out_dir, G, res["Gs"], full, design,
                                                      runs, plants, table,
                                                      SEED_DISTURBANCE)),
           optional=True)

    results = {
        "plant": _ssdict(G),
        "weights": {"W1": _ssdict(W1)},
        "eps_max": float(e_max),
        "full_order": {"K": _ssdict(full.K), "Kinf": _ssdict(full.Kinf),
                       "eps": float(full.eps), "order": int(full.order)},
        "structured": {"params": [float(v) for v in design.x], "eps": float(design.eps),
                       "iterations": int(design.nit),
                       "evaluations": int(design.nfev),
                       "seconds": float(design.elapsed)},
        "feedback": "negative",
    }
    write_json(results, root / "results.json")

    h = design.history
    last_gain = int(np.flatnonzero(h >= h[-1] - 1e-12)[0]) if h.size else 0
    stand_in = ("this run uses the documented stand-in plant (the EHS paper omits the "
                "plant's numbers; see the modelling page of the manual), so values differ from "
                "the paper's")
    pvr = [
        {"quantity": "eps_max of the shaped plant", "published": PUBLISHED["eps_max"],
         "this_run": round(e_max, 4), "note": stand_in + "; the stand-in's expected value is "
         "~0.484"},
        {"quantity": "full-order design margin", "published": PUBLISHED["eps_full"],
         "this_run": round(full.eps, 4),
         "note": f"designed at gamma = {factor:.4f} gamma_min as in the paper "
                 f"(1/gamma = {1 / full.gamma:.4f}); exact achieved b(Gs, Kinf)"},
        {"quantity": "full-order controller order", "published": PUBLISHED["order"],
         "this_run": int(full.order), "note": "4 plant + 2x1 weight states, doubled "
                                              "by the weights in K = W1 Kinf W2"},
        {"quantity": "PI eps (eq. (14))", "published": PUBLISHED["eps_pi"],
         "this_run": round(design.eps, 4),
         "note": f"exact (AB13DD), seed {seed}; best of {len(runs)} seeds "
                 f"{eps_runs.max():.4f} (median {np.median(eps_runs):.4f}); stand-in "
                 "plant; a 480,000-evaluation differential evolution reaches 0.3155 on "
                 "it"},
        {"quantity": "PSO iterations to the best", "published": PUBLISHED["iterations"],
         "this_run": last_gain,
         "note": f"of {design.nit} swarm iterations, then local refinement; "
                 f"{design.nfev} evaluations in all"},
        {"quantity": "the paper's eq. (15) PI on this plant", "published": PUBLISHED["eps_pi"],
         "this_run": round(max(seed_pi.values()), 4),
         "note": "exact margin on the stand-in, read with either feedback sign "
                 "(0 = unstable loop): the paper's gains belong to its own plant"},
    ]
    tables = [_table1(swarm, design), _seed_table(runs, eps_runs),
              _params_table(design)]
    if table is not None:
        tables.append({"title": "Perturbed plants: margin b of each design next to the "
                                "nu-gap from the nominal shaped plant",
                       "columns": table.columns(), "rows": table.rows(),
                       "note": "robust stability is guaranteed where nu-gap < b of the "
                               "design on the nominal plant (Vinnicombe); b = 0: unstable"})
    if rstudy is not None:
        tables.append(rstudy["table"])
        figures.append(rstudy["figure"])
    summary = (f"Stand-in EHS plant, weights of eq. (13): eps_max {e_max:.4f}; full-order "
               f"McFarlane-Glover controller eps {full.eps:.4f} (order {full.order}); MIMO "
               f"PI by PSO eps {design.eps:.4f} (best of {len(runs)} seeds "
               f"{eps_runs.max():.4f}, median {np.median(eps_runs):.4f}, worst "
               f"{eps_runs.min():.4f}).")
    out = dict(results)
    out.update({
        "title": "The EHS paper: robust PI for the MIMO electro-hydraulic servo",
        "summary": summary,
        "notes": [stand_in, "all controllers and PI parameters are for negative feedback "
                  "u = K (r - y); the paper writes positive feedback",
                  f"Figs. 9-10 perturbed plant: {FIG9_CASE}; input disturbance "
                  f"{SEED_DISTURBANCE} u(t) on both valve commands from t = 0",
                  "fastest closed-loop pole |s|: " + ", ".join(
                      f"{k} {v:.3g} rad/s" for k, v in fastest.items())
                  + " (the stand-in's force loop is very fast: a discrete implementation "
                    "needs a period of a few microseconds, far below the HIL's 1 ms)"],
        "status": "ok" if all(s["status"] in _DONE for s in st.items) else "partial",
        "stages": st.items,
        "figures": figures,
        "tables": tables,
        "published_vs_run": pvr,
        "seeds": {"eps": eps_runs.tolist(), "best": float(eps_runs.max()),
                  "median": float(np.median(eps_runs)), "worst": float(eps_runs.min())},
        "seed_pi_on_stand_in": seed_pi,
        "fastest_closed_loop_pole": fastest,
        "stages_eps": design.stages,
        "robustness_study": rstudy["numbers"] if rstudy is not None else None,
    })
    return out


def _table1(swarm, design) -> dict[str, Any]:
    rows = [["population size", 500, swarm["n_particles"]],
            ["maximum iteration", 100, design.nit],
            ["acceleration coefficients", 2.1, 2.1],
            ["inertia weight", "0.9 -> 0.6", "0.9 -> 0.6"],
            ["velocity (fraction of range)", "0 .. 0.2", "0 .. 0.2"],
            ["p1..p8 range", "[-60, 60]", "[-60, 60]"],
            ["evaluations", "50,000", f"{design.nfev:,} (swarm + local search "
                                       f"+ {design.exact_checks} exact checks)"]]
    return {"title": "Table 1: PSO parameters and controller parameter ranges",
            "columns": ["parameter", "the EHS paper", "this run"], "rows": rows,
            "note": "iterations are cut so that swarm + local refinement stay within the "
                    "evaluation budget"}


def _seed_table(runs, eps_runs) -> dict[str, Any]:
    rows = [[r.seed, round(r.stages.get("swarm", 0.0), 4), round(r.eps, 4), r.nfev,
             round(r.elapsed, 2)] for r in runs]
    return {"title": f"eps of the eq. (14) PI over {len(runs)} seeds: best "
                     f"{eps_runs.max():.4f}, median {np.median(eps_runs):.4f}, worst "
                     f"{eps_runs.min():.4f}",
            "columns": ["seed", "eps after swarm", "eps final (exact)", "evaluations",
                        "seconds"],
            "rows": rows}


def _params_table(design) -> dict[str, Any]:
    rows = [[f"p{i + 1}", float(SEED_PI[i]), round(float(v), 5)]
            for i, v in enumerate(design.x)]
    return {"title": "PI parameters of eq. (14)", "columns": ["parameter",
                                                              "seed eq. (15) (its plant)",
                                                              "this run (negative feedback)"],
            "rows": rows}


def _figures(out_dir, G, Gs, full, design, runs, plants, table, dist) -> list[dict[str, str]]:
    figs = []
    w = np.logspace(-2, 4, 600)
    fig = agg_figure((6.5, 4))
    ax = fig.subplots()
    ax.semilogx(w, 20 * np.log10(sigma(G, w)), "k--", lw=1)
    ax.semilogx(w, 20 * np.log10(sigma(Gs, w)), "b-", lw=1.2)
    ax.plot([], [], "k--", label="plant G")
    ax.plot([], [], "b-", label="shaped plant G W1")
    ax.set_xlabel("frequency (rad/s)")
    ax.set_ylabel("singular values (dB)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    figs.append(save_figure(fig, out_dir, "ehs/fig5_singular_values.png",
                            "Fig. 5: singular values of the plant (dashed) and the shaped "
                            "plant (solid)"))

    fig = agg_figure((6.5, 3.6))
    ax = fig.subplots()
    for r in runs:
        if r is not design:
            ax.plot(r.history, color="0.75", lw=0.8)
    ax.plot(design.history, "b-", lw=1.5, label=f"seed {design.seed}")
    ax.axhline(design.eps, color="r", ls=":", label=f"after local refinement {design.eps:.4f}")
    ax.set_xlabel("iteration")
    ax.set_ylabel("stability margin eps")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    figs.append(save_figure(fig, out_dir, "ehs/fig6_eps_vs_iteration.png",
                            "Fig. 6: exact eps of the swarm's best per iteration (grey: "
                            "other seeds), and after the local refinement"))

    names = ["force F2 (kN)", "position y1 (cm)"]
    Gp = plants.get(FIG9_CASE, G)
    specs = [("fig7_step_position", G, 1, None, 0.4,
              "Fig. 7: unit step on the position command, nominal plant"),
             ("fig8_step_force", G, 0, None, 0.4,
              "Fig. 8: unit step on the force command, nominal plant (time on a log axis "
              "from 1 us: the force responds within microseconds and settles within a few "
              "ms; the coupling into position lasts about 0.1 s)"),
             ("fig9_perturbed_position", Gp, 1, dist, 0.8,
              f"Fig. 9: perturbed plant ({FIG9_CASE}), unit step on the position command "
              f"and input disturbance {dist} u(t)"),
             ("fig10_perturbed_force", Gp, 0, dist, 0.8,
              f"Fig. 10: perturbed plant ({FIG9_CASE}), unit step on the force command "
              f"and input disturbance {dist} u(t)")]
    for fname, plant, ch, d, tend, cap in specs:
        # the force loop is about 40x faster than the position loop: its step on a linear
        # 0.4 s axis would sit in the first pixels, so Fig. 8 uses a log time axis
        log_time = fname == "fig8_step_force"
        t = np.linspace(0, tend, 1601)
        r = np.zeros(2)
        r[ch] = 1.0
        dv = None if d is None else np.full(2, d)
        fig = agg_figure((10, 3.6))
        axes = fig.subplots(1, 2)
        for K, lab, sty in ((full.K, "H-inf loop shaping", "b-"), (design.K, "PSO PI", "r--")):
            s = step_response(plant, K, t, reference=r, disturbance=dv, label=lab)
            tt, yy = t, s.y
            if log_time:
                # the responses need equally spaced samples: a 1 us grid over the first 2 ms
                # joined to the 0.25 ms grid after it (both from rest, the same response)
                tf = np.linspace(0, 2e-3, 2001)
                sf = step_response(plant, K, tf, reference=r, disturbance=dv, label=lab)
                late = t > tf[-1]
                tt = np.concatenate([tf, t[late]])
                yy = np.concatenate([sf.y, s.y[:, late]], axis=1)
            for i, k in enumerate((1, 0)):
                axes[i].plot(tt, yy[k], sty, lw=1.2, label=lab)
                axes[i].set_ylabel(names[k])
        for a in axes:
            if log_time:
                a.set_xscale("log")
                a.set_xlim(1e-6, tend)
            a.set_xlabel("time (s)")
            a.grid(True, alpha=0.3)
            a.legend(fontsize=8)
        fig.tight_layout()
        figs.append(save_figure(fig, out_dir, f"ehs/{fname}.png", cap))

    if table is not None:
        fig = table.plot()
        figs.append(save_figure(fig, out_dir, "ehs/fig_margins_nugap.png",
                                "Margins b of both designs on perturbed plants, and the "
                                "nu-gap of each plant from the nominal"))
    return figs
