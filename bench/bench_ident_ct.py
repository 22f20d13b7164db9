"""Continuous-time identification, frequency responses and ARMAX, side by side in one run.

1. tfest (SRIVC) on a second-order (10 Hz, zeta 0.3) and a third-order system (20 Hz,
   zeta 0.2, real pole at 30 rad/s, one zero at 100 rad/s), sampled at 1 kHz behind a
   zero-order hold, PRBS input, 20,000 samples, white output noise at two levels: noise
   power 10 % of the output's (SNR 10 dB) and SNR 20 dB (noise std 10 %). Over the noise
   realisations: bias and spread of every continuous pole, relative to its magnitude,
   next to servotune's output-error estimate (SRIV start, small swarm, polish) converted
   by ZOH d2c, and SIPPY's discrete OE (``OE_mod="OPT"``) + d2c on a few realisations
   (SIPPY has no continuous-time estimator). Time per fit (goal: <= 1 s for 20,000 samples).
2. FRF: a periodic Schroeder multisine (1 s period, 1-100 Hz, 20 periods after one
   discarded) through the second-order system at SNR 20 dB; error of the periodic
   estimate and of Welch H1 (Hann, 8 segments, PRBS record of the same length) against
   the true ZOH frequency response at the lines with coherence > 0.9 (goal: <= 0.5 dB and
   3 degrees).
3. ARMAX(2, 2, 2, 1) with coloured noise, 5000 samples: parameter error and time of
   servotune's prediction-error fit against SIPPY's ARMAX (``ILLS`` and ``OPT``).

    python bench/bench_ident_ct.py [--realisations 50] [--sippy 3] [--quick]

Writes bench/results/bench_ident_ct.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
import warnings
from pathlib import Path

import numpy as np
import scipy.signal as sig
from scipy.optimize import linear_sum_assignment

from servotune.ident import ARMAX, OutputErrorPSO, TFEst, frf_periodic, frf_welch
from servotune.ident.tfest import zoh_tf
from servotune.models.convert import d2c
from servotune.signals import periodic_multisine, prbs

DT = 1e-3
W2, Z2 = 2 * np.pi * 10, 0.3
W3, Z3, P3, ZERO3 = 2 * np.pi * 20, 0.2, 30.0, 100.0
SYSTEMS = {
    "2nd order": (np.array([W2**2]), np.array([1.0, 2 * Z2 * W2, W2**2]), 0),
    "3rd order": (np.array([W3**2 * P3 / ZERO3, W3**2 * P3]),
                  np.polymul([1.0, 2 * Z3 * W3, W3**2], [1.0, P3]), 1),
}
NOISE = {"SNR 10 dB (10 % power)": 10.0, "SNR 20 dB": 20.0}
RESULTS = Path(__file__).resolve().parent / "results" / "bench_ident_ct.json"


def noisy(y0, snr_db, seed):
    e = np.random.default_rng(seed).standard_normal(y0.size)
    return y0 + e * np.std(y0) / np.std(e) / 10 ** (snr_db / 20)


def matched(est, true):
    """Estimated poles reordered to match ``true`` (assignment on distance)."""
    c = np.abs(est[:, None] - true[None, :])
    r, k = linear_sum_assignment(c)
    out = np.empty_like(true)
    out[k] = est[r]
    return out


def pole_stats(est, true):
    """Relative bias and spread (rms about the mean) of each pole over realisations, %."""
    est = np.asarray(est)
    d = est - true[None, :]
    mean = d.mean(axis=0)
    spread = np.sqrt(np.mean(np.abs(d - mean) ** 2, axis=0))
    return 100 * np.abs(mean) / np.abs(true), 100 * spread / np.abs(true)


def fmt_pole(p) -> str:
    return f"{p.real:.4g}" if abs(p.imag) < 1e-9 else f"{p.real:.4g}{p.imag:+.4g}j"


def oe_d2c(u, y, n):
    m = OutputErrorPSO(n, n, 1, dt=DT, n_particles=40, max_iter=15, seed=1).fit(u, y)
    return np.asarray(d2c(m.model_).poles())


def sippy_oe_d2c(u, y, n):
    from sippy_unipi import system_identification

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = system_identification(y, u, "OE", OE_orders=[n, n, 1], OE_mod="OPT", tsample=DT)
    # the ZOH d2c poles are ln(z)/T; SIPPY pads its denominator with poles at z = 0
    # (the delay), which have no continuous image and are dropped
    z = np.roots(np.asarray(s.G.den[0][0], float))
    z = z[np.abs(z) > 1e-9]
    return np.log(z.astype(complex)) / DT


def bench_tfest(args, rows, notes):
    try:
        import sippy_unipi  # noqa: F401
        have_sippy = True
    except ImportError:
        have_sippy = False
        notes.append("SIPPY (sippy-unipi) not installed: its column is missing")
    n = args.samples
    u = prbs(n, hold=5, seed=1, order=14)
    for sname, (num, den, nz) in SYSTEMS.items():
        true = np.roots(den)
        order = np.lexsort((true.imag, true.real))
        true = true[order]
        b, a = zoh_tf(num, den, DT)
        y0 = sig.lfilter(b, a, u)
        for nname, snr in NOISE.items():
            est = {"tfest (SRIVC)": [], "OE + d2c": [], "SIPPY OE + d2c": []}
            times = {k: [] for k in est}
            for r in range(args.realisations):
                y = noisy(y0, snr, 1000 * r + int(snr))
                t0 = time.perf_counter()
                m = TFEst(den.size - 1, nz, dt=DT).fit(u, y)
                times["tfest (SRIVC)"].append(time.perf_counter() - t0)
                est["tfest (SRIVC)"].append(matched(m.poles_, true))
                if r < args.oe:
                    t0 = time.perf_counter()
                    p = oe_d2c(u, y, den.size - 1)
                    times["OE + d2c"].append(time.perf_counter() - t0)
                    est["OE + d2c"].append(matched(p, true))
                if have_sippy and r < args.sippy:
                    t0 = time.perf_counter()
                    try:
                        p = sippy_oe_d2c(u, y, den.size - 1)
                        est["SIPPY OE + d2c"].append(matched(p, true))
                    except Exception as e:  # a peer's failure is a result, not a crash
                        notes.append(f"SIPPY OE on {sname}, {nname}: failed: "
                                     f"{type(e).__name__}: {str(e)[:60]}")
                    times["SIPPY OE + d2c"].append(time.perf_counter() - t0)
            for meth, vals in est.items():
                if not vals:
                    continue
                bias, spread = pole_stats(vals, true)
                for i, p in enumerate(true):
                    if p.imag < -1e-9:
                        continue  # the conjugate shows the same figures
                    row = {"system": sname, "noise": nname, "method": meth,
                           "realisations": len(vals), "pole": fmt_pole(p),
                           "bias_percent": float(bias[i]), "spread_percent": float(spread[i]),
                           "time_per_fit_s": float(np.median(times[meth]))}
                    rows.append(row)
                    print(f"  {sname:<9} {nname:<22} {meth:<15} n={len(vals):3d} pole "
                          f"{fmt_pole(p):>16}: bias {bias[i]:7.3f} %  spread {spread[i]:7.3f} %"
                          f"  {np.median(times[meth]):6.3f} s/fit")
    t_tf = [r["time_per_fit_s"] for r in rows if r["method"] == "tfest (SRIVC)"]
    notes.append(f"tfest time per fit ({n} samples): median over cases {np.median(t_tf):.3f} "
                 f"s, worst case {max(t_tf):.3f} s; goal <= 1 s: "
                 f"{'met' if max(t_tf) <= 1 else 'NOT met'}")


def bench_frf(args, rows, notes):
    num, den, _ = SYSTEMS["2nd order"]
    b, a = zoh_tf(num, den, DT)

    def truth(f):
        zi = np.exp(-2j * np.pi * f * DT)
        return np.polyval(b[::-1], zi) / np.polyval(a[::-1], zi)

    def score(name, estimates):
        db, deg, lines = [], [], []
        for F in estimates:
            g = F.coherence > 0.9
            ratio = F.h[g] / truth(F.f[g])
            db.append(np.abs(20 * np.log10(np.abs(ratio))))
            deg.append(np.abs(np.degrees(np.angle(ratio))))
            lines.append(int(g.sum()))
        db, deg = np.concatenate(db), np.concatenate(deg)
        ok = db.max() <= 0.5 and deg.max() <= 3
        rows.append({"estimator": name, "records": len(estimates),
                     "lines_coherence_gt_0.9": int(np.mean(lines)),
                     "max_db": float(db.max()), "p95_db": float(np.percentile(db, 95)),
                     "rms_db": float(np.sqrt(np.mean(db**2))),
                     "max_deg": float(deg.max()), "p95_deg": float(np.percentile(deg, 95)),
                     "rms_deg": float(np.sqrt(np.mean(deg**2))), "goal_met": bool(ok)})
        print(f"  {name:<36} {int(np.mean(lines)):4d} lines: max {db.max():.3f} dB / "
              f"{deg.max():.2f} deg, 95 % {np.percentile(db, 95):.3f} dB / "
              f"{np.percentile(deg, 95):.2f} deg, rms {np.sqrt(np.mean(db**2)):.3f} dB / "
              f"{np.sqrt(np.mean(deg**2)):.2f} deg (goal: max 0.5 dB, 3 deg: "
              f"{'met' if ok else 'NOT met'})")

    for f_max, periods in ((100, 20), (30, 20), (30, 80)):
        ms = periodic_multisine(1.0, DT, f_min=1, f_max=f_max, n_periods=periods + 1)
        y0 = sig.lfilter(b, a, ms.signal)
        est = [frf_periodic(ms.signal, noisy(y0, 20, 50 + r), DT, ms.period_samples,
                            lines=ms.lines) for r in range(args.frf_realisations)]
        score(f"multisine 1-{f_max} Hz, {periods} periods", est)
    n = 21 * 1000
    u_w = prbs(n, hold=2, seed=3, order=15)
    y0_w = sig.lfilter(b, a, u_w)
    est = [frf_welch(u_w, noisy(y0_w, 20, 80 + r), DT, segments=8)
           for r in range(args.frf_realisations)]
    score("Welch H1, PRBS 21 s, hann x 8", est)
    notes.append("FRF: second-order system, SNR 20 dB on the whole record; multisine period "
                 "1 s (one more period discarded), Schroeder phases, every DFT line in the "
                 "band; the error of a line with coherence just above 0.9 shrinks only as "
                 "1/sqrt(periods), so the worst line meets 0.5 dB / 3 deg with enough "
                 "periods or a band matched to the plant")


def bench_armax(args, rows, notes):
    A = np.array([1.0, -1.5, 0.7])
    B = np.array([1.0, 0.5])
    C = np.array([1.0, -1.0, 0.4])
    truth = np.r_[A[1:], B, C[1:]]
    n = 5000
    u = prbs(n, seed=1, hold=2)
    data = []
    for r in range(args.armax_realisations):
        e = 0.5 * np.random.default_rng(500 + r).standard_normal(n)
        data.append(sig.lfilter(np.r_[0.0, B], A, u) + sig.lfilter(C, A, e))

    def run(name, fit, count):
        errs, times = [], []
        for y in data[:count]:
            t0 = time.perf_counter()
            try:
                th = fit(y)
            except Exception as e:  # a peer's failure is a result, not a crash
                notes.append(f"{name}: failed: {type(e).__name__}: {str(e)[:60]}")
                return
            times.append(time.perf_counter() - t0)
            errs.append(np.linalg.norm(th - truth) / np.linalg.norm(truth))
        rows.append({"estimator": name, "realisations": len(errs),
                     "mean_rel_param_error": float(np.mean(errs)),
                     "time_per_fit_s": float(np.median(times))})
        print(f"  {name:<22} n={len(errs):2d}: relative parameter error {np.mean(errs):.4f}, "
              f"{np.median(times):.3f} s/fit")

    run("servotune ARMAX (PEM)", lambda y: ARMAX(2, 2, 2, 1).fit(u, y).params_,
        args.armax_realisations)
    try:
        from sippy_unipi import system_identification
    except ImportError:
        notes.append("SIPPY not installed: no ARMAX comparison")
        return

    def sippy(mod):
        def fit(y):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                s = system_identification(y, u, "ARMAX", ARMAX_orders=[2, 2, 2, 0],
                                          ARMAX_mod=mod, tsample=1.0)
            den = np.asarray(s.G.den[0][0], float)
            num = np.asarray(s.G.num[0][0], float)[-2:]
            c = np.asarray(s.H.num[0][0], float)
            return np.r_[den[1:], num, c[1:]]
        return fit

    for mod in ("ILLS", "OPT"):
        run(f"SIPPY ARMAX ({mod})", sippy(mod), args.sippy_armax)
    notes.append("ARMAX: A = 1 - 1.5 q^-1 + 0.7 q^-2, B = q^-1 (1 + 0.5 q^-1), "
                 "C = 1 - q^-1 + 0.4 q^-2, e white with std 0.5, 5000 samples; error = "
                 "||theta - theta_true|| / ||theta_true||; SIPPY's RLLS mode raises on this "
                 "version")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realisations", type=int, default=50)
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--oe", type=int, default=10, help="realisations for OE + d2c")
    ap.add_argument("--sippy", type=int, default=3, help="realisations for SIPPY OE + d2c")
    ap.add_argument("--frf-realisations", type=int, default=5)
    ap.add_argument("--armax-realisations", type=int, default=10)
    ap.add_argument("--sippy-armax", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="a few realisations of everything")
    args = ap.parse_args()
    if args.quick:
        args.realisations, args.oe, args.sippy = 4, 2, 1
        args.frf_realisations, args.armax_realisations, args.sippy_armax = 2, 2, 1
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    t_start = time.time()
    notes: list[str] = []
    rows_tf: list[dict] = []
    rows_frf: list[dict] = []
    rows_armax: list[dict] = []
    # warm the jit caches and imports so they are not charged to the first fit
    u0 = prbs(600, seed=9)
    TFEst(2, 0, dt=DT).fit(u0, sig.lfilter([0, 0.1], [1, -0.9], u0))
    y0 = sig.lfilter([0, 0.1, 0.05], [1, -1.5, 0.7], u0)
    OutputErrorPSO(2, 2, 1, dt=DT, n_particles=4, max_iter=1).fit(u0, y0 + 1e-3 * u0[::-1])
    print(f"tfest vs OE + d2c vs SIPPY: {args.samples} samples at 1 kHz, "
          f"{args.realisations} realisations (OE {args.oe}, SIPPY {args.sippy})")
    bench_tfest(args, rows_tf, notes)
    print("FRF against the true response where coherence > 0.9")
    bench_frf(args, rows_frf, notes)
    print("ARMAX against SIPPY")
    bench_armax(args, rows_armax, notes)
    notes.append(f"total run time {time.time() - t_start:.0f} s")
    cmd = "python bench/bench_ident_ct.py" + (" --quick" if args.quick else "")
    base = {"script": "bench_ident_ct.py", "command": cmd,
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(t_start)),
            "machine": {"cpus": os.cpu_count(), "load": load,
                        "python": platform.python_version()}}
    out = dict(base, title="Continuous-time identification (tfest), FRF and ARMAX",
               description=__doc__.split("\n\n")[1].replace("\n", " "),
               rows=rows_tf + rows_frf + rows_armax, notes=notes,
               sections={"tfest": rows_tf, "frf": rows_frf, "armax": rows_armax})
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=1) + "\n")
    for n in notes:
        print(f"note: {n}")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
