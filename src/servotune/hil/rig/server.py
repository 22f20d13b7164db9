"""The virtual rig as a separate real-time process on UDP (``servotune rig serve``).

The pneumatic thesis, chapters 3.5-3.6: in HIL the controller is a swappable software
component and the rig may be real or virtual. :class:`RigServer` plays the real target: it
steps a :class:`~servotune.models.pneumatic.PneumaticRig` on its own clock (1 kHz default),
whether or not anybody listens, so a late client sees the plant move on without it. A
drive-style watchdog puts the valve in its safe centre when the owner's commands stop.

The protocol -- messages, sessions and the owner lease, authentication, push budget, rate
limits and the threat model -- is specified in docs/reference/rig-protocol.md; layouts and
constants are in :mod:`servotune.hil.rig.protocol`. In short: one controlling client at a
time (the owner lease, taken by a control session's first CMD or RESET and fed by its
CMDs); CMD and RESET from anybody else are refused and counted; read-only observers may
READ and subscribe; with a pre-shared key every datagram is authenticated.

Run it with ``python -m servotune.hil.rig.server --port 5555`` or ``servotune rig serve``.
"""

from __future__ import annotations

import argparse
import errno
import math
import os
import select
import signal
import socket
import sys
import time
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from hmac import compare_digest

from servotune._checks import check_positive_float
from servotune.hil.clock import heap_frozen
from servotune.hil.clock import realtime as realtime_block
from servotune.hil.rig.protocol import (
    BYE,
    CMD,
    CMD_FMT,
    FLAG_CLAMPED,
    FLAG_NOT_OWNER,
    FLAG_OVERRUN,
    FLAG_REFUSED,
    FLAG_WATCHDOG,
    HEADER,
    HELLO,
    HELLO_PAD,
    MAGIC,
    MAX_PAD,
    MAX_RATE,
    MAX_SESSIONS,
    MAX_SUBSCRIBERS,
    PUSH_CREDIT_MAX,
    PUSH_FACTOR,
    READ,
    REJECT,
    REJECT_AUTH,
    REJECT_NO_SESSION,
    RESET,
    ROLE_CONTROL,
    ROLE_OBSERVE,
    RX_BUF,
    SAMPLE,
    SESSION_TIMEOUT,
    STATE,
    STATE_FMT,
    SUBSCRIBE,
    SUBSCRIPTION_TIMEOUT,
    TAG_SIZE,
    TRAILER,
    UNSUBSCRIBE,
    V2_CMD,
    V2_HELLO,
    V2_REJECT,
    V2_STATE,
    V2_WELCOME,
    V_MAX,
    V_MIN,
    VERSION_1,
    VERSION_2,
    WELCOME,
    WELCOME_BUSY,
    WELCOME_FULL,
    WELCOME_OK,
    is_loopback,
    late_us,
    load_key,
    session_key,
    tag,
)

__all__ = ["RigServer", "ServerStats", "serve", "add_arguments", "main", "MAX_WAIT"]

#: longest single wait of the server loop (s): SIGINT/SIGTERM and ``duration`` are
#: honoured within this time at any clock rate
MAX_WAIT = 0.05
#: datagrams taken at a due tick before the plant is stepped (the tick is served first)
TICK_BATCH = 64
#: datagrams handled between two looks at the clock while draining the socket
CLOCK_CHECK = 16
#: sources whose rate-limit buckets are kept (the table is cleared when it is full)
MAX_SOURCES = 4096
#: HELLO client nonces remembered against replays
MAX_NONCES = 4096
_NO_TAG = bytes(TAG_SIZE)
_V2_HELLO_SIZE = HEADER.size + V2_HELLO.size + HELLO_PAD + TRAILER.size
_V2_MIN = HEADER.size + TRAILER.size


@dataclass
class ServerStats:
    """Counters of a running server (printed on shutdown).

    Attributes
    ----------
    ticks : int
        Plant steps.
    packets : int
        Datagrams received.
    bad_packets : int
        Malformed datagrams (wrong size, magic, version, type; NaN command).
    commands : int
        Commands applied (the owner's).
    watchdog_trips : int
        Times the valve went to its safe centre for lack of the owner's commands.
    late_ticks : int
        Ticks later than one period.
    max_lateness : float
        Largest tick lateness (s).
    pushed : int
        SAMPLE datagrams pushed.
    subscriptions : int
        Push streams started.
    lapsed : int
        Push streams ended by the subscriber's silence.
    refused : int
        CMD / RESET refused: the sender does not hold the owner lease.
    clamped : int
        Commands outside 0-10 V, clamped before use.
    rate_limited : int
        Datagrams dropped by the per-source rate limit (not parsed, not answered).
    auth_failed : int
        Datagrams whose tag did not verify, or unauthenticated ones on a keyed server.
    replayed : int
        Datagrams whose counter was not above the session's last one (replays, reorders).
    no_session : int
        Version-2 datagrams naming an unknown session (answered with a short REJECT).
    throttled : int
        Pushes skipped because the subscriber had no push credit left.
    sessions : int
        Sessions opened.
    leases : int
        Times the owner lease was taken.
    """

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
    refused: int = 0
    clamped: int = 0
    rate_limited: int = 0
    auth_failed: int = 0
    replayed: int = 0
    no_session: int = 0
    throttled: int = 0
    sessions: int = 0
    leases: int = 0

    def summary(self) -> str:
        return (f"ticks {self.ticks}, packets {self.packets}, commands {self.commands}, "
                f"malformed {self.bad_packets}, watchdog trips {self.watchdog_trips}, "
                f"sessions {self.sessions}, leases {self.leases}, refused commands "
                f"{self.refused}, clamped {self.clamped}, rate-limited {self.rate_limited}, "
                f"auth failed {self.auth_failed}, replayed {self.replayed}, "
                f"subscriptions {self.subscriptions} (lapsed {self.lapsed}), "
                f"samples pushed {self.pushed} (throttled {self.throttled}), "
                f"late ticks {self.late_ticks}, max lateness {1e3 * self.max_lateness:.3f} ms")


class _Session:
    """One handshake's state on the server."""

    __slots__ = ("sid", "addr", "key", "role", "rx", "tx", "seen", "credit", "subscribed",
                 "ip_key")

    def __init__(self, sid: int, addr: tuple, key: bytes | None, role: int, now: float,
                 ip_key) -> None:
        self.sid = sid
        self.addr = addr
        self.key = key
        self.role = role
        self.rx = 0  # highest counter received
        self.tx = 0  # counter of the last datagram sent
        self.seen = now
        self.credit = 0.0  # push budget (bytes)
        self.subscribed = False
        self.ip_key = ip_key  # "source address" of the one-push-stream rule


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
        Clock frequency (Hz), 1000 by default (the pneumatic thesis: Ts = 1 ms); at most
        :data:`~servotune.hil.rig.protocol.MAX_RATE`.
    watchdog : float
        Seconds without a CMD from the owner after which the valve goes to ``safe_volts``
        (0.05); the owner lease lapses with it.
    safe_volts : float
        Valve command of the safe state (5 V, closed centre).
    seed : int, optional
        Sensor noise seed of the default rig.
    key : bytes, optional
        Pre-shared key: every datagram must then carry a valid tag (protocol version 2).
    insecure : bool
        Allow a non-loopback ``host`` without a key (anybody who reaches the port can then
        command the rig). Without it such a bind raises ValueError.
    """

    def __init__(self, rig=None, *, host: str = "127.0.0.1", port: int = 5555,
                 rate: float = 1000.0, watchdog: float = 0.05, safe_volts: float = 5.0,
                 seed: int | None = None, key: bytes | None = None,
                 insecure: bool = False) -> None:
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port: expected an integer in [0, 65535], got {port!r}")
        if not isinstance(host, str) or not host.strip():
            raise ValueError(f"host: expected an address or host name, got {host!r}")
        self.rate = check_rate(rate)
        self.watchdog = check_positive_float("watchdog", watchdog)
        self.safe_volts = float(safe_volts)
        if not V_MIN <= self.safe_volts <= V_MAX:
            raise ValueError(f"safe_volts: expected a value in [{V_MIN:g}, {V_MAX:g}] V, "
                             f"got {safe_volts!r}")
        if key is not None and (not isinstance(key, bytes) or not key):
            raise TypeError("key: expected non-empty bytes (see protocol.load_key)")
        self.host = host.strip()
        self.port = port
        self.loopback = is_loopback(self.host)
        if not self.loopback and key is None and not insecure:
            raise ValueError(f"host: {self.host} is not a loopback address: anybody who "
                             "reaches the port could command the valve; give a key file "
                             "(--key-file) or accept that explicitly (--insecure)")
        self.key = key
        self.insecure = bool(insecure) and key is None and not self.loopback
        if rig is None:
            # loaded on use: the rig model brings numba; the CLI's parser imports this module
            from servotune.models.pneumatic import PneumaticRig

            rig = PneumaticRig(seed=seed)
        self.rig = rig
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
        """Open and bind the socket; returns the address.

        Raises ValueError naming ``host`` (does not resolve, not an address of this
        machine) or ``port`` (in use, not permitted).
        """
        try:
            infos = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_DGRAM)
        except (socket.gaierror, UnicodeError) as e:
            raise ValueError(f"host: cannot resolve {self.host!r}: "
                             f"{getattr(e, 'strerror', None) or e}") from None
        family, _, _, _, sockaddr = infos[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        sock.setblocking(False)
        try:
            sock.bind(sockaddr)
        except OSError as e:  # the user's choice of address: one line naming it
            sock.close()
            if e.errno == errno.EADDRNOTAVAIL:
                raise ValueError(f"host: {self.host} is not an address of this machine") \
                    from None
            if e.errno == errno.EADDRINUSE:
                raise ValueError(f"port: {self.port} is in use on {self.host} (another rig "
                                 "server? --port 0 picks a free one)") from None
            if e.errno == errno.EACCES:
                raise ValueError(f"port: binding {self.host}:{self.port} is not permitted "
                                 "(ports below 1024 need privileges)") from None
            raise ValueError(f"host: cannot bind {self.host}:{self.port}: "
                             f"{e.strerror or e}") from None
        self._sock = sock
        return self.address

    def stop(self) -> None:
        """Ask :meth:`serve_forever` to return within :data:`MAX_WAIT` s (signal-safe)."""
        self._running = False

    # ---- the loop --------------------------------------------------------------------

    def serve_forever(self, *, duration: float | None = None, log=None) -> ServerStats:
        """Run the clock and answer requests until :meth:`stop` (or ``duration`` s).

        Parameters
        ----------
        duration : float, optional
            Seconds to serve; None: until :meth:`stop`.
        log : callable, optional
            ``log(message)`` for the server's events (lease, watchdog, lapses).

        Returns
        -------
        ServerStats
        """
        if self._sock is None:
            self.bind()
        self._log = log
        self._setup_state()
        sock = self._sock
        dt = 1.0 / self.rate
        perf = time.perf_counter
        sleep = time.sleep
        wait_on = [sock]
        drain = self._drain
        tick = self._tick
        t0 = self._t0 = perf()
        t_end = math.inf if duration is None else t0 + duration
        self._next_tick = t0 + dt
        self._running = True
        try:
            while self._running:
                now = perf()
                if now >= t_end:
                    break
                if now >= self._next_tick:
                    if now - self._next_tick > 0.1:
                        self._resumed(now)
                    # the tick first: at most TICK_BATCH queued datagrams (this period's
                    # commands), then the plant steps whatever else is waiting
                    drain(TICK_BATCH, now)
                    tick(now, dt)
                    continue
                wait = min(self._next_tick, t_end) - now
                if wait > MAX_WAIT:
                    wait = MAX_WAIT
                if self._subscribed and now - self._t_other > SUBSCRIPTION_TIMEOUT:
                    # only subscribers: sleep to the tick and take their datagrams then,
                    # one wake-up per tick; a client that asks and waits keeps the prompt
                    # select below for SUBSCRIPTION_TIMEOUT after it spoke
                    sleep(wait)
                    continue
                ready, _, _ = select.select(wait_on, (), (), wait)
                if ready:
                    drain(1 << 30, self._next_tick)
        finally:
            self._running = False
        return self.stats

    def _setup_state(self) -> None:
        rig = self.rig
        self._u_cmd = self.safe_volts
        self._t_last_cmd = -math.inf
        self._safe = True
        self._overrun = False  # a late tick since the last answer
        self._overrun_push = False  # ... since the last push
        self._clamped_flag = False
        self._sample = 0
        self._late_us = 0
        self._y = rig.y
        # the applied valve volts change only in rig.step() / rig.reset(): read them there
        self._valve = rig.state.valve_volts
        self._sessions: dict[int, _Session] = {}
        self._by_addr: dict[tuple, _Session] = {}
        self._subscribed = 0  # sessions with a push stream
        self._owner = None  # session id, or ("v1", addr) for a version-1 client
        self._t_owner_seen = -math.inf
        self._t_other = -math.inf  # last datagram from a client that is not subscribed
        self._buckets: dict[tuple, list] = {}
        self._nonces: OrderedDict[bytes, None] = OrderedDict()
        self._n_drained = 0
        self._src_rate = max(4.0 * self.rate, 4000.0)  # datagrams / s per source
        self._src_burst = max(self._src_rate * 0.05, 200.0)
        self._last_purge = 0.0
        self._t_resumed = -math.inf  # end of the last stall of the server itself

    def _resumed(self, now: float) -> None:
        """The server itself did not run for a while (suspended, starved): nobody is
        taken for silent, and no lease for free, because of that; their datagrams are
        still queued. Silence counts again from now, purging waits half a second."""
        self._t_resumed = now
        self._last_purge = now + 0.5

    def _drain(self, max_n: int, deadline: float) -> None:
        """Handle queued datagrams: at most ``max_n``, and none after ``deadline``."""
        recvfrom = self._sock.recvfrom
        handle = self._handle
        perf = time.perf_counter
        n = 0
        self._n_drained = 0
        while n < max_n:
            try:
                data, addr = recvfrom(RX_BUF)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP error from a vanished client
                break
            n += 1
            handle(data, addr)
            if n % CLOCK_CHECK == 0 and perf() >= deadline:
                break
        self._n_drained = n

    def _tick(self, now: float, dt: float) -> None:
        st = self.stats
        # watchdog first: a silent owner must not keep the valve open, whoever else talks
        if now - self._t_last_cmd > self.watchdog and not self._safe:
            st.watchdog_trips += 1
            self._safe = True
            self._u_cmd = self.safe_volts
            if self._log:
                self._log(f"watchdog: no command from the owner for "
                          f"{1e3 * self.watchdog:.0f} ms, valve to safe {self.safe_volts} V")
        rig = self.rig
        self._y = rig.step(self.safe_volts if self._safe else self._u_cmd, dt)
        self._valve = rig.state.valve_volts
        self._sample += 1
        st.ticks += 1
        late = now - self._next_tick
        self._late_us = late_us(late)
        if late > dt:
            st.late_ticks += 1
            self._overrun = True
            self._overrun_push = True
        if late > st.max_lateness:
            st.max_lateness = late
        self._next_tick += dt
        if now - self._next_tick > 0.1:
            # more than 100 ms behind (suspended process): drop the backlog instead of
            # running the plant at full speed to catch up; and forget nobody for having
            # been silent while the server itself was not running (their datagrams are
            # still queued)
            self._next_tick = now + dt
        if self._subscribed:
            self._push(now)
        if now - self._last_purge > 0.1:
            self._last_purge = now
            self._purge(now)

    # ---- datagrams -------------------------------------------------------------------

    def _handle(self, data: bytes, addr: tuple) -> None:
        st = self.stats
        st.packets += 1
        now = time.perf_counter()
        # per-source token bucket before any parsing: a flood costs a dict lookup each
        b = self._buckets.get(addr)
        if b is None:
            if len(self._buckets) >= MAX_SOURCES:
                self._buckets.clear()
            b = self._buckets[addr] = [self._src_burst, now]
        else:
            b[0] = min(self._src_burst, b[0] + (now - b[1]) * self._src_rate)
            b[1] = now
        if b[0] < 1.0:
            st.rate_limited += 1
            return
        b[0] -= 1.0
        n = len(data)
        if n < HEADER.size:
            st.bad_packets += 1
            return
        magic, ver, kind, seq = HEADER.unpack_from(data)
        if magic != MAGIC:
            st.bad_packets += 1
        elif ver == VERSION_2:
            self._handle_v2(data, n, kind, seq, addr, now)
        elif ver == VERSION_1:
            if self.key is not None:  # a keyed server speaks authenticated v2 only
                st.auth_failed += 1
                return
            self._handle_v1(data, n, kind, seq, addr, now)
        else:
            st.bad_packets += 1

    def _command_volts(self, volts: float) -> float | None:
        """Range check before any arithmetic: NaN is malformed, anything else clamped."""
        if volts != volts:  # NaN
            return None
        if volts < V_MIN or volts > V_MAX:
            self.stats.clamped += 1
            self._clamped_flag = True
            return V_MIN if volts < V_MIN else V_MAX
        return volts

    def _lease_held(self, now: float) -> bool:
        """Somebody holds the owner lease, or it lapsed but is still reserved for its
        session (the owner's session is alive, at most SESSION_TIMEOUT since it spoke)."""
        owner = self._owner
        seen = max(self._t_owner_seen, self._t_resumed)
        return owner is not None and now - seen <= SESSION_TIMEOUT and \
            (not isinstance(owner, int) or owner in self._sessions)

    def _may_command(self, who, now: float) -> bool:
        """Owner lease: ``who`` holds it, or takes it when it is free."""
        if self._owner == who:
            return True
        if self._lease_held(now):
            return False
        self._owner = who
        self._t_owner_seen = now
        self.stats.leases += 1
        if self._log:
            name = f"session {who:016x}" if isinstance(who, int) else \
                f"version-1 client {who[1][0]}:{who[1][1]}"
            self._log(f"owner lease to {name}")
        return True

    def _apply_cmd(self, volts: float, now: float) -> None:
        self._u_cmd = volts
        self._t_last_cmd = now
        self._safe = False
        self.stats.commands += 1

    def _apply_reset(self) -> None:
        """Rig back to rest with the valve centred: the held command does not re-apply."""
        self._y = self.rig.reset()
        self._valve = self.rig.state.valve_volts
        self._u_cmd = self.safe_volts
        self._safe = True
        self._t_last_cmd = -math.inf

    def _release_owner(self) -> None:
        self._owner = None
        self._safe = True
        self._u_cmd = self.safe_volts
        self._t_last_cmd = -math.inf

    def _flags(self, extra: int = 0) -> int:
        flags = (FLAG_WATCHDOG if self._safe else 0) | (FLAG_OVERRUN if self._overrun else 0) \
            | (FLAG_CLAMPED if self._clamped_flag else 0) | extra
        self._overrun = False
        self._clamped_flag = False
        return flags

    def _handle_v1(self, data: bytes, n: int, kind: int, seq: int, addr: tuple,
                   now: float) -> None:
        """Version 1: no session; the lease is held by the source address."""
        st = self.stats
        extra = 0
        who = ("v1", addr)
        if self._owner == who:
            self._t_owner_seen = now
        if kind == CMD and n == CMD_FMT.size:
            volts = self._command_volts(CMD_FMT.unpack(data)[4])
            if volts is None:
                st.bad_packets += 1
                return
            if self._may_command(who, now):
                self._apply_cmd(volts, now)
            else:
                st.refused += 1
                extra = FLAG_NOT_OWNER
        elif n != HEADER.size:
            st.bad_packets += 1
            return
        elif kind == RESET:
            if self._may_command(who, now):
                self._apply_reset()
            else:
                st.refused += 1
                extra = FLAG_NOT_OWNER
        elif kind == SUBSCRIBE:
            extra = FLAG_REFUSED  # push needs a version-2 session (address validated)
        elif kind not in (READ, UNSUBSCRIBE):
            st.bad_packets += 1
            return
        self._t_other = now
        try:
            self._sock.sendto(STATE_FMT.pack(
                MAGIC, VERSION_1, STATE, seq, self._sample, now - self._t0, self._y,
                self._valve, self._flags(extra), st.bad_packets), addr)
        except OSError:
            pass  # a client that cannot be reached is the client's problem

    def _reject(self, seq: int, reason: int, addr: tuple) -> None:
        try:
            self._sock.sendto(HEADER.pack(MAGIC, VERSION_2, REJECT, seq) +
                              V2_REJECT.pack(reason), addr)
        except OSError:
            pass

    def _handle_v2(self, data: bytes, n: int, kind: int, seq: int, addr: tuple,
                   now: float) -> None:
        st = self.stats
        if n < _V2_MIN:
            st.bad_packets += 1
            return
        if kind == HELLO:
            self._hello(data, n, seq, addr, now)
            return
        end = n - TRAILER.size
        sid, ctr, tg = TRAILER.unpack_from(data, end)
        sess = self._sessions.get(sid)
        if sess is None or sess.addr != addr:
            st.no_session += 1
            self._reject(seq, REJECT_NO_SESSION, addr)  # shorter than the datagram
            return
        if sess.key is not None and not compare_digest(tag(sess.key, data[:end], sid, ctr),
                                                       tg):
            st.auth_failed += 1
            return
        if ctr <= sess.rx:
            st.replayed += 1
            return
        sess.rx = ctr
        sess.seen = now
        if sess.subscribed:
            c = sess.credit + PUSH_FACTOR * n
            sess.credit = c if c < PUSH_CREDIT_MAX else PUSH_CREDIT_MAX
        is_owner = self._owner == sess.sid
        if is_owner:
            self._t_owner_seen = now
        plen = end - HEADER.size
        extra = 0
        if kind == CMD:
            if plen != V2_CMD.size:
                st.bad_packets += 1
                return
            volts = self._command_volts(V2_CMD.unpack_from(data, HEADER.size)[0])
            if volts is None:
                st.bad_packets += 1
                return
            if sess.role == ROLE_CONTROL and self._may_command(sess.sid, now):
                self._apply_cmd(volts, now)
                if sess.subscribed:
                    return  # the next pushed SAMPLE is the answer
            else:
                st.refused += 1
                extra = FLAG_NOT_OWNER
        elif kind == READ and plen == 0:
            pass
        elif kind == RESET and plen == 0:
            if sess.role == ROLE_CONTROL and self._may_command(sess.sid, now):
                self._apply_reset()
            else:
                st.refused += 1
                extra = FLAG_NOT_OWNER
        elif kind == SUBSCRIBE and plen <= MAX_PAD:
            controlling = is_owner or (sess.role == ROLE_CONTROL and
                                       not self._lease_held(now))
            if not self._subscribe(sess, n, controlling):
                extra = FLAG_REFUSED
        elif kind == UNSUBSCRIBE and plen == 0:
            self._unsubscribe(sess)
        elif kind == BYE and plen == 0:
            self._end_session(sess)
            return
        else:
            st.bad_packets += 1
            return
        if not sess.subscribed:
            self._t_other = now
        self._answer(sess, STATE, seq, self._flags(extra))

    def _subscribe(self, sess: _Session, n: int, controlling: bool) -> bool:
        """Start or renew a push stream; False when the observer slots are full."""
        if not sess.subscribed:
            if not controlling:
                observers = sum(1 for s in self._sessions.values()
                                if s.subscribed and s.sid != self._owner)
                if observers >= MAX_SUBSCRIBERS:
                    return False
            # at most one push stream per source address (per socket on loopback)
            for other in self._sessions.values():
                if other.subscribed and other.ip_key == sess.ip_key:
                    self._unsubscribe(other)
            sess.subscribed = True
            self._subscribed += 1
            self.stats.subscriptions += 1
            c = sess.credit + PUSH_FACTOR * n
            sess.credit = c if c < PUSH_CREDIT_MAX else PUSH_CREDIT_MAX
        return True

    def _unsubscribe(self, sess: _Session) -> None:
        if sess.subscribed:
            sess.subscribed = False
            sess.credit = 0.0
            self._subscribed -= 1

    def _end_session(self, sess: _Session) -> None:
        self._unsubscribe(sess)
        self._sessions.pop(sess.sid, None)
        if self._by_addr.get(sess.addr) is sess:
            del self._by_addr[sess.addr]
        if self._owner == sess.sid:
            self._release_owner()  # the owner left: valve to the safe centre at once

    def _hello(self, data: bytes, n: int, seq: int, addr: tuple, now: float) -> None:
        st = self.stats
        if n != _V2_HELLO_SIZE:
            st.bad_packets += 1
            return
        end = n - TRAILER.size
        role, cnonce = V2_HELLO.unpack_from(data, HEADER.size)
        _, _, tg = TRAILER.unpack_from(data, end)
        if role not in (ROLE_OBSERVE, ROLE_CONTROL):
            st.bad_packets += 1
            return
        if self.key is not None:
            if not compare_digest(tag(self.key, data[:end], 0, 0), tg):
                st.auth_failed += 1
                self._reject(seq, REJECT_AUTH, addr)  # 16 bytes for 96: no amplification
                return
            if cnonce in self._nonces:
                st.replayed += 1
                return
            self._nonces[cnonce] = None
            if len(self._nonces) > MAX_NONCES:
                self._nonces.popitem(last=False)
        old = self._by_addr.get(addr)
        if old is not None:  # the same socket starts over: its old session ends
            self._end_session(old)
        if len(self._sessions) >= MAX_SESSIONS and not self._evict():
            self._welcome(None, seq, addr, WELCOME_FULL, ROLE_OBSERVE, bytes(16), 0)
            return
        sid = int.from_bytes(os.urandom(8), "little") | 1
        snonce = os.urandom(16)
        key = None if self.key is None else session_key(self.key, cnonce, snonce, sid)
        result = WELCOME_OK
        granted = role
        if role == ROLE_CONTROL and self._lease_held(now):
            result, granted = WELCOME_BUSY, ROLE_OBSERVE
        host = addr[0]
        ip_key = addr if is_loopback_ip(host) else host
        sess = _Session(sid, addr, key, granted, now, ip_key)
        self._sessions[sid] = sess
        self._by_addr[addr] = sess
        st.sessions += 1
        self._t_other = now
        self._welcome(sess, seq, addr, result, granted, snonce, sid)

    def _welcome(self, sess: _Session | None, seq: int, addr: tuple, result: int, role: int,
                 snonce: bytes, sid: int) -> None:
        body = HEADER.pack(MAGIC, VERSION_2, WELCOME, seq) + V2_WELCOME.pack(
            result, role, 0, min(int(self.watchdog * 1e6), 0xFFFFFFFF),
            int(SUBSCRIPTION_TIMEOUT * 1e3), 0 if self.key is None else 1, snonce)
        key = sess.key if sess is not None else None
        t = _NO_TAG if key is None else tag(key, body, sid, 0)
        try:
            self._sock.sendto(body + TRAILER.pack(sid, 0, t), addr)
        except OSError:
            pass

    def _evict(self) -> bool:
        """Make room for a new session: forget the least recently seen non-owner one."""
        candidates = [s for s in self._sessions.values() if s.sid != self._owner]
        if not candidates:
            return False
        self._end_session(min(candidates, key=lambda s: s.seen))
        return True

    def _purge(self, now: float) -> None:
        """Lapse silent subscriptions, forget silent sessions, free a stale lease."""
        st = self.stats
        resumed = self._t_resumed
        for sess in list(self._sessions.values()):
            if sess.seen < resumed:
                sess.seen = resumed  # silent only since the server runs again
            if sess.subscribed and now - sess.seen > SUBSCRIPTION_TIMEOUT:
                self._unsubscribe(sess)
                st.lapsed += 1
                if self._log:
                    self._log(f"subscription of {sess.addr[0]}:{sess.addr[1]} lapsed (silent "
                              f"for {SUBSCRIPTION_TIMEOUT:g} s)")
            if now - sess.seen > SESSION_TIMEOUT:
                self._end_session(sess)
        if self._owner is not None and now - max(self._t_owner_seen, resumed) > \
                SESSION_TIMEOUT:
            self._release_owner()

    def _state_body(self, kind: int, seq: int, flags: int) -> bytes:
        return HEADER.pack(MAGIC, VERSION_2, kind, seq) + V2_STATE.pack(
            self._sample, time.perf_counter() - self._t0, self._y, self._valve, flags,
            self.stats.bad_packets, self._late_us)

    def _answer(self, sess: _Session, kind: int, seq: int, flags: int) -> bytes:
        body = self._state_body(kind, seq, flags)
        sess.tx += 1
        t = _NO_TAG if sess.key is None else tag(sess.key, body, sess.sid, sess.tx)
        msg = body + TRAILER.pack(sess.sid, sess.tx, t)
        try:
            self._sock.sendto(msg, sess.addr)
        except OSError:
            pass
        return msg

    def _push(self, now: float) -> None:
        """This tick's SAMPLE to every subscriber with push credit left."""
        st = self.stats
        flags = (FLAG_WATCHDOG if self._safe else 0) | \
            (FLAG_OVERRUN if self._overrun_push else 0) | \
            (FLAG_CLAMPED if self._clamped_flag else 0)
        self._overrun_push = False
        self._clamped_flag = False
        body = self._state_body(SAMPLE, 0, flags)
        size = len(body) + TRAILER.size
        sendto = self._sock.sendto
        for sess in self._sessions.values():
            if not sess.subscribed:
                continue
            if sess.credit < size:
                st.throttled += 1
                continue
            sess.credit -= size
            sess.tx += 1
            t = _NO_TAG if sess.key is None else tag(sess.key, body, sess.sid, sess.tx)
            try:
                sendto(body + TRAILER.pack(sess.sid, sess.tx, t), sess.addr)
                st.pushed += 1
            except OSError:
                pass  # a subscriber that cannot be reached lapses on its own

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def is_loopback_ip(ip: str) -> bool:
    """True for a loopback IP literal (the key of the one-push-stream-per-address rule).

    Parameters
    ----------
    ip : str
        An IP address as the socket reports it.
    """
    return ip.startswith("127.") or ip == "::1" or ip.startswith("::ffff:127.")


def check_rate(rate) -> float:
    """The server clock rate (Hz): positive and at most :data:`MAX_RATE`.

    Parameters
    ----------
    rate : float
        Clock rate (Hz); ValueError naming ``rate`` otherwise.
    """
    rate = check_positive_float("rate", rate)
    if rate > MAX_RATE:
        raise ValueError(f"rate: expected at most {MAX_RATE:g} Hz (one Python process "
                         f"cannot step the plant faster), got {rate:g}")
    return rate


def serve(*, host: str = "127.0.0.1", port: int = 5555, params=None, seed: int | None = None,
          rate: float = 1000.0, watchdog: float = 0.05, duration: float | None = None,
          quiet: bool = False, realtime: bool = False, cpu: int = 0,
          key_file: str | os.PathLike | None = None, insecure: bool = False) -> ServerStats:
    """Build the rig, bind, print ``listening on HOST:PORT`` and serve until SIGINT/SIGTERM.

    The first stdout line is the bound address (useful with ``port=0``). ``realtime``
    asks for SCHED_FIFO, pins the process to ``cpu`` and holds the garbage collector off
    (:func:`servotune.hil.clock.realtime`); CPU 0 by default because the HIL runner pins
    itself to the last CPU, and two FIFO tasks of equal priority on one CPU do not
    preempt each other. Every input is checked before the plant is built.

    Parameters
    ----------
    host, port : str, int
        Address to bind (loopback by default; ``port=0`` picks a free port).
    params : RigParams or path, optional
        Rig parameters (default: the built-in rig).
    seed : int, optional
        Sensor noise seed.
    rate : float
        Clock rate (Hz), at most :data:`~servotune.hil.rig.protocol.MAX_RATE`.
    watchdog : float
        Seconds without a command from the owner before the valve goes safe.
    duration : float, optional
        Stop after this many seconds.
    quiet : bool
        No log on stderr.
    realtime : bool
        SCHED_FIFO, pinned CPU, GC off.
    cpu : int
        CPU to pin to with ``realtime``.
    key_file : path, optional
        Pre-shared key file (needed for a non-loopback ``host`` unless ``insecure``).
    insecure : bool
        Allow a non-loopback ``host`` without a key (with a warning).

    Returns
    -------
    ServerStats
    """
    # loaded on use: the rig model brings numba; the CLI's parser imports this module
    from servotune.models.pneumatic import PneumaticRig, RigParams

    rate = check_rate(rate)
    watchdog = check_positive_float("watchdog", watchdog)
    if duration is not None:
        duration = check_positive_float("duration", duration)
    key = load_key(key_file) if key_file is not None else None
    if params is not None and not isinstance(params, RigParams):
        params = RigParams.load(params)
    rig = PneumaticRig(params, seed=seed)
    server = RigServer(rig, host=host, port=port, rate=rate, watchdog=watchdog, key=key,
                       insecure=insecure)

    def log(msg: str) -> None:
        if not quiet:
            print(f"rig server: {msg}", file=sys.stderr, flush=True)

    h, p = server.bind()
    if not server.loopback:
        warnings.warn(f"rig server: {server.host} is not a loopback address: the port is "
                      "reachable from the network" + (
                          "; --insecure: commands are NOT authenticated" if server.insecure
                          else " (every datagram authenticated with the key)"),
                      RuntimeWarning, stacklevel=2)
    # compile/load the jitted kernel before the clock starts (one short step: a step of
    # 1/rate at a very low rate would simulate minutes of plant)
    rig.step(5.0, min(1.0 / rate, 1e-3))
    rig.reset()
    print(f"rig server listening on {h}:{p} (pid {os.getpid()}, {rate:g} Hz, "
          f"watchdog {1e3 * watchdog:g} ms, "
          f"{'authenticated' if key is not None else 'no key'})", flush=True)

    def on_signal(signum, frame) -> None:
        server.stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        # the heap frozen while serving: a full collection of the imported modules stops
        # the server for 15 ms idle, 30-50 ms on a shared two-core machine, which a
        # client in request mode sees as a link silent for its whole timeout
        with heap_frozen(), realtime_block(realtime, cpu=cpu) as status:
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
    """Options shared by ``python -m servotune.hil.rig.server`` and ``servotune rig serve``.

    Parameters
    ----------
    p : argparse.ArgumentParser
        The parser to add them to.
    """
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default: 127.0.0.1, loopback; anything else needs "
                        "--key-file or --insecure)")
    p.add_argument("--port", type=int, default=5555, help="UDP port, 0 for any free port "
                   "(default: 5555)")
    p.add_argument("--params", default=None, help="rig parameter JSON, RigParams.to_dict "
                   "(default: the built-in rig)")
    p.add_argument("--seed", type=int, default=None, help="sensor noise seed (default: none, "
                   "fresh entropy)")
    p.add_argument("--rate", type=float, default=1000.0,
                   help=f"clock rate, Hz (default: 1000, at most {MAX_RATE:g})")
    p.add_argument("--watchdog", type=float, default=0.05,
                   help="seconds without a command from the owner before the valve goes "
                        "safe and the owner lease lapses (default: 0.05)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many s "
                   "(default: run until stopped)")
    p.add_argument("--key-file", default=None,
                   help="pre-shared key file: every datagram authenticated by HMAC-SHA256 "
                        "(default: none, loopback only)")
    p.add_argument("--insecure", action="store_true",
                   help="allow a non-loopback --host without a key (warning)")
    p.add_argument("--quiet", action="store_true", help="no log on stderr")
    p.add_argument("--realtime", action="store_true",
                   help="SCHED_FIFO, pinned CPU, GC off (needs CAP_SYS_NICE)")
    p.add_argument("--cpu", type=int, default=0, help="CPU to pin to with --realtime (default: 0)")


def serve_args(args: argparse.Namespace) -> ServerStats:
    """:func:`serve` with the options of :func:`add_arguments`.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed options.
    """
    return serve(host=args.host, port=args.port, params=args.params, seed=args.seed,
                 rate=args.rate, watchdog=args.watchdog, duration=args.duration,
                 quiet=args.quiet, realtime=args.realtime, cpu=args.cpu,
                 key_file=args.key_file, insecure=args.insecure)


def main(argv: list[str] | None = None) -> int:
    """``python -m servotune.hil.rig.server``: serve; 2 on a user error.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).
    """
    p = argparse.ArgumentParser(prog="python -m servotune.hil.rig.server",
                                description="virtual servo-pneumatic rig on UDP")
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        serve_args(args)
    except (ValueError, TypeError, OSError) as e:
        print(f"rig server: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
