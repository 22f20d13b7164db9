"""`servotune hil run` / `hil compare`: end to end on the virtual rig, user errors, signals."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from servotune.cli import main
from servotune.hil.log import read_log
from servotune.hil.runner import read_log_columns


@pytest.fixture
def pid_json(seed_pid_json):
    return seed_pid_json


def _one_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1, err
    return lines[0]


def test_hil_run_fast_writes_log_summary_and_rls_model(tmp_path, pid_json, capsys):
    log = tmp_path / "run.csv"
    rc = main(["hil", "run", "--rig", "virtual", "--fast", "--controller", str(pid_json),
               "--profile", "speed", "--duration", "3", "--disturbance", "step:0.5@2",
               "--ident", "4,4", "--log", str(log), "--no-status", "--seed", "2",
               "--compare-plant", "virtual"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "HIL run: completed" in out and "Table 5.7" in out
    assert "agreement: max |y_run - y_sim| = 0," in out  # lockstep run = simulation
    cols = read_log(log)
    # 3001 ticks, then the final safe-state write (marked in the "safe" column)
    assert cols["t"].size == 3002 and cols["t"][-2] == pytest.approx(3.0)
    assert cols["safe"][-1] == 1 and cols["v"][-1] == 5.0 and not cols["safe"][:-1].any()
    cols = {k: v[:-1] for k, v in cols.items()}
    assert np.all(cols["d"][cols["t"] >= 2.0] == 0.5)
    s = json.loads((tmp_path / "run.summary.json").read_text())
    assert s["exit_code"] == 0 and s["profile"] == "speed" and s["rig_seed"] == 2
    assert s["controller"]["type"] == "pid" and s["disturbance"] == "step:0.5@2"
    for k in ("min", "max", "mean", "std"):
        assert k in s["tracking"]["y"] and k in s["tracking"]["abs_e"]
    assert (tmp_path / "run.rls.json").is_file()
    # the speed profile (1 -> 7 cm) is tracked
    assert abs(cols["y"][-1] - 7.0) < 0.3

    rc = main(["hil", "compare", str(log), "--controller", str(pid_json)])
    out = capsys.readouterr().out
    assert rc == 0 and "rms = 0" in out and "simulation" in out


@pytest.mark.realtime
def test_hil_run_realtime_short_with_status_and_parquet(tmp_path, pid_json, capsys):
    log = tmp_path / "rt.parquet"
    rc = main(["hil", "run", "--controller", str(pid_json), "--profile", "step",
               "--duration", "0.6", "--log", str(log), "--status", "--realtime", "--plot",
               str(tmp_path / "rt.png")])
    cap = capsys.readouterr()
    assert rc in (0, 3), cap.err  # 3 only if an overloaded machine trips the overrun path
    assert "t " in cap.err and " us" in cap.err  # live status lines
    assert read_log(log)["t"].size > 0
    assert (tmp_path / "rt.png").stat().st_size > 0
    rt = json.loads((tmp_path / "rt.summary.json").read_text())["realtime"]
    # granted (root) or refused with a warning (unprivileged CI); either way it ran
    assert rt["requested"] and (rt["sched_fifo"] or "SCHED_FIFO" in " ".join(rt["warnings"]))
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


@pytest.mark.parametrize("argv,needle", [
    (["hil", "run", "--controller", "nope.json"], "controller file not found"),
    (["hil", "run", "--controller", "{pid}", "--rig", "serial:x"], "rig:"),
    (["hil", "run", "--controller", "{pid}", "--rig", "udp://127.0.0.1:9", "--fast"],
     "--fast"),
    (["hil", "run", "--controller", "{pid}", "--duration", "-1"], "--duration"),
    (["hil", "run", "--controller", "{pid}", "--profile", "zigzag"], "invalid choice"),
    (["hil", "run", "--controller", "{pid}", "--fast", "--disturbance", "kick"],
     "disturbance"),
    (["hil", "run", "--controller", "{pid}", "--fast", "--ident", "4"], "--ident"),
    (["hil", "run", "--controller", "{pid}", "--rate", "500"], "rate_hz"),
    (["hil", "run", "--controller", "{pid}", "--safety", "missing.json"], "safety file"),
    (["hil", "compare", "missing.csv", "--controller", "{pid}"], "log file not found"),
])
def test_user_errors_are_one_line_exit_2(argv, needle, pid_json, capsys):
    argv = [a.replace("{pid}", str(pid_json)) for a in argv]
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2
    assert needle in _one_line(err)


def test_bad_safety_json_and_bad_log(tmp_path, pid_json, capsys):
    bad = tmp_path / "s.json"
    bad.write_text("{not json")
    assert main(["hil", "run", "--controller", str(pid_json), "--safety", str(bad)]) == 2
    assert "malformed JSON" in _one_line(capsys.readouterr().err)
    bad.write_text(json.dumps({"y_max": 3, "y_min": 4}))
    assert main(["hil", "run", "--controller", str(pid_json), "--safety", str(bad)]) == 2
    assert "y_max" in _one_line(capsys.readouterr().err)
    log = tmp_path / "l.csv"
    log.write_text("t,y\n0,1\n0.001,2\n")
    assert main(["hil", "compare", str(log), "--controller", str(pid_json)]) == 2
    assert "missing columns" in _one_line(capsys.readouterr().err)


def test_safety_fault_exit_code_3(tmp_path, pid_json, capsys):
    cfg = tmp_path / "safety.json"
    cfg.write_text(json.dumps({"y_max": 6.5}))  # the speed profile goes to 7 cm
    rc = main(["hil", "run", "--fast", "--controller", str(pid_json), "--profile", "speed",
               "--duration", "3", "--safety", str(cfg), "--log", str(tmp_path / "f.csv"),
               "--no-status"])
    cap = capsys.readouterr()
    assert rc == 3
    assert "soft_limit" in cap.err and "stopped" in cap.err
    s = json.loads((tmp_path / "f.summary.json").read_text())
    assert s["fault"]["name"] == "soft_limit" and s["exit_code"] == 3


def test_sigint_to_a_running_process_goes_safe_and_writes_summary(tmp_path, pid_json):
    log = tmp_path / "sig.csv"
    relaxed = tmp_path / "relaxed.json"  # a loaded CI machine must not trip the overrun path
    relaxed.write_text(json.dumps({"max_missed": 10**6}))
    proc = subprocess.Popen(
        [sys.executable, "-m", "servotune.cli", "hil", "run", "--controller", str(pid_json),
         "--profile", "step", "--duration", "30", "--log", str(log), "--no-status",
         "--safety", str(relaxed)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.time() + 60
    while not log.exists() or log.stat().st_size < 2000:  # a few chunks in
        assert proc.poll() is None, proc.stderr.read()
        assert time.time() < deadline
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "interrupt" in err
    s = json.loads((tmp_path / "sig.summary.json").read_text())
    assert s["exit_reason"] == "interrupt" and s["fault"]["name"] == "interrupt"
    assert read_log(log)["t"].size == s["samples"] + 1  # + the safe-state row


def test_hil_run_on_an_ni_card_through_a_fake_task(tmp_path, pid_json, capsys, monkeypatch):
    """`--rig nidaqmx:...` end to end with nidaqmx.Task replaced by a fake card whose AI
    reads a potentiometer that follows the valve (no NI hardware on this machine)."""
    import nidaqmx

    class Chans:
        def __init__(self, task):
            self.task = task

        def add_ai_voltage_chan(self, chan, **kw):
            self.task.chans.append(chan)

        add_ao_voltage_chan = add_ai_voltage_chan

    class Timing:
        def cfg_samp_clk_timing(self, rate, **kw):
            raise RuntimeError("no HW-timed single point on this fake")

    volts = [5.0]  # 5 V on the potentiometer = 4 cm with the calibration below
    writes = []

    class FakeTask:
        def __init__(self, name=""):
            self.chans = []
            self.ai_channels = self.ao_channels = Chans(self)
            self.timing = Timing()

        def start(self):
            pass

        def stop(self):
            pass

        def close(self):
            pass

        def read(self, timeout=10.0):
            return volts[0]

        def write(self, v):
            writes.append(v)
            volts[0] += 0.001 * (v - 5.0)

    monkeypatch.setattr(nidaqmx, "Task", FakeTask)
    cfg = tmp_path / "s.json"
    cfg.write_text(json.dumps({"frozen_time": 0.0, "max_missed": 10**6}))
    rc = main(["hil", "run", "--rig", "nidaqmx:Dev1/ai0,Dev1/ao0", "--controller",
               str(pid_json), "--profile", "step", "--duration", "0.3", "--calibration",
               "1.0,-1.0,0,10", "--safety", str(cfg), "--log", str(tmp_path / "ni.csv"),
               "--no-status"])
    assert rc == 0, capsys.readouterr()
    cols = read_log(tmp_path / "ni.csv")
    assert cols["y"][0] == pytest.approx(4.0)  # 5 V * 1.0 - 1.0
    assert writes[0] == 5.0 and writes[-1] == 5.0  # centred first and last
    assert all(0.0 <= w <= 10.0 for w in writes)


@pytest.mark.parametrize("cal", ["1", "0,1", "a,b", "1,0,5,2"])
def test_bad_calibration_is_a_user_error(cal, pid_json, capsys):
    rc = main(["hil", "run", "--rig", "nidaqmx:Dev1/ai0,Dev1/ao0", "--controller",
               str(pid_json), "--calibration", cal])
    assert rc == 2 and "--calibration" in _one_line(capsys.readouterr().err)
    rc = main(["hil", "run", "--controller", str(pid_json), "--calibration", "1,0"])
    assert rc == 2 and "virtual rig" in _one_line(capsys.readouterr().err)


def test_realtime_refused_is_a_one_line_warning(tmp_path, pid_json, capsys, monkeypatch):
    def refuse(*a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    rc = main(["hil", "run", "--fast", "--controller", str(pid_json), "--duration", "0.2",
               "--realtime", "--log", str(tmp_path / "w.csv"), "--no-status"])
    err = capsys.readouterr().err
    assert rc == 0
    lines = [ln for ln in err.splitlines() if "SCHED_FIFO" in ln]
    assert len(lines) == 1 and lines[0].startswith("servotune: warning: --realtime:")


def test_reference_from_a_csv_file(tmp_path, pid_json, capsys):
    t = np.arange(0, 1.0001, 0.01)
    r = 5.0 + 0.5 * (t >= 0.3)
    ref = tmp_path / "ref.csv"
    ref.write_text("t,r\n" + "".join(f"{a},{b}\n" for a, b in zip(t, r, strict=True)))
    rc = main(["hil", "run", "--fast", "--controller", str(pid_json), "--reference", str(ref),
               "--log", str(tmp_path / "ref_run.csv"), "--no-status"])
    assert rc == 0, capsys.readouterr().err
    cols = read_log_columns(tmp_path / "ref_run.csv")  # the ticks, not the safe-state row
    assert cols["t"].size == 1001  # interpolated onto the 1 kHz grid, duration from the file
    np.testing.assert_allclose(cols["r"], np.interp(cols["t"], t, r))
    s = json.loads((tmp_path / "ref_run.summary.json").read_text())
    assert s["reference_file"] == str(ref) and s["profile"] is None
    bad = tmp_path / "bad.csv"
    bad.write_text("time,pos\n0,1\n1,2\n")
    assert main(["hil", "run", "--fast", "--controller", str(pid_json), "--reference",
                 str(bad)]) == 2
    assert "columns t and r" in _one_line(capsys.readouterr().err)


def test_bad_output_paths_and_numbers_fail_before_the_run(tmp_path, pid_json, capsys):
    f = tmp_path / "f"
    f.write_text("x")
    log = str(tmp_path / "run.csv")
    safety = tmp_path / "s.json"
    safety.write_text("[1, 2]")
    cases = [
        (["--log", str(f / "run.csv")], "--log: cannot write"),
        (["--log", str(tmp_path)], "--log: " + str(tmp_path) + " is a directory"),
        (["--log", log, "--plot", str(tmp_path / "fig.txt")], "--plot: expected a figure"),
        (["--log", log, "--plot", str(f / "fig.png")], "--plot: cannot write"),
        (["--log", log, "--rate", "nan"], "--rate: expected a finite number"),
        (["--log", log, "--duration", "nan"], "--duration: expected a finite number"),
        (["--log", log, "--seed", "-1"], "--seed: expected an integer >= 0"),
        (["--log", log, "--safety", str(safety)], "safety: expected a JSON object"),
    ]
    for argv, needle in cases:
        rc = main(["hil", "run", "--controller", str(pid_json), "--fast", "--no-status",
                   *argv])
        assert rc == 2, argv
        assert needle in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "run.csv").exists()
    log_file = tmp_path / "l.csv"
    log_file.write_text("t,r,y,u\n0,1,0,5\n0.001,1,0,5\n")
    for argv, needle in ((["--seed", "-1"], "--seed: expected an integer >= 0"),
                         (["--plot", str(f / "c.png")], "--plot: cannot write")):
        rc = main(["hil", "compare", str(log_file), "--controller", str(pid_json), *argv])
        assert rc == 2 and needle in _one_line(capsys.readouterr().err)


def test_compare_directory_instead_of_log(tmp_path, pid_json, capsys):
    assert main(["hil", "compare", str(tmp_path), "--controller", str(pid_json)]) == 2
    assert f"log file: {tmp_path} is a directory" in _one_line(capsys.readouterr().err)


def test_reference_time_must_increase_and_controller_must_be_siso(tmp_path, pid_json, capsys):
    ref = tmp_path / "ref.csv"
    ref.write_text("t,r\n0,1\n0.5,2\n0.2,3\n1,3\n")
    rc = main(["hil", "run", "--controller", str(pid_json), "--fast", "--no-status",
               "--reference", str(ref), "--log", str(tmp_path / "run.csv")])
    assert rc == 2
    assert "--reference: column t must increase, got t = 0.5 then 0.2" in \
        _one_line(capsys.readouterr().err)
    k = tmp_path / "k.json"
    k.write_text(json.dumps({"type": "lti", "domain": "discrete", "dt": 0.001,
                             "A": [[0.5]], "B": [[1.0]], "C": [[1.0], [2.0]],
                             "D": [[0.0], [0.0]]}))
    rc = main(["hil", "run", "--controller", str(k), "--fast", "--no-status",
               "--duration", "0.1", "--log", str(tmp_path / "run.csv")])
    assert rc == 2
    assert "has 2 outputs; the rig has one valve" in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "run.csv").exists()


def test_disturbance_after_the_end_of_the_run(tmp_path, pid_json, capsys):
    rc = main(["hil", "run", "--controller", str(pid_json), "--fast", "--no-status",
               "--duration", "0.2", "--disturbance", "step:1@5",
               "--log", str(tmp_path / "run.csv")])
    assert rc == 2
    assert "disturbance: T = 5 s is after the end of the run" in \
        _one_line(capsys.readouterr().err)


def test_negative_gains_are_refused_before_the_run(tmp_path, capsys):
    pid = tmp_path / "pid.json"
    pid.write_text(json.dumps({"type": "pid", "kp": -1.0, "ki": 0.0, "kd": 0.0, "dt": 0.001}))
    cas = tmp_path / "cas.json"
    cas.write_text(json.dumps({"type": "cascade", "dt": 0.001,
                               "outer": {"kp": 10.0}, "inner": {"kp": 0.5, "ki": -2.0}}))
    for path, needle in ((pid, "kp = -1; expected >= 0"), (cas, "inner ki = -2; expected >= 0")):
        rc = main(["hil", "run", "--controller", str(path), "--fast", "--no-status",
                   "--duration", "0.1", "--log", str(tmp_path / "run.csv")])
        assert rc == 2
        assert needle in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "run.csv").exists()


def test_compare_with_a_multi_output_controller(tmp_path, capsys):
    k = tmp_path / "k.json"
    k.write_text(json.dumps({"type": "lti", "domain": "discrete", "dt": 0.001,
                             "A": [[0.5]], "B": [[1.0]], "C": [[1.0], [2.0]],
                             "D": [[0.0], [0.0]]}))
    log = tmp_path / "l.csv"
    log.write_text("t,r,y,u\n0,1,0,5\n0.001,1,0,5\n")
    assert main(["hil", "compare", str(log), "--controller", str(k)]) == 2
    assert "has 2 outputs; the rig has one valve" in _one_line(capsys.readouterr().err)


def test_compare_binary_log(tmp_path, pid_json, capsys):
    p = tmp_path / "bin.csv"
    p.write_bytes(b"\x7fELF\x02\x01\x01\x00\xf0\x9f\xff\xfe" * 20)
    assert main(["hil", "compare", str(p), "--controller", str(pid_json)]) == 2
    assert "not a text (CSV) log file" in _one_line(capsys.readouterr().err)
