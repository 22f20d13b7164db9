"""``servotune workbench`` as a process: Ctrl-C stops it safely with the recording closed,
and the loop outlives its web process, which comes back at the same address."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from rig_helpers import children
from servotune.hil.log import read_log, read_summary

# a process start and most of a minute of CPU on a loaded machine
pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]
SRC = Path(__file__).resolve().parents[1] / "src"


def test_ctrl_c_closes_the_recording_and_the_loop_outlives_the_web_process(tmp_path):  # noqa: E501
    (tmp_path / "pid.json").write_text(json.dumps(
        {"type": "pid", "kp": 1.5, "ki": 4.7568, "kd": 0.0, "dt": 0.001, "umin": -5,
         "umax": 5}))
    (tmp_path / "safety.json").write_text(json.dumps({"max_missed": 1000000}))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(SRC), os.environ.get(
        "PYTHONPATH", "")]))
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys; from servotune.cli import main; sys.exit(main())",
         "workbench", "--rig", "virtual", "--controller", str(tmp_path / "pid.json"),
         "--dir", str(tmp_path), "--port", "0", "--safety", str(tmp_path / "safety.json")],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
        m = re.match(r"workbench: (http://127\.0\.0\.1:\d+)/\?token=(\S+)$", line.strip())
        assert m, line
        base, token = m.groups()
        req = urllib.request.Request(base + "/api/record", data=b'{"on": true}',
                                     headers={"Authorization": "Bearer " + token})
        name = json.loads(urllib.request.urlopen(req, timeout=10).read())["recording"]
        web = [p for p in children(proc.pid)
               if b"servotune.web.server" in Path(f"/proc/{p}/cmdline").read_bytes()]
        assert len(web) == 1
        os.kill(web[0], signal.SIGKILL)  # the web process dies: the loop goes on
        warning = proc.stderr.readline()
        assert "web process was killed by SIGKILL" in warning and "loop goes on" in warning
        assert "back at the same address" in proc.stderr.readline()  # restarted
        req = urllib.request.Request(base + "/api/state",
                                     headers={"Authorization": "Bearer " + token})
        st = json.loads(urllib.request.urlopen(req, timeout=10).read())
        assert st["recording"] == name and st["mode"] == "hold"
        assert proc.poll() is None
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, (out, err)
    assert "interrupt" in out
    log = read_log(tmp_path / name)
    summary = read_summary(tmp_path / name.replace(".csv", ".summary.json"))
    assert summary["samples"] == log["t"].size > 500  # ticks recorded after the web died
    assert log["v"][-1] == 5.0 and log["u"][-1] == 0.0  # the final safe-state write
    assert log["safe"][-1] == 1.0 and not log["safe"][:-1].any()
    assert np.all(np.diff(log["t"][:-1]) > 0)
