"""The UDP rig protocol: message types, layouts, versions and constants (the single source).

The specification, with its threat model, is docs/reference/rig-protocol.md; this module is
the code it describes. :mod:`servotune.hil.rig.server` and :mod:`servotune.hil.rig.client`
import every layout and constant from here.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from servotune.hil.io.base import LinkLost

__all__ = ["MAGIC", "VERSION", "CMD", "STATE", "READ", "RESET", "SUBSCRIBE", "SAMPLE",
           "UNSUBSCRIBE", "HEADER", "CMD_FMT", "STATE_FMT", "FLAG_WATCHDOG", "FLAG_OVERRUN",
           "FLAG_REFUSED", "SUBSCRIPTION_TIMEOUT", "MAX_SUBSCRIBERS", "RX_BUF", "RigReply",
           "SubscriptionRefused", "ServerNotRunning"]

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
RX_BUF = 2048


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



class SubscriptionRefused(LinkLost):
    """The server serves :data:`MAX_SUBSCRIBERS` subscribers already."""


class ServerNotRunning(LinkLost):
    """Nothing listens on the server's port (ICMP port unreachable)."""

