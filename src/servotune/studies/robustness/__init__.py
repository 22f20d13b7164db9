"""Robustness studies: how often does a controller meet its specification over the
plausible range of the plant, and what is the worst case?

The study draws ``N`` perturbed plants (:mod:`.perturb`), runs the closed loop on each
(:mod:`.evaluate`), spreads the runs over a Dask cluster or runs them in this process
(:mod:`.engine`), streams the rows to Parquet partitions and summarizes them
(:mod:`.study`, :mod:`.summary`).
:func:`~servotune.studies.robustness.tuning.robust_set` puts the same sample plan under a
PSO tuning (:mod:`.tuning`).

Examples
--------
>>> from servotune.studies.robustness import prepare
>>> setup, plan, config = prepare({"type": "pid", "kp": 1.5, "ki": 4.76, "kd": 6e-4,
...                                "dt": 0.001, "umin": -5, "umax": 5},
...                               "virtual", samples=4, seed=1)
>>> plan.values.shape
(4, 6)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from servotune.studies.robustness.evaluate import METRICS, StudySetup, evaluate_sample
from servotune.studies.robustness.perturb import (
    DEFAULTS,
    SamplePlan,
    parameters,
    parse_perturb,
    sample_plan,
)
from servotune.studies.robustness.study import (
    StudyInterrupted,
    StudyResult,
    read_samples,
    run_study,
)
from servotune.studies.robustness.summary import parse_spec

__all__ = ["prepare", "robustness_study", "StudyResult", "StudyInterrupted", "read_samples",
           "parse_perturb", "sample_plan", "parameters", "DEFAULTS", "METRICS", "parse_spec",
           "plant_kind", "StudySetup", "SamplePlan", "evaluate_sample"]

#: default seconds per run: the pneumatic thesis' 2 s tuning horizon; the EHS stand-in's
#: loops settle within tens of milliseconds
DEFAULT_DURATION = {"virtual": 2.0, "lti": 2.0, "ehs": 0.2}


def plant_kind(plant: Any) -> str:
    """``"virtual"``, ``"ehs"`` or ``"lti"`` (a plant JSON path or a python-control model)."""
    if isinstance(plant, str) and plant in ("virtual", "ehs"):
        return plant
    return "lti"


def _controller_dict(controller: Any) -> dict:
    if isinstance(controller, dict):
        return controller
    if hasattr(controller, "to_dict"):
        return controller.to_dict()
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from servotune._checks import read_json_file

    d = read_json_file(controller, "controller")
    if not isinstance(d, dict):
        raise ValueError(f"--controller: {controller}: expected a JSON object")
    return d


def _fit_virtual(cd: dict) -> dict:
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from servotune.controllers.base import controller_from_dict
    from servotune.controllers.lti import LTIController

    c = controller_from_dict(cd)
    if isinstance(c, LTIController) and (c.n_inputs, c.n_outputs) != (1, 1):
        raise ValueError(f"--controller: the virtual rig has one measurement and one valve "
                         f"command; the controller takes {c.n_inputs} measurement(s) and "
                         f"gives {c.n_outputs} command(s)")
    return c.to_dict()


def _fit_lti(cd: dict, plant: Any):
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from servotune.controllers.base import controller_from_dict
    from servotune.controllers.pid import PID, CascadePID
    from servotune.models.io import load_plant

    c = controller_from_dict(cd)
    if not isinstance(c, PID | CascadePID):
        raise ValueError("--controller: a plant JSON study takes a pid or cascade "
                         f"controller, got type {cd.get('type')!r}")
    G = load_plant(plant) if isinstance(plant, str | Path) else plant
    if G.ninputs != 1:
        raise ValueError(f"--controller: the PID drives one input; the plant has "
                         f"{G.ninputs}")
    if isinstance(c, PID) and G.noutputs != 1:
        raise ValueError(f"--controller: a PID needs a one-output plant; this one has "
                         f"{G.noutputs}")
    if isinstance(c, CascadePID) and c.velocity == "measured" and G.noutputs < 2:
        raise ValueError("--controller: a cascade with velocity='measured' needs a plant "
                         "with outputs [position, velocity]")
    if G.isdtime(strict=True) and abs(float(G.dt) - c.dt) > 1e-12 * c.dt:
        raise ValueError(f"--controller: its period dt = {c.dt:g} s differs from the "
                         f"discrete plant's {float(G.dt):g} s")
    return c.to_dict(), G


def _fit_ehs(cd: dict):
    if cd.get("type") != "lti" or cd.get("domain") != "continuous":
        raise ValueError("--controller: the EHS study takes a continuous 2x2 controller "
                         "(type 'lti', domain 'continuous', as servotune robust writes)")
    try:
        D = np.atleast_2d(np.asarray(cd["D"], dtype=float))
        n = 0 if np.size(cd.get("A", [])) == 0 else np.asarray(cd["A"], float).shape[0]
        A = np.asarray(cd.get("A", []), float).reshape(n, n)
        B = np.asarray(cd.get("B", []), float).reshape(n, D.shape[1])
        C = np.asarray(cd.get("C", []), float).reshape(D.shape[0], n)
    except (KeyError, ValueError, TypeError) as e:
        raise ValueError(f"--controller: bad A, B, C, D matrices ({e})") from None
    if D.shape != (2, 2):
        raise ValueError(f"--controller: the EHS has 2 outputs and 2 valve commands; the "
                         f"controller is {D.shape[0]}x{D.shape[1]}")
    sign = -1.0 if cd.get("feedback") == "positive" else 1.0
    return tuple(m.tolist() for m in (A, B, sign * C, sign * D))


def prepare(controller: Any, plant: Any, *, perturb: str | None = None, samples: int = 100,
            seed: int = 0, sampling: str = "lhs", profile: str = "step",
            duration: float | None = None) -> tuple[StudySetup, SamplePlan, dict]:
    """Check the inputs and build what a study runs: ``(setup, plan, config)``.

    Parameters
    ----------
    controller : dict, Controller or path
        A controller file's contents, an object with ``to_dict()`` or a JSON path.
    plant : "virtual", "ehs", a plant JSON path or a python-control LTI model
    perturb : str, optional
        ``--perturb`` spec (default: the kind's :data:`DEFAULTS`).
    samples, seed, sampling
        Plan size, study seed, "lhs" or "random".
    profile : {"step", "ramp", "speed", "multi-speed"}
        Reference of the virtual-rig and linear runs.
    duration : float, optional
        Seconds per run (default :data:`DEFAULT_DURATION`).

    Returns
    -------
    setup : StudySetup
    plan : SamplePlan
    config : dict
        The study's identity, as ``study.json`` records it.
    """
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from servotune._checks import check_positive_float
    from servotune.signals import REFERENCES

    kind = plant_kind(plant)
    if profile not in REFERENCES:
        raise ValueError(f"--profile: expected one of {', '.join(REFERENCES)}, got {profile!r}")
    duration = DEFAULT_DURATION[kind] if duration is None else \
        check_positive_float("--duration", duration)
    cd = _controller_dict(controller)
    pert = parse_perturb(perturb, kind)
    plant_desc: Any = plant if isinstance(plant, str) else "model"
    if kind == "virtual":
        # loaded on use: a worker imports only what its plant kind needs (start-up)
        from servotune.models.pneumatic import RigParams

        cdict, base = _fit_virtual(cd), RigParams()
        # loaded on use: a worker imports only what its plant kind needs (start-up)
        from servotune.controllers.base import controller_from_dict

        if duration / controller_from_dict(cdict).dt > 2e6:
            raise ValueError(f"--duration: {duration:g} s is too many periods for one run")
    elif kind == "ehs":
        # loaded on use: a worker imports only what its plant kind needs (start-up)
        from servotune.models.hydraulic import EHSParameters

        cdict, base = _fit_ehs(cd), EHSParameters()
    else:
        # loaded on use: a worker imports only what its plant kind needs (start-up)
        from servotune.studies.robustness.evaluate import lti_base

        cdict, G = _fit_lti(cd, plant)
        # loaded on use: a worker imports only what its plant kind needs (start-up)
        from servotune.controllers.base import controller_from_dict

        dt = controller_from_dict(cdict).dt
        if duration / dt > 2e6:
            raise ValueError(f"--duration: {duration:g} s is too many periods for one run")
        base = lti_base(G, dt)
        if isinstance(plant, str | Path):
            # loaded on use: a worker imports only what its plant kind needs (start-up)
            from servotune._checks import read_json_file

            plant_desc = read_json_file(plant, "plant")
    plan = sample_plan(pert, samples, seed=seed, sampling=sampling, base=base
                       if kind != "lti" else None)
    setup = StudySetup(kind, cdict, pert.names, profile, float(duration), int(seed), base)
    config = {"kind": kind, "controller": cdict if kind != "ehs" else cd, "plant": plant_desc,
              "perturb": pert.spec(), "samples": int(plan.n), "seed": int(seed),
              "sampling": sampling, "profile": profile, "duration": float(duration)}
    return setup, plan, config


def robustness_study(controller: Any, plant: Any, out_dir: str | Path, *,
                     perturb: str | None = None, samples: int = 100, seed: int = 0,
                     sampling: str = "lhs", profile: str = "step",
                     duration: float | None = None, spec: str | None = None,
                     scheduler: str | None = "local", workers: int | None = None,
                     resume: bool = False, progress: bool | None = None,
                     figures: bool = True, chunk: int | None = None,
                     log: Any = None) -> StudyResult:
    """Run a robustness study (``servotune study robustness``) and write it to ``out_dir``.

    Parameters are those of :func:`prepare` plus ``spec`` (``"overshoot<=10,settling<=0.2"``)
    and the execution options of :func:`~servotune.studies.robustness.study.run_study`.

    Returns
    -------
    StudyResult
    """
    setup, plan, config = prepare(controller, plant, perturb=perturb, samples=samples,
                                  seed=seed, sampling=sampling, profile=profile,
                                  duration=duration)
    conditions = parse_spec(spec, setup.kind)
    return run_study(setup, plan, out_dir, config=config, scheduler=scheduler,
                     workers=workers, resume=resume, conditions=conditions,
                     progress=progress, make_figures=figures, chunk=chunk, log=log)
