"""The client side of the UDP rig protocol (used by :class:`servotune.hil.io.udp.UDPRig`).

The protocol is specified in docs/reference/rig-protocol.md; its layouts and constants are
in :mod:`servotune.hil.rig.protocol`.
"""

from __future__ import annotations

import math
import select
import socket
import time
from dataclasses import dataclass

from servotune._checks import check_positive_float
from servotune.hil.io.base import LinkLost
from servotune.hil.rig.protocol import (
    CMD,
    CMD_FMT,
    FLAG_REFUSED,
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
    RigReply,
    ServerNotRunning,
    SubscriptionRefused,
)

__all__ = ["RigClient", "LinkStats", "RENEW_AFTER", "MAX_SAMPLE_AGE", "RigReply",
           "SubscriptionRefused", "ServerNotRunning"]

_RX_BUF = RX_BUF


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
