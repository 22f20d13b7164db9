"""The UDP rig server as a real subprocess, RigClient and the UDPRig backend."""

from __future__ import annotations

import math
import os
import select
import signal
import socket
import struct
import time

import numpy as np
import pytest

from rig_helpers import FakeServer, RawSession, recv_all, start_server, stop, unpack_state
from servotune.hil.io.base import IOBackend, LinkLost
from servotune.hil.io.udp import UDPRig, parse_udp_url
from servotune.hil.rig.client import RigClient
from servotune.hil.rig.protocol import CMD, CMD_FMT, HEADER, MAGIC, READ, SUBSCRIBE
from servotune.hil.rig.protocol import VERSION_1 as VERSION
from servotune.hil.rig.server import RigServer
from servotune.hil.rig.server import main as server_main
from servotune.models.pneumatic import RIG_CALIBRATION


@pytest.fixture
def server():
    proc, port = start_server("--seed", "1")
    try:
        yield proc, port
    finally:
        stop(proc)


@pytest.mark.realtime
def test_round_trip_and_plant_runs_on_its_own_clock(server):
    proc, port = server
    with RigClient("127.0.0.1", port, timeout=0.5) as c:
        r1 = c.read()  # (the handshake went first, with sequence 1)
        assert r1.seq == 2 and not math.isnan(r1.sensor_volts)
        assert RIG_CALIBRATION.to_units(r1.sensor_volts) == pytest.approx(5.0, abs=0.05)
        assert r1.watchdog and r1.valve_volts == 5.0  # no command yet: safe centre
        time.sleep(0.3)
        r2 = c.read()
        # 1 kHz clock independent of the client (loose bounds: shared, loaded CPU)
        ticks = r2.sample - r1.sample
        wall = r2.server_time - r1.server_time
        assert 0.25 < wall < 1.0
        assert ticks == pytest.approx(1000 * wall, rel=0.2)
        r3 = c.exchange(5.2)
        assert r3.seq == 4 and not r3.watchdog
        assert c.stats.received == 4 and c.stats.lost == 0 and c.stats.rtt_max < 0.5


@pytest.mark.realtime
def test_commands_move_the_piston_and_silent_client_trips_watchdog(server):
    _, port = server
    with RigClient("127.0.0.1", port, timeout=0.5) as c:
        y0 = c.read().sensor_volts
        t_end = time.perf_counter() + 0.15
        while time.perf_counter() < t_end:
            c.command(6.0)
            time.sleep(0.005)
        r = c.read()
        assert r.valve_volts == pytest.approx(6.0, abs=1e-3) and not r.watchdog
        assert r.sensor_volts > y0 + 0.05  # extended
        # go silent: after the 50 ms watchdog the server holds the valve at the centre
        time.sleep(0.2)
        r = c.read()
        assert r.watchdog and r.valve_volts == 5.0
        y1 = r.sensor_volts
        time.sleep(0.2)
        assert abs(c.read().sensor_volts - y1) < 0.01  # and the piston stays put
        assert c.stats.acks > 0  # the fire-and-forget commands were answered too


@pytest.mark.slow  # starts a rig server process: runs in CI's slow step
def test_garbage_packets_are_counted_and_dropped(server):
    proc, port = server
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bad = [
        b"",
        b"hello",
        os.urandom(3000),  # oversized
        b"XX" + HEADER.pack(MAGIC, VERSION, READ, 1)[2:],  # wrong magic
        HEADER.pack(MAGIC, VERSION + 1, READ, 1),  # wrong version
        HEADER.pack(MAGIC, VERSION, 99, 1),  # unknown type
        HEADER.pack(MAGIC, VERSION, CMD, 1),  # CMD without volts
        CMD_FMT.pack(MAGIC, VERSION, CMD, 1, float("nan")),  # non-finite command
        CMD_FMT.pack(MAGIC, VERSION, CMD, 1, 6.0) + b"\0",  # one byte too long
        struct.pack("<2sBBId", MAGIC, VERSION, READ, 1, 1.0),  # READ with payload
    ]
    for b in bad:
        raw.sendto(b, ("127.0.0.1", port))
    raw.close()
    time.sleep(0.1)
    assert proc.poll() is None
    with RigClient("127.0.0.1", port, timeout=0.5) as c:
        r = c.read()
    assert r.bad_packets == len(bad)
    assert r.watchdog and r.valve_volts == 5.0  # no garbage reached the valve


@pytest.mark.slow  # starts a rig server process: runs in CI's slow step
def test_sigterm_shuts_down_cleanly():
    proc, port = start_server("--seed", "2")
    try:
        with RigClient("127.0.0.1", port, timeout=0.5) as c:
            c.read()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        stop(proc)


@pytest.mark.slow  # starts a rig server process: runs in CI's slow step
@pytest.mark.realtime
def test_server_killed_client_times_out_clearly():
    proc, port = start_server()
    try:
        c = RigClient("127.0.0.1", port, timeout=0.05)
        c.read()
        proc.kill()
        proc.wait(10)
        t0 = time.perf_counter()
        with pytest.raises(LinkLost, match=f"rig server 127.0.0.1:{port}"):
            c.read()
        assert time.perf_counter() - t0 < 1.0
        assert c.stats.lost == 1
        c.close()
    finally:
        stop(proc)


@pytest.mark.realtime
@pytest.mark.parametrize("mode", ["push", "request"])
def test_udp_backend_reads_cm_and_raises_link_lost_after_timeout(mode):
    proc, port = start_server("--seed", "3")
    try:
        io = UDPRig(f"udp://127.0.0.1:{port}", link_timeout=0.1, mode=mode)
        assert isinstance(io, IOBackend)
        with io:
            y = io.read()
            assert y.shape == (1,) and y[0] == pytest.approx(5.0, abs=0.05)
            for _ in range(100):
                io.write(5.8)
                y = io.read()
                time.sleep(0.002)
            assert y[0] > 5.05
            assert io.last_reply.valve_volts == pytest.approx(5.8, abs=1e-3)
            with pytest.raises(ValueError, match="finite"):
                io.write(float("nan"))
            for _ in range(250):  # the reply reports the valve at the server's last tick
                io.write(99.0)
                y = io.read()
                if io.last_reply.valve_volts > 9.0:
                    break
                time.sleep(0.002)
            assert io.last_reply.valve_volts == pytest.approx(10.0, abs=1e-3)  # clipped
            assert y.shape == (1,) and np.isfinite(y[0])
            proc.kill()
            proc.wait(10)
            t0 = time.perf_counter()
            msg = "no answer for 100 ms" if mode == "request" else "no new sample for 100 ms"
            with pytest.raises(LinkLost, match=msg):
                while time.perf_counter() - t0 < 2.0:  # bridged for link_timeout, then lost
                    io.read()
                    time.sleep(0.001)
            assert time.perf_counter() - t0 < 1.0
            s = io.stats
            assert s.answered > 90 and s.mode == mode
            if mode == "request":  # the READs after the kill went unanswered
                assert s.lost >= 1 and s.rtt_mean < 0.1
            else:  # nothing more was pushed: the reads repeated the last sample for 100 ms
                assert s.held >= 20 and s.lost == 0
            assert f"({mode})" in s.summary() and "lost" in s.summary()
            io.safe_state()  # must not raise with the server gone
        assert np.isfinite(io.stats.rtt_mean)  # request mode: every READ; push: SUBSCRIBE
    finally:
        stop(proc)


def test_udp_backend_open_without_server_explains():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()  # a port nobody listens on
    with pytest.raises(LinkLost, match="rig serve"):
        UDPRig("127.0.0.1", port, link_timeout=0.05).open()
    with pytest.raises(RuntimeError, match="open"):
        UDPRig("127.0.0.1", port).read()


@pytest.mark.slow  # starts a rig server process: runs in CI's slow step
def test_cli_serve_runs_for_duration_and_exits():
    proc, port = start_server("--duration", "1.0", "--seed", "0", module="servotune.cli")
    try:
        with RigClient("127.0.0.1", port, timeout=0.5) as c:
            assert c.exchange(5.0).sample >= 0
        assert proc.wait(15) == 0
    finally:
        stop(proc)


def test_the_server_serves_with_its_heap_frozen(monkeypatch):
    import gc

    from servotune.hil.rig import server as server_mod

    seen = {}

    def serve_forever(self, *, duration=None, log=None):
        seen["frozen"] = gc.get_freeze_count()
        return self.stats

    monkeypatch.setattr(server_mod.RigServer, "serve_forever", serve_forever)
    server_mod.serve(port=0, quiet=True, duration=0.01)
    assert seen["frozen"] > 1000 and gc.get_freeze_count() == 0


def test_server_in_process_and_argument_errors():
    srv = RigServer(port=0, seed=0)
    host, port = srv.bind()
    assert host == "127.0.0.1" and port > 0
    stats = srv.serve_forever(duration=0.05)
    srv.close()
    assert 10 < stats.ticks <= 60 and stats.bad_packets == 0
    assert "ticks" in stats.summary()
    with pytest.raises(ValueError, match="port"):
        RigServer(port=70000)
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        with pytest.raises(ValueError, match="port: [0-9]+ is in use on 127.0.0.1"):
            RigServer(port=busy.getsockname()[1]).bind()
    finally:
        busy.close()
    with pytest.raises(ValueError, match="rate"):
        RigServer(rate=0.0)
    assert server_main(["--port", "0", "--watchdog", "-1", "--quiet"]) == 2
    assert server_main(["--port", "0", "--params", "/nonexistent.json", "--quiet"]) == 2
    for bad in ("tcp://x:1", "udp://host", "udp://:5", 5):
        with pytest.raises((ValueError, TypeError), match="url"):
            parse_udp_url(bad)
    assert parse_udp_url("udp://[::1]:6000") == ("::1", 6000)
    assert parse_udp_url("udp://h:6000?mode=request") == ("h", 6000)
    with pytest.raises(ValueError, match=r"url: expected udp://HOST:PORT\[\?mode=push"):
        parse_udp_url("udp://h:6000?mode=fast")
    assert UDPRig("udp://h:6000?mode=request").mode == "request"
    assert UDPRig("udp://h:6000", mode="request").mode == "request"
    with pytest.raises(ValueError, match="kind"):
        RigClient("127.0.0.1", 9).request(42)


@pytest.mark.parametrize("argv, needle", [
    (["--rate", "0"], "rate: expected a positive number, got 0.0"),
    (["--rate", "-5"], "rate: expected a positive number, got -5.0"),
    (["--duration", "-1"], "duration: expected a positive number"),
    (["--duration", "nan"], "duration: expected a finite number"),
    (["--seed", "-1"], "seed: expected an integer >= 0"),
])
def test_cli_serve_bad_numbers_one_line_exit_2(capsys, argv, needle):
    from servotune.cli import main

    rc = main(["rig", "serve", "--port", "0", "--quiet", *argv])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert needle in err


# ------------------------------------------------------------------ push mode


def test_push_stream_quiet_commands_and_unsubscribe(server):
    from servotune.hil.rig.protocol import SAMPLE, STATE, UNSUBSCRIBE

    _, port = server
    raw = RawSession(port)
    try:
        raw.send(SUBSCRIBE, bytes(1024))  # padded: push credit for ~50 samples
        got = [unpack_state(m) for m in recv_all(raw.sock, 0.3)]
        assert got[0][0] == STATE and got[0][1] == raw.seq  # the answer echoes the sequence
        samples = [m for m in got[1:] if m[0] == SAMPLE]
        # ~1 per ms while the subscriber has push credit (4 x the bytes it sent)
        assert len(samples) == len(got) - 1 and len(samples) > 30
        idx = [m[2] for m in samples]
        assert np.all(np.diff(idx) > 0)  # one per tick, in order
        assert all(m[1] == 0 for m in samples)
        # a subscriber's CMD is not answered: the stream carries its effect
        for _ in range(5):
            raw.cmd(6.5)
        got = [unpack_state(m) for m in recv_all(raw.sock, 0.02)]  # inside the watchdog
        assert got and all(m[0] == SAMPLE for m in got)
        assert got[-1][5] == pytest.approx(6.5, abs=1e-3)  # applied valve volts
        raw.send(UNSUBSCRIBE)
        got = [unpack_state(m) for m in recv_all(raw.sock, 0.05)]
        assert [m[1] for m in got if m[0] == STATE] == [raw.seq]
        assert not recv_all(raw.sock, 0.1)  # the stream has stopped
    finally:
        raw.close()


@pytest.mark.slow  # starts a rig server process: runs in CI's slow step
def test_silent_subscriber_lapses_and_server_limits_subscribers(server):
    from servotune.hil.rig.protocol import (
        FLAG_REFUSED,
        MAX_SUBSCRIBERS,
        ROLE_OBSERVE,
        SUBSCRIPTION_TIMEOUT,
        SubscriptionRefused,
    )

    _, port = server
    socks = []
    try:
        for _ in range(MAX_SUBSCRIBERS):
            socks.append(RawSession(port, ROLE_OBSERVE))
            socks[-1].send(SUBSCRIBE, bytes(1024))
            assert not unpack_state(recv_all(socks[-1].sock, 0.02)[0])[6] & FLAG_REFUSED
        with RigClient("127.0.0.1", port, timeout=0.5, role="observe") as c:
            with pytest.raises(SubscriptionRefused, match="refused the subscription"):
                c.subscribe()
            assert not c.subscribed
        with pytest.raises(SubscriptionRefused, match=f"{MAX_SUBSCRIBERS} read-only"):
            UDPRig("127.0.0.1", port, role="observe").open()
        # the raw subscribers say nothing more: after SUBSCRIPTION_TIMEOUT the pushes stop
        time.sleep(SUBSCRIPTION_TIMEOUT + 0.3)
        for s in socks:
            while select.select([s.sock], [], [], 0)[0]:
                s.sock.recv(2048)
        time.sleep(0.05)
        assert not any(select.select([s.sock], [], [], 0)[0] for s in socks)
        with RigClient("127.0.0.1", port, timeout=0.5, role="observe") as c:
            assert c.subscribe().flags & FLAG_REFUSED == 0  # room again
    finally:
        for s in socks:
            s.close()


def test_latest_takes_newest_and_counts_gaps_reorders_and_garbage():
    from servotune.hil.rig.client import RENEW_AFTER
    from servotune.hil.rig.protocol import SAMPLE, STATE, SUBSCRIBE

    fake = FakeServer()
    c = RigClient("127.0.0.1", fake.port, timeout=1.0)
    try:
        with pytest.raises(RuntimeError, match="subscribe"):
            c.latest()
        import threading

        def answer():
            _, _, kind, seq = fake.recv()
            assert kind == SUBSCRIBE
            fake.send(SAMPLE, 0, 10, 1.0)  # a push may overtake the answer
            fake.send(STATE, seq, 10, 1.0)

        th = threading.Thread(target=answer)
        th.start()
        assert c.subscribe().sample == 10 and c.subscribed
        th.join()
        # the push that came first carries the answer's sample, not newer: dropped, so a
        # RESET's answer is never followed by the pre-reset sample
        assert c.latest() is None  # nothing new: never waits
        for k in (11, 12, 15):  # 13 and 14 dropped on the way
            fake.send(SAMPLE, 0, k, 0.1 * k)
        fake.send(SAMPLE, 0, 14, 9.0)  # late, older than 15
        fake.sock.sendto(b"junk", fake.peer)
        time.sleep(0.02)
        r = c.latest()
        assert r.sample == 15 and r.sensor_volts == pytest.approx(1.5)
        st = c.stats
        # 13 never came (lost), 14 came late (stale, no longer lost); 11 and 12 superseded
        # by 15 in the same drain, 10 by the answer
        assert (st.lost, st.superseded, st.stale, st.bad) == (1, 3, 1, 1)
        with pytest.raises(RuntimeError, match="command"):
            c.exchange(5.0)
        # silent for RENEW_AFTER: the next latest() renews the subscription
        time.sleep(RENEW_AFTER + 0.05)
        assert c.latest() is None
        assert fake.recv()[2] == SUBSCRIBE
        c.close()  # ends the push
        assert fake.recv()[2] == 11  # BYE: the session ends, and its push
    finally:
        fake.sock.close()


def test_a_timed_out_read_returns_a_newer_state_that_came_late_and_never_an_older_one():
    """Request mode on a loaded machine: answers come after their READ gave up. Such an
    answer (or a command's acknowledgement) still carries the server's latest sample, so
    the next READ that times out returns it when it is newer than anything returned;
    older ones, and anything from before a RESET, never."""
    import threading

    from servotune.hil.rig.protocol import RESET, STATE

    fake = FakeServer()
    c = RigClient("127.0.0.1", fake.port, timeout=0.02)
    first = {}
    try:
        th = threading.Thread(target=lambda: first.update(hdr=fake.recv()))
        th.start()
        c.hello(timeout=5.0)
        with pytest.raises(LinkLost, match="no answer within 20.0 ms"):
            c.read()  # unanswered, nothing came late either
        th.join(5)
        s1 = first["hdr"][3]
        assert c.stats.lost == 1 and c.stats.late_taken == 0
        fake.send(STATE, s1, 10, 1.0)  # the answer to that READ, late
        r = c.read()  # unanswered too: the late answer is the newest state
        assert (r.seq, r.sample, r.sensor_volts) == (s1, 10, 1.0)
        st = c.stats
        assert (st.lost, st.stale, st.late_taken) == (2, 1, 1)
        fake.send(STATE, s1 + 1, 9, 0.9)  # the last READ's answer, older than sample 10
        with pytest.raises(LinkLost):
            c.read()
        # a late answer and, after it, this READ's own answer in time: the own one wins
        fake.send(STATE, s1 + 2, 13, 1.3)
        fake.send(STATE, c._seq + 1, 14, 1.4)
        r = c.read()
        assert (r.seq, r.sample) == (c._seq, 14) and c.stats.late_taken == 1
        # a command's acknowledgement is a state too
        seq = c.command(5.0)
        fake.send(STATE, seq, 20, 2.0)
        r = c.read()
        assert (r.seq, r.sample) == (seq, 20) and c.stats.acks == 1
        assert c.stats.late_taken == 2
        # a READ times out, its answer comes late, a RESET is asked: that answer shows
        # the rig before the reset and must not be returned after it
        with pytest.raises(LinkLost):
            c.read()
        fake.send(STATE, c._seq, 30, 3.0)
        fake.send(STATE, c._seq + 1, 25, 5.0)  # the RESET's answer, in time
        assert c.reset().sample == 25
        with pytest.raises(LinkLost):
            c.read()
        assert c.stats.late_taken == 2
        # a RESET that times out: until its answer comes, nothing late is taken (a
        # command's ack sent before it shows the rig before the reset) ...
        ack = c.command(5.0)
        with pytest.raises(LinkLost):
            c.reset()
        reset_seq = c._seq
        fake.send(STATE, ack, 40, 4.0)
        with pytest.raises(LinkLost):
            c.read()
        # ... then the reset's late answer, and a late answer after it, which is taken
        fake.send(STATE, reset_seq, 41, 5.0)
        fake.send(STATE, c._seq, 42, 4.2)
        r = c.read()
        assert (r.seq, r.sample) == (reset_seq + 1, 42) and c.stats.late_taken == 3
        # a RESET whose answer never comes: the next answer in time ends the wait
        with pytest.raises(LinkLost):
            c.reset()
        fake.send(STATE, c._seq + 1, 50, 5.0)
        assert c.read().sample == 50
        with pytest.raises(LinkLost):
            c.read()
        fake.send(STATE, c._seq, 51, 5.1)
        assert c.read().sample == 51 and c.stats.late_taken == 4
        c.close()
    finally:
        fake.sock.close()


@pytest.mark.realtime
def test_push_backend_holds_then_raises_when_samples_stop():
    from servotune.hil.rig.protocol import SAMPLE, STATE

    fake = FakeServer()
    io = UDPRig("127.0.0.1", fake.port, link_timeout=0.02)
    import threading

    def answer():
        _, _, _, seq = fake.recv()
        fake.send(STATE, seq, 1, 2.0)

    th = threading.Thread(target=answer)
    th.start()
    io.open()
    th.join()
    try:
        volts = 2.0
        assert io.read_volts() == volts  # the answer's sample
        fake.send(SAMPLE, 0, 2, 3.0)
        time.sleep(0.01)
        assert io.read_volts() == 3.0
        t0 = time.perf_counter()
        with pytest.raises(LinkLost, match="no new sample for 20 ms"):
            while time.perf_counter() - t0 < 1.0:
                assert io.read_volts() == 3.0  # held while within link_timeout
        assert 0.015 < time.perf_counter() - t0 < 0.5
        assert io.stats.held >= 1
        fake.send(SAMPLE, 0, 3, 4.0)  # the link comes back: the next read takes it
        time.sleep(0.01)
        assert io.read_volts() == 4.0
    finally:
        io.close()
        fake.sock.close()
    with pytest.raises(ValueError, match="mode: expected 'push' or 'request'"):
        UDPRig("127.0.0.1", 1, mode="poll")


@pytest.mark.slow  # starts a rig server process: runs in CI's slow step
def test_reset_while_subscribed_never_returns_the_pre_reset_sample(server):
    _, port = server
    with RigClient("127.0.0.1", port, timeout=0.5) as c:
        c.subscribe()
        for _ in range(10):
            t_end = time.perf_counter() + 0.06
            while time.perf_counter() < t_end:  # drive the piston out
                c.command(8.0)
                time.sleep(0.002)
            c.latest()
            ans = c.reset()
            assert RIG_CALIBRATION.to_units(ans.sensor_volts) == pytest.approx(5.0, abs=0.05)
            r = c.latest()  # whatever comes next is newer than the reset and at rest
            assert r is None or (r.sample > ans.sample and RIG_CALIBRATION.to_units(
                r.sensor_volts) == pytest.approx(5.0, abs=0.2))


@pytest.mark.slow  # starts a rig server process: runs in CI's slow step
@pytest.mark.realtime
def test_requests_stay_prompt_next_to_a_subscriber_and_watchdog_still_trips(server):
    from servotune.hil.rig.protocol import FLAG_WATCHDOG

    _, port = server

    def median_rtt(c) -> float:
        rtt = []
        for _ in range(60):
            t0 = time.perf_counter()
            c.read(timeout=0.05)
            rtt.append(time.perf_counter() - t0)
            time.sleep(0.0013)
        return float(np.median(rtt))

    raw = RawSession(port)
    try:
        with RigClient("127.0.0.1", port, timeout=0.5, role="observe") as c:
            c.read()  # the first may wait for the tick; from then on the server answers now
            # the same reads with nobody subscribed: this machine's round trip right now
            # (0.1-0.2 ms idle, more on a loaded or slow host)
            base = median_rtt(c)
            raw.send(SUBSCRIBE, bytes(1024))
            raw.cmd(6.5)
            with_sub = median_rtt(c)
            # answered at the tick, the round trip would be that plus a uniform 0-1 ms
            # (median 0.5 ms more); answered at once, it stays where it was
            assert with_sub < max(0.35e-3, base + 0.25e-3), (with_sub, base)
            # the subscriber fell silent after its one CMD: the watchdog puts the valve
            # safe (its pushes stopped earlier: no credit without datagrams from it)
            time.sleep(0.15)
            r = c.read()
            assert r.flags & FLAG_WATCHDOG and r.valve_volts == 5.0
    finally:
        raw.close()


@pytest.mark.slow  # starts a rig server process: runs in CI's slow step
@pytest.mark.realtime
def test_samples_left_behind_by_a_long_pause_are_not_taken_as_current(server):
    from servotune.hil.rig.client import MAX_SAMPLE_AGE

    _, port = server
    with RigClient("127.0.0.1", port, timeout=0.5) as c, \
            RigClient("127.0.0.1", port, timeout=0.5, role="observe") as probe:
        c.subscribe()
        c.command(5.0)  # (keeps the subscription alive: any datagram does)
        time.sleep(0.8)  # the socket buffer fills up; the kernel drops the newer samples
        t_end = time.perf_counter() + 0.5
        r = c.latest()
        while r is None and time.perf_counter() < t_end:
            time.sleep(0.0005)
            r = c.latest()
        now = probe.read().sample
        assert c.stats.stale > 50  # the buffered ones were recognised as old ...
        assert r is not None and now - r.sample < 1000 * MAX_SAMPLE_AGE  # ... and skipped
        assert c.stats.received < 50  # (and not counted as received)
        # a new subscription after a pause counts no gap: nothing was pushed meanwhile
        c.unsubscribe()
        time.sleep(0.3)
        c.subscribe()
        lost = c.stats.lost
        time.sleep(0.02)
        assert c.latest() is not None and c.stats.lost == lost


def _answering(fake, handler, n):
    """Run ``handler(kind, seq)`` on the fake server for ``n`` received datagrams."""
    import threading

    def loop():
        for _ in range(n):
            _, _, kind, seq = fake.recv()
            handler(kind, seq)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    return th


def test_client_resubscribes_when_its_commands_get_answered_and_reports_refusal():
    from servotune.hil.rig.protocol import (
        FLAG_REFUSED,
        STATE,
        SUBSCRIBE,
        SubscriptionRefused,
    )

    fake = FakeServer()
    c = RigClient("127.0.0.1", fake.port, timeout=1.0)
    try:
        th = _answering(fake, lambda kind, seq: fake.send(STATE, seq, 5), 1)
        c.subscribe()
        th.join()
        seq = c.command(5.5)
        assert fake.recv()[2] == CMD
        fake.send(STATE, seq, 6)  # a subscriber's CMD answered: the server forgot us
        time.sleep(0.02)
        assert c.latest() is None
        _, _, kind, sub_seq = fake.recv()
        assert kind == SUBSCRIBE  # asked again at once
        fake.send(STATE, sub_seq, 7, flags=FLAG_REFUSED)  # ... and refused
        time.sleep(0.02)
        assert c.latest() is None  # the refusal is read with this drain
        with pytest.raises(SubscriptionRefused, match="refused to renew"):
            c.latest()
    finally:
        c.close()
        fake.sock.close()
