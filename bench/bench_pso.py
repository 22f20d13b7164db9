"""servotune's swarm against pyswarms' GlobalBestPSO, side by side in one run.

Same problem, same budget (the EHS paper: 500 particles x 100 iterations), same update law
(inertia 0.9 -> 0.4 linearly, c1 = c2 = 2, speed clamped to 0.2 of the range, positions clipped
to the box), several seeds. Prints median wall time, median final best and the ratios.

    python bench/bench_pso.py [--seeds 20] [--dims 10]
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from _results import write_results  # noqa: E402  (bench/ is the script's directory)
from servotune.optim.pso import minimize


def rastrigin(X):
    return 10.0 * X.shape[1] + np.sum(X**2 - 10.0 * np.cos(2 * np.pi * X), axis=1)


def sphere(X):
    return np.sum(X**2, axis=1)


def rosenbrock(X):
    return np.sum(100.0 * (X[:, 1:] - X[:, :-1] ** 2) ** 2 + (1 - X[:, :-1]) ** 2, axis=1)


# sphere is cheap to evaluate, so its row shows the optimizers' own per-iteration overhead
PROBLEMS = {"rastrigin": (rastrigin, 5.12), "rosenbrock": (rosenbrock, 5.0),
            "sphere": (sphere, 5.0)}


def run_servotune(f, half, dims, n, iters, seed):
    t0 = time.perf_counter()
    res = minimize(f, [(-half, half)] * dims, n_particles=n, max_iter=iters, inertia=(0.9, 0.4),
                   c1=2.0, c2=2.0, v_max=0.2, seed=seed)
    return time.perf_counter() - t0, res.fun


def run_pyswarms(f, half, dims, n, iters, seed):
    from pyswarms.single import GlobalBestPSO

    np.random.seed(seed)  # noqa: NPY002 -- pyswarms draws from numpy's global generator
    vmax = 0.2 * 2 * half
    opt = GlobalBestPSO(n_particles=n, dimensions=dims, options={"c1": 2.0, "c2": 2.0, "w": 0.9},
                        bounds=(np.full(dims, -half), np.full(dims, half)),
                        oh_strategy={"w": "lin_variation"}, bh_strategy="nearest",
                        velocity_clamp=(-vmax, vmax))
    t0 = time.perf_counter()
    cost, _ = opt.optimize(f, iters=iters, verbose=False)
    return time.perf_counter() - t0, cost


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--dims", type=int, default=10)
    ap.add_argument("--particles", type=int, default=500)
    ap.add_argument("--iters", type=int, default=100)
    a = ap.parse_args()
    logging.getLogger("pyswarms").setLevel(logging.ERROR)
    logging.disable(logging.INFO)
    print(f"{a.dims}-D, {a.particles} particles x {a.iters} iterations, {a.seeds} seeds")
    print(f"{'problem':<11} {'tool':<10} {'time med (s)':>12} {'best med':>11} "
          f"{'speed ratio':>11}")
    table = []
    for name, (f, half) in PROBLEMS.items():
        rows = {}
        for tool, fn in (("servotune", run_servotune), ("pyswarms", run_pyswarms)):
            out = [fn(f, half, a.dims, a.particles, a.iters, s) for s in range(a.seeds)]
            rows[tool] = (np.median([o[0] for o in out]), np.median([o[1] for o in out]))
        ratio = rows["pyswarms"][0] / rows["servotune"][0]
        for tool, (t, best) in rows.items():
            r = f"{ratio:11.1f}" if tool == "servotune" else f"{'1.0':>11}"
            print(f"{name:<11} {tool:<10} {t:12.4f} {best:11.4g} {r}")
            table.append({"problem": name, "tool": tool, "time_median_s": float(t),
                          "best_median": float(best),
                          "speed_ratio": float(ratio) if tool == "servotune" else 1.0})
    write_results("bench_pso", "Particle swarm: servotune vs pyswarms",
                  f"{a.dims}-D problems, {a.particles} particles x {a.iters} iterations, "
                  f"{a.seeds} seeds, medians; same update law (inertia 0.9 -> 0.4, c1 = c2 = "
                  "2, speed clamp 0.2 of the range). Speed ratio: pyswarms' time / servotune's.",
                  table)


if __name__ == "__main__":
    main()
