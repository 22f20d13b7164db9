"""``servotune rig record`` / ``rig info`` and the record() excitation."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from servotune.cli import main
from servotune.hil.record import record
from servotune.models.pneumatic import RIG_CALIBRATION


def arx_ls(u: np.ndarray, y: np.ndarray, na: int = 4, nb: int = 4) -> np.ndarray:
    """Least-squares ARX(na, nb, nk=1) denominator, built independently of servotune.ident."""
    n = y.size
    k0 = max(na, nb)
    phi = np.column_stack([-y[k0 - i:n - i] for i in range(1, na + 1)]
                          + [u[k0 - i:n - i] for i in range(1, nb + 1)])
    theta, *_ = np.linalg.lstsq(phi, y[k0:], rcond=None)
    return np.r_[1.0, theta[:na]]


def test_record_virtual_prbs_columns_and_informative_data():
    res = record("virtual", "prbs", 8.0, seed=1)
    n = 8000
    assert res.t.shape == (n,) and np.allclose(np.diff(res.t), 0.001)
    np.testing.assert_allclose(res.u, res.u_volts - 5.0)
    np.testing.assert_allclose(res.y, RIG_CALIBRATION.to_units(res.y_volts))
    assert np.all(np.abs(res.y - 5.0) < 2.0)  # the P loop keeps it near mid-stroke
    assert np.all((res.u_volts >= 0) & (res.u_volts <= 10))
    assert set(np.unique(res.e)) == {-0.5, 0.5}
    # the loop law u = kp (r - y) + e holds sample by sample (before clipping)
    np.testing.assert_allclose(res.u, 0.5 * (5.0 - res.y) + res.e, atol=1e-12)
    # ARX on the record sees the integrating cylinder: a real pole within 0.5 % of z = 1
    poles = np.roots(arx_ls(res.u, res.y))
    assert np.min(np.abs(poles - 1.0)) < 5e-3
    again = record("virtual", "prbs", 8.0, seed=1)
    np.testing.assert_array_equal(again.y_volts, res.y_volts)
    assert "virtual rig" in res.summary()


@pytest.mark.parametrize("signal", ["multisine", "steps"])
def test_record_other_signals(signal):
    res = record("virtual", signal, 3.0, amplitude=0.4, seed=2)
    # multisine is scaled to its peak; random steps are uniform in [-A, A]
    assert 0.3 < np.max(np.abs(res.e)) <= 0.4 + 1e-12
    assert np.ptp(res.y) > 0.1 and np.all(np.abs(res.y - 5.0) < 4.0)


def test_record_guard_stops_a_runaway():
    with pytest.raises(ValueError, match="amplitude: the excitation drove the piston"):
        record("virtual", "steps", 5.0, amplitude=3.0, kp=0.0, hold=1.0)


def test_cli_record_writes_csv_for_identify(tmp_path, capsys):
    out = tmp_path / "data.csv"
    png = tmp_path / "rec.png"
    rc = main(["rig", "record", "--rig", "virtual", "--signal", "prbs", "--duration", "6",
               "--out", str(out), "--plot", str(png), "--seed", "3"])
    assert rc == 0
    assert png.stat().st_size > 1000
    with open(out, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["t", "u", "u_volts", "y", "y_volts", "e"]
    assert len(rows) == 6001
    data = np.array(rows[1:], dtype=float)
    np.testing.assert_allclose(data[:, 1], data[:, 2] - 5.0, atol=2e-6)
    assert "wrote" in capsys.readouterr().out
    # and the identify command accepts it as written
    model = tmp_path / "model.json"
    rc = main(["identify", str(out), "--u", "u", "--y", "y", "--t", "t", "--na", "4",
               "--nb", "4", "--out", str(model)])
    assert rc == 0
    m = json.loads(model.read_text())
    poles = np.roots(m["den"])
    assert np.min(np.abs(poles - 1.0)) < 5e-3


@pytest.mark.parametrize("argv, needle", [
    (["--rig", "serial://x"], "rig"),
    (["--duration", "-1"], "duration"),
    (["--kp", "-1"], "kp"),
    (["--amplitude", "4", "--kp", "0", "--signal", "steps", "--hold", "1"], "amplitude"),
    (["--rig", "udp://127.0.0.1"], "url"),
])
def test_cli_record_user_errors(tmp_path, capsys, argv, needle):
    rc = main(["rig", "record", "--duration", "2", *argv, "--out", str(tmp_path / "x.csv")])
    err = capsys.readouterr().err
    assert rc == 2
    assert needle in err and len(err.strip().splitlines()) == 1


def test_cli_record_missing_directory(tmp_path, capsys):
    rc = main(["rig", "record", "--out", str(tmp_path / "no" / "x.csv")])
    assert rc == 2 and "does not exist" in capsys.readouterr().err


@pytest.mark.slow  # starts a rig server process: runs in CI's slow step
@pytest.mark.realtime
def test_record_over_udp_server(tmp_path):
    from rig_helpers import start_server, stop

    proc, port = start_server("--seed", "4")
    try:
        res = record(f"udp://127.0.0.1:{port}", "prbs", 1.0, settle=0.2, seed=4)
    finally:
        stop(proc)
    assert res.t.size == 1000
    assert np.all(np.abs(res.y - 5.0) < 2.0) and np.ptp(res.y) > 0.05
    # paced in real time (loose: loaded CI machine); a missed deadline is skipped and
    # counted, and the record goes on until every sample is in, so it lasts that much longer
    assert 0.9 < res.elapsed < 3.0 + 1.5e-3 * res.missed
    assert "udp link" in res.link


def test_cli_info_prints_parameters_and_linearization(tmp_path, capsys):
    pj = tmp_path / "rig.json"
    rc = main(["rig", "info", "--write-params", str(pj)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "cylinder.bore" in out and "the pneumatic thesis G1 pole" in out and "mode" in out
    assert json.loads(pj.read_text())["cylinder"]["bore"] == 0.027
    rc = main(["rig", "info", "--params", str(pj), "--position", "3"])
    assert rc == 0 and "x = 3.00 cm" in capsys.readouterr().out
    pj.write_text('{"cylinder": {"bore": -1}}')
    assert main(["rig", "info", "--params", str(pj)]) == 2
    assert "cylinder.bore" in capsys.readouterr().err


def test_cli_serve_user_errors(tmp_path, capsys):
    import socket

    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        rc = main(["rig", "serve", "--port", str(busy.getsockname()[1]), "--quiet"])
    finally:
        busy.close()
    err = capsys.readouterr().err
    assert rc == 2 and "is in use" in err and len(err.strip().splitlines()) == 1
    rc = main(["rig", "serve", "--params", str(tmp_path / "none.json"), "--port", "0"])
    assert rc == 2 and "none.json" in capsys.readouterr().err


@pytest.mark.parametrize("argv, needle", [
    (["--settle", "-1"], "settle: expected a non-negative number"),
    (["--seed", "-1"], "seed: expected an integer >= 0"),
    (["--dt", "10"], "dt: expected a sampling period <= 1 s"),
    (["--reference", "50"], "reference: expected a position inside the stroke (0, 10) cm"),
    (["--rig", "udp://127.0.0.1:1"], "no rig server at udp://127.0.0.1:1"),
    (["--plot", "fig.txt"], "--plot: expected a figure file"),
])
def test_cli_record_more_user_errors(tmp_path, capsys, argv, needle):
    argv = [a.replace("fig.txt", str(tmp_path / "fig.txt")) for a in argv]
    rc = main(["rig", "record", "--duration", "2", *argv, "--out", str(tmp_path / "x.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert needle in err


def test_cli_record_and_info_output_under_a_file(tmp_path, capsys):
    f = tmp_path / "f.json"
    f.write_text("{}")
    for argv, flag in ((["rig", "record", "--duration", "0.1", "--out", str(f / "x.csv")],
                        "--out"),
                       (["rig", "info", "--write-params", str(f / "p.json")], "--write-params"),
                       (["rig", "info", "--plot", str(f / "p.png")], "--plot")):
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2 and len(err.strip().splitlines()) == 1
        assert f"{flag}: cannot write" in err and "is a file, not a directory" in err


@pytest.mark.parametrize("content, needle", [
    (None, "rig params file not found"),
    ("{bad", "malformed JSON"),
    ("dir", "is a directory"),
])
def test_cli_info_bad_params_file(tmp_path, capsys, content, needle):
    p = tmp_path / "params.json"
    if content == "dir":
        p.mkdir()
    elif content is not None:
        p.write_text(content)
    rc = main(["rig", "info", "--params", str(p)])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and needle in err


def test_cli_info_position_in_cm(capsys):
    rc = main(["rig", "info", "--position", "50"])
    err = capsys.readouterr().err
    assert rc == 2 and "--position: expected a position inside the stroke (0, 10) cm" in err


def test_multisine_with_a_too_long_period_names_dt():
    from servotune.signals import excitation

    with pytest.raises(ValueError, match=r"dt: the multisine excitation needs dt < 2 s"):
        excitation("multisine", 10, 3.0)
    # record() refuses such a period before (a sampling period is at most 1 s)
    with pytest.raises(ValueError, match=r"dt: expected a sampling period <= 1 s"):
        record("virtual", "multisine", 30.0, dt=3.0)
