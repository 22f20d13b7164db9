"""The HIL loop over a real ``rig serve`` process: late is not lost (runs ride through the
stalls of a loaded machine, counting them), and a dead or stopped server still ends in
link_lost and the safe state within the configured link timeout."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from rig_helpers import LAST_LOG, start_server, stop, stop_and_stats
from servotune.controllers.pid import PID
from servotune.hil.rig.client import RigClient
from servotune.hil.runner import run, run_profile
from servotune.hil.safety import SafetyConfig

DT = 0.001
#: wider than the 50 ms default: a loaded two-core machine starves the server for tens of
#: ms at times, and these tests are about the fault after a real loss
LINK_TIMEOUT = 0.15


def _pid() -> PID:
    # the pneumatic thesis' Table 5.4 gains, valve deviation within the 0-10 V range
    return PID(1.5, 4.7568, 0.00062219, dt=DT, umin=-5, umax=5)


@pytest.fixture
def busy_loops():
    """Two CPU-bound processes beside the test (a loaded two-core machine)."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
            p.wait(10)


def _consecutive_runs(mode: str, n: int) -> None:
    """``n`` consecutive 3 s step runs against one ``rig serve`` process in ``mode``, all
    completed; the held-sample counts are printed."""
    proc, port = start_server("--seed", "0", quiet=False)
    held, gaps, late, taken = [], [], [], []
    try:
        for i in range(n):
            # the link policy is the default (link_timeout 50 ms); the overrun limit is
            # wide because on a shared two-core machine the busy loops (and whatever else
            # runs) starve this process for tens of ms: that is the clock's fault path,
            # tested with the clock, not the link's
            res = run_profile(_pid(), "step", duration=3.0, fast=False,
                              rig=f"udp://127.0.0.1:{port}?mode={mode}",
                              safety=SafetyConfig(max_missed=500))
            link = res.info["link"]
            if res.exit_reason != "completed":
                # the server's own account (its tick lateness) tells a stalled server
                # from a lost link
                stop_and_stats(proc)
                server = [x for x in LAST_LOG if "stopped:" in x]
                pytest.fail(f"run {i} ({mode}): {res.exit_reason} {res.fault}; link "
                            f"{link}; {server}")
            assert link["mode"] == mode and "samples held" in link["text"]
            held.append(link["held"] + link["late"])
            gaps.append(link["longest_gap"])
            late.append(link["server_late_max"])
            taken.append(link["late_taken"])
    finally:
        stop(proc)
    print(f"\n{mode}: held per run {held}\nlongest gap ms {np.round(1e3 * np.array(gaps), 1)}"
          f"\nserver tick late max ms {np.round(1e3 * np.array(late), 1)}"
          f"\nlate answers taken {taken}")


# two tests, not one of 25 runs: a wall-clock test retried once (the realtime marker)
# repeats only its own mode's runs
@pytest.mark.slow
@pytest.mark.realtime
def test_twenty_push_mode_runs_complete_next_to_two_busy_loops(busy_loops):
    _consecutive_runs("push", 20)


@pytest.mark.slow
@pytest.mark.realtime
def test_five_request_mode_runs_complete_next_to_two_busy_loops(busy_loops):
    _consecutive_runs("request", 5)


def _run_until_server_dies(port: int, mode: str, kill) -> tuple:
    """A constant-set-point run; ``kill()`` at 0.3 s. Returns (result, t_kill since the
    start, t_kill as perf_counter)."""
    marks = {}

    def at_300ms():
        marks["t"] = time.perf_counter()
        kill()

    timer = threading.Timer(0.3, at_300ms)
    t0 = time.perf_counter()
    timer.start()
    try:
        res = run(PID(1.0, 0.0, 0.0, dt=DT, umin=-5, umax=5),
                  f"udp://127.0.0.1:{port}?mode={mode}", np.full(3001, 5.0),
                  safety=SafetyConfig(max_missed=1000, link_timeout=LINK_TIMEOUT))
    finally:
        timer.cancel()
    t_abs = marks.get("t", t0 + 0.3)
    return res, t_abs - t0, t_abs


@pytest.mark.parametrize("mode", ["push", pytest.param("request", marks=pytest.mark.slow)])
def test_killed_server_ends_in_link_lost_within_the_link_timeout(mode):
    proc, port = start_server("--seed", "0")
    try:
        res, t_kill, _ = _run_until_server_dies(port, mode, proc.kill)
    finally:
        stop(proc)
    assert res.exit_reason == "fault" and res.fault.name == "link_lost", res.fault
    # the last good sample came before the kill; the fault follows within the link
    # timeout plus the backend's bridge and the ticks of a loaded machine
    good = np.flatnonzero(np.isfinite(res.y))
    assert res.t[good[-1]] <= t_kill + 0.02
    assert res.fault.time - res.t[good[-1]] < LINK_TIMEOUT + 0.05
    assert res.fault.time > 0.25


@pytest.mark.slow  # a rig server of its own, stopped for half a second
@pytest.mark.parametrize("mode", ["push", "request"])
def test_server_stopped_for_500_ms_ends_in_link_lost_and_the_safe_state(mode):
    proc, port = start_server("--seed", "0")
    try:
        res, _, t_stop = _run_until_server_dies(port, mode,
                                                lambda: os.kill(proc.pid, signal.SIGSTOP))
        time.sleep(max(0.0, t_stop + 0.5 - time.perf_counter()))  # stopped for 500 ms
        os.kill(proc.pid, signal.SIGCONT)
        assert res.exit_reason == "fault" and res.fault.name == "link_lost", res.fault
        good = np.flatnonzero(np.isfinite(res.y))
        assert res.fault.time - res.t[good[-1]] < LINK_TIMEOUT + 0.05
        # the run's last word was the safe centre, and the server (resumed) holds it:
        # its watchdog took over once the commands stopped
        time.sleep(0.1)
        with RigClient("127.0.0.1", port, timeout=1.0, role="observe") as c:
            r = c.read()
        assert r.watchdog and r.valve_volts == 5.0
    finally:
        stop(proc)


@pytest.mark.parametrize("argv, needle", [
    (["hil", "run", "--controller", "{pid}", "--link-timeout", "0"],
     "--link-timeout: expected a positive number"),
    (["hil", "run", "--controller", "{pid}", "--link-timeout", "nan"],
     "--link-timeout: expected a finite number"),
    (["rig", "record", "--rig", "udp://127.0.0.1:9", "--link-timeout", "-1", "--out", "{out}"],
     "link_timeout: expected a positive number"),
    (["workbench", "--controller", "{pid}", "--dir", "{dir}", "--link-timeout", "0"],
     "--link-timeout: expected a positive number"),
])
def test_link_timeout_options_reject_bad_values(tmp_path, capsys, argv, needle):
    from servotune.cli import main
    from servotune.controllers.base import save_controller

    pid = save_controller(_pid(), tmp_path / "pid.json")
    argv = [a.replace("{pid}", str(pid)).replace("{out}", str(tmp_path / "x.csv"))
            .replace("{dir}", str(tmp_path)) for a in argv]
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1


def test_hil_run_link_timeout_option_reaches_the_safety_config(tmp_path):
    from servotune.cli import main
    from servotune.controllers.base import save_controller

    pid = save_controller(_pid(), tmp_path / "pid.json")
    log = tmp_path / "run.csv"
    rc = main(["hil", "run", "--controller", str(pid), "--fast", "--duration", "0.2",
               "--link-timeout", "0.012", "--log", str(log)])
    import json

    summary = json.loads(log.with_name("run.summary.json").read_text())
    assert rc == 0 and summary["safety"]["link_timeout"] == 0.012
