"""The workbench end to end: a real loop (virtual rig, real time, 1 kHz), its web process,
the JSON API and the page in Debian's chromium (the ``browser`` fixture)."""

from __future__ import annotations

import json
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

from rig_helpers import children
from servotune.controllers.base import save_controller
from servotune.controllers.pid import PID
from servotune.hil.io import open_backend
from servotune.hil.log import read_log, table57_stats
from servotune.hil.safety import SafetyConfig

pytestmark = pytest.mark.timeout(120)

KP, KI = 1.5, 4.7568


@pytest.fixture(scope="module")
def wb(tmp_path_factory):
    from servotune.web.session import WorkbenchSession

    d = tmp_path_factory.mktemp("session")
    pid = PID(KP, KI, 0.0, dt=0.001, umin=-5, umax=5)
    save_controller(PID(3.0, KI, 0.0, dt=0.001, umin=-5, umax=5), d / "pid2.json")
    save_controller(PID(KP, KI, 0.0, dt=0.001, umin=-5, umax=5), d / "pid1.json")
    save_controller(PID(1.0, 1.0, 0.0, dt=0.002), d / "slow.json")
    (d / "high.csv").write_text("t,r\n0,5\n1,20\n")
    (d.parent / "outside.json").write_text((d / "pid2.json").read_text())
    io = open_backend("virtual", rate_hz=1000, position=0.05, seed=0)
    # a loaded 2-core machine misses deadlines in runs of more than 10, and a starved loop
    # may ring against the valve's rails, or (a stall of a few hundred ms with the valve
    # open, which the virtual rig integrates) run the piston to an end stop, where the
    # sensor stands still: count, don't stop (the safety layer has its tests). The soft
    # limits stay inside what the commands are validated against (set-points, profiles).
    safety = SafetyConfig(max_missed=10**6, rail_time=0, max_reversals=0, frozen_time=0,
                          y_min=-1.0, y_max=15.0)
    s = WorkbenchSession(pid, io, reference=5.0, rate_hz=1000, session_dir=d, port=0,
                         safety=safety,
                         engine_kw={"handle_signals": False})
    s.start_web()
    th = threading.Thread(target=s.run, daemon=True)
    th.start()
    deadline = time.monotonic() + 20
    while s.ring.written < 200 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert s.ring.written >= 200, "the loop did not start"
    yield s
    s.channel.put(s.eng.Stop())
    th.join(10)
    s.close()
    assert not th.is_alive()


def _base(s):
    return s.url.split("/?")[0]


def call(s, path, body=None, token="ok", headers=None, raw=None):
    """(status, JSON) of a request; token "ok" = the session's, None = none."""
    h = dict(headers or {})
    if token is not None:
        h["Authorization"] = "Bearer " + (s.token if token == "ok" else token)
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    req = urllib.request.Request(_base(s) + path, data=data, headers=h,
                                 method="POST" if data is not None else "GET")
    try:
        with urllib.request.urlopen(req, timeout=10) as f:
            return f.status, f.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def jcall(s, path, body=None, **kw):
    status, raw = call(s, path, body, **kw)
    return status, json.loads(raw)


def state(s):
    status, st = jcall(s, "/api/state")
    assert status == 200
    return st


def events(s):
    return [json.loads(x) for x in (s.session_dir / "events.jsonl").read_text().splitlines()]


# ------------------------------------------------------------------------- API, security

@pytest.mark.parametrize("path", ["/", "/static/app.js", "/static/uPlot.iife.js", "/api/state",
                                  "/api/recordings", "/ws"])
def test_every_request_needs_the_token(wb, path):
    assert call(wb, path, token=None)[0] == 401
    assert call(wb, path, token="wrong")[0] == 401
    status, _ = call(wb, path.replace("/ws", "/api/state"))
    assert status == 200


def test_commands_without_token_change_nothing(wb):
    before = state(wb)
    for path, body in [("/api/gains", {"kp": 9.0}), ("/api/estop", {}),
                       ("/api/setpoint", {"r": 7.0})]:
        status, reply = jcall(wb, path, body, token=None)
        assert status == 401 and not reply["ok"]
    after = state(wb)
    assert after["controller"] == before["controller"] and after["mode"] == before["mode"]
    assert after["r"] == before["r"]


def test_websocket_checks_origin(wb):
    import asyncio

    import aiohttp

    async def attempt(origin):
        async with aiohttp.ClientSession() as cs:
            try:
                async with cs.ws_connect(_base(wb) + "/ws?token=" + wb.token,
                                         headers={"Origin": origin}) as ws:
                    msg = await ws.receive(timeout=5)
                    return json.loads(msg.data)["type"]
            except aiohttp.WSServerHandshakeError as e:
                return e.status

    def run_apart(coro):
        # Playwright's sync API keeps an event loop running in this thread once a browser
        # test has run, and asyncio.run refuses to nest: the client gets a thread of its own
        out = []
        th = threading.Thread(target=lambda: out.append(asyncio.run(coro)))
        th.start()
        th.join(timeout=30)
        assert out, "the WebSocket attempt did not finish within 30 s"
        return out[0]

    assert run_apart(attempt("http://evil.example")) == 403
    assert run_apart(attempt(_base(wb))) == "hello"


BAD = [
    ("/api/gains", {"kp": -1.0}, "expected >= 0"),
    ("/api/gains", {"kp": 1e400}, "finite"),
    ("/api/gains", {"kq": 1.0}, "unknown field"),
    ("/api/gains", [1, 2], "JSON object"),
    ("/api/setpoint", {"r": 50.0}, "soft limits"),
    ("/api/setpoint", {"r": 5.0, "speed": 1}, "unknown field 'speed'"),
    ("/api/setpoint", {}, "missing field 'r'"),
    ("/api/profile", {"name": "zigzag"}, "expected one of"),
    ("/api/profile", {"name": "high.csv"}, "leaves the soft limits"),
    ("/api/profile", {"name": "step", "duration": 0}, "duration"),
    ("/api/profile", {"name": "../x.csv"}, "plain file name"),
    ("/api/controller", {"file": "../outside.json"}, "plain file name"),
    ("/api/controller", {"file": "/etc/passwd.json"}, "plain file name"),
    ("/api/controller", {"file": "missing.json"}, "not found"),
    ("/api/controller", {"file": "slow.json"}, "dt = 0.002"),
    ("/api/record", {"on": "yes"}, "true or false"),
    ("/api/record", {"on": False}, "not recording"),
    ("/api/estop", {"now": True}, "unknown field 'now'"),
    ("/api/stop", {"session": 1}, "true or false"),
]


@pytest.mark.parametrize("path, body, msg", BAD)
def test_bad_commands_are_400_and_change_nothing(wb, path, body, msg):
    before = state(wb)
    status, reply = jcall(wb, path, body)
    assert status == 400, reply
    assert msg in reply["error"] and "\n" not in reply["error"]
    after = state(wb)
    assert after["controller"] == before["controller"]
    assert after["mode"] == before["mode"] and after["recording"] == before["recording"]
    assert after["r"] == before["r"]


def test_malformed_and_oversized_bodies(wb):
    before = state(wb)
    status, reply = jcall(wb, "/api/gains", raw=b"{kp: 1")
    assert status == 400 and "not JSON" in reply["error"]
    status, reply = jcall(wb, "/api/gains", raw=json.dumps({"kp": 1.0, "pad": "x" * 70000})
                          .encode())
    assert status == 400 and "64 KB" in reply["error"]
    assert state(wb)["controller"] == before["controller"]


def test_scope_mode_refuses_workbench_commands_and_other_hosts_warn():
    from types import SimpleNamespace

    from servotune.web.session import LivePage

    page = LivePage(PID(KP, KI, 0.0, dt=0.001), rate_hz=1000, mode="scope", host="0.0.0.0",
                    port=0)
    try:
        with pytest.warns(UserWarning, match="reachable from other machines"):
            page.start_web()
        page.publisher.on_start(SimpleNamespace(safe_volts=5.0))  # a run has started
        page.url = page.url.replace("0.0.0.0", "127.0.0.1")
        status, reply = jcall(page, "/api/profile", {"name": "step"})
        assert status == 400 and "hil run --scope" in reply["error"]
        assert jcall(page, "/api/record", {"on": True})[0] == 400
        assert jcall(page, "/api/gains", {"kp": -1})[0] == 400
        assert jcall(page, "/api/state")[1]["session"] == "scope"
    finally:
        page.close()


# ------------------------------------------------------------------------- in the browser

@pytest.fixture(scope="module")
def page(wb, browser):
    p = browser.new_page()
    p.failed = []  # responses >= 400 and failed requests, for wait_page's message
    p.on("response", lambda r: r.status >= 400 and p.failed.append(f"{r.status} {r.url}"))
    p.on("requestfailed", lambda r: p.failed.append(f"failed {r.url}: {r.failure}"))
    yield p
    p.close()


_PAGE_STATE = """() => ({visibility: document.visibilityState, focus: document.hasFocus(),
  wb: window.__wb ? {frames: window.__wb.frames, redraws: window.__wb.redraws,
                     connected: window.__wb.connected, xrange: window.__wb.xrange} : null})"""


def wait_page(page, expression: str, timeout: float, wb=None) -> None:
    """``page.wait_for_function``; on a timeout, fail with what the page was doing (and
    the session's ``/api/state`` when ``wb`` is given)."""
    from playwright.sync_api import TimeoutError as PageTimeout

    try:
        page.wait_for_function(expression, timeout=timeout)
    except PageTimeout:
        state = page.evaluate(_PAGE_STATE)
        failed = getattr(page, "failed", [])[-10:]
        loop = jcall(wb, "/api/state")[1] if wb is not None else None
        pytest.fail(f"the page did not reach {expression!r} in {timeout / 1000:g} s: {state}; "
                    f"failed requests: {failed}; session state: {loop}")


def test_page_refuses_without_token(wb, browser):
    p = browser.new_page()
    try:
        resp = p.goto(_base(wb) + "/")
        assert resp.status == 401
        assert "token" in p.content()
    finally:
        p.close()


def test_page_loads_and_frames_redraw_the_plot(wb, page):
    resp = page.goto(wb.url)
    page.bring_to_front()
    assert resp.status == 200
    wait_page(page, "window.__wb && window.__wb.frames > 10 && window.__wb.redraws > 3", 20000,
              wb)
    r1 = page.evaluate("window.__wb.redraws")
    page.wait_for_function(f"window.__wb.redraws > {r1 + 3}", timeout=10000)
    assert page.locator("canvas").count() >= 3  # uPlot's canvases
    assert page.evaluate("window.__wb.lastFrame.last_k") > 0
    assert page.evaluate("window.__wb.fps") == 25


def test_fps_parameter_caps_the_redraws_not_the_frames(wb, browser):
    p = browser.new_page()
    try:
        p.goto(wb.url + "&fps=4")
        p.wait_for_function("window.__wb && window.__wb.redraws > 1", timeout=20000)
        assert p.evaluate("window.__wb.fps") == 4
        f0, r0 = p.evaluate("[window.__wb.frames, window.__wb.redraws]")
        time.sleep(2.0)
        f1, r1 = p.evaluate("[window.__wb.frames, window.__wb.redraws]")
        # frames keep coming at 25 a second (20 or more in 2 s even on a loaded machine);
        # the plot is drawn at most 4 times a second, and still at least once
        assert f1 - f0 >= 20
        assert 1 <= r1 - r0 <= 9
    finally:
        p.close()


def _record_on(page):
    page.click("#rec-toggle")
    page.wait_for_function("window.__wb.state && window.__wb.state.recording", timeout=10000)


def _record_off(page):
    page.click("#rec-toggle")
    page.wait_for_function("window.__wb.state && !window.__wb.state.recording", timeout=10000)


def _kp_fit(log, lo, hi, ki=KI, dt=1e-3):
    """Least-squares kp from du_k = kp de_k + ki dt e_k (kd = 0, no saturation)."""
    k = np.rint(log["t"] / dt).astype(int)
    e = log["r"] - log["y"]
    du, de = np.diff(log["u"]), np.diff(e)
    kk = k[1:]
    sel = (kk >= lo) & (kk < hi) & (np.diff(k) == 1) & (np.abs(log["u"][1:]) < 4.9) & \
        (np.diff(log["r"]) == 0) & (np.abs(de) > 0)
    assert sel.sum() > 20
    rhs = du[sel] - ki * dt * e[1:][sel]
    return float(np.dot(de[sel], rhs) / np.dot(de[sel], de[sel]))


def test_gain_typed_in_the_page_reaches_the_controller(wb, page):
    page.goto(wb.url)
    page.wait_for_selector("#gain-kp", timeout=10000)
    _record_on(page)
    assert jcall(wb, "/api/setpoint", {"r": 6.0})[0] == 200
    time.sleep(0.4)
    page.fill("#gain-kp", "2.5")
    page.click("#apply-gains")
    page.wait_for_function("window.__wb.state && window.__wb.state.controller.kp === 2.5",
                           timeout=10000)
    time.sleep(0.4)
    _record_off(page)
    assert state(wb)["controller"]["kp"] == 2.5
    ev = [e for e in events(wb) if e["command"] == "gains" and e["error"] is None][-1]
    # applied at the first tick executed after it reached the engine's channel (a loaded
    # machine may skip deadlines: those are not executed ticks); web server -> loop within
    # a wide margin here, measured in bench/bench_workbench.py
    assert ev["body"] == {"kp": 2.5} and ev["ticks_between_queued"] <= 1
    assert ev["applied_at"] - ev["arrived_tick"] <= 1000
    rec = state(wb)  # the logged response: du = kp de + ki dt e with the new kp from then on
    name = [e for e in events(wb) if e["command"] == "record"][-1]
    log = read_log(sorted(wb.session_dir.glob("rec-*.csv"))[-1])
    k_apply = ev["applied_at"]
    assert _kp_fit(log, 0, k_apply) == pytest.approx(KP, abs=1e-6)
    assert _kp_fit(log, k_apply, 10**9) == pytest.approx(2.5, abs=1e-6)
    assert rec and name
    assert jcall(wb, "/api/gains", {"kp": KP})[0] == 200


def test_recording_is_listed_and_is_a_valid_log(wb, page):
    page.goto(wb.url)
    page.wait_for_selector("#rec-toggle", timeout=10000)
    _record_on(page)
    time.sleep(0.5)
    _record_off(page)
    page.wait_for_function("document.querySelectorAll('#recordings tbody tr').length > 0",
                           timeout=10000)
    st, listing = jcall(wb, "/api/recordings")
    newest = listing["recordings"][0]
    assert page.locator("#recordings tbody tr").first.locator("a").inner_text() == newest["log"]
    log = read_log(wb.session_dir / newest["log"])
    assert log["t"].size == newest["samples"] > 100
    assert np.all(np.diff(np.rint(log["t"] * 1000)) >= 1)
    ref = table57_stats(log["y"])  # the listed Table 5.7 figures, recomputed from the file
    for key in ("min", "max", "mean", "std"):
        assert newest["tracking"]["y"][key] == pytest.approx(ref[key], rel=1e-9, abs=1e-12)
    ref_e = table57_stats(np.abs(log["r"] - log["y"]))
    assert newest["tracking"]["abs_e"]["mean"] == pytest.approx(ref_e["mean"], rel=1e-9)
    status, body = call(wb, "/recordings/" + newest["log"])
    assert status == 200 and body == (wb.session_dir / newest["log"]).read_bytes()
    assert call(wb, "/recordings/" + newest["log"], token=None)[0] == 401
    assert call(wb, "/recordings/..%2Fevents.jsonl")[0] == 404


def test_estop_drives_the_valve_safe_within_one_period(wb, page):
    page.goto(wb.url)
    page.wait_for_selector("#estop", timeout=10000)
    assert jcall(wb, "/api/setpoint", {"r": 5.5})[0] == 200
    _record_on(page)
    time.sleep(0.3)
    page.click("#estop")
    page.wait_for_function("window.__wb.state && window.__wb.state.mode === 'estop'",
                           timeout=10000)
    # latched: a set-point does not release it
    assert jcall(wb, "/api/setpoint", {"r": 6.0})[0] == 200
    # at least 150 executed ticks after the E-stop before the recording stops (a loaded
    # machine executes far fewer than a thousand a second, so a fixed sleep is not enough)
    st = state(wb)
    done0, deadline = st["ticks"] - st["missed"], time.monotonic() + 20
    while True:
        st = state(wb)
        assert st["mode"] == "estop"
        if st["ticks"] - st["missed"] >= done0 + 150:
            break
        assert time.monotonic() < deadline, "the loop executed under 150 ticks in 20 s"
        time.sleep(0.05)
    _record_off(page)
    ev = [e for e in events(wb) if e["command"] == "estop" and e["error"] is None][-1]
    assert ev["ticks_between_queued"] <= 1 and ev["applied_at"] - ev["arrived_tick"] <= 1000
    log = read_log(sorted(wb.session_dir.glob("rec-*.csv"))[-1])
    k = np.rint(log["t"] * 1000).astype(int)
    after = k >= ev["applied_at"]
    assert after.sum() > 100 and np.all(log["v"][after] == 5.0)
    assert np.all(log["estop"][after] == 1.0)
    assert np.any(log["v"][~after] != 5.0)
    page.click("#reset")
    page.wait_for_function("window.__wb.state && window.__wb.state.mode === 'hold'",
                           timeout=10000)


def _swap_while_moving(wb, page):
    """Swap to pid2.json from the page while the piston moves; the log around the swap."""
    assert jcall(wb, "/api/reset", {})[0] == 200  # whatever an earlier test left latched
    _record_on(page)
    name = page.evaluate("window.__wb.state.recording")
    page.select_option("#ctrl-file", "pid2.json")
    # swap while the piston moves along the speed profile, so the error and u are far from
    # zero (a swap at rest would be bumpless trivially); polled, not slept
    assert jcall(wb, "/api/profile", {"name": "speed", "duration": 6})[0] == 200
    # past the start of the profile (a loop starved by a loaded machine saturates there for
    # a moment and settles again), then a steady |u|: three polls in a row
    time.sleep(0.5)
    deadline, steady = time.monotonic() + 10, 0
    while steady < 3:
        assert time.monotonic() < deadline, "the piston never moved under the speed profile"
        steady = steady + 1 if abs(state(wb)["u"]) >= 0.15 else 0
        # 20 ms: faster polling spends this client's request budget (50 a second, bursts
        # of 200) and can leave the next test's page load with 429 answers
        time.sleep(0.02)

    def swaps():
        return [e for e in events(wb) if e["command"] == "controller" and e["error"] is None]

    n_before = len(swaps())
    page.click("#ctrl-load")
    # this click's own swap, from the events log (the page's state may still show the kp
    # of an earlier attempt's swap for one refresh)
    deadline = time.monotonic() + 20
    while len(swaps()) == n_before:
        assert time.monotonic() < deadline, "the swap was not applied"
        time.sleep(0.02)
    ev = swaps()[n_before]
    assert ev["body"]["file"] == "pid2.json", ev
    page.wait_for_function("window.__wb.state && window.__wb.state.controller.kp === 3.0",
                           timeout=10000)
    time.sleep(0.2)
    _record_off(page)
    assert jcall(wb, "/api/stop", {})[0] == 200  # hold: later tests see no profile running
    log = read_log(wb.session_dir / name)
    k = np.rint(log["t"] * 1000).astype(int)
    return log, int(np.flatnonzero(k == ev["applied_at"])[0])


def test_controller_swap_is_bumpless(wb, page):
    page.goto(wb.url)
    page.wait_for_function("document.querySelectorAll('#ctrl-file option').length >= 2",
                           timeout=10000)
    for _attempt in range(3):
        log, i = _swap_while_moving(wb, page)
        if abs(log["u"][i - 1]) > 0.05:
            break
        # a slow machine let the move end before the click arrived: swap back, try again
        back = jcall(wb, "/api/controller", {"file": "pid1.json"})
        assert back[0] == 200, (back, state(wb)["fault"])
    else:
        pytest.fail("three swaps all landed with the piston at rest (u ~ 0): not a test")
    e = log["r"] - log["y"]
    step = abs(log["u"][i] - log["u"][i - 1])
    # no step beyond the new controller's own action on the change of the error: bumpless
    # takeover makes the first step kp de + ki dt de (de is large when a loaded machine
    # skipped ticks of the moving reference in between)
    bound = (3.0 + KI * 1e-3) * abs(e[i] - e[i - 1]) + KI * 1e-3 * abs(e[i]) + 1e-9
    assert step <= bound, (step, bound)


def test_trigger_zoom_and_pause(wb, page):
    page.goto(wb.url)
    # a page behind another tab gets no animation frames, so it draws nothing (a second
    # page opened and closed by an earlier test can leave this one behind)
    page.bring_to_front()
    # a loaded machine takes a while to load the page and open its WebSocket
    wait_page(page, "window.__wb.frames > 5 && window.__wb.xrange", 30000, wb)
    page.fill("#window", "1")
    page.dispatch_event("#window", "change")
    page.wait_for_function("Math.abs(window.__wb.xrange[1] - window.__wb.xrange[0] - 1) < 1e-9",
                           timeout=10000)
    # single shot: armed, a reference change, the window freezes around it
    page.click("#trigger")
    time.sleep(0.2)
    assert jcall(wb, "/api/setpoint", {"r": 5.2})[0] == 200
    page.wait_for_function("window.__wb.paused === true", timeout=10000)
    text = page.inner_text("#trigstate")
    assert text.startswith("triggered at t = ")
    t_trig = float(text.split("=")[1].split()[0])
    lo, hi = page.evaluate("window.__wb.xrange")
    assert lo == pytest.approx(t_trig - 0.2) and hi == pytest.approx(t_trig + 0.8)
    # the reference change is inside the frozen window, at 20 % of its width
    k_set = [e for e in events(wb) if e["command"] == "setpoint"][-1]["applied_at"]
    assert abs(t_trig - k_set / 1000) < 0.06
    page.click("#live")
    page.wait_for_function("window.__wb.paused === false", timeout=5000)
    # drag across the position plot: zoom into that span and pause
    box = page.locator("#plot-pos .u-over").bounding_box()
    y = box["y"] + box["height"] / 2
    page.mouse.move(box["x"] + 0.3 * box["width"], y)
    page.mouse.down()
    page.mouse.move(box["x"] + 0.6 * box["width"], y, steps=5)
    page.mouse.up()
    page.wait_for_function("window.__wb.paused === true", timeout=5000)
    span = page.evaluate("window.__wb.plots[0].scales.x.max - window.__wb.plots[0].scales.x.min")
    assert span == pytest.approx(0.3, abs=0.05)
    page.click("#live")


def test_bridge_restarts_a_web_process_that_died_while_its_socket_stayed_open(
        monkeypatch, capsys):
    """A web process that dies while another process holds its end of the socket sends no
    EOF; the watcher still notices the exit, names the signal and the page comes back."""
    import os
    import signal
    import subprocess
    import sys

    from servotune.web import session as S

    real_popen = subprocess.Popen
    keeper = "import os, subprocess, sys; fd = int(sys.argv[1]); " \
        "subprocess.Popen(['sleep', '60'], pass_fds=(fd,)); " \
        "os.execv(sys.executable, [sys.executable, '-m', 'servotune.web.server', '--fd', " \
        "str(fd)])"
    spawned = []

    def popen(argv, **kw):  # the first web process leaves a sleeper holding its socket
        if not spawned:
            argv = [sys.executable, "-c", keeper, argv[-1]]
        p = real_popen(argv, **kw)
        spawned.append(p)
        return p

    monkeypatch.setattr(S.subprocess, "Popen", popen)
    page = S.LivePage(PID(KP, KI, 0.0, dt=0.001), rate_hz=1000, mode="scope", port=0)
    sleepers = []
    try:
        page.start_web()
        first = spawned[0]
        sleepers = [p for p in children(first.pid)
                    if b"sleep" in open(f"/proc/{p}/cmdline", "rb").read()]
        assert len(sleepers) == 1
        os.kill(first.pid, signal.SIGKILL)
        deadline = time.monotonic() + 30
        while (len(spawned) < 2 or page.proc is first) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(spawned) == 2 and page.proc is spawned[1]
        assert first.wait(5) == -signal.SIGKILL
        err = capsys.readouterr().err
        assert "the web process was killed by SIGKILL; the loop goes on" in err
        deadline = time.monotonic() + 30
        while "back at the same address" not in err and time.monotonic() < deadline:
            time.sleep(0.05)
            err += capsys.readouterr().err
        assert "back at the same address" in err
        assert jcall(page, "/api/state")[1]["session"] == "scope"  # the same URL answers
    finally:
        page.close()
        for pid in sleepers:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def test_exit_text_names_codes_and_signals():
    from servotune.web.session import _exit_text

    assert _exit_text(0) == "exited (code 0)"
    assert _exit_text(3) == "exited (code 3)"
    assert _exit_text(-9) == "was killed by SIGKILL"
    assert _exit_text(-15) == "was killed by SIGTERM"
    assert _exit_text(None) == "ended"
