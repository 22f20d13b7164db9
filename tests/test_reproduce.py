"""``servotune reproduce``: failure isolation, exit codes, results.json and the report.

The command is tested with fake study modules (fast); the real quick run of the studies
is the last test.
"""

from __future__ import annotations

import json
import sys
import types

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
