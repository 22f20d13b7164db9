"""``rig record`` and ``hil run`` are one loop: same controller and seed -> the same log;
the record keeps the numbers of the classic record loop bit for bit; inputs are checked
before the first tick."""

from __future__ import annotations

import json

import numpy as np
import pytest

from servotune.cli import main
from servotune.controllers.excitation import ProportionalExcitation
from servotune.hil.io.virtual import VirtualRig
from servotune.hil.log import read_log
from servotune.hil.record import record
from servotune.hil.runner import run
from servotune.models.pneumatic import RIG_CALIBRATION, PneumaticRig
from servotune.signals import excitation

DT = 0.001


def classic_record(signal: str, duration: float, *, seed: int, kp: float = 0.5,
                   amplitude: float = 0.5, reference: float = 5.0, settle: float = 1.0):
    """The record loop as ``rig record`` wrote it before the engine (the reference)."""
    n = int(round(duration / DT))
    n_settle = int(round(settle / DT))
    e = np.concatenate([np.zeros(n_settle),
                        excitation(signal, n, DT, amplitude=amplitude, seed=seed)])
    plant = PneumaticRig(seed=seed)
    cal = RIG_CALIBRATION
    y = plant.reset()
    u_log, y_log = np.empty(n), np.empty(n)
    for k in range(n_settle + n):
        yc = cal.gain * y + cal.offset
        u = min(max(5.0 + kp * (reference - yc) + e[k], 0.0), 10.0)
        if k >= n_settle:
            u_log[k - n_settle], y_log[k - n_settle] = u, yc
        y = plant.step(u, DT)
    return u_log - 5.0, y_log


@pytest.mark.parametrize("signal", ["prbs", "steps"])
def test_record_is_bit_identical_to_the_classic_loop(signal):
    u_ref, y_ref = classic_record(signal, 2.0, seed=3, amplitude=0.4)
    res = record("virtual", signal, 2.0, seed=3, amplitude=0.4)
    np.testing.assert_array_equal(res.u, u_ref)
    np.testing.assert_array_equal(res.y, y_ref)


def test_record_takes_the_excitation_as_an_array():
    e = np.where(np.arange(1500) >= 500, 0.3, 0.0)
    res = record("virtual", e, None, seed=2, settle=0.5)
    assert res.signal == "array" and res.t.size == 1500
    np.testing.assert_array_equal(res.e, e)
    np.testing.assert_allclose(res.u, 0.5 * (5.0 - res.y) + e, atol=1e-12)
    named = record("virtual", excitation("prbs", 1500, DT, seed=2), None, seed=2)
    again = record("virtual", "prbs", 1.5, seed=2)
    np.testing.assert_array_equal(named.y, again.y)
    with pytest.raises(ValueError, match="does not match"):
        record("virtual", e, 2.0)


def test_record_and_hil_run_write_identical_logs(tmp_path):
    """The same P + excitation controller through ``record`` and through ``hil.run``."""
    rec = record("virtual", "prbs", 1.0, seed=5, settle=0.2, log=tmp_path / "rec.csv")
    assert rec.log_path == tmp_path / "rec.csv"
    ctl = ProportionalExcitation.from_signal(0.5, "prbs", 1000, dt=DT, seed=5, settle=200,
                                             guard=4.0)
    io = VirtualRig(PneumaticRig(seed=5), RIG_CALIBRATION, dt=DT, mode="lockstep")
    res = run(ctl, io, np.full(1200, 5.0), log=tmp_path / "run.csv")
    assert res.exit_reason == "completed"
    assert (tmp_path / "rec.csv").read_bytes() == (tmp_path / "run.csv").read_bytes()
    np.testing.assert_array_equal(res.y[200:], rec.y)


def test_cli_rig_record_and_hil_run_write_identical_logs(tmp_path, capsys):
    rc = main(["rig", "record", "--duration", "1", "--settle", "0.2", "--seed", "4",
               "--out", str(tmp_path / "data.csv"), "--log", str(tmp_path / "rec.csv")])
    assert rc == 0, capsys.readouterr().err
    ctl = ProportionalExcitation.from_signal(0.5, "prbs", 1000, dt=DT, seed=4, settle=200,
                                             guard=4.0)
    (tmp_path / "exc.json").write_text(json.dumps(ctl.to_dict()))
    t = np.arange(1200) * DT
    (tmp_path / "ref.csv").write_text("t,r\n" + "".join(f"{float(a)!r},5.0\n" for a in t))
    rc = main(["hil", "run", "--fast", "--controller", str(tmp_path / "exc.json"),
               "--reference", str(tmp_path / "ref.csv"), "--seed", "4", "--no-status",
               "--log", str(tmp_path / "run.csv")])
    assert rc == 0, capsys.readouterr().err
    a, b = read_log(tmp_path / "rec.csv"), read_log(tmp_path / "run.csv")
    assert a["t"].size == 1201 and a["safe"][-1] == 1
    assert (tmp_path / "rec.csv").read_bytes() == (tmp_path / "run.csv").read_bytes()
    # the record's CSV holds the same samples after the lead-in
    data = np.loadtxt(tmp_path / "data.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(data[:, 3], b["y"][200:-1], atol=1e-6)


def test_record_guard_is_a_safe_stop_with_the_classic_message():
    with pytest.raises(ValueError, match="amplitude: the excitation drove the piston"):
        record("virtual", "steps", 5.0, amplitude=3.0, kp=0.0, hold=1.0)


# ----------------------------------------------------------------------------------
# inputs checked before the first tick (exit 2, nothing written)


@pytest.fixture
def pid_json(tmp_path):
    p = tmp_path / "pid.json"
    p.write_text(json.dumps({"type": "pid", "kp": 1.5, "ki": 4.7568, "kd": 0.00062219,
                             "dt": 0.001, "umin": -5, "umax": 5}))
    return p


def _exit_2_nothing_written(capsys, tmp_path, argv, needle):
    before = set(tmp_path.iterdir())
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert needle in err and len(err.strip().splitlines()) == 1, err
    assert set(tmp_path.iterdir()) == before


def test_hil_run_bad_compare_plant_fails_before_running(tmp_path, pid_json, capsys):
    _exit_2_nothing_written(capsys, tmp_path, [
        "hil", "run", "--fast", "--controller", str(pid_json), "--duration", "1",
        "--compare-plant", str(tmp_path / "nope.json"), "--log", str(tmp_path / "r.csv")],
        "nope.json")


@pytest.mark.parametrize("cmd", ["hil", "rig"])
def test_no_rig_server_is_exit_2_before_the_loop(tmp_path, pid_json, capsys, cmd):
    argv = (["hil", "run", "--controller", str(pid_json), "--duration", "1", "--rig",
             "udp://127.0.0.1:9", "--no-status", "--log", str(tmp_path / "r.csv")]
            if cmd == "hil" else
            ["rig", "record", "--rig", "udp://127.0.0.1:9", "--duration", "1",
             "--out", str(tmp_path / "d.csv"), "--log", str(tmp_path / "r.csv")])
    _exit_2_nothing_written(capsys, tmp_path, argv, "no rig server at udp://127.0.0.1:9")


def test_parquet_log_without_pyarrow_is_exit_2(tmp_path, pid_json, capsys, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_pyarrow(name, *a, **kw):
        if name == "pyarrow" or name.startswith("pyarrow."):
            raise ImportError("no pyarrow")
        return real_import(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_pyarrow)
    _exit_2_nothing_written(capsys, tmp_path, [
        "hil", "run", "--fast", "--controller", str(pid_json), "--duration", "1",
        "--no-status", "--log", str(tmp_path / "x.parquet")], "servotune[parquet]")


def test_existing_log_or_summary_needs_overwrite(tmp_path, pid_json, capsys):
    argv = ["hil", "run", "--fast", "--controller", str(pid_json), "--duration", "0.5",
            "--no-status", "--log", str(tmp_path / "r.csv")]
    assert main(argv) == 0
    capsys.readouterr()
    first = (tmp_path / "r.summary.json").read_text()
    _exit_2_nothing_written(capsys, tmp_path, argv, "--overwrite")
    assert (tmp_path / "r.summary.json").read_text() == first
    (tmp_path / "r.csv").unlink()  # a summary left alone still counts
    _exit_2_nothing_written(capsys, tmp_path, argv, "r.summary.json exists")
    assert main(argv + ["--overwrite"]) == 0
    rec = ["rig", "record", "--duration", "0.5", "--settle", "0", "--out",
           str(tmp_path / "d.csv"), "--log", str(tmp_path / "r.csv")]
    _exit_2_nothing_written(capsys, tmp_path, rec, "--overwrite")
