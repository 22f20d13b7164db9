"""Benchmark of robustness studies on the Dask engine (not a test).

Side by side in one run, each figure printed with the load average when it was taken
(the build machine is shared):

1. ``virtual``: N samples (default 1000) of 2 s nonlinear virtual-rig step runs, on a local
   cluster of 1 and of 2 worker processes: wall time, speed-up (goal >= 1.7x) and the
   per-sample scheduling overhead (goal <= 5 % of the per-sample work): the engine's own
   cost, ``(workers x loop wall - the tasks' own evaluation time) / that time``, each task
   timing its evaluation where it runs. Beside it, the 1-worker loop against the very same
   samples evaluated in this process.
2. ``lti``: samples per second for a plant JSON (the pneumatic thesis' RLS model), in this
   process and on 2 workers (goal >= 1000/s on two cores).
3. ``ehs``: samples per second for the EHS stand-in (closed loop, NCF margin, nu-gap).
4. ``tcp``: the virtual study through ``tcp://127.0.0.1:PORT`` with a ``dask scheduler``
   and two ``dask worker`` processes started here, against the local 2-worker cluster.
5. ``tuning``: a nominal-tuned and a robust-tuned PID (``--robust 16 --robust-cost
   cvar:0.8``) in the same study: p5 / p50 / p95 / worst, not only the mean.

    python bench/bench_study.py                  # everything, N = 1000
    python bench/bench_study.py --samples 200 --only virtual,tcp

Writes bench/results/bench_study.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from servotune.models.catalog import seed001_rls_model
from servotune.models.io import save_plant
from servotune.studies.robustness import prepare, robustness_study
from servotune.studies.robustness.engine import chunks
from servotune.studies.robustness.evaluate import evaluate_chunk, timed_chunk

ROOT = Path(__file__).resolve().parents[1]
PID = {"type": "pid", "kp": 1.5, "ki": 4.7568, "kd": 0.00062219, "dt": 0.001, "umin": -5.0,
       "umax": 5.0}


def load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def study(tmp: Path, name: str, controller, plant, n: int, **kw):
    out = tmp / name
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    res = robustness_study(controller, plant, out, samples=n, progress=False, figures=False,
                           **kw)
    wall = time.perf_counter() - t0
    return res, wall


def in_process_time(controller, plant, n: int, chunk: int, **kw) -> tuple[float, float]:
    """Wall and CPU seconds of the same ``n`` samples as the study, evaluated here.

    Timed like the study's tasks time themselves (:func:`timed_chunk`), in the same chunks,
    with no engine around them.
    """
    setup, plan, _ = prepare(controller, plant, samples=n, **kw)
    evaluate_chunk(setup, np.arange(1), plan.values[:1])   # warm: imports, kernels
    times = [timed_chunk(setup, c, plan.values[c])[1:] for c in chunks(np.arange(n), chunk)]
    return sum(t[0] for t in times), sum(t[1] for t in times)


def bench_virtual(tmp: Path, n: int, duration: float) -> dict:
    """1 and 2 local workers, and the same samples in this process between them.

    The overhead goal is judged on the engine's own cost: ``(workers x loop wall - the
    tasks' own evaluation time) / that time``, both measured in the same run. The loop wall
    against the same samples run in this process is printed too; it adds whatever makes the
    work itself slower or faster in a worker process than here (and the load, which the two
    runs do not share).
    """
    out: dict = {"samples": n, "duration_s": duration}
    for w in (1, 2):
        res, wall = study(tmp, f"virtual{w}", PID, "virtual", n, duration=duration,
                          scheduler="processes", workers=w)
        la = load()
        out[f"workers{w}"] = {"wall_s": wall, "loop_s": res.elapsed, "chunk": res.chunk,
                              "compute_s": res.compute_s, "compute_cpu_s": res.compute_cpu_s,
                              "write_s": res.write_s,
                              "overhead": res.overhead, "load": la}
        print(f"  {w} worker(s): {res.elapsed:.1f} s for {n} samples ({wall:.1f} s with "
              f"start-up, {res.chunk} per task); the tasks' own evaluation "
              f"{res.compute_s:.1f} s ({res.compute_cpu_s:.1f} s CPU), partition writes "
              f"{res.write_s:.2f} s; engine's own cost {100 * res.overhead:.1f} % of the "
              f"work; load {la}")
        if w == 1:
            # right after the 1-worker run, so that both see about the same load
            inproc, inproc_cpu = in_process_time(PID, "virtual", n, res.chunk,
                                                 duration=duration)
            la0 = load()
            out.update(per_sample_s=inproc / n, in_process_s=inproc,
                       in_process_cpu_s=inproc_cpu, load_per_sample=la0)
            print(f"  the same {n} samples in this process: {inproc:.1f} s "
                  f"({inproc_cpu:.1f} s CPU; {1e3 * inproc / n:.1f} ms per {duration:g} s run; "
                  f"load {la0})")
    w1 = out["workers1"]
    s = w1["loop_s"] / out["workers2"]["loop_s"]
    out["speedup_2_vs_1"] = s
    out["overhead_per_sample"] = w1["overhead"]
    out["overhead_vs_in_process"] = w1["loop_s"] / out["in_process_s"] - 1.0
    out["work_in_worker_vs_in_process"] = w1["compute_s"] / out["in_process_s"] - 1.0
    out["work_cpu_in_worker_vs_in_process"] = (w1["compute_cpu_s"] / out["in_process_cpu_s"]
                                               - 1.0)
    print(f"  speed-up 2 vs 1 workers: {s:.2f}x (goal >= 1.7x)")
    print(f"  scheduling overhead per sample (1 worker: loop wall - the tasks' own "
          f"evaluation, over that evaluation): {100 * w1['overhead']:.1f} % of the work "
          f"(goal <= 5 %, judged on this figure)")
    print(f"  1-worker loop against the same samples in this process: "
          f"{100 * out['overhead_vs_in_process']:+.1f} % (of which the work itself in the "
          f"worker: {100 * out['work_in_worker_vs_in_process']:+.1f} %, its CPU time "
          f"{100 * out['work_cpu_in_worker_vs_in_process']:+.1f} %: the rest is waiting for a "
          f"core or for the interpreter lock)")
    return out


def bench_rate(tmp: Path, kind: str, controller, plant, n: int) -> dict:
    out: dict = {"samples": n}
    for label, kw in (("in process", {"scheduler": "synchronous"}),
                      ("2 workers", {"scheduler": "processes", "workers": 2})):
        res, wall = study(tmp, f"{kind}-{label.replace(' ', '')}", controller, plant, n, **kw)
        la = load()
        rate = n / res.elapsed
        out[label] = {"samples_per_s": rate, "loop_s": res.elapsed, "wall_s": wall,
                      "chunk": res.chunk, "load": la}
        print(f"{kind}: {label}: {rate:.0f} samples/s ({n} in {res.elapsed:.2f} s, "
              f"{res.chunk} per task; load {la})")
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_tcp(tmp: Path, n: int, duration: float, local: dict | None) -> dict:
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    # the workers run with the settings of a local cluster's (engine.WORKER_CONFIG)
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src") + os.pathsep
           + os.environ.get("PYTHONPATH", ""),
           "DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED": "False",
           "DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL": "200ms"}
    dask = [sys.executable, "-m"]
    procs = [subprocess.Popen(dask + ["distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                                      "--port", str(port), "--no-dashboard"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        from distributed import Client

        with Client(addr, timeout="30s", set_as_default=False):
            pass
        for i in range(2):
            procs.append(subprocess.Popen(
                dask + ["distributed.cli.dask_worker", addr, "--nthreads", "1",
                        "--host", "127.0.0.1", "--no-dashboard", "--name", f"w{i}"],
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        with Client(addr, timeout="30s", set_as_default=False) as c:
            c.wait_for_workers(2, timeout=60)
        ref_local = local if (local or {}).get("samples") == n else None
        if ref_local is None:
            lres, _ = study(tmp, "tcp-local", PID, "virtual", n, duration=duration,
                            scheduler="processes", workers=2)
            ref_local = {"workers2": {"loop_s": lres.elapsed}}
        local = ref_local
        res, wall = study(tmp, "tcp", PID, "virtual", n, duration=duration, scheduler=addr)
        la = load()
        out = {"samples": n, "loop_s": res.elapsed, "wall_s": wall, "chunk": res.chunk,
               "load": la}
        ref = (local or {}).get("workers2", {}).get("loop_s")
        if ref:
            out["overhead_vs_local"] = res.elapsed / ref - 1.0
        print(f"tcp: {res.elapsed:.1f} s for {n} samples through {addr} with 2 workers"
              + (f" ({100 * out['overhead_vs_local']:+.1f} % against the local cluster)"
                 if ref else "") + f"; load {la}")
        return out
    finally:
        for p in procs:
            p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()


def bench_tuning(tmp: Path, plant: str) -> dict:
    from servotune.studies.robustness.tuning import robust_set
    from servotune.tune.pid import tune_pid

    G = seed001_rls_model()
    spec = "gain=±40%,poles=±30%,delay=0:4ms"
    opts = dict(n_particles=40, max_iter=80, patience=None, seed=1)
    nominal = tune_pid(G, **opts)
    rset = robust_set(G, 0.001, 16, perturb=spec, cost="cvar:0.8", seed=0)
    robust = tune_pid(G, robust=rset, **opts)
    out: dict = {"perturb": spec, "robust": rset.describe(), "study_samples": 1000,
                 "study_seed": 7}
    print(f"tuning: nominal vs robust-tuned PID (cvar:0.8 over 16 plants), study of 1000 "
          f"other plants ({spec})")
    print(f"  {'':8} {'metric':<10} {'p5':>10} {'p50':>10} {'p95':>10} {'worst':>10}  spec")
    for name, res in (("nominal", nominal), ("robust", robust)):
        st, _ = study(tmp, f"tune-{name}", res.controller, plant, 1000, seed=7, perturb=spec,
                      scheduler="synchronous", spec="overshoot<=10,settling<=0.1")
        s = st.stats
        entry = {"gains": res.gains, "nominal_itae": res.value,
                 "stable_fraction": s["stable_fraction"], "spec": s["spec"]}
        for m in ("itae", "overshoot", "ms"):
            e = s["metrics"][m]
            entry[m] = {k: e[k] for k in ("p5", "p50", "p95")} | {"worst": e["worst"]["value"]}
            print(f"  {name:8} {m:<10} {e['p5']:10.4g} {e['p50']:10.4g} {e['p95']:10.4g} "
                  f"{e['worst']['value']:10.4g}" + (f"  {100 * s['spec']['fraction']:.1f} % "
                                                     f"meet {s['spec']['spec']}, "
                                                     f"{100 * s['stable_fraction']:.1f} % "
                                                     "stable" if m == "itae" else ""))
        out[name] = entry
    out["load"] = load()
    return out


def _row(figure: str, value, goal: str = "", load=None, note: str = "") -> dict:
    return {"figure": figure, "value": value, "goal": goal,
            "load average (1 min)": None if load is None else load[0], "note": note}


def to_results(d: dict, command: str) -> dict:
    """The page format of ``docs/_benchpage.py``: provenance, one row per figure, notes."""
    import platform

    rows = []
    v = d.get("virtual")
    if v:
        rows.append(_row(f"virtual rig, ms per {v['duration_s']:g} s run (in process, the "
                         f"same {v['samples']} samples)", 1e3 * v["per_sample_s"],
                         load=v["load_per_sample"]))
        for w in (1, 2):
            e = v[f"workers{w}"]
            rows.append(_row(f"virtual rig, {v['samples']} samples, {w} local worker(s), s",
                             e["loop_s"], load=e["load"],
                             note=f"{e['chunk']} per task; the tasks' own evaluation "
                                  f"{e['compute_s']:.1f} s"))
        rows.append(_row("virtual rig, speed-up 2 vs 1 workers", v["speedup_2_vs_1"],
                         ">= 1.7", v["workers2"]["load"]))
        rows.append(_row("virtual rig, scheduling overhead per sample (1 worker), %",
                         100 * v["overhead_per_sample"], "<= 5", v["workers1"]["load"],
                         note="the engine's own cost: loop wall less the tasks' own "
                              "evaluation time, over that time"))
        rows.append(_row("virtual rig, the same with 2 workers, %",
                         100 * v["workers2"]["overhead"], "", v["workers2"]["load"],
                         note="includes a worker idle while the other ends the last task"))
        rows.append(_row("virtual rig, 1-worker loop vs the same samples in process, %",
                         100 * v["overhead_vs_in_process"], "", v["load_per_sample"],
                         note=f"the work itself in the worker: "
                              f"{100 * v['work_in_worker_vs_in_process']:+.1f} %, its CPU "
                              f"time {100 * v['work_cpu_in_worker_vs_in_process']:+.1f} %"))
    for kind, label in (("lti", "plant JSON"), ("ehs", "EHS")):
        e = d.get(kind)
        if e:
            for where in ("in process", "2 workers"):
                rows.append(_row(f"{label}, samples/s, {where}", e[where]["samples_per_s"],
                                 ">= 1000 on two cores" if kind == "lti" and
                                 where == "2 workers" else "", e[where]["load"]))
    t = d.get("tcp")
    if t:
        rows.append(_row(f"virtual rig via tcp:// (2 workers), {t['samples']} samples, s",
                         t["loop_s"], load=t["load"]))
        if "overhead_vs_local" in t:
            rows.append(_row("tcp:// vs local 2-worker cluster, %",
                             100 * t["overhead_vs_local"], "", t["load"]))
    tu = d.get("tuning")
    if tu:
        for name in ("nominal", "robust"):
            e = tu[name]
            rows.append(_row(f"{name}-tuned PID: ITAE p5 / p50 / p95 / worst",
                             " / ".join(f"{e['itae'][k]:.3g}" for k in ("p5", "p50", "p95",
                                                                        "worst")),
                             load=tu["load"],
                             note=f"{100 * e['stable_fraction']:.1f} % stable, "
                                  f"{100 * e['spec']['fraction']:.1f} % meet "
                                  f"{e['spec']['spec']}"))
    return {"script": "bench_study.py", "title": "Robustness studies (Dask engine)",
            "command": command, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "machine": {"cpus": os.cpu_count(), "load": d["machine"]["load_at_start"][0],
                        "python": platform.python_version()},
            "description": "servotune study robustness: wall times and rates of the "
                           "per-sample closed loops on 1 and 2 local Dask workers, the "
                           "engine's own cost beyond the work of its tasks, through a "
                           "tcp:// cluster, and a nominal-tuned against a robust-tuned PID "
                           "over 1000 perturbed models. The machine was shared with other "
                           "jobs: each figure carries the load average when it was taken.",
            "rows": rows,
            "notes": ["goals: speed-up >= 1.7x with 2 workers, scheduling overhead <= 5 % "
                      "of the per-sample work, >= 1000 linear samples/s on two cores",
                      "scheduling overhead: each task times its own evaluation where it "
                      "runs; the overhead is the worker time the study held (workers x loop "
                      "wall) beyond that work, over that work. The comparison with the same "
                      "samples run in this process adds any difference in the work itself "
                      "between a worker process and this one, and in the load",
                      "a load average above the 2 cores means the workers shared the CPUs "
                      "with other processes: the speed-up and the rates are then lower "
                      "bounds"],
            "details": d}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1000, help="virtual-rig samples")
    ap.add_argument("--duration", type=float, default=2.0, help="seconds per rig run")
    ap.add_argument("--lti-samples", type=int, default=10000)
    ap.add_argument("--ehs-samples", type=int, default=40)
    ap.add_argument("--only", default="virtual,lti,ehs,tcp,tuning")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "bench_study.json"))
    args = ap.parse_args()
    only = set(args.only.split(","))
    tmp = Path(tempfile.mkdtemp(prefix="bench_study_"))
    results: dict = {"machine": {"cpus": os.cpu_count(), "load_at_start": load()},
                     "goals": {"speedup_2_vs_1": 1.7, "overhead_per_sample": 0.05,
                               "lti_samples_per_s_two_cores": 1000}}
    try:
        plant = str(save_plant(seed001_rls_model(), tmp / "model.json"))
        if "virtual" in only:
            results["virtual"] = bench_virtual(tmp, args.samples, args.duration)
        if "lti" in only:
            results["lti"] = bench_rate(tmp, "lti", PID, plant, args.lti_samples)
        if "ehs" in only:
            from servotune.models.hydraulic import ehs_plant, ehs_weights
            from servotune.robust import MIMOPI, loopsyn_structured

            W1, W2 = ehs_weights()
            d = loopsyn_structured(ehs_plant(), W1, W2, MIMOPI(), seed=0, n_particles=60,
                                   max_evaluations=2000)
            K = d.K
            k = {"type": "lti", "domain": "continuous", "feedback": "negative", "dt": 1e-3,
                 "A": np.asarray(K.A).tolist(), "B": np.asarray(K.B).tolist(),
                 "C": np.asarray(K.C).tolist(), "D": np.asarray(K.D).tolist()}
            results["ehs"] = bench_rate(tmp, "ehs", k, "ehs", args.ehs_samples)
        if "tcp" in only:
            results["tcp"] = bench_tcp(tmp, args.samples, args.duration,
                                       results.get("virtual"))
        if "tuning" in only:
            results["tuning"] = bench_tuning(tmp, plant)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    results["machine"]["load_at_end"] = load()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    command = "python bench/bench_study.py " + " ".join(sys.argv[1:])
    Path(args.out).write_text(json.dumps(to_results(results, command.strip()), indent=2,
                                         default=float) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
