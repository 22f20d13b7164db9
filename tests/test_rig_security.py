"""Hostile traffic against a real ``rig serve`` process on 127.0.0.1 (one test per case of
the hardening review): unowned CMD/RESET, a flood, slot exhaustion, amplification, absurd
command values, authentication and replay; plus the seeded fuzz test."""

from __future__ import annotations

import json
import random
import select
import signal
import socket
import struct
import subprocess
import sys
import time

import pytest

from rig_helpers import RawSession, recv_all, start_server, stop, stop_and_stats, unpack_state
from servotune.controllers.base import save_controller
from servotune.controllers.pid import PID
from servotune.hil.io.base import LinkLost
from servotune.hil.io.udp import UDPRig
from servotune.hil.rig.client import RigClient
from servotune.hil.rig.protocol import (
    CMD,
    CMD_FMT,
    FLAG_CLAMPED,
    FLAG_NOT_OWNER,
    FLAG_REFUSED,
    HEADER,
    MAGIC,
    MAX_SUBSCRIBERS,
    PUSH_FACTOR,
    READ,
    REJECT,
    RESET,
    ROLE_CONTROL,
    ROLE_OBSERVE,
    STATE,
    STATE_FMT,
    SUBSCRIBE,
    TRAILER,
    V2_CMD,
    VERSION_1,
    VERSION_2,
    WELCOME,
    AuthFailed,
    RigBusy,
)
from servotune.hil.rig.server import RigServer
from servotune.models.pneumatic import RIG_CALIBRATION, PneumaticRig


def _v1(kind: int, seq: int = 1, volts: float | None = None) -> bytes:
    if volts is None:
        return HEADER.pack(MAGIC, VERSION_1, kind, seq)
    return CMD_FMT.pack(MAGIC, VERSION_1, kind, seq, volts)


def _v1_socket(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.connect(("127.0.0.1", port))
    return s


def _v1_answers(sock: socket.socket, wait: float = 0.05) -> list[tuple]:
    return [STATE_FMT.unpack(m) for m in recv_all(sock, wait) if len(m) == STATE_FMT.size]


@pytest.fixture
def server():
    """A server of the test's own (its counters are read when it stops)."""
    proc, port = start_server("--seed", "1", quiet=False)
    try:
        yield proc, port
    finally:
        stop(proc)


@pytest.fixture(scope="module")
def shared():
    """One server for the tests that leave it as they found it (lease free, sessions
    ended): each start costs a second or more on a loaded machine."""
    proc, port = start_server("--seed", "1")
    try:
        yield proc, port
    finally:
        stop(proc)


def test_second_socket_cannot_command_or_reset_while_the_owner_runs(shared):
    proc, port = shared
    owner = RigClient("127.0.0.1", port, timeout=0.5)
    v1 = _v1_socket(port)
    v2 = RawSession(port, ROLE_CONTROL)  # asks for control while the owner holds it
    try:
        owner.exchange(6.0)  # takes the owner lease
        assert v2.result == 0  # (the lease was free when it said hello)
        y_prev, drops, last = -1.0, 0, None
        t_end = time.perf_counter() + 0.4
        while time.perf_counter() < t_end:
            v1.send(_v1(CMD, volts=10.0))
            v1.send(_v1(RESET))
            v2.cmd(10.0)
            v2.send(RESET)
            last = owner.exchange(6.0)
            y = RIG_CALIBRATION.to_units(last.sensor_volts)
            drops += y < y_prev - 0.05  # a RESET would put the piston back to 5 cm
            y_prev = max(y_prev, y)
            assert last.valve_volts < 9.0  # the 10 V of the others never reached the valve
            time.sleep(0.002)
        assert drops == 0 and y_prev > 5.3  # the owner's 6 V moved the piston out
        answers = _v1_answers(v1)
        assert answers and all(a[8] & FLAG_NOT_OWNER for a in answers)
        v2_answers = [unpack_state(m) for m in recv_all(v2.sock, 0.05)]
        assert v2_answers and all(a[6] & FLAG_NOT_OWNER for a in v2_answers)
        # the owner's session ends (BYE): the valve goes to its centre at once
        owner.close()
        probe = RigClient("127.0.0.1", port, timeout=0.5, role="observe")
        time.sleep(0.01)
        r = probe.read()
        assert r.watchdog and r.valve_volts == pytest.approx(6.0, abs=1.01)
        probe.close()
    finally:
        v1.close()
        v2.close()


def test_per_source_rate_limit_drops_a_flood_before_parsing():
    srv = RigServer(port=0, seed=0)
    srv.bind()
    try:
        srv._setup_state()
        srv._t0 = srv._next_tick = time.perf_counter()
        srv._log = None
        t0 = time.perf_counter()
        for _ in range(5000):  # far faster than 4000 datagrams/s from one source
            srv._handle(_v1(READ), ("127.0.0.1", 9))
        allowed = 200 + 4000 * (time.perf_counter() - t0)  # burst + refill meanwhile
        srv._handle(_v1(READ), ("127.0.0.1", 10))  # another source is not affected
        st = srv.stats
        assert st.rate_limited >= 5000 - allowed - 1 and st.rate_limited > 0
        assert st.packets == 5001 and st.bad_packets == 0
        assert srv._buckets[("127.0.0.1", 10)][0] >= 199
    finally:
        srv.close()


def test_a_stall_of_the_server_itself_does_not_free_the_lease():
    srv = RigServer(port=0, seed=0)
    srv._setup_state()
    srv._log = None
    owner, other = ("v1", ("127.0.0.1", 9)), ("v1", ("127.0.0.1", 10))
    assert srv._may_command(owner, 100.0)
    assert not srv._may_command(other, 101.0)
    srv._resumed(105.0)  # the server did not run from 101 s to 105 s
    assert not srv._may_command(other, 105.0)  # the owner's datagrams are still queued
    assert srv._lease_held(106.9) and not srv._lease_held(107.1)
    assert srv._may_command(other, 107.1)  # silent for 2 s after the server resumed


def test_reset_centres_the_valve_and_the_held_command_does_not_come_back(shared):
    _, port = shared
    with RigClient("127.0.0.1", port, timeout=0.5) as c:
        for _ in range(20):
            c.exchange(10.0)
            time.sleep(0.002)
        ans = c.reset()
        assert RIG_CALIBRATION.to_units(ans.sensor_volts) == pytest.approx(5.0, abs=0.05)
        time.sleep(0.03)  # inside the 50 ms watchdog: the old 10 V would still be held
        r = c.read()
        assert r.watchdog and r.valve_volts == 5.0
        assert RIG_CALIBRATION.to_units(r.sensor_volts) == pytest.approx(5.0, abs=0.05)


@pytest.mark.slow
def test_lease_lapses_to_the_safe_centre_whatever_others_send(server):
    proc, port = server
    owner = RigClient("127.0.0.1", port, timeout=0.5)
    v1 = _v1_socket(port)
    try:
        owner.exchange(7.0)
        t_end = time.perf_counter() + 0.3  # the owner falls silent; another socket keeps
        while time.perf_counter() < t_end:  # sending a CMD every 10 ms (< the watchdog)
            v1.send(_v1(CMD, volts=7.0))
            time.sleep(0.01)
        r = owner.read()
        assert r.watchdog and r.valve_volts == 5.0
        # the lapsed lease stays reserved for the owner's session: nobody else takes it
        with pytest.raises(RigBusy, match="controlled by another client"):
            RigClient("127.0.0.1", port, timeout=0.5).hello()
        assert owner.exchange(5.5).valve_volts in (5.0, 7.0, 5.5)  # the owner comes back
    finally:
        owner.close()
        v1.close()
    stats = stop_and_stats(proc)
    assert stats["watchdog trips"] == 1 and stats["refused commands"] >= 20


@pytest.mark.slow
def test_flood_of_requests_does_not_stall_the_plant_clock(server):
    proc, port = server
    probe = RigClient("127.0.0.1", port, timeout=0.5, role="observe")
    socks = [_v1_socket(port) for _ in range(2)]
    try:
        r0 = probe.read()
        t0 = time.perf_counter()
        msg = _v1(READ)
        sent = 0
        while time.perf_counter() - t0 < 0.5 and sent < 200_000:
            for s in socks:
                try:
                    s.send(msg)
                except OSError:
                    pass
            sent += len(socks)
        wall = time.perf_counter() - t0
        r1 = None
        for _ in range(10):  # the first READs may meet a receive buffer still full
            try:
                r1 = probe.read(timeout=0.5)
                break
            except LinkLost:
                continue
        assert r1 is not None
        # the plant kept running while the flood lasted (on two shared, loaded cores the
        # server process itself gets only part of a CPU: wide margins)
        ticks = r1.sample - r0.sample
        assert ticks >= 0.4 * 1000 * (r1.server_time - r0.server_time)
        assert r1.server_time - r0.server_time >= 0.8 * wall
    finally:
        probe.close()
        for s in socks:
            s.close()
    stats = stop_and_stats(proc)
    assert sent > 10_000
    # no tick was hundreds of ms late (the flood of the review made one 545 ms late)
    assert stats["max lateness"] < 200, stats


def test_subscriber_slots_full_of_others_do_not_lock_the_owner_out(shared):
    _, port = shared
    squatters = []
    try:
        for _ in range(MAX_SUBSCRIBERS + 2):
            s = RawSession(port, ROLE_OBSERVE)
            s.send(SUBSCRIBE, bytes(1024))
            squatters.append(s)
        refused = [unpack_state(recv_all(s.sock, 0.02)[0])[6] & FLAG_REFUSED
                   for s in squatters]
        assert sum(1 for f in refused if f) == 2  # only MAX_SUBSCRIBERS observers
        io = UDPRig(f"udp://127.0.0.1:{port}")
        with io:
            n = 0
            for _ in range(100):
                io.write(5.0)
                io.read()
                time.sleep(0.001)
                n += 1
            assert io.stats.answered > 20 and io.stats.late == 0
    finally:
        for s in squatters:
            s.close()


def test_push_bytes_are_bounded_by_the_bytes_the_subscriber_sends(shared):
    _, port = shared
    raw = RawSession(port, ROLE_OBSERVE)
    v1 = _v1_socket(port)
    try:
        sub = raw.send(SUBSCRIBE)  # one unpadded SUBSCRIBE, then silence
        got = recv_all(raw.sock, 1.2)
        pushed = sum(len(m) for m in got) - len(got[0])  # all but the answer
        assert pushed <= PUSH_FACTOR * len(sub)
        assert unpack_state(got[0])[0] == STATE
        # a version-1 SUBSCRIBE (8 bytes, no handshake) starts no stream at all
        v1.send(_v1(SUBSCRIBE))
        answers = recv_all(v1, 0.2)
        assert len(answers) == 1 and STATE_FMT.unpack(answers[0])[8] & FLAG_REFUSED
        # one stream per source address: a second handshake from the same socket ends the
        # first session and its stream
        raw.send(SUBSCRIBE, bytes(1024))
        assert len(recv_all(raw.sock, 0.05)) > 10
        old = raw.sid
        again = RawSession(port, ROLE_OBSERVE, sock=raw.sock)
        assert again.sid != old
        time.sleep(0.02)
        recv_all(raw.sock, 0.01)
        assert not recv_all(raw.sock, 0.05)  # the old stream has stopped
        raw.send(SUBSCRIBE, bytes(1024))  # the old session is unknown now: REJECT, 16 bytes
        (reject,) = recv_all(raw.sock, 0.05)
        assert len(reject) == 16 and reject[3] == REJECT
    finally:
        raw.close()
        v1.close()


def test_absurd_command_values_are_clamped_and_counted_never_fatal(shared):
    proc, port = shared
    v1 = _v1_socket(port)
    try:
        v1.send(_v1(READ))
        (before,) = _v1_answers(v1, 0.1)
        for volts in (5.5e304, 1e308, float("inf"), -1e308, float("-inf")):
            v1.send(_v1(CMD, volts=volts))
            (ans,) = _v1_answers(v1, 0.1)
            assert ans[8] & FLAG_CLAMPED  # clamped to 0-10 V, applied, answered
        v1.send(_v1(CMD, volts=float("nan")))  # NaN cannot be clamped: malformed
        time.sleep(0.02)
        v1.send(_v1(READ))
        (ans,) = _v1_answers(v1, 0.1)
        assert ans[9] == before[9] + 1 and proc.poll() is None
        v1.send(_v1(RESET))  # leave the rig at rest (and the lease to lapse)
        _v1_answers(v1, 0.05)
    finally:
        v1.close()


def test_dac_quantization_takes_any_finite_command():
    rig = PneumaticRig(seed=0)
    for u in (5.5e304, 1e308, -1e308, 1e20):
        assert 0.0 <= rig.step(u, 0.001) <= 10.0


@pytest.fixture
def key_file(tmp_path):
    path = tmp_path / "rig.key"
    path.write_text("0123456789abcdef" * 4 + "\n")
    return path


def test_authenticated_server_refuses_everything_without_the_key(key_file, tmp_path):
    proc, port = start_server("--key-file", str(key_file), "--seed", "2", quiet=False)
    try:
        key = key_file.read_bytes().strip()
        with pytest.raises(AuthFailed, match="wrong key, or the server needs one"):
            RigClient("127.0.0.1", port, timeout=0.5).hello()
        with pytest.raises(AuthFailed, match="wrong key"):
            RigClient("127.0.0.1", port, timeout=0.5, key=b"x" * 64).hello()
        v1 = _v1_socket(port)
        v1.send(_v1(CMD, volts=10.0))
        v1.send(_v1(READ))
        assert recv_all(v1, 0.1) == []  # no answer at all to unauthenticated datagrams
        v1.close()
        # the key file in the spec: handshake, push and commands authenticated
        io = UDPRig(f"udp://127.0.0.1:{port}?key-file={key_file}")
        with io:
            for _ in range(50):
                io.write(6.0)
                io.read()
                time.sleep(0.001)
            assert io.stats.authenticated and io.stats.answered > 10
            assert "authenticated" in io.stats.summary()
        # replays: a captured, valid CMD sent again is dropped; a captured HELLO too
        raw = RawSession(port, ROLE_CONTROL, key=key)
        captured = raw.cmd(9.0)
        assert unpack_state(recv_all(raw.sock, 0.05)[0])[6] & FLAG_NOT_OWNER == 0
        raw.cmd(5.0)
        raw.sock.send(captured)  # replayed: dropped (counter not above the last one)
        tampered = bytearray(raw.message(CMD, V2_CMD.pack(5.0)))
        tampered[HEADER.size] ^= 0x40  # the volts changed on the way: the tag fails
        raw.sock.send(bytes(tampered))
        time.sleep(0.05)
        assert len(recv_all(raw.sock, 0.05)) == 1  # answered: the 5 V CMD only
        raw.sock.send(raw.hello_datagram)
        assert not [m for m in recv_all(raw.sock, 0.1) if m[3] == WELCOME]
        raw.close()
        # a keyed server, a client without key file
        with pytest.raises(AuthFailed):
            UDPRig(f"udp://127.0.0.1:{port}").open()
    finally:
        stats = stop_and_stats(proc)
    assert stats["replayed"] == 2 and stats["auth failed"] >= 3
    # every applied command is accounted for: 50 writes + 3 safe-state CMDs of the
    # UDPRig, and the raw session's 9 V and 5 V (never the replay or the tampered one)
    assert stats["commands"] <= 55


def test_a_client_with_a_key_refuses_a_server_without_one(shared, key_file):
    _, port = shared
    with pytest.raises(AuthFailed, match="started without a key"):
        UDPRig(f"udp://127.0.0.1:{port}?key-file={key_file}").open()


def test_non_loopback_bind_needs_a_key_or_insecure(key_file, capsys):
    from servotune.cli import main

    rc = main(["rig", "serve", "--host", "0.0.0.0", "--port", "0", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "not a loopback address" in err and "--key-file" in err
    assert len(err.strip().splitlines()) == 1
    # allowed explicitly (not bound here: tests bind loopback only)
    srv = RigServer(host="0.0.0.0", port=0, insecure=True, seed=0)
    assert srv.insecure and not srv.loopback
    srv = RigServer(host="0.0.0.0", port=0, key=b"k" * 32, seed=0)
    assert not srv.insecure
    short = key_file.with_name("short.key")
    short.write_text("abc")
    rc = main(["rig", "serve", "--key-file", str(short), "--port", "0", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "key-file: expected a key of at least 32 characters" in err


@pytest.mark.parametrize("argv, needle", [
    (["--host", "no-such-host.invalid"], "host: cannot resolve 'no-such-host.invalid'"),
    (["--host", "192.0.2.7", "--insecure"], "host: 192.0.2.7 is not an address of this "
                                            "machine"),
    (["--rate", "1e9"], "rate: expected at most 20000 Hz"),
    (["--key-file", "/nonexistent/rig.key"], "key-file: cannot read"),
])
def test_serve_input_errors_name_the_option(capsys, argv, needle):
    from servotune.cli import main

    rc = main(["rig", "serve", "--port", "0", "--quiet", *argv])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_serve_honours_duration_and_signals_at_any_rate():
    proc, port = start_server("--rate", "0.001", "--duration", "1")
    t0 = time.perf_counter()  # listening: the clock runs
    try:
        assert proc.wait(20) == 0
        assert time.perf_counter() - t0 < 5.0  # exit included; was a 1000 s select
    finally:
        stop(proc)
    for sig in (signal.SIGINT, signal.SIGTERM):
        proc, port = start_server("--rate", "0.001", quiet=False)
        try:
            time.sleep(0.1)
            t0 = time.perf_counter()
            proc.send_signal(sig)
            # the loop ends within MAX_WAIT: its last log line; then the interpreter exits
            line = ""
            while "stopped:" not in line and time.perf_counter() - t0 < 5.0:
                if select.select([proc.stderr], [], [], 0.5)[0]:
                    line = proc.stderr.readline()
            assert "stopped:" in line and time.perf_counter() - t0 < 0.5
            assert proc.wait(10) == 0
        finally:
            stop(proc)


# ------------------------------------------------------------------------------ fuzz


def _fuzz_datagrams(rng: random.Random, n: int, templates: list[bytes]):
    """``n`` random and mutated datagrams (seeded): random bytes, bit flips, cuts and
    extensions of valid messages, valid headers with random payloads and sessions, and
    CMDs with random doubles (huge, NaN, inf, negative)."""
    doubles = [5.5e304, 1e308, -1e308, float("nan"), float("inf"), float("-inf"), -1.0,
               10.0, 99.0, 0.0]
    for _ in range(n):
        kind = rng.randrange(6)
        if kind == 0:
            yield rng.randbytes(rng.randrange(0, 120))
        elif kind == 1:
            t = bytearray(rng.choice(templates))
            for _ in range(rng.randrange(1, 4)):
                t[rng.randrange(len(t))] ^= 1 << rng.randrange(8)
            yield bytes(t)
        elif kind == 2:
            t = rng.choice(templates)
            yield t[:rng.randrange(len(t))] if rng.random() < 0.5 else \
                t + rng.randbytes(rng.randrange(1, 40))
        elif kind == 3:
            ver = rng.choice((VERSION_1, VERSION_2, 0, 3, 255))
            yield HEADER.pack(MAGIC, ver, rng.randrange(16), rng.getrandbits(32)) + \
                rng.randbytes(rng.choice((0, 8, 32, 40, 56, rng.randrange(100))))
        elif kind == 4:
            volts = rng.choice(doubles) if rng.random() < 0.5 else \
                struct.unpack("<d", rng.randbytes(8))[0]
            yield CMD_FMT.pack(MAGIC, VERSION_1, CMD, rng.getrandbits(32), volts)
        else:
            volts = rng.choice(doubles)
            body = HEADER.pack(MAGIC, VERSION_2, rng.choice((CMD, RESET, SUBSCRIBE, READ)),
                               rng.getrandbits(32)) + V2_CMD.pack(volts)
            yield body + TRAILER.pack(rng.getrandbits(64), rng.getrandbits(64),
                                      rng.randbytes(16))


@pytest.mark.slow
def test_fuzz_100k_datagrams_while_a_legitimate_hil_run_completes(tmp_path):
    proc, port = start_server("--seed", "5", quiet=False)
    obs = RawSession(port, ROLE_OBSERVE)
    templates = [_v1(READ), _v1(RESET), _v1(SUBSCRIBE), _v1(CMD, volts=9.0),
                 obs.message(READ), obs.message(SUBSCRIBE, bytes(64)),
                 obs.message(CMD, V2_CMD.pack(9.0)), obs.message(RESET), obs.hello_datagram]
    pid = save_controller(PID(1.5, 4.7568, 0.00062219, dt=0.001, umin=-5, umax=5),
                          tmp_path / "pid.json")
    # a loaded shared machine starves the client and the server for tens of ms at times;
    # the loop's timing is not what this test is about (test_rig_link is), so the overrun
    # and link limits are wide here
    safety = tmp_path / "safety.json"
    safety.write_text(json.dumps({"max_missed": 10**6, "link_timeout": 2.0}))
    log = tmp_path / "run.csv"
    run = subprocess.Popen(
        [sys.executable, "-m", "servotune.cli", "hil", "run", "--rig", f"udp://127.0.0.1:{port}",
         "--controller", str(pid), "--profile", "step", "--duration", "12", "--log", str(log),
         "--safety", str(safety)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    socks = [_v1_socket(port) for _ in range(3)] + [obs.sock]
    sent = 0
    try:
        # wait until the run commands the valve (it holds the owner lease): before that
        # the lease is free, and anybody on loopback may take it (the threat model)
        with RigClient("127.0.0.1", port, timeout=0.5, role="observe") as probe:
            t_wait = time.perf_counter() + 60.0
            while True:
                assert time.perf_counter() < t_wait and run.poll() is None
                try:
                    if not probe.read().watchdog:
                        break
                except LinkLost:  # a busy machine: ask again
                    pass
                time.sleep(0.005)
        rng = random.Random(20261217)
        t0 = time.perf_counter()
        for i, data in enumerate(_fuzz_datagrams(rng, 100_000, templates)):
            try:
                socks[i % len(socks)].send(data)
                sent += 1
            except OSError:
                pass
            if i % 1000 == 999:
                for s in socks:  # keep the receive buffers empty
                    while select.select([s], [], [], 0)[0]:
                        try:
                            s.recv(4096)
                        except OSError:
                            break
                # 20,000 datagrams/s: a hostile stream, not a CPU hog starving the loop
                # on a shared two-core machine (the flood test is separate)
                ahead = (i + 1) / 20_000 - (time.perf_counter() - t0)
                if ahead > 0:
                    time.sleep(ahead)
        # the fuzz happened while the run held the lease (after its end anybody may
        # take the free lease, and a CMD still queued would)
        with RigClient("127.0.0.1", port, timeout=1.0, role="observe") as probe:
            for _ in range(5):  # the receive buffer may still be full of the fuzz
                try:
                    owned = not probe.read().watchdog
                    break
                except LinkLost:
                    owned = False
            fuzz_ended_first = run.poll() is None and owned
        out, err = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait(10)
        for s in socks:
            s.close()
        stats = stop_and_stats(proc)
    assert sent >= 100_000
    assert run.returncode == 0, out + err
    assert fuzz_ended_first
    summary = json.loads(log.with_name("run.summary.json").read_text())
    assert summary["exit_reason"] == "completed" and summary.get("fault") is None
    # every command the server applied came from the run (one lease, nothing unowned)
    link = summary["link"]
    import rig_helpers

    leases = [x for x in rig_helpers.LAST_LOG if "lease" in x or "watchdog" in x]
    assert stats["leases"] == 1 and stats["commands"] <= link["sent"], leases
    assert stats["refused commands"] > 1000 and stats["malformed"] > 10_000


def test_rig_spec_takes_the_key_file(key_file):
    from servotune.hil.io import open_backend, parse_spec

    spec = f"udp://127.0.0.1:5599?mode=request&key-file={key_file}"
    assert parse_spec(spec) == ("udp", {"host": "127.0.0.1", "port": 5599, "mode": "request",
                                        "key_file": str(key_file)})
    io = open_backend(spec, rate_hz=1000)
    assert io.mode == "request" and io._key == key_file.read_bytes().strip()
    for bad in ("udp://h:1?key-file=", "udp://h:1?key=abc", "udp://h:1?mode=push&mode=push"):
        with pytest.raises(ValueError, match=r"expected udp://HOST:PORT\[\?mode"):
            parse_spec(bad)
    with pytest.raises(ValueError, match="key-file: cannot read"):
        open_backend("udp://127.0.0.1:5599?key-file=/nonexistent/k")


def test_command_fast_path_sends_the_datagram_of_the_general_path():
    # the per-tick CMD is packed in one struct; it must be byte for byte _message(CMD, ...)
    class Sock:
        sent: list = []

        def send(self, data):
            self.sent.append(bytes(data))

    with RigClient("127.0.0.1", 9, timeout=0.01) as c:
        c._sock.close()
        c._sock = Sock()
        c.session, c._tx, c._seq = 77, 4, 8
        seq = c.command(5.25)
        c._tx, c._seq = 4, 8
        assert seq == 9 and Sock.sent == [c._message(CMD, 9, c._payload(CMD, 5.25))]
        c._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # for close()
