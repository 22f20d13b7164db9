"""Shared helpers of the UDP rig tests: a real server process, raw protocol sockets, a fake
server. Every server is started on 127.0.0.1 with ``--port 0`` and stopped by its PID."""

from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys
import time

from servotune.hil.rig.protocol import (
    HEADER,
    HELLO,
    HELLO_PAD,
    MAGIC,
    ROLE_CONTROL,
    TRAILER,
    V2_CMD,
    V2_HELLO,
    V2_STATE,
    V2_WELCOME,
    VERSION_2,
    WELCOME,
    session_key,
    tag,
)

STARTUP = 90.0  # s: a start loads the numba cache; on a loaded two-core machine that is slow


def start_server(*args: str, module: str = "servotune.hil.rig.server", quiet: bool = True):
    """Start a server on a free loopback port (``--port 0``); return (process, port)."""
    cmd = [sys.executable, "-m", module, *args]
    if module == "servotune.cli":
        cmd = [sys.executable, "-m", module, "rig", "serve", *args]
    proc = subprocess.Popen([*cmd, "--port", "0", *(["--quiet"] if quiet else [])],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], STARTUP)
        line = proc.stdout.readline() if ready else ""
        if "listening on" not in line:
            stop(proc)  # first: its stderr is complete only once it has ended
            raise RuntimeError(f"server did not start within {STARTUP:g} s: {line!r}")
        port = int(line.split("listening on ")[1].split()[0].rsplit(":", 1)[1])
    except BaseException:
        stop(proc)
        raise
    return proc, port


def stop(proc: subprocess.Popen) -> int:
    """SIGTERM (then SIGKILL) this process, by its PID; close its pipes."""
    if proc.poll() is None:
        try:
            os.kill(proc.pid, signal.SIGCONT)  # a test may have stopped it
        except ProcessLookupError:
            pass
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    for f in (proc.stdout, proc.stderr):
        if f:
            f.close()
    return proc.returncode


def recv_all(sock: socket.socket, wait: float) -> list[bytes]:
    """Every datagram arriving within ``wait`` s."""
    out, t_end = [], time.perf_counter() + wait
    while (left := t_end - time.perf_counter()) > 0:
        ready, _, _ = select.select([sock], [], [], left)
        if ready:
            out.append(sock.recv(4096))
    return out


def unpack_state(data: bytes) -> tuple:
    """(kind, seq, sample, server_time, sensor, valve, flags, bad, late_us) of a v2 STATE."""
    _, _, kind, seq = HEADER.unpack_from(data)
    return (kind, seq, *V2_STATE.unpack_from(data, HEADER.size))


class RawSession:
    """A bare UDP socket speaking protocol version 2 by hand (handshake included)."""

    def __init__(self, port: int, role: int = ROLE_CONTROL, key: bytes | None = None,
                 timeout: float = 2.0, sock: socket.socket | None = None) -> None:
        if sock is None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.connect(("127.0.0.1", port))
        self.sock = sock
        self.key = None
        self.ctr = 0
        self.seq = 0
        cnonce = os.urandom(16)
        body = HEADER.pack(MAGIC, VERSION_2, HELLO, 1) + V2_HELLO.pack(role, cnonce) + \
            bytes(HELLO_PAD)
        t = bytes(16) if key is None else tag(key, body, 0, 0)
        self.sock.send(body + TRAILER.pack(0, 0, t))
        self.hello_datagram = body + TRAILER.pack(0, 0, t)
        t_end = time.perf_counter() + timeout
        while True:
            left = t_end - time.perf_counter()
            if left <= 0:
                raise TimeoutError("no WELCOME")
            if not select.select([self.sock], [], [], left)[0]:
                continue
            data = self.sock.recv(4096)
            if data[3] == WELCOME:
                break
        self.result, self.role = V2_WELCOME.unpack_from(data, HEADER.size)[:2]
        snonce = V2_WELCOME.unpack_from(data, HEADER.size)[-1]
        self.sid = TRAILER.unpack_from(data, HEADER.size + V2_WELCOME.size)[0]
        if key is not None:
            self.key = session_key(key, cnonce, snonce, self.sid)

    def message(self, kind: int, payload: bytes = b"", *, seq: int | None = None) -> bytes:
        self.seq += 1
        self.ctr += 1
        body = HEADER.pack(MAGIC, VERSION_2, kind, self.seq if seq is None else seq) + payload
        t = bytes(16) if self.key is None else tag(self.key, body, self.sid, self.ctr)
        return body + TRAILER.pack(self.sid, self.ctr, t)

    def send(self, kind: int, payload: bytes = b"") -> bytes:
        msg = self.message(kind, payload)
        self.sock.send(msg)
        return msg

    def cmd(self, volts: float) -> bytes:
        from servotune.hil.rig.protocol import CMD

        return self.send(CMD, V2_CMD.pack(volts))

    def close(self) -> None:
        """End the session (BYE) and close the socket."""
        from servotune.hil.rig.protocol import BYE

        try:
            self.sock.send(self.message(BYE))
        except OSError:
            pass
        self.sock.close()


class FakeServer:
    """A bare UDP socket standing in for the rig server (no key): it answers the
    handshake itself; the test writes every other datagram."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.peer = None
        self.sid = 0x1234
        self.ctr = 0

    def recv(self, timeout: float = 5.0):
        """The header of the next datagram that is not a HELLO (answered here)."""
        while True:
            if not select.select([self.sock], [], [], timeout)[0]:
                raise TimeoutError("fake server: nothing received")
            data, self.peer = self.sock.recvfrom(4096)
            hdr = HEADER.unpack_from(data)
            if hdr[2] != HELLO:
                return hdr
            body = HEADER.pack(MAGIC, VERSION_2, WELCOME, hdr[3]) + V2_WELCOME.pack(
                0, ROLE_CONTROL, 0, 50000, 1000, 0, bytes(16))
            self.sock.sendto(body + TRAILER.pack(self.sid, 0, bytes(16)), self.peer)

    def send(self, kind, seq, sample, volts=1.0, flags=0):
        self.ctr += 1
        body = HEADER.pack(MAGIC, VERSION_2, kind, seq) + V2_STATE.pack(
            sample, 0.001 * sample, volts, 5.0, flags, 0, 0)
        self.sock.sendto(body + TRAILER.pack(self.sid, self.ctr, bytes(16)), self.peer)


LAST_LOG: list[str] = []


def stop_and_stats(proc: subprocess.Popen) -> dict[str, int]:
    """Stop a server started with ``quiet=False``; the counters of its last log line (the
    whole log is kept in ``LAST_LOG``)."""
    import re

    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)
    err = proc.stderr.read()
    LAST_LOG[:] = err.splitlines()
    stop(proc)
    line = [x for x in err.splitlines() if "stopped:" in x]
    assert line, err
    text = line[-1].split("stopped:", 1)[1]
    out = {}
    for name, value in re.findall(r"([a-z -]+?) \(?(\d+)", text):
        out[name.strip().split(" (")[0]] = int(value)
    return out


def children(pid: int) -> list[int]:
    """PIDs whose parent is ``pid`` (from /proc)."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    stat = fh.read()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d))
    return out
