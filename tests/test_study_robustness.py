"""Robustness studies: perturbation specs, per-sample metrics, the engine, the CLI."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import control as ct
import numpy as np
import pytest

from servotune.cli import main
from servotune.models.catalog import seed001_rls_model
from servotune.models.io import save_plant
from servotune.studies.robustness import prepare, read_samples, robustness_study
from servotune.studies.robustness.evaluate import (
    evaluate_chunk,
    evaluate_sample,
    freq_grid,
    margins,
    nugap_grid,
    perturb_polys,
    timed_chunk,
)
from servotune.studies.robustness.perturb import parse_perturb, sample_plan, sample_seed
from servotune.studies.robustness.summary import clopper_pearson, parse_spec

SRC = str(Path(__file__).resolve().parents[1] / "src")
PID = {"type": "pid", "kp": 1.5, "ki": 4.7568, "kd": 0.00062219, "dt": 0.001, "umin": -5.0,
       "umax": 5.0}


@pytest.fixture()
def files(tmp_path):
    plant = save_plant(seed001_rls_model(), tmp_path / "model.json")
    ctrl = tmp_path / "pid.json"
    ctrl.write_text(json.dumps(PID))
    return str(ctrl), str(plant)


# -- perturbation specs and plans ----------------------------------------------------------

def test_parse_perturb_relative_absolute_units():
    p = parse_perturb("supply_pressure=±15%,load_mass=0.5:2.0,valve_delay=1:3ms", "virtual")
    sp, lm, vd = p.ranges
    assert sp.relative and (sp.lo, sp.hi) == pytest.approx((0.85, 1.15))
    assert not lm.relative and (lm.lo, lm.hi) == (0.5, 2.0)
    assert (vd.lo, vd.hi) == pytest.approx((1e-3, 3e-3))
    q = parse_perturb("gain=+-20%,delay=0:2ms", "lti")
    assert q.names == ("gain", "delay") and q.ranges[1].hi == pytest.approx(2e-3)
    assert parse_perturb(None, "ehs").names == ("mass", "valve_gain", "bulk_modulus",
                                                "viscous_friction")


@pytest.mark.parametrize("spec, kind, words", [
    ("bogus=±10%", "virtual", "unknown parameter 'bogus'"),
    ("load_mass=-1:2", "virtual", "load_mass"),
    ("supply_pressure=-2:6bar", "virtual", "below atmospheric"),
    ("mass=-0.5:1", "ehs", "mass"),
    ("gain=±150%", "lti", "gain"),
    ("gain=2:1", "lti", "LO <= HI"),
    ("gain=±10%,gain=±5%", "lti", "twice"),
    ("delay=0:2parsecs", "lti", "unknown unit"),
])
def test_parse_perturb_rejects(spec, kind, words):
    with pytest.raises(ValueError, match=words.replace("(", r"\(")):
        parse_perturb(spec, kind)


def test_plan_is_a_latin_hypercube_and_reproducible():
    p = parse_perturb("gain=1:2,poles=1:2", "lti")
    a = sample_plan(p, 50, seed=3)
    b = sample_plan(p, 50, seed=3)
    assert np.array_equal(a.values, b.values)
    for j in range(2):  # one point per stratum in each dimension
        assert sorted(np.floor((a.values[:, j] - 1) * 50).astype(int)) == list(range(50))
    assert not np.array_equal(a.values, sample_plan(p, 50, seed=4).values)
    # each sample's stream is the i-th child of SeedSequence(seed).spawn
    kids = np.random.SeedSequence(7).spawn(5)
    assert np.array_equal(sample_seed(7, 4).generate_state(4), kids[4].generate_state(4))


def test_plan_checks_every_sample():
    # both friction levels free: some sample has Coulomb above static
    p = parse_perturb("coulomb_friction=10:29,static_friction=21:30", "virtual")
    with pytest.raises(ValueError, match="sample .* not a valid model"):
        sample_plan(p, 200, seed=0)


# -- linear metrics against independent computations ---------------------------------------

def test_linear_nominal_metrics_match_python_control(files):
    from servotune.controllers.pid import PID as PIDC
    from servotune.sim.loop import simulate
    from servotune.tune import criteria as cr

    ctrl, plant = files
    setup, _, _ = prepare(ctrl, plant, perturb="gain=±10%", samples=1)
    m, tr = evaluate_sample(setup, 0, None, record=True)
    pid = PIDC.from_dict(PID)
    G = seed001_rls_model()
    rob = cr.robustness(pid, G)
    assert m["stable"] and rob.stable
    assert m["ms"] == pytest.approx(rob.ms, rel=2e-3)
    assert m["gm_db"] == pytest.approx(rob.gm_db, abs=0.05)
    assert m["pm_deg"] == pytest.approx(rob.pm_deg, abs=0.2)
    sim = simulate(pid, G, np.ones(2001))
    assert np.allclose(tr.y, sim.y.ravel(), atol=1e-9)
    assert m["itae"] == pytest.approx(cr.itae(sim.t, 1 - sim.y.ravel()), rel=1e-9)
    assert m["settling"] == pytest.approx(cr.settling_time(sim.t, sim.y.ravel(), 1.0), abs=1e-12)
    assert m["nugap"] == 0.0


def test_perturb_polys_gain_poles_delay():
    dt = 0.01
    G = ct.c2d(ct.tf([2.0], [1.0, 3.0]), dt)   # pole exp(-3 dt), static gain 2/3
    from servotune.studies.robustness.evaluate import lti_base

    base = lti_base(G, dt)
    nums, den, d = perturb_polys(base, {"gain": 1.5, "poles": 2.0, "delay": 0.03})
    assert d == 3
    assert np.roots(den)[0].real == pytest.approx(math.exp(-6 * dt), rel=1e-12)
    assert np.polyval(nums[0], 1.0) / np.polyval(den, 1.0) == pytest.approx(1.0, rel=1e-12)


def test_grid_nugap_matches_exact_nugap():
    from servotune.robust import nugap

    dt = 0.001
    G1 = ct.tf([1.0], [1.0, 1.0])
    G2 = ct.tf([1.3], [1.0, 1.6])
    exact = nugap(G1, G2)
    # the bilinear map sends the imaginary axis onto the unit circle: same set of values
    z = np.exp(1j * freq_grid(dt, 20000) * dt)
    d1, d2 = ct.c2d(G1, dt, "tustin"), ct.c2d(G2, dt, "tustin")

    def fr(g):
        return np.polyval(g.num[0][0], z) / np.polyval(g.den[0][0], z)

    assert nugap_grid(fr(d1), fr(d2))[0] == pytest.approx(exact, rel=2e-3)


def test_margins_of_a_known_loop():
    # L = 2 / (s + 1)^3 : GM = 4 (12.04 dB) at w = sqrt(3)
    w = np.geomspace(1e-3, 100, 20000)
    L = 2.0 / (1j * w + 1) ** 3
    ms, gm, pm = margins(L)
    assert gm[0] == pytest.approx(20 * math.log10(4), abs=1e-3)
    gm_ref, pm_ref, _, _ = ct.margin(ct.tf([2.0], [1, 3, 3, 1]))
    assert pm[0] == pytest.approx(pm_ref, abs=1e-2)


def test_spec_and_confidence_interval():
    assert parse_spec("overshoot<=10,settling<0.2", "lti") == [("overshoot", "<=", 10.0),
                                                               ("settling", "<", 0.2)]
    with pytest.raises(ValueError, match="unknown metric 'speed'"):
        parse_spec("speed<=1", "lti")
    lo, hi = clopper_pearson(0, 20)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / 20), rel=1e-9)


# -- studies -------------------------------------------------------------------------------

def _table(out):
    return read_samples(out)


def _equal(a, b):
    assert a.keys() == b.keys()
    for k in a:
        if a[k].dtype == object:
            assert list(a[k]) == list(b[k]), k
        else:
            assert np.array_equal(a[k], b[k], equal_nan=True), k


def _check_timing(res, in_process=True):
    """The study's own accounting of its time: work inside the loop's wall time."""
    assert all(t > 0 for t in res.task_s)
    assert res.compute_s == pytest.approx(sum(res.task_s), rel=1e-12)
    assert 0 < res.compute_s <= res.workers * res.elapsed
    assert res.write_s >= 0
    # CPU time of the evaluating threads: at most their wall time (a 10 ms clock tick of
    # slack per task for the coarser CPU clock)
    assert 0 < res.compute_cpu_s <= res.compute_s + 0.01 * len(res.task_s)
    assert res.overhead == pytest.approx(
        (res.workers * res.elapsed - res.compute_s) / res.compute_s, rel=1e-12)
    if in_process:
        # in this process the tasks and the partition writes take turns within the loop
        assert res.compute_s + res.write_s <= res.elapsed


def test_overhead_accounting_of_a_result(tmp_path):
    from servotune.studies.robustness.study import StudyResult

    r = StudyResult(tmp_path, {}, {}, "local cluster", 2, 5, 10.0, 40, compute_s=19.0,
                    task_s=(9.0, 10.0), write_s=0.2)
    assert r.overhead == pytest.approx(1.0 / 19.0)
    idle = StudyResult(tmp_path, {}, {}, "none (all samples were on disk)", 0, 0, 0.0, 0)
    assert math.isnan(idle.overhead) and idle.task_s == () and idle.compute_s == 0.0


def test_timed_chunk_is_the_chunk_and_its_time():
    setup, plan, _ = prepare(PID, "virtual", samples=2, seed=2, duration=0.3,
                             perturb="load_mass=0.3:0.9")
    ref = evaluate_chunk(setup, np.array([0, 1]), plan.values)
    t0 = time.perf_counter()
    cols, seconds, cpu = timed_chunk(setup, np.array([0, 1]), plan.values)
    wall = time.perf_counter() - t0
    _equal(cols, ref)
    assert 0 < seconds <= wall and 0 < cpu <= seconds + 0.01


def test_linear_study_independent_of_chunking_and_resume(tmp_path, files):
    ctrl, plant = files
    kw = dict(samples=60, seed=5, perturb="gain=±30%,poles=±30%,delay=0:3ms",
              scheduler="synchronous", progress=False, figures=False)
    a = robustness_study(ctrl, plant, tmp_path / "a", chunk=7, **kw)
    robustness_study(ctrl, plant, tmp_path / "b", chunk=60, **kw)
    _equal(_table(tmp_path / "a"), _table(tmp_path / "b"))
    assert np.array_equal(a.samples["index"], np.arange(60))
    # 20 pilot samples run before the engine (timed apart), then 40 in tasks of 7
    assert a.computed == 60 and len(a.task_s) == 6
    _check_timing(a)
    # lose some partitions (as after Ctrl-C): resume computes only those
    parts = sorted((tmp_path / "a" / "samples.parquet").glob("part-*.parquet"))
    for p in parts[2:5]:
        p.unlink()
    c = robustness_study(ctrl, plant, tmp_path / "a", chunk=7, resume=True, **kw)
    assert c.computed == 21 and len(c.task_s) == 3
    _check_timing(c)
    _equal(_table(tmp_path / "a"), _table(tmp_path / "b"))
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert s["samples"] == 60 and set(s["metrics"]) >= {"itae", "ms", "nugap", "pm_deg"}
    assert s["metrics"]["ms"]["p5"] <= s["metrics"]["ms"]["p50"] <= s["metrics"]["ms"]["p95"]
    assert s["metrics"]["ms"]["worst"]["value"] == max(c.samples["ms"])


def test_virtual_rig_sample_is_a_function_of_seed_and_index():
    setup, plan, _ = prepare(PID, "virtual", samples=2, seed=2, duration=0.55,
                             perturb="load_mass=0.3:0.9,supply_pressure=±10%")
    a = evaluate_chunk(setup, np.array([0, 1]), plan.values)
    b = evaluate_chunk(setup, np.array([1]), plan.values[1:2])
    assert a["itae"][1] == b["itae"][0] and a["itae"][0] != a["itae"][1]
    assert list(a["fault"]) == ["", ""] and np.isfinite(a["itae"]).all()


@pytest.mark.slow
def test_virtual_rig_study_rows_and_faults(tmp_path):
    res = robustness_study(PID, "virtual", tmp_path / "v", samples=3, seed=2, duration=0.7,
                           perturb="load_mass=0.3:0.9,supply_pressure=±10%",
                           scheduler="synchronous", progress=False, spec="overshoot<=50")
    rows = res.samples
    assert list(rows["index"]) == [0, 1, 2]
    assert set(rows) >= {"load_mass", "supply_pressure", "itae", "fault", "rail_time"}
    assert all(f == "" for f in rows["fault"]) and rows["stable"].all()
    assert (tmp_path / "v" / "figures" / "worst.png").stat().st_size > 1000
    # a sample is a pure function of (seed, index, parameters)
    setup, plan, _ = prepare(PID, "virtual", samples=3, seed=2, duration=0.7,
                             perturb="load_mass=0.3:0.9,supply_pressure=±10%")
    again = evaluate_chunk(setup, np.array([1]), plan.values[1:2])
    assert again["itae"][0] == rows["itae"][1]


# -- CLI: bad input is one line, exit 2, nothing written -----------------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("extra, words", [
    (["--plant", "virtual", "--perturb", "bogus=±1%"], "unknown parameter 'bogus'"),
    (["--plant", "virtual", "--perturb", "load_mass=-1:1"], "load_mass"),
    (["--plant", "virtual", "--perturb", "supply_pressure=-1.5:5bar"], "below atmospheric"),
    (["--plant", "virtual", "--samples", "0"], "--samples"),
    (["--plant", "ehs"], "continuous 2x2 controller"),
    (["--plant", "PLANT", "--spec", "speed<=3"], "unknown metric"),
])
def test_cli_bad_input(tmp_path, files, capsys, extra, words):
    ctrl, plant = files
    args = ["study", "robustness", "--controller", ctrl, "--samples", "3",
            "--out", str(tmp_path / "out")]
    args += [plant if a == "PLANT" else a for a in extra]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err
    assert not (tmp_path / "out").exists()


def test_cli_controller_does_not_fit_plant(tmp_path, capsys):
    plant = save_plant(seed001_rls_model(), tmp_path / "m.json")
    ctrl = tmp_path / "c.json"
    ctrl.write_text(json.dumps({**PID, "dt": 0.002}))
    assert main(["study", "robustness", "--controller", str(ctrl), "--plant", str(plant),
                 "--samples", "2", "--out", str(tmp_path / "o")]) == 2
    assert "differs from the discrete plant" in capsys.readouterr().err
    lti = tmp_path / "k.json"
    lti.write_text(json.dumps({"type": "lti", "A": [], "B": [], "C": [],
                               "D": [[1.0, 0.0], [0.0, 1.0]], "dt": 0.001}))
    assert main(["study", "robustness", "--controller", str(lti), "--plant", "virtual",
                 "--samples", "2", "--out", str(tmp_path / "o")]) == 2
    assert "one measurement" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow  # waits out the connection attempt's bound
def test_cli_unreachable_scheduler(tmp_path, files, capsys):
    import distributed  # noqa: F401  (imported first: the bound is on the connection attempt)

    ctrl, plant = files
    addr = f"tcp://127.0.0.1:{_free_port()}"
    t0 = time.perf_counter()
    rc = main(["study", "robustness", "--controller", ctrl, "--plant", plant, "--samples", "5",
               "--scheduler", addr, "--out", str(tmp_path / "o")])
    assert rc == 2 and time.perf_counter() - t0 < 10.0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and addr in err
    assert not (tmp_path / "o").exists()


def test_cli_refuses_existing_study_without_resume(tmp_path, files, capsys):
    ctrl, plant = files
    args = ["study", "robustness", "--controller", ctrl, "--plant", plant, "--samples", "4",
            "--scheduler", "synchronous", "--no-figures", "--quiet", "--out",
            str(tmp_path / "o")]
    assert main(args) == 0
    assert main(args) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(args + ["--resume"]) == 0
    assert main(args[:-2] + ["--seed", "9", "--out", str(tmp_path / "o"), "--resume"]) == 2
    assert "differs in 'seed'" in capsys.readouterr().err


# -- a real cluster: two workers, one killed mid-study -------------------------------------

def _spawn(args, env):
    return subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_" + args[0], *args[1:]],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def _stop(procs):
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 10
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_cluster_study_survives_a_killed_worker_bit_for_bit(tmp_path):
    from distributed import Client

    kw = dict(samples=24, seed=11, duration=0.6, perturb="load_mass=0.3:0.9,friction=±30%",
              progress=False, figures=False, chunk=2)
    local = robustness_study(PID, "virtual", tmp_path / "local", scheduler="synchronous", **kw)
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}
    procs = [_spawn(["scheduler", "--host", "127.0.0.1", "--port", str(port),
                     "--no-dashboard"], env)]
    try:
        with Client(addr, timeout="30s", set_as_default=False):
            pass
        for name in ("w1", "w2"):
            procs.append(_spawn(["worker", addr, "--nthreads", "1", "--no-nanny",
                                 "--host", "127.0.0.1", "--no-dashboard", "--name", name], env))
        with Client(addr, timeout="30s", set_as_default=False) as c:
            c.wait_for_workers(2, timeout=60)
        out = tmp_path / "cluster"
        box: dict = {}
        th = threading.Thread(target=lambda: box.update(
            res=robustness_study(PID, "virtual", out, scheduler=addr, **kw)), daemon=True)
        th.start()
        parts = out / "samples.parquet"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and th.is_alive():
            if parts.is_dir() and len(list(parts.glob("part-*.parquet"))) >= 2:
                break
            time.sleep(0.05)
        assert th.is_alive(), "the study finished before a worker could be killed"
        procs[1].kill()                      # worker w1, by its PID, mid-study
        procs[1].wait(timeout=10)
        th.join(timeout=180)
        assert not th.is_alive() and "res" in box
        assert len(list(parts.glob("part-*.parquet"))) == 12
        assert box["res"].computed == 24 and len(box["res"].task_s) == 12
        _check_timing(box["res"], in_process=False)
        _equal(read_samples(out), read_samples(tmp_path / "local"))
        assert local.stats["metrics"] == box["res"].stats["metrics"]
    finally:
        _stop(procs)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_local_cluster_workers_settings_and_study_timing(tmp_path):
    import dask.config

    from servotune.studies.robustness.engine import local_cluster

    def settings(dask_worker):
        return (dask.config.get("distributed.worker.profile.enabled"),
                "profile" in dask_worker.periodic_callbacks,
                dask_worker.periodic_callbacks["tick"].callback_time)

    own = dask.config.get("distributed.worker.profile.enabled")
    eng = local_cluster(1)
    try:
        # no statistical profiler and a 200 ms event-loop check in the worker
        assert list(eng.client.run(settings).values()) == [(False, False, 200.0)]
    finally:
        eng.close()
    # this process' own settings are left alone
    assert dask.config.get("distributed.worker.profile.enabled") == own
    kw = dict(samples=6, seed=3, duration=0.4, perturb="load_mass=0.3:0.9,friction=±30%",
              progress=False, figures=False, chunk=2)
    local = robustness_study(PID, "virtual", tmp_path / "s", scheduler="synchronous", **kw)
    res = robustness_study(PID, "virtual", tmp_path / "c", scheduler="processes", workers=1,
                           **kw)
    _equal(res.samples, local.samples)
    assert res.engine == "local cluster" and len(res.task_s) == 3
    _check_timing(res, in_process=False)
    _check_timing(local)


def test_swarm_workers_takes_a_dask_client_map():
    from servotune.optim.pso import minimize

    class _Future:
        def __init__(self, v):
            self.v = v

    class _Client:  # the shape of distributed.Client: map -> futures, gather -> values
        calls = 0

        def submit(self, fn, *a, **kw):
            return _Future(fn(*a))

        def map(self, fn, xs, pure=True):
            _Client.calls += 1
            assert pure is False
            return [_Future(fn(x)) for x in xs]

        def gather(self, futs):
            return [f.v for f in futs]

    def cost(x):
        return float(np.sum((x - 0.3) ** 2))

    kw = dict(n_particles=8, max_iter=15, seed=4, vectorized=False)
    a = minimize(cost, [(-1, 1), (-1, 1)], workers=_Client().map, **kw)
    b = minimize(cost, [(-1, 1), (-1, 1)], **kw)
    assert _Client.calls == 16 and a.fun == b.fun and np.array_equal(a.x, b.x)


def test_robust_aggregates_and_robust_tuning_cli(tmp_path, files):
    from servotune.studies.robustness.tuning import parse_robust_cost

    F = np.array([[1.0, 2.0, 3.0, 10.0], [1.0, np.inf, 1.0, 1.0]])
    assert np.allclose(parse_robust_cost("mean")(F)[0], 4.0)
    assert parse_robust_cost("worst")(F).tolist() == [10.0, np.inf]
    assert parse_robust_cost("cvar:0.5")(F)[0] == pytest.approx(6.5)
    with pytest.raises(ValueError, match="--robust-cost"):
        parse_robust_cost("median")
    ctrl, plant = files
    out = tmp_path / "rob.json"
    assert main(["tune", "pid", "--plant", plant, "--particles", "10", "--iterations", "8",
                 "--seed", "1", "--robust", "4", "--robust-cost", "worst", "--quiet",
                 "--out", str(out)]) in (0, 1)
    d = json.loads(out.read_text())
    assert d["robust"]["samples"] == 4 and d["robust"]["cost"] == "worst"
    assert main(["tune", "pid", "--plant", plant, "--perturb", "gain=±5%", "--quiet",
                 "--out", str(tmp_path / "x.json")]) == 2


def test_missing_dask_names_the_extra(tmp_path, files, monkeypatch, capsys):
    ctrl, plant = files
    monkeypatch.setitem(sys.modules, "distributed", None)
    assert main(["study", "robustness", "--controller", ctrl, "--plant", plant, "--samples",
                 "3", "--scheduler", "processes", "--out", str(tmp_path / "o")]) == 2
    assert "servotune[dask]" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_ctrl_c_keeps_partitions_and_resume_finishes(tmp_path):
    ctrl = tmp_path / "pid.json"
    ctrl.write_text(json.dumps(PID))
    out = tmp_path / "o"
    args = [sys.executable, "-m", "servotune.cli", "study", "robustness", "--controller",
            str(ctrl), "--plant", "virtual", "--samples", "80", "--duration", "0.6",
            "--scheduler", "synchronous", "--no-figures", "--quiet", "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}
    # Ctrl-C as at a terminal: a test run started in the background by a non-interactive
    # shell inherits SIGINT ignored, and Python then never raises KeyboardInterrupt
    p = subprocess.Popen(args, env=env, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    parts = out / "samples.parquet"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and p.poll() is None:
        if parts.is_dir() and list(parts.glob("part-*.parquet")):
            break
        time.sleep(0.02)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130 and "--resume" in err, (p.returncode, err[-3000:])
    kept = read_samples(out)
    # eighty samples in chunks of twenty: the first partition comes long before the last,
    # so the signal lands mid-study even when a loaded machine is slow to deliver it
    assert 0 < kept["index"].size < 80 and all(f == "" for f in kept["fault"])
    assert subprocess.run(args + ["--resume"], env=env, timeout=120).returncode == 0
    ref = tmp_path / "ref"
    assert subprocess.run(args[:-1] + [str(ref)], env=env, timeout=120).returncode == 0
    _equal(read_samples(out), read_samples(ref))
