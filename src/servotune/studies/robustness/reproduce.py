"""The small robustness studies of ``servotune reproduce`` (one stage in each case study)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["pneumatic_stage", "ehs_stage", "TUNING_PERTURB", "SPEC_LTI"]

#: the pneumatic report's plant uncertainty for nominal vs robust tuning
TUNING_PERTURB = "gain=±40%,poles=±30%,delay=0:4ms"
SPEC_LTI = "overshoot<=10,settling<=0.1"
SPEC_RIG = "overshoot<=20,settling<=0.5"
SPEC_EHS = "overshoot<=40,settling<=0.15"


def _row(label: str, res) -> list[Any]:
    s = res.stats
    sp = s["spec"]
    it, ov = s["metrics"]["itae"], s["metrics"]["overshoot"]
    return [label, s["samples"], round(100 * s["stable_fraction"], 1),
            f"{100 * sp['fraction']:.1f} ({100 * sp['ci95'][0]:.1f}-{100 * sp['ci95'][1]:.1f})",
            f"{it['p5']:.3g}", f"{it['p50']:.3g}", f"{it['p95']:.3g}",
            f"{it['worst']['value']:.3g}", f"{ov['p95']:.3g}"]


_COLUMNS = ["controller / plant", "samples", "stable %", "meets spec % (95 % CI)", "ITAE p5",
            "ITAE p50", "ITAE p95", "ITAE worst", "overshoot p95 %"]


def _numbers(res) -> dict[str, Any]:
    s = res.stats
    return {"samples": s["samples"], "stable_fraction": s["stable_fraction"],
            "spec": s["spec"], "itae": {k: s["metrics"]["itae"][k] for k in ("p5", "p50",
                                                                             "p95")},
            "itae_worst": s["metrics"]["itae"]["worst"], "engine": res.engine,
            "seconds": res.elapsed}


def _figure(root: Path, res, name: str, caption: str) -> dict[str, str]:
    rel = (res.out_dir / "figures" / name).relative_to(root).as_posix()
    return {"file": rel, "caption": caption}


def pneumatic_stage(s: Any, G: Any, pid: Any, key: str) -> None:
    """Nominal vs robust-tuned PID over perturbed models, and the PID on perturbed rigs.

    Parameters
    ----------
    s : object
        The pneumatic study's stage context (``dir``, ``root``, ``quick``, ``seed``,
        ``table``, ``figures``, ``numbers``).
    G : control.TransferFunction
        The design model the PID was tuned on.
    pid : PID
        The study's tuned PID.
    key : str
        Which model ``G`` is (``"rls"`` or ``"oe"``), for the table's title.
    """
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    import shutil

    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from servotune.studies.robustness import robustness_study
    from servotune.studies.robustness.tuning import robust_set
    from servotune.tune.pid import tune_pid

    dt = float(pid.dt)
    quick = s.quick
    root = Path(s.root)
    base = Path(s.dir) / "robustness"
    shutil.rmtree(base, ignore_errors=True)
    n_tune, n_lti, n_rig = (8, 300, 6) if quick else (16, 1000, 24)
    rset = robust_set(G, dt, n_tune, perturb=TUNING_PERTURB, cost="cvar:0.8", seed=s.seed)
    robust = tune_pid(G, n_particles=30 if quick else 60, max_iter=60 if quick else 200,
                      patience=None, seed=s.seed, robust=rset).controller
    common = dict(samples=n_lti, seed=s.seed + 1, perturb=TUNING_PERTURB, spec=SPEC_LTI,
                  scheduler="synchronous", progress=False)
    nom = robustness_study(pid, G, base / "model_nominal_pid", **common)
    rob = robustness_study(robust, G, base / "model_robust_pid", **common)
    rig = robustness_study(pid, "virtual", base / "rig_nominal_pid", samples=n_rig,
                           seed=s.seed, spec=SPEC_RIG, scheduler="synchronous",
                           progress=False)
    s.table(f"Robustness: the PSO PID tuned on the {key.upper()} model vs a PID tuned over "
            f"{n_tune} perturbed models (cvar:0.8), each run on {n_lti} other perturbed "
            f"models ({TUNING_PERTURB}); and the PSO PID on {n_rig} perturbed virtual rigs "
            "(default ranges)",
            _COLUMNS, [_row("nominal-tuned PID / models", nom),
                       _row("robust-tuned PID / models", rob),
                       _row("nominal-tuned PID / virtual rig", rig)],
            note=f"spec {SPEC_LTI} on the models, {SPEC_RIG} on the rig (2 s step "
                 "runs through the HIL runner); the spread (p95, worst) is where the robust "
                 "tuning pays")
    s.figures.append(_figure(root, rig, "worst.png", "Perturbed virtual rigs: the worst "
                             "responses of the PSO PID over its nominal response"))
    s.figures.append(_figure(root, rob, "histograms.png", "Robust-tuned PID over perturbed "
                             "models: distribution of each metric"))
    s.numbers["robustness"] = {"nominal_pid_models": _numbers(nom),
                               "robust_pid_models": _numbers(rob),
                               "nominal_pid_rig": _numbers(rig),
                               "robust_pid": robust.to_dict(), "perturb": TUNING_PERTURB}


def ehs_stage(root: Path, K: Any, *, quick: bool, seed: int) -> dict[str, Any]:
    """The structured PI over perturbed EHS plants; returns a table and a figure entry."""
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    import shutil

    # loaded on use: a worker imports only what its plant kind needs (start-up)
    import numpy as np

    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from servotune.studies.robustness import robustness_study

    out = Path(root) / "ehs" / "robustness"
    shutil.rmtree(out, ignore_errors=True)
    k = {"type": "lti", "domain": "continuous", "feedback": "negative", "dt": 1e-3,
         "A": np.asarray(K.A, float).tolist(), "B": np.asarray(K.B, float).tolist(),
         "C": np.asarray(K.C, float).tolist(), "D": np.asarray(K.D, float).tolist()}
    n = 6 if quick else 60
    res = robustness_study(k, "ehs", out, samples=n, seed=seed, spec=SPEC_EHS,
                           scheduler="synchronous", progress=False)
    s = res.stats
    b = s["metrics"]["ncf_margin"]
    return {"table": {"title": f"Robustness: the MIMO PI on {n} perturbed EHS plants "
                               "(mass ±50 %, valve gain ±20 %, bulk modulus ±30 %, viscous "
                               "friction ±30 %)",
                      "columns": _COLUMNS + ["b(P, K) p5", "b worst"],
                      "rows": [_row("MIMO PI / EHS", res) + [f"{b['p5']:.3g}",
                                                             f"{b['worst']['value']:.3g}"]],
                      "note": f"spec {SPEC_EHS} (worse of the two channels, unit steps on "
                              "both); b(P, K) the NCF margin of the unshaped loop"},
            "figure": _figure(Path(root), res, "worst.png", "Perturbed EHS plants: worst "
                              "position responses of the PI over the nominal one"),
            "numbers": _numbers(res) | {"ncf_margin": {k2: b[k2] for k2 in ("p5", "p50",
                                                                             "p95")}}}
