"""The virtual rig as a separate real-time process on UDP, and the client that talks to it.

Seed 001 chapters 3.5-3.6: in HIL the controller is a swappable software component and
the rig may be real or virtual. :class:`RigServer` plays the real target: it steps a
:class:`~servotune.models.pneumatic.PneumaticRig` on its own clock (1 kHz default),
whether or not anybody listens, so a late client sees the plant move on without it. A
drive-style watchdog puts the valve in its safe centre when commands stop arriving.

Protocol (all little-endian, one datagram per message; README "UDP rig protocol")::

    header   "<2sBBI"  magic b"ST", version 1, type, sequence number (uint32)
    CMD  1   header + "<d" valve volts            client -> server (feeds the watchdog)
    READ 3   header                               client -> server
    RESET 4  header                               client -> server (rig back to rest)
    SUBSCRIBE 5    header                         client -> server (start/renew the push)
    UNSUBSCRIBE 7  header                         client -> server (end the push)
    STATE 2  header + "<QdddII"                   server -> client, echoes the sequence
             sample index, server time (s since start), sensor volts, applied valve volts,
             flags (bit 0: watchdog safe state, bit 1: deadline missed since last STATE,
             bit 2: subscription refused), count of malformed packets received so far
    SAMPLE 6 same layout as STATE, sequence 0     server -> subscriber, once per tick

Two ways to read the rig:

* request/answer: every request (CMD, READ, RESET) is answered by one STATE carrying the
  latest sample. One round trip per read: the client waits for the server process.
* push (the HIL default): after SUBSCRIBE the server sends a SAMPLE to the subscriber at
  every tick of its clock, right after stepping the plant, and stops answering that
  client's CMDs (the next SAMPLE carries their effect). The client never waits: it takes
  the newest SAMPLE in its socket buffer. The same information as a READ (the latest
  sample, 0-1 ms old because the server runs on its own clock) at one send per tick
  instead of two plus a wait. A subscription lapses after
  :data:`SUBSCRIPTION_TIMEOUT` s without any datagram from the subscriber (a CMD or a
  renewed SUBSCRIBE), so a vanished client is not pushed to forever; at most
  :data:`MAX_SUBSCRIBERS` at a time, further SUBSCRIBEs are answered with bit 2 set.
  While all its clients are subscribers the server sleeps to each tick and handles the
  datagrams queued by then just before stepping the plant (one wake-up per tick; a
  subscriber's CMD costs it no wake-up of the server process); for
  :data:`SUBSCRIPTION_TIMEOUT` s after a datagram from a client that is not subscribed it
  waits on the socket again, so requests are answered at once. The client side
  (:meth:`RigClient.latest`) drops samples left behind in a full socket buffer and
  re-subscribes when the server answers its CMDs (README, "UDP rig protocol").

A CMD takes effect at the next tick of the server clock (like a D/A write before the next
conversion). Anything else (wrong size, magic, version or type, non-finite volts) is
counted and dropped.

Run it with ``python -m servotune.hil.rig_server --port 5555`` or ``servotune rig serve``.
"""

from __future__ import annotations

import argparse
import math
import os
import select
import signal
import socket
import struct
import sys
import time
from dataclasses import dataclass

from servotune._checks import check_positive_float
from servotune.hil.io.base import LinkLost

__all__ = ["RigServer", "RigClient", "RigReply", "LinkStats", "SubscriptionRefused",
           "ServerNotRunning",
           "serve", "main", "MAGIC",
           "VERSION", "CMD", "STATE", "READ", "RESET", "HEADER", "STATE_FMT",
           "SUBSCRIBE", "UNSUBSCRIBE", "SAMPLE", "FLAG_WATCHDOG", "FLAG_OVERRUN",
           "FLAG_REFUSED", "SUBSCRIPTION_TIMEOUT", "MAX_SUBSCRIBERS", "MAX_SAMPLE_AGE"]

MAGIC = b"ST"
VERSION = 1
CMD, STATE, READ, RESET, SUBSCRIBE, SAMPLE, UNSUBSCRIBE = 1, 2, 3, 4, 5, 6, 7
HEADER = struct.Struct("<2sBBI")
CMD_FMT = struct.Struct("<2sBBId")
STATE_FMT = struct.Struct("<2sBBIQdddII")
FLAG_WATCHDOG = 1
FLAG_OVERRUN = 2
FLAG_REFUSED = 4
#: seconds without any datagram from a subscriber after which its push stops
SUBSCRIPTION_TIMEOUT = 1.0
#: subscribers served at once (each costs the server one send per tick)
MAX_SUBSCRIBERS = 4
#: receive buffer: anything longer than the longest valid message is malformed anyway
_RX_BUF = 2048


@dataclass(frozen=True)
class RigReply:
    """One STATE message: the server's latest sample."""

    seq: int
    sample: int
    server_time: float
    sensor_volts: float
    valve_volts: float
    flags: int
    bad_packets: int

    @property
    def watchdog(self) -> bool:
        """True when the server holds the valve in its safe centre (no recent CMD)."""
        return bool(self.flags & FLAG_WATCHDOG)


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


@dataclass
class LinkStats:
    """Client-side link statistics.

    ``received`` counts answered requests and pushed samples; ``lost`` counts requests
    that got no answer in time and, in push mode, samples missing from the sequence of
    sample indices (dropped on the way); ``superseded`` counts pushed samples that
    arrived but were replaced by a newer one before anybody read them.
    """

    sent: int = 0
    received: int = 0
    lost: int = 0
    acks: int = 0
    stale: int = 0
    bad: int = 0
    superseded: int = 0
    rtt_sum: float = 0.0
    rtt_max: float = 0.0
    answers: int = 0

    @property
    def rtt_mean(self) -> float:
        """Mean round-trip time of answered requests (s); nan when none was awaited."""
        return self.rtt_sum / self.answers if self.answers else math.nan

    @property
    def loss_rate(self) -> float:
        """Fraction of awaited answers and pushed samples that never arrived."""
        n = self.received + self.lost
        return self.lost / n if n else 0.0

    def summary(self) -> str:
        return (f"sent {self.sent}, received {self.received}, lost {self.lost} "
                f"({100 * self.loss_rate:.3f} %), command acks {self.acks}, "
                f"stale {self.stale}, superseded {self.superseded}, malformed {self.bad}, "
                f"rtt mean {1e6 * self.rtt_mean:.0f} us max {1e6 * self.rtt_max:.0f} us")


class SubscriptionRefused(LinkLost):
    """The server serves :data:`MAX_SUBSCRIBERS` subscribers already."""


class ServerNotRunning(LinkLost):
    """Nothing listens on the server's port (ICMP port unreachable)."""


#: a subscribed client renews its subscription when it has sent nothing for this long
RENEW_AFTER = SUBSCRIPTION_TIMEOUT / 4
#: a pushed sample older than this (s) on arrival was left behind in a full socket buffer
#: (the kernel drops the newer ones) and is not taken as the rig's present state
MAX_SAMPLE_AGE = 0.05
#: allowed drift of the server's clock against the client's (s/s) in that age estimate
_CLOCK_DRIFT = 1e-3


class RigClient:
    """UDP client of a :class:`RigServer` (used by :class:`servotune.hil.io.udp.UDPRig`).

    Two ways to read (module doc): :meth:`read` / :meth:`exchange` ask and wait for the
    answer; after :meth:`subscribe`, :meth:`latest` takes the newest sample the server
    pushed, without waiting.

    Parameters
    ----------
    host, port : str, int
        Server address.
    timeout : float
        Seconds to wait for the answer of one request before raising :class:`LinkLost`.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 5555, *,
                 timeout: float = 0.05) -> None:
        self.host = host
        self.port = int(port)
        self.timeout = check_positive_float("timeout", timeout)
        self.stats = LinkStats()
        self._seq = 0
        # fire-and-forget messages whose STATE answer may still arrive: seq -> type
        self._pending: dict[int, int] = {}
        self.subscribed = False
        self._subscribing = False  # a SUBSCRIBE awaits its answer: pushes are welcome
        self._last_sample = -1  # highest sample index seen (pushed or answered)
        self._last_server_time = -math.inf
        self._unread: RigReply | None = None  # newest push taken while awaiting a request
        self._t_sent = -math.inf
        self._t_nudged = -math.inf
        self._refusal: str | None = None  # why the server stopped pushing to us, if it did
        self._conn_refused = False  # an ICMP refusal seen by a send
        # min over samples of (local arrival time - server time): the age reference
        self._offset = math.inf
        self._t_offset = 0.0
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        # connect(): only the server's datagrams arrive, and a dead server's ICMP
        # "port unreachable" surfaces as ConnectionRefusedError instead of silence
        self._sock.connect((host, self.port))
        self._sock.setblocking(False)
        self._rlist = [self._sock]  # select()'s argument, built once

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        return self._seq

    def _send(self, data: bytes) -> None:
        try:
            self._sock.send(data)
        except ConnectionRefusedError:
            self._conn_refused = True  # reported by the next latest()
        except OSError:
            pass  # counted as a loss when the answer does not come
        self.stats.sent += 1
        self._t_sent = time.perf_counter()

    def _send_unanswered(self, kind: int, volts: float = 0.0) -> int:
        seq = self._next_seq()
        if len(self._pending) > 1024:
            self._pending.clear()
        self._pending[seq] = kind
        if kind == CMD:
            self._send(CMD_FMT.pack(MAGIC, VERSION, CMD, seq, float(volts)))
        else:
            self._send(HEADER.pack(MAGIC, VERSION, kind, seq))
        return seq

    def command(self, volts: float) -> int:
        """Send a valve command without waiting; returns its sequence number."""
        return self._send_unanswered(CMD, volts)

    def request(self, kind: int, volts: float = 0.0, *, timeout: float | None = None
                ) -> RigReply:
        """Send CMD/READ/RESET/SUBSCRIBE and wait for the STATE with the same sequence."""
        seq = self._next_seq()
        if kind == CMD:
            if self.subscribed:
                raise RuntimeError("exchange: the server does not answer a subscriber's "
                                   "commands; use command() and latest()")
            msg = CMD_FMT.pack(MAGIC, VERSION, CMD, seq, float(volts))
        elif kind in (READ, RESET, SUBSCRIBE):
            msg = HEADER.pack(MAGIC, VERSION, kind, seq)
        else:
            raise ValueError(f"kind: expected CMD, READ, RESET or SUBSCRIBE, got {kind!r}")
        t0 = time.perf_counter()
        self._send(msg)
        return self._await(seq, t0, self.timeout if timeout is None else timeout)

    def read(self, *, timeout: float | None = None) -> RigReply:
        """Latest sample (does not feed the server's watchdog)."""
        return self.request(READ, timeout=timeout)

    def exchange(self, volts: float, *, timeout: float | None = None) -> RigReply:
        """Command the valve and get the latest sample in one round trip."""
        return self.request(CMD, volts, timeout=timeout)

    def reset(self, *, timeout: float | None = None) -> RigReply:
        """Put the server's rig back to rest (mid-stroke, valve centred)."""
        return self.request(RESET, timeout=timeout)

    def subscribe(self, *, timeout: float | None = None) -> RigReply:
        """Ask the server to push every tick's sample; returns its answer (latest sample).

        Raises :class:`SubscriptionRefused` when the server is full, :class:`LinkLost`
        when it does not answer.
        """
        self._subscribing = True
        try:
            reply = self.request(SUBSCRIBE, timeout=timeout)
        finally:
            self._subscribing = False
        if reply.flags & FLAG_REFUSED:
            raise SubscriptionRefused(
                f"rig server {self.host}:{self.port} refused the subscription: it serves "
                f"{MAX_SUBSCRIBERS} subscribers already")
        self.subscribed = True
        self._refusal = None
        # the stream starts after this answer: no gap to count before it, nothing older kept
        self._last_sample = reply.sample
        self._last_server_time = reply.server_time
        self._unread = None
        # a fresh answer: the reference of the pushed samples' age (see latest())
        self._t_offset = time.perf_counter()
        self._offset = self._t_offset - reply.server_time
        return reply

    def unsubscribe(self) -> None:
        """End the push (fire-and-forget; the subscription would lapse anyway)."""
        if self.subscribed:
            self.subscribed = False
            self._send_unanswered(UNSUBSCRIBE)

    def latest(self) -> RigReply | None:
        """The newest pushed sample not returned before, or None; never waits.

        Drains the socket: older samples found with it count as ``superseded``, samples
        older than :data:`MAX_SAMPLE_AGE` on arrival (left behind by a pause that filled
        the socket buffer) as ``stale``. Renews the subscription when nothing was sent for
        ``RENEW_AFTER`` s, and at once when the server shows it no longer pushes to
        this client (it answered a CMD). Raises :class:`LinkLost` when the server's port is
        closed (ICMP port unreachable), :class:`SubscriptionRefused` when a renewal was
        refused.
        """
        if not self.subscribed:
            raise RuntimeError("latest: call subscribe() first")
        if self._refusal is not None:
            raise SubscriptionRefused(self._refusal)
        if self._conn_refused:
            self._conn_refused = False
            raise ServerNotRunning(f"rig server {self.host}:{self.port}: connection refused "
                           "(server not running)")
        perf = time.perf_counter
        if perf() - self._t_sent > RENEW_AFTER:
            self._send_unanswered(SUBSCRIBE)
        newest, self._unread = self._unread, None
        recv = self._sock.recv
        take = self._take
        while True:
            try:
                data = recv(_RX_BUF)
            except (BlockingIOError, InterruptedError):
                return newest
            except ConnectionRefusedError:
                raise ServerNotRunning(f"rig server {self.host}:{self.port}: connection refused "
                               "(server not running)") from None
            reply = take(data, -1)
            if reply is None:
                continue
            # age on arrival against the least (arrival - server time) seen, allowed to
            # creep by _CLOCK_DRIFT so a slowly drifting server clock is not "old"
            now = perf()
            d = now - reply.server_time
            ref = self._offset + _CLOCK_DRIFT * (now - self._t_offset)
            if d < ref:
                self._offset, self._t_offset, ref = d, now, d
            if d - ref > MAX_SAMPLE_AGE:
                self.stats.stale += 1
                self.stats.received -= 1  # counted by _take, but not taken
                continue
            if newest is not None:
                self.stats.superseded += 1
            newest = reply

    def _nudge(self, kind: int) -> None:
        """Send SUBSCRIBE/UNSUBSCRIBE to correct the server's view of us, at most every 10 ms
        (every datagram that shows the mismatch would otherwise trigger one)."""
        now = time.perf_counter()
        if now - self._t_nudged > 0.01:
            self._t_nudged = now
            self._send_unanswered(kind)

    def _take(self, data: bytes, seq: int) -> RigReply | None:
        """Sort one datagram: the awaited answer ``seq`` or a new SAMPLE is returned,
        acks, stale answers, old samples and garbage are counted."""
        st = self.stats
        if len(data) != STATE_FMT.size:
            st.bad += 1
            return None
        magic, ver, kind, rseq, *rest = STATE_FMT.unpack(data)
        if magic != MAGIC or ver != VERSION:
            st.bad += 1
            return None
        if kind == SAMPLE:
            if not (self.subscribed or self._subscribing):
                # the server still pushes to us (an answer to SUBSCRIBE was lost and we went
                # on without push): tell it to stop, at most every 10 ms; not a sample of ours
                self._nudge(UNSUBSCRIBE)
                return None
            sample, server_time = rest[0], rest[1]
            if server_time < self._last_server_time - 0.1:
                # the server's clock went back: a restarted server, a new sample stream
                self._last_sample = -1
                self._offset = math.inf
            self._last_server_time = server_time
            if sample <= self._last_sample:
                st.stale += 1  # reordered: older than one already taken
                if sample < self._last_sample and st.lost > 0:
                    st.lost -= 1  # ... and counted as lost in a gap: it came after all
                return None
            if self._last_sample >= 0:
                st.lost += sample - self._last_sample - 1
            self._last_sample = sample
            st.received += 1
            return RigReply(rseq, *rest)
        if kind != STATE:
            st.bad += 1
            return None
        if rseq == seq:
            return RigReply(rseq, *rest)
        sent = self._pending.pop(rseq, None)
        if sent is None:
            st.stale += 1  # a late answer to a request that already timed out
            return None
        st.acks += 1  # the answer to a fire-and-forget message
        if self.subscribed:
            if sent == SUBSCRIBE:
                if rest[4] & FLAG_REFUSED:
                    self._refusal = (f"rig server {self.host}:{self.port} refused to renew "
                                     f"the subscription: it serves {MAX_SUBSCRIBERS} "
                                     "subscribers already")
                else:  # pushes resume after this sample: no gap to count before it
                    self._last_sample = max(self._last_sample, rest[0])
            elif sent == CMD:
                # a subscriber's CMDs are not answered: the server has lost the
                # subscription (lapsed, restarted); ask again, at most every 10 ms
                self._last_sample = max(self._last_sample, rest[0])
                self._nudge(SUBSCRIBE)
        return None

    def _await(self, seq: int, t0: float, timeout: float) -> RigReply:
        deadline = t0 + timeout
        st = self.stats
        perf = time.perf_counter
        rlist = self._rlist
        recv = self._sock.recv
        while True:
            remaining = deadline - perf()
            if remaining <= 0:
                st.lost += 1
                raise LinkLost(f"rig server {self.host}:{self.port}: no answer within "
                               f"{1e3 * timeout:.1f} ms (request {seq})")
            # select, not poll/epoll: their millisecond timeouts would round a 0.5 ms
            # reply timeout up to 1 ms
            ready, _, _ = select.select(rlist, (), (), remaining)
            if not ready:
                continue
            try:
                data = recv(_RX_BUF)
            except (BlockingIOError, InterruptedError):
                continue
            except ConnectionRefusedError:
                st.lost += 1
                raise ServerNotRunning(f"rig server {self.host}:{self.port}: connection refused "
                               "(server not running)") from None
            reply = self._take(data, seq)
            if reply is None:
                continue
            if reply.seq != seq or data[3] == SAMPLE:
                if self._unread is not None:
                    st.superseded += 1
                self._unread = reply  # a push that came first: keep it for latest()
                continue
            # the answer carries the latest sample (after a RESET: the reset state); an
            # earlier push is older, and a later push of the same index must not win
            if self._unread is not None and self._unread.sample <= reply.sample:
                self._unread = None
                st.superseded += 1
            if self.subscribed:
                self._last_sample = max(self._last_sample, reply.sample)
            rtt = perf() - t0
            st.received += 1
            st.answers += 1
            st.rtt_sum += rtt
            st.rtt_max = max(st.rtt_max, rtt)
            return reply

    def close(self) -> None:
        try:
            self.unsubscribe()
        except OSError:
            pass
        self._sock.close()

    def __enter__(self) -> RigClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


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
    """Options shared by ``python -m servotune.hil.rig_server`` and ``servotune rig serve``."""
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
    p = argparse.ArgumentParser(prog="python -m servotune.hil.rig_server",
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
