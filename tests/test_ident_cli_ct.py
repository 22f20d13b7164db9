"""``servotune identify --method tfest | frf | armax`` end to end, and their user errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.signal as sig

from servotune.cli import main
from servotune.ident.tfest import zoh_tf
from servotune.models.io import load_plant
from servotune.signals import periodic_multisine, prbs

DT = 1e-3
NUM, DEN = np.array([2526.6]), np.array([1.0, 30.16, 2526.6])


def write_csv(path, u, y):
    np.savetxt(path, np.column_stack([np.arange(u.size) * DT, u, y]), delimiter=",",
               header="t,u,y", comments="", fmt="%.12g")
    return path


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    d = tmp_path_factory.mktemp("ct")
    b, a = zoh_tf(NUM, DEN, DT)
    rng = np.random.default_rng(0)
    u = prbs(4000, hold=5, seed=1, order=12)
    y = sig.lfilter(b, a, u) + 0.003 * rng.standard_normal(u.size)
    ms = periodic_multisine(1.0, DT, f_min=1, f_max=100, n_periods=6)
    ym = sig.lfilter(b, a, ms.signal) + 0.003 * rng.standard_normal(ms.signal.size)
    return write_csv(d / "prbs.csv", u, y), write_csv(d / "ms.csv", ms.signal, ym)


def test_tfest_writes_a_continuous_model_for_robust(records, tmp_path, capsys):
    out, png = tmp_path / "ct.json", tmp_path / "ct.png"
    assert main(["identify", str(records[0]), "--t", "t", "--method", "tfest", "--np", "2",
                 "--nz", "0", "--out", str(out), "--plot", str(png)]) == 0
    d = json.loads(out.read_text())
    assert d["dt"] == 0 and d["method"] == "tfest" and (d["np"], d["nz"]) == (2, 0)
    assert d["stable"] is True and d["fit_percent"] > 95
    g = load_plant(out)
    np.testing.assert_allclose(np.sort_complex(g.poles()), np.sort_complex(np.roots(DEN)),
                               rtol=0.01)
    text = capsys.readouterr().out
    assert "srivc" in text and "fit (simulation)" in text and png.stat().st_size > 1000
    assert main(["robust", "eps-max", "--plant", str(out)]) == 0


def test_tfest_order_scan(records, tmp_path, capsys):
    assert main(["identify", str(records[0]), "--t", "t", "--method", "tfest",
                 "--order-scan", "1..2"]) == 0
    out = capsys.readouterr().out
    assert "order scan (tfest" in out and "best by validation fit: np = 2" in out


def test_frf_then_tfest_from_the_frf_file(records, tmp_path, capsys):
    frf, png = tmp_path / "frf.csv", tmp_path / "bode.png"
    assert main(["identify", str(records[1]), "--t", "t", "--method", "frf", "--period", "1",
                 "--out", str(frf), "--plot", str(png)]) == 0
    head = frf.read_text().splitlines()[:2]
    assert head == ["# dt = 0.001", "f_hz,re,im,mag_db,phase_deg,coherence,var_h"]
    assert png.stat().st_size > 1000
    out = tmp_path / "m.json"
    assert main(["identify", str(frf), "--method", "tfest", "--np", "2", "--out",
                 str(out)]) == 0
    g = load_plant(out)
    np.testing.assert_allclose(np.sort_complex(g.poles()), np.sort_complex(np.roots(DEN)),
                               rtol=0.01)
    # Welch on the same record
    assert main(["identify", str(records[1]), "--t", "t", "--method", "frf", "--segments",
                 "5", "--window", "hamming", "--out", str(tmp_path / "w.csv")]) == 0
    assert "welch" in capsys.readouterr().out


def test_armax_writes_noise_model(records, tmp_path):
    out = tmp_path / "am.json"
    assert main(["identify", str(records[0]), "--t", "t", "--method", "armax", "--na", "2",
                 "--nb", "2", "--nc", "2", "--nk", "1", "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["method"] == "armax" and len(d["c"]) == 3 and d["noise_variance"] > 0
    assert d["dt"] == pytest.approx(DT)


def test_user_errors_one_line_exit_2(records, tmp_path, capsys):
    bad_order = tmp_path / "o.csv"
    bad_order.write_text("f_hz,re,im\n1,1,0\n3,1,0\n2,1,0\n")
    negative = tmp_path / "n.csv"
    negative.write_text("f_hz,re,im\n-1,1,0\n2,1,0\n")
    short = write_csv(tmp_path / "short.csv", prbs(8, seed=1), np.arange(8.0))
    cases = [
        (["identify", str(bad_order), "--method", "tfest", "--np", "1"],
         "frequencies must increase strictly"),
        (["identify", str(negative), "--method", "tfest", "--np", "1"], "negative frequency"),
        (["identify", str(records[0]), "--t", "t", "--method", "tfest", "--np", "2", "--nz",
          "2"], "--nz: expected fewer zeros than --np (2)"),
        (["identify", str(records[0]), "--t", "t", "--method", "tfest", "--np", "2", "--nz",
          "3", "--proper"], "--nz: expected fewer zeros"),
        (["identify", str(short), "--t", "t", "--method", "tfest", "--np", "3", "--nz", "1",
          "--validate-fraction", "0.25"], "too few samples"),
        (["identify", str(short), "--t", "t", "--method", "armax", "--na", "2", "--nb", "2",
          "--nc", "2", "--validate-fraction", "0.25"], "too few samples"),
        (["identify", str(records[0]), "--t", "t", "--method", "tfest", "--delay", "0.0015"],
         "delay: expected a whole number of samples"),
        (["identify", str(records[0]), "--method", "tfest"], "--t: give the time column"),
        (["identify", str(records[1]), "--t", "t", "--method", "frf", "--period", "0.0015"],
         "--period"),
        (["identify", str(records[1]), "--t", "t", "--method", "frf", "--window", "nope"],
         "window: unknown window"),
    ]
    for argv, text in cases:
        capsys.readouterr()
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert text in err and err.count("\n") == 1, (argv, err)
