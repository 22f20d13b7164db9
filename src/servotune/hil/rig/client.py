"""The client side of the UDP rig protocol (used by :class:`servotune.hil.io.udp.UDPRig`).

The protocol is specified in docs/reference/rig-protocol.md; its layouts and constants are
in :mod:`servotune.hil.rig.protocol`. The client speaks version 2: a handshake (HELLO /
WELCOME) opens a session, every datagram carries the session id and a counter, and with a
pre-shared key a truncated HMAC-SHA256 tag that the client checks on every answer too.
"""

from __future__ import annotations

import math
import os
import select
import socket
import struct
import time
from dataclasses import dataclass
from hmac import compare_digest

from servotune._checks import check_positive_float
from servotune.hil.io.base import LinkLost
from servotune.hil.rig.protocol import (
    BYE,
    CMD,
    FLAG_NOT_OWNER,
    FLAG_OVERRUN,
    FLAG_REFUSED,
    HEADER,
    HELLO,
    HELLO_PAD,
    MAGIC,
    MAX_PAD,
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
    STATE,
    SUBSCRIBE,
    TAG_SIZE,
    TRAILER,
    UNSUBSCRIBE,
    V2_CMD,
    V2_HELLO,
    V2_REJECT,
    V2_STATE,
    V2_WELCOME,
    VERSION_2,
    WELCOME,
    WELCOME_BUSY,
    WELCOME_FULL,
    AuthFailed,
    NotOwner,
    RigBusy,
    RigReply,
    ServerNotRunning,
    SubscriptionRefused,
    session_key,
    tag,
)

__all__ = ["RigClient", "LinkStats", "RENEW_AFTER", "MAX_SAMPLE_AGE", "RigReply",
           "SubscriptionRefused", "ServerNotRunning", "RigBusy", "NotOwner", "AuthFailed"]

_NO_TAG = bytes(TAG_SIZE)
#: RigReply without its Python-level __new__ (one per tick on the loop's path)
_new_reply = tuple.__new__
#: an unkeyed CMD datagram in one struct: header, valve volts, trailer
_CMD_DATAGRAM = struct.Struct("<" + HEADER.format[1:] + V2_CMD.format[1:] + TRAILER.format[1:])
_STATE_SIZE = HEADER.size + V2_STATE.size + TRAILER.size
_WELCOME_SIZE = HEADER.size + V2_WELCOME.size + TRAILER.size
_REJECT_SIZE = HEADER.size + V2_REJECT.size
_STATE_AT = HEADER.size  # offset of the STATE payload
_TRAILER_AT = HEADER.size + V2_STATE.size


@dataclass
class LinkStats:
    """Client-side link statistics.

    ``received`` counts answered requests and pushed samples; ``lost`` counts requests
    that got no answer in time and, in push mode, samples missing from the sequence of
    sample indices (dropped on the way); ``superseded`` counts pushed samples that
    arrived but were replaced by a newer one before anybody read them. ``server_late_max``
    is the largest lateness the server reported for the tick of a received sample and
    ``server_overruns`` the samples flagged with a late server tick: a slow server, as
    opposed to a lost link. ``auth_failed`` counts datagrams whose tag did not verify.
    ``late_taken`` counts READs whose own answer did not come in time but that returned
    the late answer to an earlier request instead (a newer sample than any returned
    before: late is not lost).

    Attributes
    ----------
    sent : int
        Datagrams sent.
    received : int
        Answers and pushed samples taken.
    lost : int
        Requests unanswered in time and gaps in the pushed sample indices.
    acks : int
        Answers to fire-and-forget messages.
    stale : int
        Late answers, reordered or replayed datagrams, samples too old on arrival.
    bad : int
        Malformed datagrams.
    superseded : int
        Pushed samples replaced by a newer one before anybody read them.
    rtt_sum, rtt_max : float
        Sum and largest round-trip time of awaited answers (s).
    answers : int
        Awaited answers (the count behind ``rtt_mean``).
    server_late_max : float
        Largest server tick lateness reported in a received sample (s).
    server_overruns : int
        Received samples flagged with a late server tick.
    auth_failed : int
        Datagrams whose tag did not verify.
    late_taken : int
        Timed-out READs that returned a late answer to an earlier request.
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
    server_late_max: float = 0.0
    server_overruns: int = 0
    auth_failed: int = 0
    late_taken: int = 0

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
                f"stale {self.stale} (late answers taken {self.late_taken}), "
                f"superseded {self.superseded}, malformed {self.bad}, "
                f"rtt mean {1e6 * self.rtt_mean:.0f} us max {1e6 * self.rtt_max:.0f} us, "
                f"server tick late max {1e3 * self.server_late_max:.2f} ms")


#: a subscribed client renews its subscription (padded to MAX_PAD bytes: push credit)
#: when it has sent nothing for this long; an owner commanding every tick never needs to
RENEW_AFTER = 0.04
#: a pushed sample older than this (s) on arrival was left behind in a full socket buffer
#: (the kernel drops the newer ones) and is not taken as the rig's present state
MAX_SAMPLE_AGE = 0.05
#: allowed drift of the server's clock against the client's (s/s) in that age estimate
_CLOCK_DRIFT = 1e-3
#: a renewal (padded SUBSCRIBE) is sent when the push credit estimate falls below this
_LOW_CREDIT = PUSH_CREDIT_MAX / 4
_SUBSCRIBE_SIZE = HEADER.size + MAX_PAD + TRAILER.size
_ROLES = {"control": ROLE_CONTROL, "observe": ROLE_OBSERVE}


class RigClient:
    """UDP client of a :class:`~servotune.hil.rig.server.RigServer`.

    Two ways to read: :meth:`read` / :meth:`exchange` ask and wait for the answer; after
    :meth:`subscribe`, :meth:`latest` takes the newest sample the server pushed, without
    waiting. The first message performs the handshake (:meth:`hello`).

    Parameters
    ----------
    host, port : str, int
        Server address.
    timeout : float
        Seconds to wait for the answer of one request before raising :class:`LinkLost`.
    key : bytes, optional
        The pre-shared key of a server started with ``--key-file``
        (:func:`~servotune.hil.rig.protocol.load_key`).
    role : {"control", "observe"}
        ``"control"`` asks for the right to command (the owner lease is taken by the first
        CMD or RESET); ``"observe"`` reads and subscribes only.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 5555, *,
                 timeout: float = 0.05, key: bytes | None = None,
                 role: str = "control") -> None:
        if role not in _ROLES:
            raise ValueError(f"role: expected 'control' or 'observe', got {role!r}")
        if key is not None and (not isinstance(key, bytes) or not key):
            raise TypeError("key: expected non-empty bytes (see protocol.load_key)")
        self.host = host
        self.port = int(port)
        self.timeout = check_positive_float("timeout", timeout)
        self.role = role
        self._psk = key
        self.stats = LinkStats()
        self._seq = 0
        # fire-and-forget messages whose STATE answer may still arrive: seq -> type
        self._pending: dict[int, int] = {}
        self.subscribed = False
        self._subscribing = False  # a SUBSCRIBE awaits its answer: pushes are welcome
        self._last_sample = -1  # highest sample index seen (pushed or answered)
        self._last_server_time = -math.inf
        self._unread: RigReply | None = None  # newest push taken while awaiting a request
        # request mode under load: an answer may come after its request timed out. It
        # still carries the server's latest sample, so it is kept (the newest one, as the
        # fields of a RigReply) and a READ that times out returns it when it is newer than
        # any sample a request has returned (_floor); a RESET in flight suspends this
        self._timed_out: dict[int, int] = {}  # awaited requests that timed out: seq -> type
        self._late: tuple | None = None
        self._floor = -1
        self._reset_open = False
        self._t_sent = -math.inf
        self._t_nudged = -math.inf
        self._refusal: LinkLost | None = None  # raised by the next latest()/request
        self._conn_refused = False  # an ICMP refusal seen by a send
        # min over samples of (local arrival time - server time): the age reference
        self._offset = math.inf
        self._t_offset = 0.0
        # the session (after hello())
        self.session: int | None = None
        self.granted: str | None = None
        self.authenticated = False
        self._skey: bytes | None = None
        self._tx = 0
        self._rx = 0
        self._session_lost = False
        # mirror of the server's push budget for us (bytes): a padded renewal before the
        # server would have to skip pushes (protocol: PUSH_FACTOR)
        self._credit = 0.0
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        # connect(): only the server's datagrams arrive, and a dead server's ICMP
        # "port unreachable" surfaces as ConnectionRefusedError instead of silence
        self._sock.connect((host, self.port))
        self._sock.setblocking(False)
        self._rlist = [self._sock]  # select()'s argument, built once

    @property
    def _name(self) -> str:
        return f"rig server {self.host}:{self.port}"

    # ---- handshake -------------------------------------------------------------------

    def hello(self, *, timeout: float | None = None) -> str:
        """Open a session (HELLO / WELCOME); returns the granted role.

        Parameters
        ----------
        timeout : float, optional
            Seconds to wait for the answer (default: the client's ``timeout``).

        Raises :class:`RigBusy` when control was asked for and another client holds the
        owner lease, :class:`AuthFailed` when the keys do not match (or only one side has
        one), :class:`LinkLost` when the server does not answer.
        """
        timeout = self.timeout if timeout is None else timeout
        self.session = None
        self.subscribed = False
        t0 = time.perf_counter()
        deadline = t0 + timeout
        # a lost HELLO (or WELCOME) is asked again, at most every 100 ms, with a new
        # nonce and sequence: only the answer to the latest attempt opens the session
        # (the server ends this socket's earlier session on each HELLO)
        resend = min(0.1, timeout / 3)
        perf = time.perf_counter
        t_next = t0
        while True:
            now = perf()
            if now >= t_next:
                seq = self._next_seq()
                cnonce = os.urandom(16)
                body = HEADER.pack(MAGIC, VERSION_2, HELLO, seq) + \
                    V2_HELLO.pack(_ROLES[self.role], cnonce) + bytes(HELLO_PAD)
                t = _NO_TAG if self._psk is None else tag(self._psk, body, 0, 0)
                self._send(body + TRAILER.pack(0, 0, t))
                t_next = now + resend
            remaining = deadline - now
            if remaining <= 0:
                self.stats.lost += 1
                raise LinkLost(f"{self._name}: no answer to the handshake within "
                               f"{1e3 * timeout:.1f} ms")
            ready, _, _ = select.select(self._rlist, (), (), min(remaining, t_next - now))
            if not ready:
                continue
            try:
                data = self._sock.recv(RX_BUF)
            except (BlockingIOError, InterruptedError):
                continue
            except ConnectionRefusedError:
                raise ServerNotRunning(f"{self._name}: connection refused (server not "
                                       "running)") from None
            if len(data) == _REJECT_SIZE and data[3] == REJECT and \
                    HEADER.unpack_from(data)[3] == seq:
                if V2_REJECT.unpack_from(data, HEADER.size)[0] == REJECT_AUTH:
                    raise AuthFailed(f"{self._name} rejected the handshake: wrong key, or "
                                     "the server needs one (udp://...?key-file=PATH)")
                continue
            if len(data) != _WELCOME_SIZE or data[:2] != MAGIC or data[2] != VERSION_2 or \
                    data[3] != WELCOME or HEADER.unpack_from(data)[3] != seq:
                continue  # an answer to an earlier attempt or session, or garbage
            return self._welcome(data, cnonce, perf() - t0)

    def _welcome(self, data: bytes, cnonce: bytes, rtt: float) -> str:
        result, role, _, _, _, auth, snonce = V2_WELCOME.unpack_from(data, HEADER.size)
        end = HEADER.size + V2_WELCOME.size
        sid, _, t = TRAILER.unpack_from(data, end)
        if result == WELCOME_FULL:
            raise LinkLost(f"{self._name} refused the handshake: it holds the most sessions "
                           "it serves")
        if auth and self._psk is None:
            raise AuthFailed(f"{self._name} authenticates every datagram: give its key "
                             "(udp://HOST:PORT?key-file=PATH)")
        if not auth and self._psk is not None:
            raise AuthFailed(f"{self._name} was started without a key (--key-file) but a "
                             "key was given: refusing an unauthenticated link")
        skey = None
        if self._psk is not None:
            skey = session_key(self._psk, cnonce, snonce, sid)
            if not compare_digest(tag(skey, data[:end], sid, 0), t):
                raise AuthFailed(f"{self._name}: the handshake answer does not verify "
                                 "(wrong key?)")
        if result == WELCOME_BUSY:
            raise RigBusy(f"{self._name} is controlled by another client (one owner at a "
                          "time); try again when its run has ended")
        self.session = sid
        self._skey = skey
        self._timed_out.clear()  # a new session: nothing of the last one is an answer
        self._late = None
        self._floor = -1
        self._reset_open = False
        self._tx = 0
        self._rx = 0
        self._session_lost = False
        self.authenticated = skey is not None
        self.granted = "control" if role == ROLE_CONTROL else "observe"
        self.stats.received += 1
        self.stats.answers += 1
        self.stats.rtt_sum += rtt
        self.stats.rtt_max = max(self.stats.rtt_max, rtt)
        return self.granted

    def _ensure_session(self) -> None:
        if self.session is None or self._session_lost:
            was_subscribed = self.subscribed
            self.hello()
            if was_subscribed:
                self.subscribe()

    # ---- sending ---------------------------------------------------------------------

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        return self._seq

    def _send(self, data: bytes) -> None:
        if self.subscribed or self._subscribing:
            c = self._credit + PUSH_FACTOR * len(data)
            self._credit = c if c < PUSH_CREDIT_MAX else PUSH_CREDIT_MAX
        try:
            self._sock.send(data)
        except ConnectionRefusedError:
            self._conn_refused = True  # reported by the next latest()
        except OSError:
            pass  # counted as a loss when the answer does not come
        self.stats.sent += 1
        self._t_sent = time.perf_counter()

    def _message(self, kind: int, seq: int, payload: bytes = b"") -> bytes:
        body = HEADER.pack(MAGIC, VERSION_2, kind, seq) + payload
        self._tx += 1
        sid = self.session or 0
        t = _NO_TAG if self._skey is None else tag(self._skey, body, sid, self._tx)
        return body + TRAILER.pack(sid, self._tx, t)

    @staticmethod
    def _payload(kind: int, volts: float) -> bytes:
        if kind == CMD:
            return V2_CMD.pack(float(volts))
        if kind == SUBSCRIBE:
            return bytes(MAX_PAD)  # push credit (protocol: PUSH_FACTOR)
        return b""

    def _send_unanswered(self, kind: int, volts: float = 0.0) -> int:
        if self.session is None:
            self._ensure_session()
        seq = self._next_seq()
        if len(self._pending) > 1024:
            self._pending.clear()
        self._pending[seq] = kind
        self._send(self._message(kind, seq, self._payload(kind, volts)))
        return seq

    def command(self, volts: float) -> int:
        """Send a valve command without waiting; returns its sequence number.

        Parameters
        ----------
        volts : float
            Valve command (V, absolute; the server clamps it to 0-10 V).
        """
        if self._skey is not None or self.session is None or self._session_lost:
            return self._send_unanswered(CMD, volts)
        # the loop's per-tick path: the same datagram as _message(CMD, ...) without a key,
        # packed in one call (no intermediate buffers; about 2 us less per tick)
        seq = self._seq = (self._seq + 1) & 0xFFFFFFFF
        pending = self._pending
        if len(pending) > 1024:
            pending.clear()
        pending[seq] = CMD
        tx = self._tx = self._tx + 1
        self._send(_CMD_DATAGRAM.pack(MAGIC, VERSION_2, CMD, seq, float(volts), self.session,
                                      tx, _NO_TAG))
        return seq

    def request(self, kind: int, volts: float = 0.0, *, timeout: float | None = None
                ) -> RigReply:
        """Send CMD/READ/RESET/SUBSCRIBE and wait for the STATE with the same sequence.

        Parameters
        ----------
        kind : int
            ``CMD``, ``READ``, ``RESET`` or ``SUBSCRIBE``.
        volts : float
            Valve command of a CMD (V).
        timeout : float, optional
            Seconds to wait for the answer (default: the client's ``timeout``).

        Returns
        -------
        RigReply
            The answer. A READ whose answer does not come in time returns instead the
            newest state that arrived late (the answer to an earlier request that timed
            out, or a command's acknowledgement) when it is newer than any sample returned
            before; its ``seq`` is that earlier request's (counted in
            ``stats.late_taken``).

        Raises
        ------
        NotOwner
            The server refused a CMD or RESET.
        LinkLost
            No answer in time (and, for a READ, no newer state came late either).
        """
        if kind == CMD and self.subscribed:
            raise RuntimeError("exchange: the server does not answer a subscriber's "
                               "commands; use command() and latest()")
        if kind not in (CMD, READ, RESET, SUBSCRIBE):
            raise ValueError(f"kind: expected CMD, READ, RESET or SUBSCRIBE, got {kind!r}")
        self._ensure_session()
        if self._refusal is not None:
            err, self._refusal = self._refusal, None
            raise err
        seq = self._next_seq()
        if kind == RESET:  # every earlier answer shows the state before the reset
            self._timed_out.clear()
            self._late = None
            self._reset_open = True
        t0 = time.perf_counter()
        self._send(self._message(kind, seq, self._payload(kind, volts)))
        reply = self._await(seq, t0, self.timeout if timeout is None else timeout, kind)
        if kind in (CMD, RESET) and reply.flags & FLAG_NOT_OWNER:
            raise NotOwner(self._not_owner_text())
        return reply

    def _not_owner_text(self) -> str:
        if self.granted == "observe":
            return f"{self._name}: this client observes only; it may not command the rig"
        return (f"{self._name} refused the command: another client holds the owner lease "
                "(one controlling client at a time)")

    def read(self, *, timeout: float | None = None) -> RigReply:
        """Latest sample (does not feed the server's watchdog).

        Parameters
        ----------
        timeout : float, optional
            Seconds to wait for the answer (default: the client's ``timeout``).
        """
        return self.request(READ, timeout=timeout)

    def exchange(self, volts: float, *, timeout: float | None = None) -> RigReply:
        """Command the valve and get the latest sample in one round trip.

        Parameters
        ----------
        volts : float
            Valve command (V).
        timeout : float, optional
            Seconds to wait for the answer (default: the client's ``timeout``).
        """
        return self.request(CMD, volts, timeout=timeout)

    def reset(self, *, timeout: float | None = None) -> RigReply:
        """Put the server's rig back to rest (mid-stroke, valve centred).

        Parameters
        ----------
        timeout : float, optional
            Seconds to wait for the answer (default: the client's ``timeout``).
        """
        return self.request(RESET, timeout=timeout)

    def subscribe(self, *, timeout: float | None = None) -> RigReply:
        """Ask the server to push every tick's sample; returns its answer (latest sample).

        Raises :class:`SubscriptionRefused` when the server is full, :class:`LinkLost`
        when it does not answer.

        Parameters
        ----------
        timeout : float, optional
            Seconds to wait for the answer (default: the client's ``timeout``).
        """
        self._subscribing = True
        try:
            reply = self.request(SUBSCRIBE, timeout=timeout)
        finally:
            self._subscribing = False
        if reply.flags & FLAG_REFUSED:
            raise SubscriptionRefused(
                f"{self._name} refused the subscription: it serves {MAX_SUBSCRIBERS} "
                "read-only subscribers already")
        self.subscribed = True
        self._refusal = None
        self._credit = PUSH_FACTOR * (_SUBSCRIBE_SIZE)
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
        this client (it answered a CMD). Raises :class:`ServerNotRunning` when the
        server's port is closed (ICMP port unreachable), :class:`SubscriptionRefused` when
        a renewal was refused, :class:`NotOwner` when a command was refused.
        """
        if not self.subscribed:
            raise RuntimeError("latest: call subscribe() first")
        if self._refusal is not None:
            err, self._refusal = self._refusal, None
            raise err
        if self._conn_refused:
            self._conn_refused = False
            raise ServerNotRunning(f"{self._name}: connection refused (server not running)")
        if self._session_lost:
            self._ensure_session()  # the server forgot us (restarted): a new session
        perf = time.perf_counter
        if perf() - self._t_sent > RENEW_AFTER or self._credit < _LOW_CREDIT:
            self._send_unanswered(SUBSCRIBE)
        newest, self._unread = self._unread, None
        recv = self._sock.recv
        take = self._take
        while True:
            try:
                data = recv(RX_BUF)
            except (BlockingIOError, InterruptedError):
                return newest
            except ConnectionRefusedError:
                raise ServerNotRunning(f"{self._name}: connection refused (server not "
                                       "running)") from None
            reply = take(data, -1)
            if reply is None:
                continue
            self._credit -= _STATE_SIZE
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

    # ---- receiving -------------------------------------------------------------------

    def _verify(self, data: bytes, end: int) -> bool:
        """Our session, a counter above the last one, and (with a key) a valid tag."""
        sid, ctr, t = TRAILER.unpack_from(data, end)
        if sid != self.session:
            self.stats.stale += 1  # an earlier session's datagram
            return False
        if self._skey is not None and not compare_digest(tag(self._skey, data[:end], sid,
                                                             ctr), t):
            self.stats.auth_failed += 1
            return False
        if ctr <= self._rx:
            self.stats.stale += 1  # replayed or reordered
            return False
        self._rx = ctr
        return True

    def _take(self, data: bytes, seq: int) -> RigReply | None:
        """Sort one datagram: the awaited answer ``seq`` or a new SAMPLE is returned,
        acks, stale answers, old samples and garbage are counted."""
        st = self.stats
        n = len(data)
        if n == _REJECT_SIZE and data[:2] == MAGIC and data[2] == VERSION_2 and \
                data[3] == REJECT:
            reason = V2_REJECT.unpack_from(data, HEADER.size)[0]
            if reason == REJECT_NO_SESSION:
                self._session_lost = True  # the server forgot the session: hello again
            elif reason == REJECT_AUTH:
                self._refusal = AuthFailed(f"{self._name} rejected our datagrams (key)")
            return None
        if n != _STATE_SIZE or data[:2] != MAGIC or data[2] != VERSION_2:
            st.bad += 1
            return None
        kind = data[3]
        if kind not in (SAMPLE, STATE) or not self._verify(data, _TRAILER_AT):
            if kind not in (SAMPLE, STATE):
                st.bad += 1
            return None
        rseq = HEADER.unpack_from(data)[3]
        sample, t_srv, yv, vv, flags, bad, late = V2_STATE.unpack_from(data, _STATE_AT)
        late_s = late * 1e-6
        if kind == SAMPLE:
            if not (self.subscribed or self._subscribing):
                # the server still pushes to us (an answer to SUBSCRIBE was lost and we went
                # on without push): tell it to stop, at most every 10 ms; not a sample of ours
                self._nudge(UNSUBSCRIBE)
                return None
            if t_srv < self._last_server_time - 0.1:
                # the server's clock went back: a restarted server, a new sample stream
                self._last_sample = -1
                self._offset = math.inf
            self._last_server_time = t_srv
            if sample <= self._last_sample:
                st.stale += 1  # reordered: older than one already taken
                if sample < self._last_sample and st.lost > 0:
                    st.lost -= 1  # ... and counted as lost in a gap: it came after all
                return None
            if self._last_sample >= 0:
                st.lost += sample - self._last_sample - 1
            self._last_sample = sample
            st.received += 1
            self._server_timing(flags, late_s)
            return _new_reply(RigReply, (rseq, sample, t_srv, yv, vv, flags, bad, late_s))
        if rseq == seq:
            self._server_timing(flags, late_s)
            return _new_reply(RigReply, (rseq, sample, t_srv, yv, vv, flags, bad, late_s))
        sent = self._pending.pop(rseq, None)
        if sent is None:
            st.stale += 1  # a late answer to a request that already timed out, or noise
            late_kind = self._timed_out.pop(rseq, None)
            if late_kind == RESET:
                self._reset_open = False
                if sample > self._floor:
                    self._floor = sample
            elif late_kind == READ or late_kind == CMD:
                self._keep_late((rseq, sample, t_srv, yv, vv, flags, bad, late_s))
            return None
        st.acks += 1  # the answer to a fire-and-forget message
        if sent == CMD and flags & FLAG_NOT_OWNER:
            self._refusal = NotOwner(self._not_owner_text())
            return None
        if sent == CMD and not self.subscribed:
            # a command's acknowledgement carries the latest sample too
            self._keep_late((rseq, sample, t_srv, yv, vv, flags, bad, late_s))
        if self.subscribed:
            if sent == SUBSCRIBE:
                if flags & FLAG_REFUSED:
                    self._refusal = SubscriptionRefused(
                        f"{self._name} refused to renew the subscription: it serves "
                        f"{MAX_SUBSCRIBERS} read-only subscribers already")
                else:  # pushes resume after this sample: no gap to count before it
                    self._last_sample = max(self._last_sample, sample)
            elif sent == CMD:
                # a subscriber's accepted CMDs are not answered: the server has lost the
                # subscription (lapsed); ask again, at most every 10 ms
                self._last_sample = max(self._last_sample, sample)
                self._nudge(SUBSCRIBE)
        return None

    def _keep_late(self, fields: tuple) -> None:
        """Keep a state answered after its request gave up (or a command's ack) when it is
        newer than any returned and than the one kept; not while a RESET is in flight."""
        sample = fields[1]
        if sample > self._floor and not self._reset_open and \
                (self._late is None or sample > self._late[1]):
            self._late = fields

    def _server_timing(self, flags: int, late: float) -> None:
        st = self.stats
        if late > st.server_late_max:
            st.server_late_max = late
        if flags & FLAG_OVERRUN:
            st.server_overruns += 1

    def _await(self, seq: int, t0: float, timeout: float, kind: int = READ) -> RigReply:
        deadline = t0 + timeout
        st = self.stats
        perf = time.perf_counter
        rlist = self._rlist
        recv = self._sock.recv
        while True:
            remaining = deadline - perf()
            if remaining <= 0:
                st.lost += 1
                timed_out = self._timed_out
                if len(timed_out) > 1024:
                    timed_out.clear()
                timed_out[seq] = kind
                late = self._late
                if kind == READ and late is not None:
                    # no answer in time, but a newer sample than any returned came late:
                    # the present state as well as this READ's answer would have told it
                    self._late = None
                    self._floor = late[1]
                    st.received += 1
                    st.late_taken += 1
                    self._server_timing(late[5], late[7])
                    return _new_reply(RigReply, late)
                raise LinkLost(f"{self._name}: no answer within {1e3 * timeout:.1f} ms "
                               f"(request {seq})")
            # select, not poll/epoll: their millisecond timeouts would round a 0.5 ms
            # reply timeout up to 1 ms
            ready, _, _ = select.select(rlist, (), (), remaining)
            if not ready:
                continue
            try:
                data = recv(RX_BUF)
            except (BlockingIOError, InterruptedError):
                continue
            except ConnectionRefusedError:
                st.lost += 1
                raise ServerNotRunning(f"{self._name}: connection refused (server not "
                                       "running)") from None
            reply = self._take(data, seq)
            if reply is None:
                if self._session_lost:
                    st.lost += 1
                    raise LinkLost(f"{self._name} no longer knows this session (restarted?)")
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
            if reply.sample > self._floor:
                self._floor = reply.sample
            # an answer in time to a request sent after a RESET shows the state after it
            # (the server takes datagrams in order): late answers count again
            self._reset_open = False
            late = self._late
            if late is not None and late[1] <= self._floor:
                self._late = None
            rtt = perf() - t0
            st.received += 1
            st.answers += 1
            st.rtt_sum += rtt
            st.rtt_max = max(st.rtt_max, rtt)
            return reply

    def close(self) -> None:
        """End the session (BYE, twice: UDP) and close the socket."""
        if self.session is not None and not self._session_lost:
            try:
                for _ in range(2):
                    self._send(self._message(BYE, self._next_seq()))
            except OSError:
                pass
        self.subscribed = False
        self.session = None
        self._sock.close()

    def __enter__(self) -> RigClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
