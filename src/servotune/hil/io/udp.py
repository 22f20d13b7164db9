"""IOBackend on top of the UDP rig server (:mod:`servotune.hil.rig.server`).

``read()`` returns the server's latest sample as the position in cm through the
potentiometer calibration; ``write(u)`` sends the valve volts (5 V = closed centre).

Two modes (``mode=``, or ``udp://host:port?mode=request`` in a rig spec):

* ``"push"`` (default): the client subscribes and the server sends every tick's sample
  unsolicited; ``read()`` takes the newest one in the socket buffer and never waits for
  the server process. One datagram each way per tick.
* ``"request"``: ``read()`` sends a READ and waits up to ``reply_timeout`` for the answer
  (one round trip per tick, for servers or networks where push is unwanted).

Either way a read that finds nothing new is bridged with the previous sample and
counted (``held``); only when reads have found nothing new for ``link_timeout``,
measured from the first such read, does ``read()`` raise :class:`LinkLost` (counted as
``late``). The HIL runner then holds the last command and, once the link has been silent
for the safety configuration's ``link_timeout``, treats it like a broken DAQ cable: safe
state and stop.

The client performs the protocol's handshake on ``open()`` and asks for control (the
owner lease). A server started with ``--key-file`` needs the same key:
``udp://HOST:PORT?key-file=PATH`` or ``key_file=`` (docs/reference/rig-protocol.md).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from urllib.parse import parse_qsl, urlsplit

import numpy as np

from servotune._checks import check_positive_float
from servotune.hil.io.base import Calibration, LinkLost
from servotune.hil.rig.client import RigClient
from servotune.hil.rig.protocol import (
    AuthFailed,
    NotOwner,
    RigBusy,
    ServerNotRunning,
    SubscriptionRefused,
    load_key,
)

__all__ = ["UDPRig", "UDPRigStats", "parse_udp_url", "udp_url_mode", "udp_url_options",
           "MODES"]

_URL_HELP = "udp://HOST:PORT[?mode=push|request][&key-file=PATH]"


def parse_udp_url(url: str) -> tuple[str, int]:
    """``"udp://host:port[?mode=...&key-file=...]"`` -> ``(host, port)``; IPv6 in brackets.

    The query, if any, is checked here and read with :func:`udp_url_options`.
    """
    if not isinstance(url, str):
        raise TypeError(f"url: expected a string like udp://127.0.0.1:5555, got {url!r}")
    parts = urlsplit(url)
    try:
        port = parts.port
    except ValueError:
        port = None
    if parts.scheme != "udp" or not parts.hostname or port is None:
        raise ValueError(f"url: expected udp://HOST:PORT (e.g. udp://127.0.0.1:5555), "
                         f"got {url!r}")
    udp_url_options(url)
    return parts.hostname, port


def udp_url_options(url: str) -> dict[str, str]:
    """The query of ``udp://HOST:PORT?mode=push|request&key-file=PATH`` as keywords of
    :class:`UDPRig` (``mode``, ``key_file``); ValueError naming ``url`` otherwise.

    Parameters
    ----------
    url : str
        The rig spec.
    """
    query = urlsplit(url).query
    if not query:
        return {}
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=True)
    except ValueError:
        pairs = [("", "")]
    out: dict[str, str] = {}
    for name, value in pairs:
        key = {"mode": "mode", "key-file": "key_file"}.get(name)
        if key is None or key in out or not value or \
                (key == "mode" and value not in MODES):
            raise ValueError(f"url: expected {_URL_HELP}, got {url!r}")
        out[key] = value
    return out


def udp_url_mode(url: str) -> str | None:
    """The ``mode`` of ``udp://HOST:PORT?mode=push|request``, None without one."""
    return udp_url_options(url).get("mode")


MODES = ("push", "request")


@dataclass(frozen=True)
class UDPRigStats:
    """Link figures of one session: the client's counters plus bridged samples.

    ``answered`` counts received samples (pushed ones and answers); ``lost`` the ones
    that never came (unanswered requests, gaps in the pushed sample indices); ``held``
    the reads that found nothing new and repeated the previous sample; ``late`` the reads
    that found nothing new for ``link_timeout`` and raised :class:`LinkLost` (the HIL
    runner held the command for those periods); ``longest_gap`` the longest time (s)
    between two new samples seen by reads; ``superseded`` pushed samples replaced by a
    newer one before a read took them. ``server_late_max`` (s) and ``server_overruns``
    are the server's own tick lateness as it reported it: a slow server, not a lost link.

    Attributes
    ----------
    sent, answered, lost, held, acks, stale : int
        Datagrams sent; samples received, lost, held (repeated); answers to
        fire-and-forget messages; stale or reordered datagrams.
    rtt_mean, rtt_max : float
        Round-trip time of awaited answers (s).
    last_sample : int
        Index of the last sample taken (-1 before any).
    mode : str
        ``"push"`` or ``"request"``.
    superseded : int
        Pushed samples replaced by a newer one before a read.
    late : int
        Reads that raised LinkLost (periods the runner held the command).
    longest_gap : float
        Longest time between two new samples seen by reads (s).
    server_late_max : float
        Largest lateness of the server's own tick reported in a sample (s).
    server_overruns : int
        Samples flagged with a late server tick.
    authenticated : bool
        The session is authenticated with a key.
    late_taken : int
        Request mode: reads whose own answer was late that took the late answer to an
        earlier request (or a command's acknowledgement) instead, a newer sample than the
        one before (counted in ``answered``, not ``held``).
    """

    sent: int
    answered: int
    lost: int
    held: int
    acks: int
    stale: int
    rtt_mean: float
    rtt_max: float
    last_sample: int
    mode: str = "push"
    superseded: int = 0
    late: int = 0
    longest_gap: float = 0.0
    server_late_max: float = 0.0
    server_overruns: int = 0
    authenticated: bool = False
    late_taken: int = 0

    def summary(self) -> str:
        n = self.answered + self.lost
        rate = self.lost / n if n else 0.0
        text = (f"udp link ({self.mode}{', authenticated' if self.authenticated else ''}): "
                f"{self.answered} received, {self.lost} lost ({100 * rate:.3f} %), "
                f"{self.held} samples held, {self.late} periods late, longest gap "
                f"{1e3 * self.longest_gap:.1f} ms, server tick late max "
                f"{1e3 * self.server_late_max:.1f} ms ({self.server_overruns} overruns)")
        if self.mode == "push":
            return f"{text}, {self.superseded} superseded"
        return (f"{text}, {self.late_taken} late answers taken, rtt mean "
                f"{1e6 * self.rtt_mean:.0f} us, max {1e6 * self.rtt_max:.0f} us")


class UDPRig:
    """The rig server as an I/O backend of the HIL runner.

    Parameters
    ----------
    host : str
        Server host, or a ``udp://host:port[?mode=push|request][&key-file=PATH]`` URL
        (then ``port`` is ignored, and options in the URL win over the keywords).
    port : int
        Server UDP port.
    calibration : Calibration, optional
        Sensor volts -> engineering units; default the virtual rig's
        :data:`~servotune.models.pneumatic.RIG_CALIBRATION` (cm).
    mode : {"push", "request"}
        How samples come (module doc); push by default.
    reply_timeout : float
        Wait for one answer (s) in request mode; a miss is bridged with the last sample.
        Default 2 ms.
    link_timeout : float
        Reads finding no new sample for this long (s) raise :class:`LinkLost`.
        Default 50 ms.
    safe_volts : float
        Valve command of the safe state (5 V, closed centre).
    u_min, u_max : float
        Commands are clipped to this range (the valve's 0-10 V).
    key_file : path, optional
        Pre-shared key of a server started with ``--key-file``.
    key : bytes, optional
        The key itself (instead of ``key_file``).
    role : {"control", "observe"}
        Ask for the owner lease (default) or only read.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 5555, *,
                 calibration: Calibration | None = None, mode: str = "push",
                 reply_timeout: float = 0.002, link_timeout: float = 0.05,
                 safe_volts: float = 5.0, u_min: float = 0.0, u_max: float = 10.0,
                 key_file: str | None = None, key: bytes | None = None,
                 role: str = "control") -> None:
        if host.startswith("udp://"):
            opts = udp_url_options(host)
            mode = opts.get("mode", mode)
            key_file = opts.get("key_file", key_file)
            host, port = parse_udp_url(host)
        if mode not in MODES:
            raise ValueError(f"mode: expected 'push' or 'request', got {mode!r}")
        if role not in ("control", "observe"):
            raise ValueError(f"role: expected 'control' or 'observe', got {role!r}")
        self.mode = mode
        self.role = role
        self.host = host
        self.port = int(port)
        if key is None and key_file is not None:
            key = load_key(key_file)
        self._key = key
        if calibration is None:
            # loaded on use: the rig model brings numba, which a UDP client does without
            from servotune.models.pneumatic import RIG_CALIBRATION

            calibration = RIG_CALIBRATION
        self.calibration = calibration
        self.reply_timeout = check_positive_float("reply_timeout", reply_timeout)
        self.link_timeout = check_positive_float("link_timeout", link_timeout)
        if self.link_timeout < self.reply_timeout:
            raise ValueError(f"link_timeout: expected >= reply_timeout "
                             f"({self.reply_timeout}), got {self.link_timeout}")
        self.safe_volts = float(safe_volts)
        if not u_min < u_max:
            raise ValueError(f"u_min: expected < u_max ({u_max}), got {u_min}")
        self.u_min, self.u_max = float(u_min), float(u_max)
        self._client = None
        self._t_miss: float | None = None
        self._t_fresh: float | None = None  # when a read last found a new sample
        self._longest_gap = 0.0
        self._y_volts = math.nan
        self._held = 0
        self._late = 0
        self._link_stats = None
        self._authenticated = False
        self.last_reply = None

    #: the connection check of :meth:`open` waits at least this long (s): it is not a
    #: real-time exchange, and a 1 ms link timeout would fail on a busy machine
    OPEN_TIMEOUT = 0.5

    def open(self) -> None:
        """Handshake, subscribe (push mode) and check that the server answers (within
        ``max(link_timeout, 0.5 s)``).

        Raises :class:`LinkLost` (no server), :class:`RigBusy` (another client controls the
        rig), :class:`AuthFailed` (keys differ) or :class:`SubscriptionRefused`.
        """
        if self._client is not None:
            return
        client = RigClient(self.host, self.port, timeout=self.reply_timeout, key=self._key,
                           role=self.role)
        self._link_stats = client.stats
        timeout = max(self.link_timeout, self.OPEN_TIMEOUT)
        try:
            self._hello(client, timeout)
            if self.mode == "push":
                reply = client.subscribe(timeout=timeout)
            else:
                reply = client.read(timeout=timeout)
        except (SubscriptionRefused, RigBusy, AuthFailed, ServerNotRunning):
            client.close()
            raise
        except LinkLost as e:
            client.close()
            raise LinkLost(f"{e}; is `servotune rig serve --port {self.port}` (protocol "
                           "version 2) running?") from None
        self._client = client
        self._authenticated = client.authenticated
        self._accept(reply)
        self._t_fresh = None  # the gap figures start with the first read

    #: how long :meth:`open` keeps asking while another client holds the owner lease (s):
    #: a previous run whose goodbye was lost holds it until the server forgets its
    #: session (SESSION_TIMEOUT)
    BUSY_WAIT = 2.5

    def _hello(self, client, timeout: float) -> None:
        t_end = time.perf_counter() + self.BUSY_WAIT
        while True:
            try:
                client.hello(timeout=timeout)
                return
            except RigBusy:
                if time.perf_counter() > t_end:
                    raise
                time.sleep(0.05)

    def _accept(self, reply) -> None:
        self.last_reply = reply
        self._y_volts = reply.sensor_volts
        self._t_miss = None

    def _need_client(self):
        if self._client is None:
            raise RuntimeError("UDPRig: call open() first (or use it as a context manager)")
        return self._client

    def reset_rig(self) -> None:
        """Ask the server to put its rig back to rest (mid-stroke, valve centred)."""
        self._accept(self._need_client().reset(timeout=max(self.link_timeout,
                                                           self.OPEN_TIMEOUT)))

    def read_volts(self) -> float:
        """Latest sensor volts (bridging single losses, see the class doc).

        The link counts as lost when requests have gone unanswered for ``link_timeout``,
        measured from the first unanswered one (not from the last answer, so a pause
        between ``open()`` and the first ``read()`` is no fault).
        """
        client = self._need_client()
        t_req = time.perf_counter()
        try:
            reply = client.latest() if self.mode == "push" else client.read()
        except (SubscriptionRefused, NotOwner, AuthFailed):
            raise  # permanent: nothing to bridge
        except LinkLost as e:
            return self._hold(t_req, e)
        if reply is None:  # push: nothing new since the last read
            return self._hold(t_req, None)
        self._accept(reply)
        if self._t_fresh is not None:
            gap = t_req - self._t_fresh
            if gap > self._longest_gap:
                self._longest_gap = gap
        self._t_fresh = t_req
        return self._y_volts

    def _hold(self, t_req: float, error: LinkLost | None) -> float:
        """Repeat the previous sample, or raise LinkLost after ``link_timeout``."""
        if self._t_miss is None:
            self._t_miss = t_req
        if self._t_fresh is None:
            self._t_fresh = t_req
        gap = time.perf_counter() - self._t_fresh
        if gap > self._longest_gap:
            self._longest_gap = gap
        if time.perf_counter() - self._t_miss > self.link_timeout:
            self._late += 1
            ms = f"{1e3 * self.link_timeout:g} ms"
            if self.mode == "request":
                raise LinkLost(f"{error}; no answer for {ms}")
            raise LinkLost(f"rig server {self.host}:{self.port}: no new sample for {ms}"
                           + (f" ({error})" if error else ""))
        self._held += 1
        return self._y_volts

    def read(self) -> np.ndarray:
        """Position in engineering units (cm by default), shape ``(1,)``."""
        volts = self.read_volts()
        cal = self.calibration
        if type(cal) is Calibration:
            # Calibration.to_units in plain floats: the same IEEE operations, one array
            return np.array((cal.gain * volts + cal.offset,), dtype=float)
        return np.atleast_1d(cal.to_units(volts))

    def write(self, u: float | np.ndarray) -> None:
        """Send the valve command (V, absolute; clipped to ``[u_min, u_max]``)."""
        v = u if type(u) is float else float(np.asarray(u, dtype=float).reshape(-1)[0])
        if not math.isfinite(v):
            raise ValueError(f"u: expected a finite valve command, got {u!r}")
        self._need_client().command(min(max(v, self.u_min), self.u_max))

    def safe_state(self) -> None:
        """Valve to the closed centre; never raises (the server's watchdog backs this up)."""
        if self._client is None:
            return
        try:
            for _ in range(3):  # UDP: say it more than once
                self._client.command(self.safe_volts)
        except Exception:  # noqa: BLE001 - a safe-state path must not raise
            pass

    def close(self) -> None:
        """Safe state, end the session (the owner lease is released) and close."""
        if self._client is not None:
            self.safe_state()
            try:
                self._client.close()
            except Exception:  # noqa: BLE001 - closing must not hide the run's outcome
                pass
            self._client = None

    @property
    def stats(self) -> UDPRigStats:
        """Loss and timing figures so far."""
        s = self._link_stats
        if s is None:
            return UDPRigStats(0, 0, 0, 0, 0, 0, math.nan, math.nan, -1, self.mode)
        return UDPRigStats(s.sent, s.received, s.lost, self._held, s.acks, s.stale,
                           s.rtt_mean, s.rtt_max,
                           self.last_reply.sample if self.last_reply else -1,
                           self.mode, s.superseded, self._late, self._longest_gap,
                           s.server_late_max, s.server_overruns, self._authenticated,
                           s.late_taken)

    def __enter__(self) -> UDPRig:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
