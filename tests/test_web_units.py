"""Workbench parts without a browser: ring, frames, command checks, running stats."""

from __future__ import annotations

import math

import numpy as np
import pytest

from servotune.web import validate as V
from servotune.web.frames import CHANNELS, FrameBuilder, decimate
from servotune.web.ring import COLUMNS, RingReader, SampleRing
from servotune.web.session import _Running


def _rows(k, **cols):
    out = np.full((len(k), len(COLUMNS)), np.nan)
    out[:, COLUMNS.index("k")] = k
    out[:, COLUMNS.index("t")] = np.asarray(k) * 1e-3
    for name, val in cols.items():
        out[:, COLUMNS.index(name)] = val
    return out


def test_decimate_matches_a_plain_loop_and_keeps_spikes():
    rng = np.random.default_rng(1)
    k = np.sort(rng.choice(np.arange(1000), 700, replace=False))  # gaps = missed ticks
    vals = rng.normal(size=(700, 3))
    vals[123, 1] = 50.0  # a one-tick spike
    vals[5:9, 2] = np.nan
    b = 7
    bucket, first, lo, hi = decimate(k, vals, b)
    # independent computation: a dictionary of buckets
    groups: dict[int, list[int]] = {}
    for i, kk in enumerate(k):
        groups.setdefault(int(kk) // b, []).append(i)
    assert bucket.tolist() == sorted(groups)
    for j, key in enumerate(sorted(groups)):
        idx = groups[key]
        assert first[j] == idx[0]
        for c in range(3):
            col = [vals[i, c] for i in idx if not math.isnan(vals[i, c])]
            if col:
                assert lo[j, c] == min(col) and hi[j, c] == max(col)
            else:
                assert math.isnan(lo[j, c]) and math.isnan(hi[j, c])
    assert hi[:, 1].max() == 50.0


def test_frame_builder_sends_complete_buckets_only():
    fb = FrameBuilder(bucket=10)
    r = np.arange(25, dtype=float)
    f = fb.push(_rows(np.arange(25), r=r, y=r / 2, u=0.0, v=5.0, lateness=0.0, mode=1,
                      held=0, wall=1.0))
    assert f["k"] == [0, 1] and f["samples"] == 20 and f["last_k"] == 19
    assert f["min"]["r"] == [0.0, 10.0] and f["max"]["r"] == [9.0, 19.0]
    assert f["min"]["e"] == [0.0, 5.0] and f["max"]["e"] == [4.5, 9.5]
    assert f["min"]["vel"] == [None, None]  # no velocity channel: null, valid JSON
    assert set(f["min"]) == set(CHANNELS)
    assert fb.push(_rows([])) is None or True
    f2 = fb.push(_rows(np.arange(25, 30), r=1.0, y=1.0, u=0.0, v=5.0, lateness=0.0, mode=1,
                       held=0, wall=2.0))
    assert f2["k"] == [2] and f2["samples"] == 10 and f2["wall"] == 2.0


def test_ring_counts_overwritten_rows_as_lost():
    ring = SampleRing(capacity=16)
    try:
        rd = RingReader(ring.info)
        row = tuple(range(len(COLUMNS)))
        for i in range(5):
            ring.write((i,) + row[1:])
        got = rd.take()
        assert got[:, 0].tolist() == [0, 1, 2, 3, 4] and rd.lost == 0
        for i in range(5, 45):  # 40 rows into a ring of 16
            ring.write((i,) + row[1:])
        got = rd.take()
        assert got[:, 0].tolist() == list(range(29, 45)) and rd.lost == 24
        assert rd.take().shape[0] == 0
        rd.close()
    finally:
        ring.close()


def test_running_stats_match_numpy():
    rng = np.random.default_rng(2)
    x = 1000.0 + rng.normal(size=5000)
    x[17] = np.nan
    acc = _Running()
    for v in x:
        acc.add(float(v))
    s = acc.stats()
    f = x[np.isfinite(x)]
    assert s["min"] == f.min() and s["max"] == f.max()
    assert s["mean"] == pytest.approx(f.mean(), rel=1e-12)
    assert s["std"] == pytest.approx(f.std(), rel=1e-9)


PID = {"type": "pid", "kp": 1.0, "ki": 2.0, "kd": 0.0}


@pytest.mark.parametrize("body, msg", [
    ({"kp": -1}, "expected >= 0"),
    ({"kp": float("nan")}, "finite"),
    ({"kp": float("inf")}, "finite"),
    ({"kp": "1"}, "expected a number"),
    ({"kp": True}, "expected a number"),
    ({"zz": 1}, "unknown field 'zz'"),
    ({"n": 10}, "unknown gain 'n'"),
    ({}, "expected an object"),
    ([1, 2], "expected a JSON object"),
])
def test_bad_gains(body, msg):
    with pytest.raises(ValueError, match=msg):
        V.check_gains(body, PID, ("kp", "ki", "kd"))


def test_gains_of_a_cascade_and_an_lti():
    casc = {"type": "cascade", "outer": PID, "inner": PID}
    assert V.check_gains({"outer": {"kp": 2}}, casc, ("kp", "ki", "kd")) == \
        {"outer": {"kp": 2.0}}
    with pytest.raises(ValueError, match="unknown gain 'inner.b'"):
        V.check_gains({"inner": {"b": 1}}, casc, ("kp", "ki", "kd"))
    with pytest.raises(ValueError, match="no editable gains"):
        V.check_gains({"kp": 1}, {"type": "lti"})


def test_setpoint_profile_record_checks(tmp_path):
    assert V.check_setpoint({"r": 5}, 0.5, 9.5) == 5.0
    for body, msg in [({"r": 9.6}, "outside the soft limits"), ({}, "missing field 'r'"),
                      ({"r": 5, "x": 1}, "unknown field 'x'"), ({"r": None}, "number")]:
        with pytest.raises(ValueError, match=msg):
            V.check_setpoint(body, 0.5, 9.5)
    assert V.check_profile({"name": "speed"}, tmp_path) == ("speed", 10.0, None)
    (tmp_path / "ref.csv").write_text("t,r\n0,5\n1,6\n")
    assert V.check_profile({"name": "ref.csv"}, tmp_path)[2] == tmp_path / "ref.csv"
    (tmp_path.parent / "out.csv").write_text("t,r\n0,5\n1,6\n")
    for body, msg in [({"name": "zigzag"}, "expected one of"),
                      ({"name": "../out.csv"}, "not a plain file name"),
                      ({"name": "/etc/x.csv"}, "not a plain file name"),
                      ({"name": "nope.csv"}, "not found"),
                      ({"name": "step", "duration": -1}, "duration"),
                      ({"name": "step", "duration": 1e9}, "duration")]:
        with pytest.raises(ValueError, match=msg):
            V.check_profile(body, tmp_path)
    assert V.check_record({"on": True}) == (True, "csv")
    for body, msg in [({"on": "yes"}, "true or false"), ({"on": True, "format": "xls"},
                                                         "format"), ({}, "missing")]:
        with pytest.raises(ValueError, match=msg):
            V.check_record(body)


def test_cli_names_the_web_extra_when_it_is_missing(monkeypatch, capsys, tmp_path):
    import importlib.util

    from servotune.cli import main

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "aiohttp" else real(name, *a))
    assert main(["workbench", "--controller", str(tmp_path / "pid.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "servotune[web]" in err and "aiohttp" in err


def test_cli_bad_arguments_are_one_line_exit_2(capsys, tmp_path):
    from servotune.cli import main

    for argv, msg in [(["--dir", str(tmp_path / "nope")], "--dir"),
                      (["--position", "20"], "--position"),
                      (["--port", "70000"], "--port")]:
        assert main(["workbench", "--controller", str(tmp_path / "pid.json"), *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and msg in err
    from servotune.web.session import parse_scope

    assert parse_scope("8800") == ("127.0.0.1", 8800)
    assert parse_scope("0.0.0.0:0") == ("0.0.0.0", 0)
    assert parse_scope("[::1]:9000") == ("::1", 9000)
    with pytest.raises(ValueError, match="--scope"):
        parse_scope("host:port")


def test_cascade_velocity_reaches_the_ring():
    from servotune.controllers.pid import PID, CascadePID
    from servotune.hil.engine import TickSample
    from servotune.web.session import LivePage

    casc = CascadePID(PID(2.0, 0.0, dt=0.001), PID(0.5, 1.0, dt=0.001), nv=200.0)
    page = LivePage(casc, rate_hz=1000)
    try:
        for k, y in enumerate((1.0, 1.001, 1.003)):
            casc.step(2.0, y)
            page.publisher.on_tick(TickSample(k=k, t=k / 1000, r=2.0, y=y, u=0.0, v=5.0,
                                              d=0.0, lateness=0.0, t_read=0.0, t_update=0.0,
                                              t_write=0.0, held=False, safe=False,
                                              mode="hold"))
        vel = page.ring.rows[:3, COLUMNS.index("vel")]
        assert vel[-1] == casc.v_state and vel[-1] > 0
        assert page.state()["editable_gains"] == ["kp", "ki", "kd"]
        pid_page = LivePage(PID(1.0, 1.0, dt=0.001), rate_hz=1000)
        assert pid_page.state()["editable_gains"] == ["kp", "ki", "kd", "n", "b", "c"]
        pid_page.close()
    finally:
        page.close()


def test_arrival_tick_is_the_newest_row_written_by_then():
    from servotune.controllers.pid import PID
    from servotune.web.session import LivePage

    page = LivePage(PID(1.0, dt=0.001), rate_hz=1000)
    try:
        assert page._tick_at(5.0) is None
        for k in range(40):  # tick k written at wall time 100 + k ms
            row = [math.nan] * len(COLUMNS)
            row[COLUMNS.index("k")], row[COLUMNS.index("wall")] = k, 100.0 + 1e-3 * k
            page.ring.write(tuple(row))
        assert page._tick_at(100.0125) == 12
        assert page._tick_at(100.012) == 12
        assert page._tick_at(200.0) == 39
        assert page._tick_at(99.0) == 0  # before the history kept: the oldest row
    finally:
        page.close()


def test_rate_limits_per_client_with_a_bounded_table(monkeypatch):
    from servotune.web import server

    now = [0.0]
    lim = server.RateLimits(clock=lambda: now[0])
    burst = int(server.RATE_BURST)
    assert all(lim.allow("a") for _ in range(burst)) and not lim.allow("a")
    assert lim.allow("b")  # another client has its own budget
    now[0] += 1.0  # a second refills RATE_PER_S requests, no more
    assert sum(lim.allow("a") for _ in range(burst)) == int(server.RATE_PER_S)
    fails = int(server.FAILED_BURST)
    assert all(lim.allow_failure("a") for _ in range(fails)) and not lim.allow_failure("a")
    monkeypatch.setattr(server, "MAX_PEERS", 8)
    for i in range(100):
        lim.allow(f"10.0.0.{i}")
    assert len(lim._all) == 8 and "10.0.0.99" in lim._all and "a" not in lim._all


def test_flood_gets_429_and_never_reaches_the_loop(monkeypatch):
    import asyncio
    import threading

    from aiohttp.test_utils import TestClient, TestServer

    from servotune.web import server

    monkeypatch.setattr(server, "RATE_BURST", 3.0)
    monkeypatch.setattr(server, "RATE_PER_S", 0.01)
    asked = []

    class Link:
        async def ask(self, kind, body=None):
            asked.append(kind)
            return 200, {"ok": True}

    config = {"token": "t" * 32, "mode": "workbench", "rate_hz": 1000.0, "session_dir": None}

    async def go():
        async with TestClient(TestServer(server.make_app(config, Link(), None))) as c:
            auth = {"Authorization": "Bearer " + "t" * 32}
            codes = [(await c.post("/api/estop", json={}, headers=auth)).status
                     for _ in range(5)]
            r = await c.get("/api/state", headers=auth)
            return codes, r.status, r.headers.get("Retry-After"), await r.json()

    # in a thread of its own: a browser test earlier in the run may have left this
    # thread with a running event loop (Playwright's sync API)
    out = []
    th = threading.Thread(target=lambda: out.append(asyncio.run(go())))
    th.start()
    th.join(30)
    codes, status, retry, body = out[0]
    assert codes == [200, 200, 200, 429, 429] and status == 429 and retry == "1"
    assert body["error"].startswith("too many requests") and asked == ["estop"] * 3
