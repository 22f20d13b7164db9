"""Benchmark: fixed-structure H-infinity loop shaping of the EHS (the EHS paper) at its budget.

Prints, measured in the same run on the same machine:

1. servotune's batched swarm cost at the seed's budget (500 particles x 100 iterations,
   about 50,000 margin evaluations; refined estimate + exact checks of every new best);
2. the full ``loopsyn_structured`` design (swarm + local refinement, 50,000 evaluations);
3. the swarm with an exact AB13DD norm per particle (``norm="exact"``), reduced budget;
4. a baseline a user would write: each particle's T_zw built with python-control
   interconnections and its norm by ``control.linfnorm``, reduced budget;

with evaluations per second and the ratio to the baseline (goal >= 30x).

Run: ``python bench/bench_robust.py [--quick]``
"""

from __future__ import annotations

import argparse
import time

import control as ct
import numpy as np

from _results import write_results  # noqa: E402  (bench/ is the script's directory)
from servotune.models.hydraulic import ehs_plant, ehs_weights
from servotune.optim.pso import minimize
from servotune.robust import MIMOPI, ShapedLoopCost, loopsyn_structured
from servotune.robust.ncf import _inverse, shape_plant

BOUNDS = [(-60.0, 60.0)] * 8
SEED_PSO = {"c1": 2.1, "c2": 2.1, "inertia": (0.9, 0.6), "v_max": 0.2, "v_min": 0.0}


def baseline_cost_factory(G, W1, W2):
    """Per-particle cost with python-control objects (what a user would write)."""
    Gs = shape_plant(G, W1, W2)
    W1inv = _inverse(W1, "W1")
    I2 = ct.ss([], [], [], np.eye(2))
    sum2 = ct.ss([], [], [], np.hstack([np.eye(2), np.eye(2)]))
    st = MIMOPI()

    def one(p):
        Kinf = ct.series(st.to_ss(p), W1inv)          # W1^-1 K(p), W2 = I
        S = ct.feedback(I2, ct.series(Kinf, Gs))      # (I + Gs Kinf)^-1
        if np.max(np.real(ct.poles(S))) >= 0:
            return 1.0
        SG = ct.feedback(Gs, Kinf)                    # (I + Gs Kinf)^-1 Gs
        top = ct.series(ct.append(S, SG), sum2)       # [S, S Gs]
        col = ct.ss(Kinf.A, Kinf.B, np.vstack([np.zeros((2, Kinf.nstates)), Kinf.C]),
                    np.vstack([np.eye(2), Kinf.D]))   # [I; Kinf]
        gpeak, _ = ct.linfnorm(ct.series(top, col))
        return -1.0 / gpeak

    return lambda P: np.array([one(p) for p in P])


def run_swarm(cost, n, iters, seed=0):
    seen = []

    def recorded(P):
        seen.append(P.copy())
        return cost(P)

    t0 = time.perf_counter()
    r = minimize(recorded, BOUNDS, n_particles=n, max_iter=iters, seed=seed, **SEED_PSO)
    return r, time.perf_counter() - t0, np.vstack(seen)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="smaller baseline sample")
    args = ap.parse_args(argv)
    G = ehs_plant()
    W1, W2 = ehs_weights()
    cost = ShapedLoopCost(G, W1, W2, MIMOPI())
    # numba compile (or cache load) outside the timings
    loopsyn_structured(G, W1, W2, MIMOPI(), n_particles=10, max_evaluations=300, seed=0)
    rows = []

    r, dt, seen = run_swarm(cost, 500, 100)
    rows.append(("servotune swarm cost, seed budget (500 x 100)", r.nfev, dt,
                 cost.eps_exact(r.x)))

    t0 = time.perf_counter()
    d = loopsyn_structured(G, W1, W2, MIMOPI(), seed=0)
    rows.append(("servotune loopsyn_structured (swarm + local search)", d.evaluations,
                 time.perf_counter() - t0, d.eps))

    # the same particles for every per-particle method: (a) a sample of what the swarm
    # visited (mostly unstable, cheap to reject), (b) stable particles near the design,
    # where the local search spends its budget and every evaluation needs a norm
    rng = np.random.default_rng(5)
    n_s = 150 if args.quick else 400
    visited = seen[rng.choice(len(seen), n_s, replace=False)]
    near = d.params * (1 + 0.2 * rng.standard_normal((4 * n_s, 8)))
    near = near[np.all(cost.closed_loop_poles(near).real < 0, axis=1)][:n_s]
    base = baseline_cost_factory(G, W1, W2)
    checks = []
    for label, sample in (("visited", visited), ("stable", near)):
        t0 = time.perf_counter()
        ours = cost(sample)
        rows.append((f"servotune batched cost, {len(sample)} {label} particles", len(sample),
                     time.perf_counter() - t0, np.nan))
        t0 = time.perf_counter()
        exact = np.array([cost.eps_exact(p) for p in sample])
        rows.append((f"servotune AB13DD per particle, same {label}", len(sample),
                     time.perf_counter() - t0, np.nan))
        t0 = time.perf_counter()
        theirs = base(sample)
        rows.append((f"baseline python-control + linfnorm, same {label}", len(sample),
                     time.perf_counter() - t0, np.nan))
        st = ours < 0
        checks.append((label, int(st.sum()), bool(np.all(st == (theirs < 0))),
                       float(np.max(np.abs(ours[st] - theirs[st]), initial=0.0)),
                       float(np.max(np.abs(-ours[st] - exact[st]), initial=0.0))))

    print(f"{'method':58s} {'evals':>7s} {'seconds':>8s} {'evals/s':>9s} {'x base':>7s} "
          f"{'eps':>7s}")
    base_rates = {"visited": rows[4][1] / rows[4][2], "stable": rows[7][1] / rows[7][2]}
    for k, (name, n, t, eps) in enumerate(rows):
        rate = n / t
        ref = base_rates["stable" if k >= 5 else "visited"]
        print(f"{name:58s} {n:7d} {t:8.2f} {rate:9.0f} {rate / ref:7.1f} {eps:7.4f}")
    print("(x base: against the baseline on the visited sample, for the last three rows on "
          "the stable sample)")
    for label, n_st, agree, dmax, dex in checks:
        print(f"{label}: {n_st} stable, stability verdicts agree {agree}, max |eps - baseline| "
              f"{dmax:.1e}, max |estimate - AB13DD| {dex:.1e}")
    table = [{"method": name, "evaluations": n, "seconds": t, "evaluations_per_s": n / t,
              "ratio_to_baseline": (n / t) / base_rates["stable" if k >= 5 else "visited"],
              "eps": eps} for k, (name, n, t, eps) in enumerate(rows)]
    write_results(
        "bench_robust", "Fixed-structure H-infinity loop shaping of the EHS stand-in",
        "Margin evaluations per second of servotune's batched swarm cost against a baseline "
        "a user would write (each particle's closed loop built with python-control and its "
        "norm by control.linfnorm), at the EHS paper's budget of 500 particles x 100 "
        "iterations. Ratio: against the baseline on the visited sample (the last three rows "
        "on the stable sample).", table,
        notes=[f"{label}: {n_st} stable, stability verdicts agree: {agree}; max |eps - "
               f"baseline| {dmax:.1e}, max |estimate - AB13DD| {dex:.1e}."
               for label, n_st, agree, dmax, dex in checks],
        argv=["--quick"] if args.quick else [])


if __name__ == "__main__":
    main()
