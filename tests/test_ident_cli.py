"""``servotune identify``: end to end on a CSV file, model.json round trip, user errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.signal as sig

from servotune.cli import main
from servotune.models.catalog import seed001_rls_model
from servotune.models.io import load_plant
from servotune.signals import prbs


@pytest.fixture
def rig_csv(tmp_path):
    g = seed001_rls_model()
    n = 4000
    u = prbs(n, hold=2, seed=1)
    e = 1e-4 * np.random.default_rng(0).standard_normal(n)
    y = sig.lfilter(g.num[0][0], g.den[0][0], u) + sig.lfilter([1], g.den[0][0], e)
    p = tmp_path / "rig.csv"
    t = np.arange(n) * 1e-3
    np.savetxt(p, np.column_stack([t, u, y]), delimiter=",", header="time,valve,pos",
               comments="", fmt="%.10g")
    return p


def test_identify_arx_writes_loadable_model(rig_csv, tmp_path, capsys):
    out = tmp_path / "model.json"
    png = tmp_path / "val.png"
    rc = main(["identify", str(rig_csv), "--u", "valve", "--y", "pos", "--t", "time",
               "--method", "arx", "--na", "4", "--nb", "4", "--nk", "0",
               "--validate-fraction", "0.3", "--out", str(out), "--plot", str(png)])
    assert rc == 0
    d = json.loads(out.read_text())
    assert d["type"] == "tf" and d["dt"] == pytest.approx(1e-3)
    assert d["method"] == "arx" and (d["na"], d["nb"], d["nk"]) == (4, 4, 0)
    assert d["fit_percent"] > 95 and d["mse"] > 0
    g = seed001_rls_model()
    np.testing.assert_allclose(d["den"], g.den[0][0], atol=5e-3)
    np.testing.assert_allclose(d["num"], g.num[0][0], atol=5e-3)
    sys = load_plant(out)
    assert sys.dt == pytest.approx(1e-3)
    assert png.stat().st_size > 1000
    assert "fit (simulation)" in capsys.readouterr().out


def test_identify_rls_and_oe(rig_csv, tmp_path, capsys):
    out = tmp_path / "rls.json"
    assert main(["identify", str(rig_csv), "--u", "valve", "--y", "pos", "--ts", "0.001",
                 "--method", "rls", "--nk", "0", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["method"] == "rls"
    out2 = tmp_path / "oe.json"
    assert main(["identify", str(rig_csv), "--u", "valve", "--y", "pos", "--t", "time",
                 "--method", "oe", "--nk", "0", "--seed", "3", "--particles", "20",
                 "--iterations", "5", "--out", str(out2)]) == 0
    d = json.loads(out2.read_text())
    assert d["method"] == "oe" and d["seed"] == 3 and d["fit_percent"] > 95
    assert "swarm" in capsys.readouterr().out


def test_identify_order_scan(rig_csv, tmp_path, capsys):
    out = tmp_path / "best.json"
    assert main(["identify", str(rig_csv), "--u", "valve", "--y", "pos", "--t", "time",
                 "--nk", "0", "--order-scan", "2..5", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "order scan" in text and "AIC" in text
    d = json.loads(out.read_text())
    assert d["na"] in (4, 5)


@pytest.mark.parametrize("extra, msg", [
    (["--u", "nope", "--t", "time"], "no column 'nope'"),
    (["--u", "valve", "--y", "pos"], "--t: give the time column (--t NAME) or the sampling"),
    (["--u", "valve", "--y", "pos", "--ts", "-1"], "--ts"),
    (["--u", "valve", "--y", "pos", "--t", "time", "--validate-fraction", "1.5"],
     "--validate-fraction"),
    (["--u", "valve", "--y", "pos", "--t", "time", "--na", "-2"], "na"),
    (["--u", "valve", "--y", "pos", "--t", "time", "--order-scan", "x..y"], "orders"),
    (["--u", "valve", "--y", "pos", "--t", "time", "--method", "magic"], "invalid choice"),
])
def test_identify_user_errors_one_line_exit_2(rig_csv, extra, msg, capsys):
    assert main(["identify", str(rig_csv), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and msg in err


@pytest.mark.parametrize("flag, target, msg", [
    ("--out", "{file}/m.json", "--out: cannot write"),
    ("--out", "{dir}", "is a directory, expected a file name"),
    ("--plot", "{tmp}/fig.txt", "--plot: expected a figure file"),
    ("--plot", "{file}/fig.png", "--plot: cannot write"),
])
def test_identify_bad_output_path_fails_first(rig_csv, tmp_path, capsys, flag, target, msg):
    (tmp_path / "f").write_text("x")
    (tmp_path / "d").mkdir()
    target = target.format(file=tmp_path / "f", dir=tmp_path / "d", tmp=tmp_path)
    rc = main(["identify", str(rig_csv), "--u", "valve", "--y", "pos", "--t", "time",
               flag, target])
    cap = capsys.readouterr()
    assert rc == 2 and len(cap.err.strip().splitlines()) == 1 and msg in cap.err
    assert cap.out == ""  # refused before the fit, not after it


def test_identify_offset_hint_and_detrend(tmp_path, capsys):
    rng = np.random.default_rng(2)
    u = prbs(600, hold=3, seed=2)
    y = 5.0 + sig.lfilter([0, 0.2], [1, -0.8], u) + 0.001 * rng.standard_normal(600)
    p = tmp_path / "off.csv"
    np.savetxt(p, np.column_stack([u, y]), delimiter=",", header="u,y", comments="")
    assert main(["identify", str(p), "--ts", "0.01", "--na", "1", "--nb", "1"]) == 0
    assert "--detrend mean" in capsys.readouterr().out
    out = tmp_path / "m.json"
    assert main(["identify", str(p), "--ts", "0.01", "--na", "1", "--nb", "1",
                 "--detrend", "mean", "--out", str(out)]) == 0
    assert "note:" not in capsys.readouterr().out
    d = json.loads(out.read_text())
    assert d["detrend"] == "mean" and d["fit_percent"] > 95


def test_identify_bad_file_and_bad_cell(tmp_path, capsys):
    assert main(["identify", str(tmp_path / "none.csv"), "--ts", "1"]) == 2
    assert "not found" in capsys.readouterr().err
    p = tmp_path / "bad.csv"
    p.write_text("u,y\n" + "\n".join(f"{i % 3},{i}" for i in range(30)) + "\n1,\n")
    assert main(["identify", str(p), "--ts", "0.01", "--na", "1", "--nb", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "row 32" in err and len(err.splitlines()) == 1


def test_identify_with_separate_step_validation_record(rig_csv, tmp_path, capsys):
    g = seed001_rls_model()
    n = 1500
    t = np.arange(n) * 1e-3
    u = np.where(t >= 0.1, 1.0, 0.0)  # a step test, as the pneumatic thesis' Fig. 5.4
    y = sig.lfilter(g.num[0][0], g.den[0][0], u)
    step = tmp_path / "step.csv"
    np.savetxt(step, np.column_stack([t, u, y]), delimiter=",", header="time,valve,pos",
               comments="", fmt="%.10g")
    out = tmp_path / "m.json"
    assert main(["identify", str(rig_csv), "--u", "valve", "--y", "pos", "--t", "time",
                 "--nk", "0", "--validate-data", str(step), "--out", str(out)]) == 0
    assert json.loads(out.read_text())["fit_percent"] > 99
    assert "step.csv" in capsys.readouterr().out
    # a validation record at another rate is refused
    np.savetxt(step, np.column_stack([t * 2, u, y]), delimiter=",", header="time,valve,pos",
               comments="", fmt="%.10g")
    assert main(["identify", str(rig_csv), "--u", "valve", "--y", "pos", "--t", "time",
                 "--validate-data", str(step)]) == 2
    assert "sampling period" in capsys.readouterr().err


def test_identify_directory_instead_of_data_file(tmp_path, capsys):
    assert main(["identify", str(tmp_path), "--ts", "0.001"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"data file: {tmp_path} is a directory" in err


def test_identify_same_column_twice(rig_csv, capsys):
    assert main(["identify", str(rig_csv), "--u", "pos", "--y", "pos", "--t", "time"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--y: column 'pos' is already the --u column" in err
    assert main(["identify", str(rig_csv), "--u", "valve", "--y", "pos", "--t", "valve"]) == 2
    assert "--t: column 'valve' is already the --u column" in capsys.readouterr().err


def test_identify_binary_file(tmp_path, capsys):
    p = tmp_path / "bin.csv"
    p.write_bytes(b"\x7fELF\x02\x01\x01\x00\xf0\x9f\xff\xfe" * 20)
    assert main(["identify", str(p), "--ts", "0.001"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a text (UTF-8) CSV file" in err
