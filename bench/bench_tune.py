"""PID tuning on the pneumatic thesis' reference case: servotune vs pyswarms + per-particle
simulation.

The issue's case: the seed's RLS model (section 5.5), Ts = 1 ms, unit step, 2 s horizon,
|u| <= 5 V, ITAE with Ms <= 1.6.

1. servotune ``tune_pid`` at the seed's full budget, 200 particles x 5000 iterations, early
   stop off: wall time, evaluations per second, and the time until the best cost was within
   1 % of its final value.
2. The same search as a user would write it with pyswarms: ``GlobalBestPSO`` (same c1, c2,
   inertia schedule, speed clamp) with a cost that simulates each particle in a Python loop
   (the straightforward state-space recursion with the saturating PID), on a reduced budget.
   Also servotune's own object path (``sim.simulate``) per particle, for reference.
3. Evaluations per second both ways and the ratio, measured in this run.

    python bench/bench_tune.py [--iterations 5000] [--peer-particles 20 --peer-iterations 5]
"""

from __future__ import annotations

import argparse
import logging
import os
import time

import control as ct
import numpy as np

from _results import write_results  # noqa: E402  (bench/ is the script's directory)
from servotune.controllers import PID
from servotune.models.catalog import seed001_rls_model
from servotune.signals import reference
from servotune.sim import discrete_ss, simulate
from servotune.tune import criteria as cr
from servotune.tune import tune_pid

DT = 0.001
T_END = 2.0
BOUNDS = np.array([[0.0, 50.0], [0.0, 200.0], [0.0, 0.05]])


def python_loop_cost(plant, r):
    """A per-particle cost the way a user writes it: ITAE of a Python sample loop.

    The loop uses the previous command in the feedthrough term (the usual shortcut), plus
    an Ms check with python-control per particle: Ms > 1.6 or instability -> big cost.
    """
    A, B, C, D = discrete_ss(plant, DT)
    t = np.arange(r.size) * DT
    w = cr.grid(DT, 400)
    z = np.exp(1j * w * DT)
    gz = plant(z)

    def cost(p):
        kp, ki, kd = p
        c = kp + ki * DT * z / (z - 1) + kd * (z - 1) / (DT * z)
        ms = np.max(1 / np.abs(1 + c * gz))
        L = PID(kp, ki, kd, dt=DT).tf() * plant
        if np.max(np.abs(ct.feedback(L, 1).poles())) >= 1 or ms > 1.6:
            return 1e6
        x = np.zeros(A.shape[0])
        integ, e_prev, u = 0.0, None, 0.0
        itae = 0.0
        for k in range(r.size):
            y = float(C[0] @ x + D[0, 0] * u)
            e = r[k] - y
            integ_new = integ + ki * DT * e
            de = 0.0 if e_prev is None else (e - e_prev) / DT
            v = kp * e + integ_new + kd * de
            u = min(max(v, -5.0), 5.0)
            if u == v:
                integ = integ_new
            e_prev = e
            itae += t[k] * abs(e) * DT
            x = A @ x + B[:, 0] * u
        return itae

    return cost


def object_path_cost(plant, r):
    """servotune's own object path per particle (exact feedthrough solution)."""
    t = np.arange(r.size) * DT

    def cost(p):
        res = simulate(PID(*p, dt=DT, umin=-5, umax=5), plant, r)
        return float(np.sum(t * np.abs(res.e)) * DT)

    return cost


def run_pyswarms(cost, n, iters, seed):
    from pyswarms.single import GlobalBestPSO

    np.random.seed(seed)  # noqa: NPY002 -- pyswarms draws from numpy's global generator
    vmax = 0.2 * (BOUNDS[:, 1] - BOUNDS[:, 0])
    opt = GlobalBestPSO(n_particles=n, dimensions=3, options={"c1": 2.0, "c2": 2.0, "w": 0.9},
                        bounds=(BOUNDS[:, 0], BOUNDS[:, 1]), oh_strategy={"w": "lin_variation"},
                        bh_strategy="nearest", velocity_clamp=(-vmax, vmax))

    def batch(X):
        return np.array([cost(x) for x in X])

    t0 = time.perf_counter()
    best, pos = opt.optimize(batch, iters=iters, verbose=False)
    return time.perf_counter() - t0, best, pos, n * iters


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=200)
    ap.add_argument("--iterations", type=int, default=5000)
    ap.add_argument("--peer-particles", type=int, default=20)
    ap.add_argument("--peer-iterations", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    logging.getLogger("pyswarms").setLevel(logging.ERROR)

    G = seed001_rls_model()
    _, r = reference("step", T_END, DT)
    seed_itae = cr.performance(simulate(PID(1.5, 4.7568, 0.00062219, dt=DT, umin=-5, umax=5),
                                        G, r)).itae

    # warm the numba caches so compile time is not counted
    tune_pid(G, n_particles=10, max_iter=2, patience=None, seed=0)

    stamps: list[tuple[float, float]] = []
    t_start = [0.0]

    def cb(state):
        stamps.append((time.perf_counter() - t_start[0], state.fun))

    cpu0 = time.process_time()
    t_start[0] = time.perf_counter()
    res = tune_pid(G, "step", criterion="itae", t_end=T_END, umin=-5, umax=5, ms_max=1.6,
                   n_particles=args.particles, max_iter=args.iterations, patience=None,
                   seed=args.seed, callback=cb)
    wall = time.perf_counter() - t_start[0]
    cpu = time.process_time() - cpu0
    final = res.swarm.fun
    t_1pct = next(t for t, f in stamps if f <= final * 1.01)
    it_1pct = next(i + 1 for i, (_, f) in enumerate(stamps) if f <= final * 1.01)
    evs = res.swarm.nfev / res.swarm.elapsed

    # throughput without pruning: the first 500 iterations of the same run
    raw = tune_pid(G, n_particles=args.particles, max_iter=500, patience=None,
                   seed=args.seed, prune=False)
    evs_raw = raw.swarm.nfev / raw.swarm.elapsed

    peer_t, peer_best, peer_x, peer_n = run_pyswarms(python_loop_cost(G, r),
                                                     args.peer_particles,
                                                     args.peer_iterations, args.seed)
    evs_peer = peer_n / peer_t
    obj_cost = object_path_cost(G, r)
    t0 = time.perf_counter()
    n_obj = 20
    rng = np.random.default_rng(args.seed)
    for x in BOUNDS[:, 0] + rng.random((n_obj, 3)) * (BOUNDS[:, 1] - BOUNDS[:, 0]):
        obj_cost(x)
    evs_obj = n_obj / (time.perf_counter() - t0)

    print("PID tuning, the pneumatic thesis' RLS model, unit step 2 s, |u| <= 5 V, ITAE, Ms <= 1.6")
    print(f"  the thesis' Table 5.4 gains: ITAE {seed_itae:.4g}")
    print(f"servotune tune_pid {args.particles} x {args.iterations} (early stop off):")
    print(f"  wall {wall:.2f} s, swarm {res.swarm.elapsed:.2f} s, {res.swarm.nfev} evaluations,"
          f" {evs:,.0f} evaluations/s; CPU {cpu:.1f} s over {os.cpu_count()} cores"
          f" (load average {os.getloadavg()[0]:.1f} at the end)")
    print(f"  best ITAE {res.value:.4g} ({seed_itae / res.value:,.0f}x below the thesis' gains),"
          f" Ms {res.ms:.4f}, GM {res.gm_db:.2f} dB, PM {res.pm_deg:.1f} deg,"
          f" settling {res.settling_time * 1e3:.0f} ms")
    print(f"  within 1 % of the final best after {t_1pct:.2f} s (iteration {it_1pct})")
    print(f"  gains kp {res.gains['kp']:.5g}, ki {res.gains['ki']:.5g}, kd {res.gains['kd']:.5g}")
    print(f"  without pruning (first 500 iterations): {evs_raw:,.0f} evaluations/s")
    print(f"pyswarms GlobalBestPSO {args.peer_particles} x {args.peer_iterations}, "
          f"per-particle Python loop: {peer_t:.2f} s, {evs_peer:,.1f} evaluations/s, "
          f"best {peer_best:.4g}")
    print(f"servotune object path per particle (sim.simulate): {evs_obj:,.1f} evaluations/s")
    print(f"ratio servotune / pyswarms-loop: {evs / evs_peer:,.0f}x "
          f"(without pruning {evs_raw / evs_peer:,.0f}x)")
    print(f"goals: full budget <= 30 s: {'met' if res.swarm.elapsed <= 30 else 'NOT met'};"
          f" 1 % in <= 2 s: {'met' if t_1pct <= 2 else 'NOT met'};"
          f" ratio >= 100x: {'met' if evs / evs_peer >= 100 else 'NOT met'}")
    write_results(
        "bench_tune", "PID tuning: servotune vs pyswarms with a per-particle simulation",
        "The thesis' RLS model, unit step over 2 s, |u| <= 5 V, ITAE with Ms <= 1.6. "
        "Evaluations per second of each way to run the same search; the peer is pyswarms' "
        "GlobalBestPSO with a cost that simulates each particle in a Python loop.",
        [{"method": f"servotune tune_pid, {args.particles} x {args.iterations}",
          "evaluations": int(res.swarm.nfev), "seconds": res.swarm.elapsed,
          "evaluations_per_s": evs, "best_ITAE": res.value, "ratio_to_peer": evs / evs_peer},
         {"method": "servotune tune_pid without pruning (500 iterations)",
          "evaluations": int(raw.swarm.nfev), "seconds": raw.swarm.elapsed,
          "evaluations_per_s": evs_raw, "best_ITAE": raw.value,
          "ratio_to_peer": evs_raw / evs_peer},
         {"method": f"pyswarms + Python loop, {args.peer_particles} x {args.peer_iterations}",
          "evaluations": int(peer_n), "seconds": peer_t, "evaluations_per_s": evs_peer,
          "best_ITAE": peer_best, "ratio_to_peer": 1.0},
         {"method": "servotune object path per particle (sim.simulate)",
          "evaluations": n_obj, "seconds": n_obj / evs_obj, "evaluations_per_s": evs_obj,
          "best_ITAE": None, "ratio_to_peer": evs_obj / evs_peer}],
        notes=[f"The thesis' Table 5.4 gains give ITAE {seed_itae:.4g} on the same model.",
               f"servotune's best was within 1 % of its final value after {t_1pct:.2f} s "
               f"(iteration {it_1pct}).",
               f"Gains found: Kp {res.gains['kp']:.5g}, Ki {res.gains['ki']:.5g}, "
               f"Kd {res.gains['kd']:.5g}; Ms {res.ms:.4f}."])


if __name__ == "__main__":
    main()
