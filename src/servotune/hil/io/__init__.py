"""I/O backends of the HIL runner, chosen by a rig spec string.

``open_backend(spec, **kw)`` builds (does not open) the backend a spec names:

==============================  =============================================================
spec                            backend
==============================  =============================================================
``virtual``                     :class:`~servotune.hil.io.virtual.VirtualRig`, the pneumatic thesis
                                pneumatic rig model in-process (``mode="realtime"`` or
                                ``"lockstep"`` as a keyword)
``udp://HOST:PORT``             :class:`~servotune.hil.io.udp.UDPRig`, a ``servotune rig
                                serve`` process; samples pushed by the server each tick,
                                or ``udp://HOST:PORT?mode=request`` for one READ round
                                trip per tick; ``&key-file=PATH`` for a server started
                                with ``--key-file``
``nidaqmx:AI,AO``               :class:`~servotune.hil.io.nidaqmx.NIDAQmxBackend`, e.g.
                                ``nidaqmx:Dev1/ai0,Dev1/ao0``
==============================  =============================================================
"""

from __future__ import annotations

from typing import Any
from urllib.parse import urlsplit

from servotune.hil.io.base import Calibration, IOBackend, LinkLost

__all__ = ["open_backend", "parse_spec", "IOBackend", "Calibration", "LinkLost"]

_SPEC_HELP = "expected 'virtual', 'udp://HOST:PORT' or 'nidaqmx:DEV/aiN,DEV/aoN'"


def parse_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """Split a rig spec into ``(kind, arguments)``; raises ValueError naming the problem."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"rig: {_SPEC_HELP}, got {spec!r}")
    spec = spec.strip()
    if spec == "virtual":
        return "virtual", {}
    if spec.startswith("udp://"):
        parts = urlsplit(spec)
        try:
            port = parts.port
        except ValueError:
            port = None
        if not parts.hostname or port is None or parts.path not in ("", "/"):
            raise ValueError(f"rig: {_SPEC_HELP}, got {spec!r} (bad host or port)")
        # each backend loads on use (start-up time; nidaqmx is an optional extra)
        from servotune.hil.io.udp import udp_url_options

        args: dict[str, Any] = {"host": parts.hostname, "port": port}
        try:
            args.update(udp_url_options(spec))
        except ValueError as e:
            raise ValueError(f"rig: {str(e).removeprefix('url: ')}") from None
        return "udp", args
    if spec.startswith("nidaqmx:"):
        chans = [c.strip() for c in spec[len("nidaqmx:"):].split(",")]
        if len(chans) != 2 or not all("/" in c for c in chans):
            raise ValueError(f"rig: {_SPEC_HELP}, got {spec!r} (need one AI and one AO "
                             "channel)")
        return "nidaqmx", {"ai": chans[0], "ao": chans[1]}
    raise ValueError(f"rig: {_SPEC_HELP}, got {spec!r}")


def open_backend(spec: str, *, rate_hz: float | None = None, **kw: Any) -> IOBackend:
    """The backend a rig spec names, constructed with ``kw`` (open it with ``with``).

    With ``rate_hz`` the per-backend timing defaults follow the loop period ``T``:
    the virtual rig steps its model by ``dt = T``; the UDP client reports the link lost
    after ``2 T`` without a new sample in push mode, and in request mode waits at most
    ``T / 2`` for one answer and reports the link lost after ``T`` (the runner then counts
    further silent periods, :mod:`servotune.hil.safety`); the DAQ card's hardware clock
    runs at ``rate_hz``. Explicit ``kw`` win.
    """
    kind, args = parse_spec(spec)
    if rate_hz is not None:
        period = 1.0 / float(rate_hz)
        defaults: dict[str, Any] = {
            "virtual": {"dt": period},
            "udp": {"reply_timeout": min(0.5 * period, 0.002),
                    # push: a sample may arrive just after the read that wanted it, so a
                    # read finding nothing new is bridged for two periods, not one
                    "link_timeout": period if (args.get("mode") or kw.get("mode"))
                    == "request" else 2 * period},
            "nidaqmx": {"rate_hz": float(rate_hz)},
        }[kind]
        kw = {**defaults, **kw}
    if kind == "virtual":
        # each backend loads on use (start-up time; nidaqmx is an optional extra)
        from servotune.hil.io.virtual import VirtualRig

        return VirtualRig(**kw)
    if kind == "udp":
        # each backend loads on use (start-up time; nidaqmx is an optional extra)
        from servotune.hil.io.udp import UDPRig

        return UDPRig(**{**kw, **args})  # the spec's ?mode= wins, as in UDPRig
    # each backend loads on use (start-up time; nidaqmx is an optional extra)
    from servotune.hil.io.nidaqmx import NIDAQmxBackend

    return NIDAQmxBackend(args["ai"], args["ao"], **kw)
