"""``servotune reproduce``: failure isolation, exit codes, results.json and the report.

The command is tested with fake study modules (fast); the real quick run of the studies
is the last test.
"""

from __future__ import annotations

import json
import sys
import types

import numpy as np
import pytest

from servotune.cli import main
from servotune.commands import reproduce


def _fake(name, run):
    mod = types.ModuleType(name)
    mod.run = run
    return mod


def _ok_run(out_dir, *, quick=False, seed=0, log=print):
    log("stage a")
    (out_dir / "fake").mkdir(exist_ok=True)
    return {"title": "Fake OK", "value": 1.5, "quick_seen": quick, "seed_seen": seed,
            "stages": [{"name": "a", "status": "ok", "seconds": 0.0, "message": ""}]}


def _partial_run(out_dir, *, quick=False, seed=0, log=print):
    return {"title": "Fake partial", "value": 2.0,
            "stages": [{"name": "a", "status": "ok", "seconds": 0.0, "message": ""},
                       {"name": "b", "status": "failed", "seconds": 0.0,
                        "message": "ImportError: missing piece"}]}


def _raising_run(out_dir, *, quick=False, seed=0, log=print):
    raise RuntimeError("boom")


@pytest.fixture
def fakes(monkeypatch):
    def install(**runs):
        for study, run in runs.items():
            modname = f"_servotune_fake_{study}"
            monkeypatch.setitem(sys.modules, modname, _fake(modname, run))
            monkeypatch.setitem(reproduce.STUDIES, study, modname)
    return install


def test_all_ok_exit_zero_and_files(tmp_path, fakes, capsys):
    fakes(ehs=_ok_run, pneumatic=_ok_run)
    rc = main(["reproduce", "all", "--out", str(tmp_path), "--quick", "--seed", "3"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "== study ehs (quick), seed 3" in out and "stage a" in out
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["ok"] is True and res["complete"] is True and res["quick"] is True
    assert res["seed"] == 3
    assert set(res["studies"]) == {"ehs", "pneumatic"}
    for s in res["studies"].values():
        assert s["status"] == "ok" and s["quick_seen"] is True and s["seed_seen"] == 3
        assert s["seconds"] >= 0
    assert (tmp_path / "index.html").read_text().count("Fake OK") >= 2


def test_failures_are_isolated(tmp_path, fakes, capsys):
    fakes(ehs=_raising_run, pneumatic=_partial_run)
    rc = main(["reproduce", "--out", str(tmp_path)])
    assert rc == 1
    err = capsys.readouterr().err
    assert "study ehs: FAILED: RuntimeError: boom" in err
    assert "stage b FAILED: ImportError: missing piece" in err
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["ok"] is False
    assert res["studies"]["ehs"]["status"] == "failed"
    assert "boom" in (tmp_path / "ehs" / "error.txt").read_text()
    assert res["studies"]["pneumatic"]["status"] == "partial"
    assert res["studies"]["pneumatic"]["value"] == 2.0
    page = (tmp_path / "index.html").read_text()
    assert "RuntimeError: boom" in page and "missing piece" in page


def test_unavailable_study(tmp_path, monkeypatch, fakes, capsys):
    fakes(pneumatic=_ok_run)
    monkeypatch.setitem(reproduce.STUDIES, "ehs", "_servotune_no_such_module")
    rc = main(["reproduce", "all", "--out", str(tmp_path), "--quiet"])
    assert rc == 1
    cap = capsys.readouterr()
    assert cap.out == ""
    assert "study ehs: not available" in cap.err
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["studies"]["ehs"]["status"] == "unavailable"
    assert res["studies"]["pneumatic"]["status"] == "ok"


def test_single_study_keeps_other_entries(tmp_path, fakes):
    fakes(ehs=_ok_run, pneumatic=_partial_run)
    assert main(["reproduce", "ehs", "--out", str(tmp_path), "--quiet"]) == 0
    assert main(["reproduce", "pneumatic", "--out", str(tmp_path), "--quiet"]) == 1
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["studies"]["ehs"]["status"] == "ok"
    assert res["studies"]["pneumatic"]["status"] == "partial"


@pytest.mark.parametrize("argv, msg", [
    (["reproduce", "--seed", "-1"], "--seed"),
    (["reproduce", "nonsense"], "invalid choice"),
    (["reproduce", "--seed", "x"], "invalid int"),
])
def test_user_errors_one_line_exit_2(tmp_path, argv, msg, capsys):
    rc = main([*argv, "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1


def test_out_is_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["reproduce", "--out", str(f)]) == 2
    assert "not a directory" in capsys.readouterr().err


# -- the real quick run (slow: about two minutes on two cores; CI runs it with -m slow) ---


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    rc = main(["reproduce", "all", "--quick", "--quiet", "--out", str(out)])
    return rc, out, json.loads((out / "results.json").read_text())


def _closed_loop_rho(loop_tf) -> float:
    """Largest closed-loop pole magnitude of 1 + L(z) = 0, from L's polynomials."""
    num = np.asarray(loop_tf.num[0][0], float)
    den = np.asarray(loop_tf.den[0][0], float)
    n = max(num.size, den.size)
    char = np.pad(den, (n - den.size, 0)) + np.pad(num, (n - num.size, 0))
    return float(np.max(np.abs(np.roots(char))))


@pytest.mark.slow
def test_quick_run_succeeds_and_writes_files(quick_run):
    from servotune.controllers.base import load_controller
    from servotune.models.io import load_plant

    rc, out, res = quick_run
    assert rc == 0, {k: (v.get("status"), v.get("error"), [
        s for s in v.get("stages", []) if s["status"] != "ok"]) for k, v in res["studies"].items()}
    assert res["ok"] is True and res["complete"] is True
    assert set(res["studies"]) == {"ehs", "pneumatic"}
    page = (out / "index.html").read_text()
    assert page.count("data:image/png;base64,") >= 25
    assert "Published vs this run" in page and "Table 5.7" in page
    for name in ("model_rls", "model_oe"):
        load_plant(out / "pneumatic" / f"{name}.json")
    for name in ("pid", "cascade"):
        load_controller(out / "pneumatic" / f"{name}.json")


@pytest.mark.slow
def test_quick_run_numbers_finite(quick_run):
    from servotune.report.results import iter_numbers, non_finite

    _, _, res = quick_run
    assert non_finite(res) == []
    assert all(np.isfinite(v) for _, v in iter_numbers(res))
    p = res["studies"]["pneumatic"]
    for key in ("rls", "oe"):
        for q in ("fit_percent_sim", "fit_percent_step", "fit_percent_ramp", "gm_db",
                  "pm_deg", "spectral_radius"):
            assert isinstance(p[key][q], float) and np.isfinite(p[key][q]), (key, q)
        assert len(p[key]["poles"]) == 4
    for case, v in p["table_5_7"].items():
        for ck in ("pid", "cascade"):
            assert all(isinstance(x, float) for x in v[ck]["loop"] + v[ck]["sim"]), case
    for row in p["published_vs_run"]:
        assert row["this_run"] is not None or row["published"] is None, row["quantity"]


@pytest.mark.slow
def test_quick_run_identified_models_stable(quick_run):
    from servotune.models.io import load_plant

    _, out, _ = quick_run
    for name in ("model_rls", "model_oe"):
        G = load_plant(out / "pneumatic" / f"{name}.json")
        den = np.asarray(G.den[0][0], float)
        assert G.dt == pytest.approx(0.001)
        assert np.max(np.abs(np.roots(den))) < 1.0, name


@pytest.mark.slow
def test_quick_run_controllers_stable_on_identified_model(quick_run):
    from servotune.controllers.base import load_controller
    from servotune.models.io import load_plant
    from servotune.tune.criteria import loop_tf

    _, out, res = quick_run
    d = out / "pneumatic"
    for name in ("pid", "cascade"):
        meta = json.loads((d / f"{name}.json").read_text())
        G = load_plant(d / meta["plant"])
        ctrl = load_controller(d / f"{name}.json")
        assert _closed_loop_rho(loop_tf(ctrl, G)) < 1.0, name
        assert meta["stable"] is True
    # the PID loop also by hand: C(z) of the parallel PID with a backward-difference D
    pid = json.loads((d / "pid.json").read_text())
    G = load_plant(d / pid["plant"])
    import control as ct

    z = ct.tf([1, 0], [1], 0.001)
    C = pid["kp"] + pid["ki"] * 0.001 * z / (z - 1) + pid["kd"] / 0.001 * (z - 1) / z
    assert _closed_loop_rho(C * G) < 1.0


@pytest.mark.slow
def test_quick_run_loop_without_safety_fault(quick_run):
    _, out, res = quick_run
    loop = res["studies"]["pneumatic"]["loop"]
    assert len(loop) == 10
    for key, run in loop.items():
        assert run["exit_reason"] == "completed" and run["fault"] is None, (key, run["fault"])
        summary = json.loads((out / run["log"]).with_suffix(".summary.json").read_text())
        assert summary["fault"] is None and summary["exit_code"] == 0


@pytest.mark.slow
def test_quick_run_has_the_seed_figures(quick_run):
    _, out, res = quick_run
    files = [f["file"] for f in res["studies"]["pneumatic"]["figures"]]
    for no in ("5_2", "5_4", "5_6", "5_8", "5_9", "5_10", "5_11", "5_12", "5_14", "5_15",
               "5_17", "5_18", "5_20", "5_22", "5_24", "5_26", "5_29", "5_31", "5_33"):
        assert any(f.startswith(f"pneumatic/fig_{no}_") for f in files), no
    for f in files:
        assert (out / f).read_bytes().startswith(b"\x89PNG")


# -- stage isolation inside the pneumatic study (fast) ------------------------------------


def test_stage_failures_are_isolated(tmp_path):
    import logging

    from servotune.studies.pneumatic import LoopOutput, _Study

    lines = []
    s = _Study(tmp_path, True, 0, lines.append)

    def missing(st):
        import servotune._no_such_piece  # noqa: F401

    def broken(st):
        raise RuntimeError("bad data")

    def good(st):
        logging.getLogger("servotune.optim.pso").info("  swarm progress line")
        st.out.loop = LoopOutput({"x": 1})

    s.stage("a", missing)
    s.stage("b", broken)
    s.stage("c", good)
    s.stage("d", good, needs=("y",))
    st = {x["name"]: x for x in s.stages}
    assert st["a"]["status"] == "failed"
    assert "needs servotune._no_such_piece, not available" in st["a"]["message"]
    assert st["b"]["status"] == "failed" and st["b"]["message"] == "RuntimeError: bad data"
    assert "bad data" in (tmp_path / "pneumatic" / "errors.txt").read_text()
    assert st["c"]["status"] == "ok" and s.out.loop.runs == {"x": 1}
    assert st["d"]["status"] == "skipped" and "needs y" in st["d"]["message"]
    # the swarms' progress (logging) reaches the study's log while a stage runs, and only then
    assert "    swarm progress line" in lines
    logging.getLogger("servotune.optim.pso").info("after the stage")
    assert not any("after the stage" in ln for ln in lines)


def test_loop_run_stopped_by_overruns_falls_back_to_simulated_clock(tmp_path, monkeypatch):
    """A loop run the machine keeps stalling is repeated, then run on the simulated clock,
    and the results say so (fault injection: every real-time attempt reports an overrun)."""
    import dataclasses

    import servotune.studies.pneumatic as P
    from servotune.controllers.pid import PID
    from servotune.hil import runner
    from servotune.hil.safety import Fault
    from servotune.models.catalog import seed001_rls_model

    real_run = runner.run
    calls = []

    def stalling_run(ctrl, io, r, **kw):
        calls.append(kw["realtime_mode"])
        if not kw["realtime_mode"]:
            return real_run(ctrl, io, r, **kw)
        io.lockstep = True  # fast stand-in for the wall-clock attempt
        res = real_run(ctrl, io, r, **kw)
        return dataclasses.replace(res, exit_reason="fault",
                                   fault=Fault("overrun", 0.1, "10 consecutive deadlines"))

    monkeypatch.setattr(runner, "run", stalling_run)
    monkeypatch.setattr(P, "_CASES", (("step", "step", False),))
    monkeypatch.setattr(P, "LOOP_RETRY_PAUSE", 0.0)
    s = P._Study(tmp_path, True, 0, lambda m: None)
    s.budget["loop_step_s"] = 0.6
    s.out.pid = P.PIDOutput(PID(1.7, 1.1, 0.0228, dt=0.001, umin=-5, umax=5))
    s.out.oe = P.ModelOutput(seed001_rls_model(), {})
    s.numbers["oe"] = {"fit_percent_sim": 50.0, "spectral_radius": 0.97}
    P._stage_loop(s)
    run = s.out.loop.runs["pid/step"]
    assert calls == [True] * (1 + P.LOOP_RETRIES) + [False]
    assert run["clock"].startswith("simulated") and run["fault"] is None
    assert [f["name"] for f in run["overrun_retries"]] == ["overrun"] * (1 + P.LOOP_RETRIES)
    assert any("ran on the simulated clock" in n for n in s.notes)
    assert (tmp_path / "pneumatic" / "loop" / "pid_step.csv").is_file()


def test_out_under_a_file_is_one_line(tmp_path, capsys):
    f = tmp_path / "f"
    f.write_text("x")
    rc = main(["reproduce", "ehs", "--quick", "--quiet", "--out", str(f / "sub")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert f"--out: cannot create directory {f / 'sub'}" in err[0]


def test_quick_run_report_reads_well_in_a_browser(quick_run, browser):
    """At 1400 px every table of the real report fits its box (Table 5.7 is split), every
    figure loads, and the report names no machine path, ticket or document code."""
    import re

    from report_checks import measure_report, report_problems

    _, out, _ = quick_run
    index = out / "index.html"
    m = measure_report(browser, index)
    assert report_problems(m, tables_fit=True) == []
    assert len(m["images"]) >= 20
    text = index.read_text()
    # the figures are embedded: drop the base64 data before looking for words
    words = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", text)
    assert not re.search(r"/work/|/root/|\bissue #\d|\bseed 00[01]\b", words, re.I)
    assert "Table 5.7 (single PID)" in words and "Table 5.7 (cascaded PID)" in words
    assert "Kp (V/cm)" in words and "gain-reduction margin" in words
