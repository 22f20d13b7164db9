"""Output-error identification by PSO: batched kernel vs a per-particle loop, and vs SIPPY.

Data: the pneumatic thesis' RLS model G1 (section 5.5) with one more sample of input delay
(G1 / z, so that SIPPY, whose numerators have no direct term, fits the same structure:
na = nf = 4, nb = 4, nk = 1), PRBS input, white output noise at SNR 20 dB; 20,000
estimation samples and a separate 10,000-sample validation record.

Rows:
- the seed's coding (raw coefficients in [-5, 10], no start, no polish) at the seed's
  budget, 500 particles x 100 iterations (Table 5.1): all particles in one batched jitted
  simulation, then the same swarm with ``scipy.signal.lfilter`` per particle;
- servotune's default output-error path (SRIV start, continuous-time-pole swarm with the
  numerator by variable projection, least-squares polish), same budget;
- ARX by least squares, servotune and SIPPY; SIPPY's OE (``OE_mod="OPT"``) when it runs.

    python bench/bench_ident.py [--samples 20000] [--particles 500] [--iterations 100]
    python bench/bench_ident.py --case fast3
    python bench/bench_ident.py --case rls

``--case rls``: cost of one ``RLS.update`` call (the HIL runner's per-tick path at 1 kHz),
ARX(4, 4, 0), against the same recursion written in plain numpy, in the same run.

``--case fast3``: what each output-error stage gives at fast sampling: a lightly damped
third-order plant (8 Hz, zeta 0.05, real pole at 15 rad/s) sampled at 1 kHz, PRBS, 20 dB
output noise, 10,000 samples; continuous-time pole errors of ARX, the seed's plain swarm,
a polish from ARX, SRIV alone and the default path (and SIPPY's OE where it runs).
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import scipy.signal as sig
from scipy.optimize import linear_sum_assignment

from _results import write_results  # noqa: E402  (bench/ is the script's directory)
from servotune.ident import ARX, OutputErrorPSO, fit_percent
from servotune.ident.arx import arx_tf
from servotune.ident.validate import simulate_ic
from servotune.models.catalog import TS_RIG, seed001_rls_model
from servotune.optim.pso import minimize
from servotune.signals import prbs

NF = NB = 4
NK = 1


def plant():
    g = seed001_rls_model()
    num = np.r_[0.0, g.num[0][0][:4]]  # b0..b3 one sample later: G1 / z
    den = g.den[0][0]
    return num, den


def record(n, seed, num, den):
    u = prbs(n, hold=1, order=15, seed=seed)
    y0 = sig.lfilter(num, den, u)
    e = np.random.default_rng(1000 + seed).standard_normal(n)
    return u, y0 + e * np.std(y0) / np.std(e) / 10.0  # SNR 20 dB


def pole_error(model_poles, den) -> float:
    true = np.roots(den)
    c = np.abs(model_poles[:, None] - true[None, :])
    r, k = linear_sum_assignment(c)
    return float(np.max(np.abs(model_poles[r] - true[k]) / np.abs(true[k])))


def lfilter_cost(u, y):
    """Seed 001 eq. (3.1) one particle at a time, same penalty as the batched cost."""
    ynorm = float(np.sqrt(y @ y))

    def cost(x):
        f, b = x[:NF], x[NF:]
        rho = np.max(np.abs(np.roots(np.r_[1.0, f])))
        if rho >= 1.0:
            return ynorm * (1e3 + rho)
        e = y - sig.lfilter(np.r_[np.zeros(NK), b], np.r_[1.0, f], u)
        return float(np.sqrt(e @ e))
    return cost


def row(name, seconds, fit, perr, note=""):
    print(f"  {name:<46} {seconds:9.2f} s  fit {fit:7.2f} %  max pole err {100 * perr:8.2f} %"
          f"  {note}")


def fast3(args) -> None:
    import control as ct

    from servotune.ident import sriv

    wn, zeta, a = 2 * np.pi * 8, 0.05, 15.0
    gc = ct.tf([wn**2 * a], np.polymul([1, 2 * zeta * wn, wn**2], [1, a]))
    gd = ct.c2d(gc, TS_RIG, "zoh")
    u = prbs(10000, hold=20, seed=2)
    y0 = simulate_ic(gd, u)
    e = np.random.default_rng(5).standard_normal(u.size)
    y = y0 + e * np.std(y0) / np.std(e) / 10.0

    def ct_err(poles) -> float:
        s = np.log(np.asarray(poles, complex)) / TS_RIG
        true = gc.poles()
        c = np.abs(s[:, None] - true[None, :])
        r, k = linear_sum_assignment(c)
        return float(np.max(np.abs(s[r] - true[k]) / np.abs(true[k])))

    print("fast sampling: 3rd order, 8 Hz zeta 0.05 + 15 rad/s, Ts 1 ms, 20 dB output noise, "
          f"10000 samples, budget {args.particles} x {args.iterations}")
    print(f"  {'estimator':<46} {'time':>9}    fit (noise-free) max CT pole err")

    def show(name, seconds, f, b):
        fit = fit_percent(y0, sig.lfilter(np.r_[0.0, b], np.r_[1.0, f], u))
        err = 100 * ct_err(np.roots(np.r_[1, f]))
        print(f"  {name:<46} {seconds:7.2f} s  {fit:8.2f} %  {err:10.2f} %")

    t0 = time.perf_counter()
    arx = ARX(3, 3, 1, dt=TS_RIG).fit(u, y)
    show("ARX(3, 3, 1)", time.perf_counter() - t0, arx.params_[:3], arx.params_[3:])
    t0 = time.perf_counter()
    f, b, it = sriv(u, y, 3, 3, 1)
    show(f"SRIV alone ({it} iterations)", time.perf_counter() - t0, f, b)
    budget = dict(n_particles=args.particles, max_iter=args.iterations, seed=args.seed,
                  dt=TS_RIG)
    variants = [
        ("seed: plain swarm, raw coefficients", dict(parametrization="poly", init=None,
                                                      polish=False)),
        ("raw coefficients, ARX start + polish", dict(parametrization="poly", init="arx")),
        ("CT poles, ARX start + polish", dict(parametrization="ct", init="arx")),
        ("default: SRIV start, CT poles, polish", dict()),
    ]
    for name, kw in variants:
        t0 = time.perf_counter()
        m = OutputErrorPSO(3, 3, 1, **budget, **kw).fit(u, y)
        show(name, time.perf_counter() - t0, m.f_, m.b_)
        for st in m.stages_:
            print(f"      {st.line()}   CT pole err {100 * ct_err(np.roots(np.r_[1, st.f])):.2f} %")
    try:
        from sippy_unipi import system_identification
    except ImportError:
        print("  SIPPY (sippy-unipi) not installed")
        return
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            so = system_identification(y, u, "OE", OE_orders=[3, 3, 0], OE_mod="OPT",
                                       tsample=TS_RIG)
        den = np.asarray(so.G.den[0][0], float)
        num = np.asarray(so.G.num[0][0], float)
        num = np.r_[np.zeros(den.size - num.size), num]
        fit = fit_percent(y0, sig.lfilter(num, den, u))
        print(f"  {'SIPPY OE (OPT)':<46} {time.perf_counter() - t0:7.2f} s  {fit:8.2f} %  "
              f"{100 * ct_err(np.roots(den)):10.2f} %")
    except Exception as e:  # a peer's failure is a result to report, not a crash
        print(f"  SIPPY OE (OPT): failed: {type(e).__name__}: {str(e)[:80]}")


def rls_timing() -> None:
    from servotune.ident import RLS

    num, den = seed001_rls_model().num[0][0], seed001_rls_model().den[0][0]
    n = 20000
    u = prbs(n, hold=2, seed=3)
    y = sig.lfilter(num, den, u)
    r = RLS(4, 4, 0, forgetting=0.999, dt=TS_RIG)
    r.update(0.0, 0.0)
    r.reset()
    t0 = time.perf_counter()
    for k in range(n):
        r.update(u[k], y[k])
    t_st = (time.perf_counter() - t0) / n

    theta, P = np.zeros(8), np.eye(8) * 1e4
    lam = 0.999
    yp, up = np.r_[np.zeros(4), y], np.r_[np.zeros(3), u]  # from rest, as update() starts
    t0 = time.perf_counter()
    for k in range(n):
        phi = np.r_[-yp[k + 3::-1][:4], up[k + 3::-1][:4]]
        e = y[k] - phi @ theta
        pphi = P @ phi
        gain = pphi / (lam + phi @ pphi)
        theta = theta + gain * e
        P = (P - np.outer(gain, pphi)) / lam
    t_np = (time.perf_counter() - t0) / n
    print(f"RLS ARX(4, 4, 0) update: servotune {1e6 * t_st:.2f} us/call, plain numpy "
          f"{1e6 * t_np:.2f} us/call ({t_np / t_st:.1f}x); budget at 1 kHz: 1000 us; "
          f"max |theta difference| {np.max(np.abs(theta - r.params_)):.1e}")
    write_results(
        "bench_ident", "Identification: the on-line RLS update",
        "Cost of one RLS.update call (the HIL runner's per-tick path at 1 kHz), ARX(4, 4, 0) "
        "on 20,000 samples of the thesis' RLS model, against the same recursion in plain "
        "numpy, in the same run.",
        [{"implementation": "servotune RLS.update", "us_per_call": 1e6 * t_st,
          "ratio": t_np / t_st},
         {"implementation": "plain numpy recursion", "us_per_call": 1e6 * t_np, "ratio": 1.0}],
        notes=[f"Estimates equal to {np.max(np.abs(theta - r.params_)):.1e}; the budget of a "
               "1 kHz tick is 1000 us."])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=["seed4", "fast3", "rls"], default="seed4",
                    help="seed4: timing and SIPPY on the seed model (default); fast3: stages "
                         "at fast sampling; rls: cost of one RLS.update")
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--particles", type=int, default=500)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--skip-loop", action="store_true", help="skip the per-particle loop")
    args = ap.parse_args()
    if args.case == "fast3":
        fast3(args)
        return
    if args.case == "rls":
        rls_timing()
        return
    num, den = plant()
    u, y = record(args.samples, args.seed, num, den)
    uv, yv = record(10000, args.seed + 1, num, den)
    budget = f"{args.particles} x {args.iterations}"
    print(f"output-error nf={NF} nb={NB} nk={NK}, {args.samples} samples, budget {budget}, "
          f"seed {args.seed}")

    def val_fit(model):
        return fit_percent(yv, simulate_ic(model, uv, yv))

    # warm the jit caches so compile time is not charged to the first row
    OutputErrorPSO(NF, NB, NK, parametrization="poly", init=None, polish=False,
                   n_particles=4, max_iter=1, dt=TS_RIG).fit(u[:200], y[:200])
    OutputErrorPSO(NF, NB, NK, n_particles=4, max_iter=1, dt=TS_RIG).fit(u[:400], y[:400])

    # pure simulation throughput: one swarm-sized batch of stable candidates near G1 / z
    rng = np.random.default_rng(args.seed)
    x_true = np.r_[den[1:], num[1:]]
    X = x_true + 1e-4 * rng.standard_normal((args.particles, NF + NB))
    batch = OutputErrorPSO(NF, NB, NK, parametrization="poly", dt=TS_RIG)._batch_cost(
        "poly", u, y)
    batch(X[:4])
    t0 = time.perf_counter()
    c_batch = batch(X)
    t_b1 = time.perf_counter() - t0
    one = lfilter_cost(u, y)
    t0 = time.perf_counter()
    c_loop = np.array([one(x) for x in X])
    t_l1 = time.perf_counter() - t0
    print(f"  one batch of {args.particles} stable candidates: kernel {1e3 * t_b1:.1f} ms, "
          f"lfilter loop {1e3 * t_l1:.1f} ms ({t_l1 / t_b1:.1f}x); max rel. cost difference "
          f"{np.max(np.abs(c_batch - c_loop) / c_loop):.1e}")

    opts = dict(n_particles=args.particles, max_iter=args.iterations, seed=args.seed)
    t0 = time.perf_counter()
    seedpso = OutputErrorPSO(NF, NB, NK, parametrization="poly", init=None, polish=False,
                             dt=TS_RIG, **opts).fit(u, y)
    t_batch = time.perf_counter() - t0
    row(f"seed coding, batched kernel ({budget})", t_batch, val_fit(seedpso.model_),
        pole_error(seedpso.model_.poles(), den), f"cost {seedpso.cost_:.6g}")

    if not args.skip_loop:
        t0 = time.perf_counter()
        res = minimize(lfilter_cost(u, y), np.tile([-5.0, 10.0], (NF + NB, 1)),
                       vectorized=False, **opts)
        t_loop = time.perf_counter() - t0
        f, b = res.x[:NF], res.x[NF:]
        loop_model = arx_tf(f, b, NK, TS_RIG)
        row(f"seed coding, lfilter per particle ({budget})", t_loop, val_fit(loop_model),
            pole_error(np.roots(np.r_[1.0, f]), den), f"cost {res.fun:.6g}")
        print(f"  -> batched kernel is {t_loop / t_batch:.1f}x faster than the per-particle "
              f"loop (goal: batched <= 10 s: {'met' if t_batch <= 10 else 'NOT met'})")

    t0 = time.perf_counter()
    robust = OutputErrorPSO(NF, NB, NK, dt=TS_RIG, **opts).fit(u, y)
    t_rob = time.perf_counter() - t0
    row(f"servotune OE default ({robust.parametrization_}, {budget})", t_rob,
        val_fit(robust.model_), pole_error(robust.model_.poles(), den),
        f"cost {robust.cost_:.6g}")
    for s in robust.stages_:
        print(f"      {s.line()}")

    t0 = time.perf_counter()
    arx = ARX(NF, NB, NK, dt=TS_RIG).fit(u, y)
    row("servotune ARX (lstsq)", time.perf_counter() - t0, val_fit(arx.model_),
        pole_error(arx.model_.poles(), den))

    try:
        from sippy_unipi import system_identification
    except ImportError:
        print("  SIPPY (sippy-unipi) not installed: pip install sippy-unipi to compare")
        return
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sp = system_identification(y, u, "ARX", ARX_orders=[NF, NB, NK - 1], tsample=TS_RIG)
    row("SIPPY ARX (LLS)", time.perf_counter() - t0, val_fit(sp.G),
        pole_error(np.asarray(sp.G.poles()), den))
    for mod in ("OPT", "RLLS"):
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                so = system_identification(y, u, "OE", OE_orders=[NB, NF, NK - 1],
                                           OE_mod=mod, tsample=TS_RIG)
        except Exception as e:  # a peer's failure is a result to report, not a crash
            print(f"  SIPPY OE ({mod}): failed: {type(e).__name__}: {str(e)[:80]}")
            continue
        row(f"SIPPY OE ({mod})", time.perf_counter() - t0, val_fit(so.G),
            pole_error(np.asarray(so.G.poles()), den))


if __name__ == "__main__":
    main()
