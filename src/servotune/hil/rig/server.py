"""The virtual rig as a separate real-time process on UDP (``servotune rig serve``).

The pneumatic thesis, chapters 3.5-3.6: in HIL the controller is a swappable software
component and the rig may be real or virtual. :class:`RigServer` plays the real target: it
steps a :class:`~servotune.models.pneumatic.PneumaticRig` on its own clock (1 kHz default),
whether or not anybody listens, so a late client sees the plant move on without it. A
drive-style watchdog puts the valve in its safe centre when commands stop arriving.

The protocol (messages, sessions, authentication, threat model) is specified in
docs/reference/rig-protocol.md; its layouts and constants are in
:mod:`servotune.hil.rig.protocol`.

Run it with ``python -m servotune.hil.rig.server --port 5555`` or ``servotune rig serve``.
"""

from __future__ import annotations

import argparse
import math
import os
import select
import signal
import socket
import sys
import time
from dataclasses import dataclass

from servotune._checks import check_positive_float
from servotune.hil.rig.protocol import (
    CMD,
    CMD_FMT,
    FLAG_OVERRUN,
    FLAG_REFUSED,
    FLAG_WATCHDOG,
    HEADER,
    MAGIC,
    MAX_SUBSCRIBERS,
    READ,
    RESET,
    RX_BUF,
    SAMPLE,
    STATE,
    STATE_FMT,
    SUBSCRIBE,
    SUBSCRIPTION_TIMEOUT,
    UNSUBSCRIBE,
    VERSION,
)

__all__ = ["RigServer", "ServerStats", "serve", "add_arguments", "main"]

_RX_BUF = RX_BUF


@dataclass
class ServerStats:
    """Counters of a running server (printed on shutdown)."""

    ticks: int = 0
    packets: int = 0
    bad_packets: int = 0
    commands: int = 0
    watchdog_trips: int = 0
    late_ticks: int = 0
    max_lateness: float = 0.0
    pushed: int = 0
    subscriptions: int = 0
    lapsed: int = 0

    def summary(self) -> str:
        return (f"ticks {self.ticks}, packets {self.packets}, commands {self.commands}, "
                f"malformed {self.bad_packets}, watchdog trips {self.watchdog_trips}, "
                f"subscriptions {self.subscriptions} (lapsed {self.lapsed}), "
                f"samples pushed {self.pushed}, "
                f"late ticks {self.late_ticks}, max lateness {1e3 * self.max_lateness:.3f} ms")


class RigServer:
    """Real-time UDP front end of a virtual rig.

    Parameters
    ----------
    rig : PneumaticRig, optional
        The plant (default ``PneumaticRig(seed=seed)``).
    host, port : str, int
        Address to bind; loopback by default. ``port=0`` picks a free port
        (see :attr:`address` after :meth:`bind`).
    rate : float
        Clock frequency (Hz), 1000 by default (seed 001: Ts = 1 ms).
    watchdog : float
        Seconds without a CMD after which the valve goes to ``safe_volts`` (0.05).
    safe_volts : float
        Valve command of the safe state (5 V, closed centre).
    """

    def __init__(self, rig=None, *, host: str = "127.0.0.1", port: int = 5555,
                 rate: float = 1000.0, watchdog: float = 0.05, safe_volts: float = 5.0,
                 seed: int | None = None) -> None:
        if rig is None:
            from servotune.models.pneumatic import PneumaticRig

            rig = PneumaticRig(seed=seed)
        self.rig = rig
        self.host = host
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port: expected an integer in [0, 65535], got {port!r}")
        self.port = port
        self.rate = check_positive_float("rate", rate)
        self.watchdog = check_positive_float("watchdog", watchdog)
        self.safe_volts = float(safe_volts)
        self.stats = ServerStats()
        self._sock: socket.socket | None = None
        self._running = False

    @property
    def address(self) -> tuple[str, int]:
        """The bound ``(host, port)``."""
        if self._sock is None:
            raise RuntimeError("server not bound")
        return self._sock.getsockname()[:2]

    def bind(self) -> tuple[str, int]:
        """Open and bind the socket; returns the address."""
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        sock.setblocking(False)
        try:
            sock.bind((self.host, self.port))
        except OSError as e:  # in use, no such address: the user's choice, one line
            sock.close()
            raise ValueError(f"port: cannot bind {self.host}:{self.port}: {e.strerror or e}") \
                from None
        self._sock = sock
        return self.address

    def stop(self) -> None:
        """Ask :meth:`serve_forever` to return after the current tick (signal-safe)."""
        self._running = False

    def serve_forever(self, *, duration: float | None = None, log=None) -> ServerStats:
        """Run the clock and answer requests until :meth:`stop` (or ``duration`` s)."""
        if self._sock is None:
            self.bind()
        sock = self._sock
        dt = 1.0 / self.rate
        rig = self.rig
        u_cmd = self.safe_volts
        t_last_cmd = -math.inf
        safe = True
        overrun = False  # a tick was late since the last STATE answer
        overrun_push = False  # ... since the last pushed SAMPLE
        sample = 0
        y = rig.y
        # the applied valve volts change only in rig.step() / rig.reset(): read them there,
        # not per answer (rig.state builds a full snapshot, several us before each reply)
        valve = rig.state.valve_volts
        pack = STATE_FMT.pack
        perf = time.perf_counter
        sleep = time.sleep
        recvfrom = sock.recvfrom
        sendto = sock.sendto
        parse = self._parse
        t0 = time.perf_counter()
        t_end = math.inf if duration is None else t0 + duration
        next_tick = t0 + dt
        # subscriber address -> time of its last datagram (see the module doc: push mode)
        subs: dict = {}
        t_other = -math.inf  # last datagram from a client that is not subscribed
        self._running = True
        st = self.stats
        try:
            while self._running:
                now = time.perf_counter()
                if now >= t_end:
                    break
                due = now >= next_tick
                if not due:
                    if subs and now - t_other > SUBSCRIPTION_TIMEOUT:
                        # only subscribers: sleep to the tick and take the datagrams then,
                        # so a CMD costs its sender no wake-up of this process (one
                        # wake-up per tick, not two); a client that asks and waits keeps
                        # the prompt select below for SUBSCRIPTION_TIMEOUT after it spoke
                        sleep(next_tick - now)
                        continue
                    ready, _, _ = select.select([sock], [], [], next_tick - now)
                    if not ready:
                        continue
                if not due or subs:
                    while True:
                        try:
                            data, addr = recvfrom(_RX_BUF)
                        except (BlockingIOError, InterruptedError):
                            break
                        except OSError:  # e.g. ICMP error from a vanished client
                            break
                        st.packets += 1
                        kind, seq, volts = parse(data)
                        if kind is None:
                            st.bad_packets += 1
                            continue
                        t_rx = perf()
                        subscribed = addr in subs
                        if subscribed:
                            subs[addr] = t_rx  # any datagram keeps a subscription alive
                        refused = 0
                        if kind == CMD:
                            u_cmd = volts
                            t_last_cmd = t_rx
                            safe = False
                            st.commands += 1
                            if subscribed:
                                continue  # the next pushed SAMPLE is the answer
                        elif kind == RESET:
                            y = rig.reset()
                            valve = rig.state.valve_volts
                        elif kind == SUBSCRIBE:
                            if subscribed or len(subs) < MAX_SUBSCRIBERS:
                                if not subscribed:
                                    st.subscriptions += 1
                                subs[addr] = t_rx
                            else:
                                refused = FLAG_REFUSED
                        elif kind == UNSUBSCRIBE:
                            subs.pop(addr, None)
                        if addr not in subs:
                            t_other = t_rx
                        flags = (FLAG_WATCHDOG if safe else 0) | \
                            (FLAG_OVERRUN if overrun else 0) | refused
                        overrun = False
                        try:
                            sendto(pack(MAGIC, VERSION, STATE, seq, sample, perf() - t0, y, valve,
                                        flags, st.bad_packets), addr)
                        except OSError:
                            pass  # a client that cannot be reached is the client's problem
                if not due:
                    continue
                # watchdog first: a silent client must not keep the valve open
                if now - t_last_cmd > self.watchdog:
                    if not safe:
                        st.watchdog_trips += 1
                        if log:
                            log(f"watchdog: no command for {1e3 * self.watchdog:.0f} ms,"
                                f" valve to safe {self.safe_volts} V")
                    safe = True
                u = self.safe_volts if safe else u_cmd
                y = rig.step(u, dt)
                valve = rig.state.valve_volts
                sample += 1
                st.ticks += 1
                late = now - next_tick
                if late > dt:
                    st.late_ticks += 1
                    overrun = True
                    overrun_push = bool(subs)
                st.max_lateness = max(st.max_lateness, late)
                next_tick += dt
                if now - next_tick > 0.1:
                    # more than 100 ms behind (suspended process): drop the backlog
                    # instead of running the plant at full speed to catch up
                    next_tick = now + dt
                if subs:
                    flags = (FLAG_WATCHDOG if safe else 0) | \
                        (FLAG_OVERRUN if overrun_push else 0)
                    overrun_push = False
                    self._push(pack(MAGIC, VERSION, SAMPLE, 0, sample, perf() - t0, y,
                                    valve, flags, st.bad_packets), subs, now, log)
        finally:
            self._running = False
        return st

    def _push(self, msg: bytes, subs: dict, now: float, log) -> None:
        """Send this tick's SAMPLE to every live subscriber; drop the lapsed ones."""
        st = self.stats
        sendto = self._sock.sendto
        for addr, seen in list(subs.items()):
            if now - seen > SUBSCRIPTION_TIMEOUT:
                del subs[addr]
                st.lapsed += 1
                if log:
                    log(f"subscription of {addr[0]}:{addr[1]} lapsed (silent for "
                        f"{SUBSCRIPTION_TIMEOUT:g} s)")
                continue
            try:
                sendto(msg, addr)
                st.pushed += 1
            except OSError:
                pass  # a subscriber that cannot be reached lapses on its own

    @staticmethod
    def _parse(data: bytes) -> tuple[int | None, int, float]:
        """``(type, seq, volts)`` of a valid request, ``(None, 0, 0)`` otherwise."""
        if len(data) < HEADER.size:
            return None, 0, 0.0
        magic, ver, kind, seq = HEADER.unpack_from(data)
        if magic != MAGIC or ver != VERSION:
            return None, 0, 0.0
        if kind == CMD and len(data) == CMD_FMT.size:
            volts = CMD_FMT.unpack(data)[4]
            if not math.isfinite(volts):
                return None, 0, 0.0
            return CMD, seq, volts
        if kind in (READ, RESET, SUBSCRIBE, UNSUBSCRIBE) and len(data) == HEADER.size:
            return kind, seq, 0.0
        return None, 0, 0.0

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None



def serve(*, host: str = "127.0.0.1", port: int = 5555, params=None, seed: int | None = None,
          rate: float = 1000.0, watchdog: float = 0.05, duration: float | None = None,
          quiet: bool = False, realtime: bool = False, cpu: int = 0) -> ServerStats:
    """Build the rig, bind, print ``listening on HOST:PORT`` and serve until SIGINT/SIGTERM.

    The first stdout line is the bound address (useful with ``port=0``). ``realtime``
    asks for SCHED_FIFO, pins the process to ``cpu`` and holds the garbage collector off
    (:func:`servotune.hil.clock.realtime`); CPU 0 by default because the HIL runner pins
    itself to the last CPU, and two FIFO tasks of equal priority on one CPU do not
    preempt each other.
    """
    from servotune.hil.clock import realtime as realtime_block
    from servotune.models.pneumatic import PneumaticRig, RigParams

    if params is not None and not isinstance(params, RigParams):
        params = RigParams.load(params)
    rate = check_positive_float("rate", rate)
    watchdog = check_positive_float("watchdog", watchdog)
    if duration is not None:
        duration = check_positive_float("duration", duration)
    rig = PneumaticRig(params, seed=seed)
    rig.step(5.0, 1.0 / rate)  # compile/load the jitted kernel before the clock starts
    rig.reset()
    server = RigServer(rig, host=host, port=port, rate=rate, watchdog=watchdog)

    def log(msg: str) -> None:
        if not quiet:
            print(f"rig server: {msg}", file=sys.stderr, flush=True)

    h, p = server.bind()
    print(f"rig server listening on {h}:{p} (pid {os.getpid()}, {rate:g} Hz, "
          f"watchdog {1e3 * watchdog:g} ms)", flush=True)

    def on_signal(signum, frame) -> None:
        server.stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with realtime_block(realtime, cpu=cpu) as status:
            if realtime:
                log(f"realtime: SCHED_FIFO {status.sched_fifo}, cpu {status.cpu}")
            stats = server.serve_forever(duration=duration, log=log)
    finally:
        for s, h_old in old.items():
            signal.signal(s, h_old)
        server.close()
    log(f"stopped: {stats.summary()}")
    return stats


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by ``python -m servotune.hil.rig.server`` and ``servotune rig serve``."""
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback)")
    p.add_argument("--port", type=int, default=5555, help="UDP port, 0 for any free port "
                   "(default: 5555)")
    p.add_argument("--params", default=None, help="rig parameter JSON, RigParams.to_dict "
                   "(default: the built-in rig)")
    p.add_argument("--seed", type=int, default=None, help="sensor noise seed (default: none, "
                   "fresh entropy)")
    p.add_argument("--rate", type=float, default=1000.0, help="clock rate, Hz (default 1000)")
    p.add_argument("--watchdog", type=float, default=0.05,
                   help="seconds without a command before the valve goes safe (default: 0.05)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many s "
                   "(default: run until stopped)")
    p.add_argument("--quiet", action="store_true", help="no log on stderr")
    p.add_argument("--realtime", action="store_true",
                   help="SCHED_FIFO, pinned CPU, GC off (needs CAP_SYS_NICE)")
    p.add_argument("--cpu", type=int, default=0, help="CPU to pin to with --realtime (default: 0)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m servotune.hil.rig.server",
                                description="virtual servo-pneumatic rig on UDP")
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        serve(host=args.host, port=args.port, params=args.params, seed=args.seed,
              rate=args.rate, watchdog=args.watchdog, duration=args.duration,
              quiet=args.quiet, realtime=args.realtime, cpu=args.cpu)
    except (ValueError, TypeError, OSError) as e:
        print(f"rig server: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
