"""Robust tuning: the swarm costs each particle on a fixed set of perturbed plants.

``servotune tune pid|cascade --robust N --perturb SPEC --robust-cost mean|worst|cvar:0.9``
draws the ``N`` plants once per run from the study's sample plan
(:func:`~servotune.studies.robustness.perturb.sample_plan`, the same perturbations and
streams as ``servotune study robustness --plant PLANT.json``), so the swarm sees a
deterministic cost, and aggregates the per-plant costs of every particle:

``mean``
    the average over the plants (an unstable plant makes it inf);
``worst``
    the largest;
``cvar:A``
    the conditional value at risk at level ``A``: the mean of the worst ``1 - A``
    fraction (at least one plant), between ``mean`` (``A = 0``) and ``worst``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from servotune.studies.robustness.evaluate import _delayed, lti_base, perturb_polys
from servotune.studies.robustness.perturb import (
    Perturbation,
    SamplePlan,
    build_params,
    parse_perturb,
    sample_plan,
)

__all__ = ["RobustSet", "robust_set", "Aggregate", "parse_robust_cost"]


@dataclass(frozen=True)
class Aggregate:
    """Per-particle aggregate of an ``(n_particles, n_plants)`` cost matrix (picklable)."""

    kind: str
    alpha: float = 0.0

    def __call__(self, F: np.ndarray) -> np.ndarray:
        F = np.atleast_2d(np.asarray(F, dtype=float))
        F = np.where(np.isnan(F), np.inf, F)
        if self.kind == "mean":
            return F.mean(axis=1)
        if self.kind == "worst":
            return F.max(axis=1)
        k = max(1, math.ceil((1.0 - self.alpha) * F.shape[1] - 1e-9))
        return np.sort(F, axis=1)[:, -k:].mean(axis=1)

    def __str__(self) -> str:
        return f"cvar:{self.alpha:g}" if self.kind == "cvar" else self.kind


def parse_robust_cost(text: str) -> Aggregate:
    """``"mean"``, ``"worst"`` or ``"cvar:A"`` with ``0 <= A < 1``."""
    t = str(text).strip().lower()
    if t in ("mean", "worst"):
        return Aggregate(t)
    if t.startswith("cvar"):
        _, _, a = t.partition(":")
        try:
            alpha = float(a) if a else 0.9
        except ValueError:
            alpha = math.nan
        if not 0.0 <= alpha < 1.0:
            raise ValueError(f"--robust-cost: cvar level must be in [0, 1), got {a!r}")
        return Aggregate("cvar", alpha)
    raise ValueError(f"--robust-cost: expected mean, worst or cvar:A, got {text!r}")


@dataclass(frozen=True)
class RobustSet:
    """The fixed plant set of a robust tuning (see :func:`servotune.tune.pid.tune_pid`).

    Attributes
    ----------
    plants : tuple of python-control TransferFunction
        The perturbed plants, discrete at the controller period.
    aggregate : Aggregate
    map : callable or None
        ``map(fn, items) -> list`` of an engine, or None for this process.
    chunks : int
        Groups of plants per swarm iteration when ``map`` is set.
    perturbation : Perturbation
    plan : SamplePlan
    """

    plants: tuple
    aggregate: Aggregate
    map: Any
    chunks: int
    perturbation: Perturbation
    plan: SamplePlan

    def describe(self) -> dict[str, Any]:
        """What the controller file records about the robust tuning."""
        return {"samples": self.plan.n, "perturb": self.perturbation.spec(),
                "cost": str(self.aggregate), "seed": self.plan.seed,
                "sampling": self.plan.sampling}


def robust_set(plant: Any, dt: float, n: int, *, perturb: str | None = None,
               cost: str | Aggregate = "mean", seed: int = 0, sampling: str = "lhs",
               engine: Any = None) -> RobustSet:
    """Draw the ``n`` perturbed plants of a robust tuning.

    Parameters
    ----------
    plant : python-control LTI
        Nominal model (discretized at ``dt`` with a zero-order hold when continuous).
    dt : float
        Controller period.
    n : int
        Plants in the set (``--robust N``).
    perturb : str, optional
        ``--perturb`` spec for a linear plant (default ``gain=±20%,poles=±20%,delay=0:2ms``).
    cost : str or Aggregate
        ``mean``, ``worst`` or ``cvar:A``.
    seed, sampling
        Of the sample plan.
    engine : Engine, optional
        Spread the plants over its workers.

    Returns
    -------
    RobustSet
    """
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    import control as ct

    agg = cost if isinstance(cost, Aggregate) else parse_robust_cost(cost)
    pert = parse_perturb(perturb, "lti")
    plan = sample_plan(pert, n, seed=seed, sampling=sampling)
    base = lti_base(plant, dt)
    plants = []
    for i in range(plan.n):
        p = build_params("lti", dict(zip(pert.names, plan.values[i], strict=True)))
        nums, den, d = perturb_polys(base, p)
        nd, dd = _delayed(nums, den, d)
        if nd.shape[0] == 1:
            plants.append(ct.tf(nd[0], dd, dt))
        else:
            plants.append(ct.tf([[list(r)] for r in nd], [[list(dd)] for _ in nd], dt))
    m = None if engine is None or engine.client is None else engine.map
    chunks = 1 if m is None else 2 * max(1, engine.workers)
    return RobustSet(tuple(plants), agg, m, chunks, pert, plan)
