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
measured from the first such read, does ``read()`` raise :class:`LinkLost`, which the
HIL runner treats like a broken DAQ cable: safe state and stop.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from urllib.parse import urlsplit

import numpy as np

from servotune._checks import check_positive_float
from servotune.hil.io.base import Calibration, LinkLost
from servotune.hil.rig.protocol import ServerNotRunning, SubscriptionRefused

__all__ = ["UDPRig", "UDPRigStats", "parse_udp_url", "udp_url_mode", "MODES"]


def parse_udp_url(url: str) -> tuple[str, int]:
    """``"udp://host:port[?mode=...]"`` -> ``(host, port)``; IPv6 hosts in brackets.

    The mode query, if any, is checked here and read with :func:`udp_url_mode`.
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
    udp_url_mode(url)
    return parts.hostname, port


def udp_url_mode(url: str) -> str | None:
    """The ``mode`` of ``udp://HOST:PORT?mode=push|request``, None without a query."""
    query = urlsplit(url).query
    if not query:
        return None
    mode = query.removeprefix("mode=")
    if not query.startswith("mode=") or mode not in MODES:
        raise ValueError(f"url: expected udp://HOST:PORT?mode=push or ?mode=request, "
                         f"got {url!r}")
    return mode


MODES = ("push", "request")


@dataclass(frozen=True)
class UDPRigStats:
    """Link figures of one session: the client's counters plus bridged samples.

    ``answered`` counts received samples (pushed ones and answers); ``lost`` the ones
    that never came (unanswered requests, gaps in the pushed sample indices); ``held``
    the reads that found nothing new and repeated the previous sample; ``superseded``
    pushed samples replaced by a newer one before a read took them.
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

    def summary(self) -> str:
        n = self.answered + self.lost
        rate = self.lost / n if n else 0.0
        text = (f"udp link ({self.mode}): {self.answered} received, {self.lost} lost "
                f"({100 * rate:.3f} %), {self.held} samples held")
        if self.mode == "push":
            return f"{text}, {self.superseded} superseded"
        return (f"{text}, rtt mean {1e6 * self.rtt_mean:.0f} us, "
                f"max {1e6 * self.rtt_max:.0f} us")


class UDPRig:
    """The rig server as an I/O backend of the HIL runner.

    Parameters
    ----------
    host : str
        Server host, or a ``udp://host:port[?mode=push|request]`` URL (then ``port`` is
        ignored, and a mode in the URL wins over ``mode``).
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
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 5555, *,
                 calibration: Calibration | None = None, mode: str = "push",
                 reply_timeout: float = 0.002, link_timeout: float = 0.05,
                 safe_volts: float = 5.0, u_min: float = 0.0, u_max: float = 10.0) -> None:
        if host.startswith("udp://"):
            mode = udp_url_mode(host) or mode
            host, port = parse_udp_url(host)
        if mode not in MODES:
            raise ValueError(f"mode: expected 'push' or 'request', got {mode!r}")
        self.mode = mode
        self.host = host
        self.port = int(port)
        if calibration is None:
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
        self._y_volts = math.nan
        self._held = 0
        self._link_stats = None
        self.last_reply = None

    #: the connection check of :meth:`open` waits at least this long (s): it is not a
    #: real-time exchange, and a 1 ms link timeout would fail on a busy machine
    OPEN_TIMEOUT = 0.5

    def open(self) -> None:
        """Connect and check that the server answers (within ``max(link_timeout, 0.5 s)``)."""
        from servotune.hil.rig.client import RigClient

        if self._client is not None:
            return
        self._client = RigClient(self.host, self.port, timeout=self.reply_timeout)
        self._link_stats = self._client.stats
        timeout = max(self.link_timeout, self.OPEN_TIMEOUT)
        try:
            if self.mode == "push":
                try:
                    reply = self._client.subscribe(timeout=timeout)
                except (SubscriptionRefused, ServerNotRunning):
                    raise
                except LinkLost:  # no answer: perhaps a server without push
                    reply = self._fall_back_to_request(timeout)
            else:
                reply = self._client.read(timeout=timeout)
        except SubscriptionRefused:
            self._client.close()
            self._client = None
            raise
        except LinkLost as e:
            self._client.close()
            self._client = None
            raise LinkLost(f"{e}; is `servotune rig serve --port {self.port}` running?") \
                from None
        self._accept(reply)

    def _fall_back_to_request(self, timeout: float):
        """A server that answers READ but not SUBSCRIBE predates push mode: use requests.

        Raises LinkLost (from the READ) when the server does not answer at all.
        """
        from servotune.hil.rig.protocol import UNSUBSCRIBE

        # if only the answer was lost, the server does push: stop it before going on
        self._client._send_unanswered(UNSUBSCRIBE)
        reply = self._client.read(timeout=timeout)
        warnings.warn(f"rig server {self.host}:{self.port} answers READ but did not answer "
                      "SUBSCRIBE (an older servotune rig server?): using request mode, one "
                      "READ round trip per tick", RuntimeWarning, stacklevel=3)
        self.mode = "request"
        return reply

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
        except SubscriptionRefused:
            raise  # permanent: nothing to bridge
        except LinkLost as e:
            return self._hold(t_req, e)
        if reply is None:  # push: nothing new since the last read
            return self._hold(t_req, None)
        self._accept(reply)
        return self._y_volts

    def _hold(self, t_req: float, error: LinkLost | None) -> float:
        """Repeat the previous sample, or raise LinkLost after ``link_timeout``."""
        if self._t_miss is None:
            self._t_miss = t_req
        if time.perf_counter() - self._t_miss > self.link_timeout:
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
        if self._client is not None:
            self.safe_state()
            self._client.close()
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
                           self.mode, s.superseded)

    def __enter__(self) -> UDPRig:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
