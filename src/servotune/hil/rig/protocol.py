"""The UDP rig protocol: message types, layouts, versions and constants (the single source).

The specification, with its threat model, is docs/reference/rig-protocol.md; this module is
the code it describes. :mod:`servotune.hil.rig.server` and :mod:`servotune.hil.rig.client`
take every layout, constant and the authentication arithmetic from here.

Version 1 (the original protocol, no sessions) is still accepted by a server without a key;
version 2 adds the handshake (HELLO / WELCOME), sessions with an owner lease, a per-session
counter and, with a pre-shared key, a truncated HMAC-SHA256 tag on every datagram.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import os
import socket
import struct
from pathlib import Path
from typing import NamedTuple

from servotune.hil.io.base import LinkLost

__all__ = [
    "MAGIC", "VERSION", "VERSION_1", "VERSION_2", "CMD", "STATE", "READ", "RESET",
    "SUBSCRIBE", "SAMPLE", "UNSUBSCRIBE", "HELLO", "WELCOME", "REJECT", "BYE", "HEADER", "CMD_FMT",
    "STATE_FMT", "TRAILER", "TAG_SIZE", "V2_STATE", "V2_CMD", "V2_HELLO", "V2_WELCOME",
    "V2_REJECT", "HELLO_PAD", "MAX_PAD", "FLAG_WATCHDOG", "FLAG_OVERRUN", "FLAG_REFUSED",
    "FLAG_NOT_OWNER", "FLAG_CLAMPED", "ROLE_OBSERVE", "ROLE_CONTROL", "WELCOME_OK",
    "WELCOME_BUSY", "WELCOME_FULL", "REJECT_NO_SESSION", "REJECT_AUTH", "REJECT_NOT_OWNER",
    "REJECT_VERSION", "SUBSCRIPTION_TIMEOUT", "SESSION_TIMEOUT", "MAX_SUBSCRIBERS",
    "MAX_SESSIONS", "PUSH_FACTOR", "PUSH_CREDIT_MAX", "V_MIN", "V_MAX", "MAX_RATE",
    "RX_BUF", "MIN_KEY_CHARS", "RigReply", "SubscriptionRefused", "ServerNotRunning",
    "RigBusy", "NotOwner", "AuthFailed", "session_key", "tag", "load_key",
    "is_loopback", "late_us",
]

MAGIC = b"ST"
VERSION_1 = 1
VERSION_2 = 2
#: the version this code speaks (servers also accept version 1 without a key)
VERSION = VERSION_2

# message types (the header's third field)
CMD, STATE, READ, RESET, SUBSCRIBE, SAMPLE, UNSUBSCRIBE = 1, 2, 3, 4, 5, 6, 7
HELLO, WELCOME, REJECT, BYE = 8, 9, 10, 11

#: every message starts with magic, version, type, sequence number (uint32)
HEADER = struct.Struct("<2sBBI")

# ---- version 1 layouts (no trailer) -----------------------------------------------------
CMD_FMT = struct.Struct("<2sBBId")  # header + valve volts
#: header + sample index, server time, sensor volts, applied valve volts, flags, malformed
STATE_FMT = struct.Struct("<2sBBIQdddII")

# ---- version 2: header + payload + trailer ----------------------------------------------
TAG_SIZE = 16  # bytes of HMAC-SHA256 kept (128 bits)
#: session id (uint64), counter (uint64, strictly increasing per sender and session), tag
TRAILER = struct.Struct(f"<QQ{TAG_SIZE}s")
V2_CMD = struct.Struct("<d")  # valve volts
#: sample, server time, sensor volts, applied valve volts, flags, malformed count,
#: lateness of the server tick that produced the sample (us, saturated at 2**32 - 1)
V2_STATE = struct.Struct("<QdddIII")
#: role, 7 reserved bytes, client nonce; then HELLO_PAD zero bytes
V2_HELLO = struct.Struct("<B7x16s")
#: result, granted role, reserved, watchdog (lease) in us, subscription timeout in ms,
#: authentication on (1) / off (0), 3 reserved bytes, server nonce
V2_WELCOME = struct.Struct("<BBHIIB3x16s")
#: header + reason + 7 reserved bytes, and no trailer: a REJECT answers datagrams that could
#: not be verified, so it is shorter than any of them and carries no tag (it is advisory)
V2_REJECT = struct.Struct("<B7x")
#: zero padding of a HELLO, so that it is at least as long as the WELCOME it causes
HELLO_PAD = 32
#: longest padding a SUBSCRIBE may carry (push credit for read-only observers)
MAX_PAD = 1024

FLAG_WATCHDOG = 1  # the valve is held in the safe centre (no command from the owner)
FLAG_OVERRUN = 2  # a server tick was late (> one period) since the last message
FLAG_REFUSED = 4  # a SUBSCRIBE was refused (subscriber slots full)
FLAG_NOT_OWNER = 8  # a CMD/RESET was refused: the sender does not hold the owner lease
FLAG_CLAMPED = 16  # a command outside [V_MIN, V_MAX] was clamped since the last message

ROLE_OBSERVE, ROLE_CONTROL = 0, 1
WELCOME_OK, WELCOME_BUSY, WELCOME_FULL = 0, 1, 2
REJECT_NO_SESSION, REJECT_AUTH, REJECT_NOT_OWNER, REJECT_VERSION = 1, 2, 3, 4

#: seconds without any datagram from a subscriber after which its push stops
SUBSCRIPTION_TIMEOUT = 1.0
#: seconds without any datagram after which a session is forgotten (and a lapsed owner
#: lease, reserved for its session until then, becomes free)
SESSION_TIMEOUT = 2.0
#: read-only subscribers served at once (the owner always has its own push stream)
MAX_SUBSCRIBERS = 4
#: sessions held at once (owner included)
MAX_SESSIONS = 16
#: push budget: bytes pushed to a subscriber <= PUSH_FACTOR x bytes received from it
PUSH_FACTOR = 4
#: most push credit a subscriber can bank (bytes)
PUSH_CREDIT_MAX = 8192
#: the valve's input range (V); commands outside are clamped and counted
V_MIN, V_MAX = 0.0, 10.0
#: highest server clock rate accepted (Hz)
MAX_RATE = 20000.0
#: receive buffer: anything longer than the longest valid message is malformed anyway
RX_BUF = 2048
#: shortest pre-shared key accepted (characters of the key file, whitespace stripped)
MIN_KEY_CHARS = 32


class RigReply(NamedTuple):
    """One STATE or SAMPLE message: the server's latest sample.

    A named tuple, not a dataclass: the loop builds one per tick, and a frozen dataclass
    costs about 2.5 us to construct against 0.2 us here.

    Attributes
    ----------
    seq : int
        Sequence number of the request answered (0 in a pushed SAMPLE).
    sample : int
        Index of the server tick that produced the sample.
    server_time : float
        Server time of the answer (s since the server started).
    sensor_volts : float
        Position sensor reading (V).
    valve_volts : float
        Valve command applied at that tick, after the transport delay (V).
    flags : int
        ``FLAG_*`` bits (watchdog, overrun, refused, not owner, clamped).
    bad_packets : int
        Malformed datagrams the server has received so far.
    server_late : float
        Lateness (s) of the server tick that produced the sample, so a slow server can be
        told from a lost link.
    """

    seq: int
    sample: int
    server_time: float
    sensor_volts: float
    valve_volts: float
    flags: int
    bad_packets: int
    server_late: float = 0.0

    @property
    def watchdog(self) -> bool:
        """True when the server holds the valve in its safe centre (no recent CMD)."""
        return bool(self.flags & FLAG_WATCHDOG)


class SubscriptionRefused(LinkLost):
    """The server serves :data:`MAX_SUBSCRIBERS` subscribers already."""

    server_answered = True  # (the server is there: the message needs no "no server")


class ServerNotRunning(LinkLost):
    """Nothing listens on the server's port (ICMP port unreachable)."""


class RigBusy(LinkLost):
    """Another client holds the owner lease: this one may observe but not command."""

    server_answered = True


class NotOwner(LinkLost):
    """The server refused a CMD or RESET: this client does not hold the owner lease."""


class AuthFailed(LinkLost):
    """The server and the client do not share the key (or one of them has none)."""

    server_answered = True


def session_key(key: bytes, client_nonce: bytes, server_nonce: bytes, session: int) -> bytes:
    """The per-session MAC key: HMAC-SHA256(key, label | nonces | session id).

    Parameters
    ----------
    key : bytes
        The pre-shared key.
    client_nonce, server_nonce : bytes
        The 16-byte nonces of the HELLO and of the WELCOME.
    session : int
        The session id (uint64) the WELCOME assigned.

    Returns
    -------
    bytes
        32 bytes.
    """
    msg = b"servotune-rig-v2 session" + client_nonce + server_nonce + session.to_bytes(8, "little")
    return hmac.new(key, msg, hashlib.sha256).digest()


def tag(key: bytes, body: bytes, session: int, counter: int) -> bytes:
    """Truncated HMAC-SHA256 over header + payload (``body``), session id and counter.

    Parameters
    ----------
    key : bytes
        The session key (the pre-shared key itself for a HELLO).
    body : bytes
        Header and payload of the datagram.
    session : int
        Session id (0 in a HELLO).
    counter : int
        The sender's counter of this datagram.

    Returns
    -------
    bytes
        The first :data:`TAG_SIZE` bytes of the MAC.
    """
    mac = hmac.new(key, body, hashlib.sha256)
    mac.update(session.to_bytes(8, "little") + counter.to_bytes(8, "little"))
    return mac.digest()[:TAG_SIZE]


def load_key(path: str | os.PathLike) -> bytes:
    """Read a pre-shared key file: its text, surrounding whitespace stripped.

    Parameters
    ----------
    path : path
        The key file.

    Returns
    -------
    bytes
        The key.

    Raises
    ------
    ValueError
        Naming ``key-file``: the file cannot be read, or the key is shorter than
        :data:`MIN_KEY_CHARS` characters.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ValueError(f"key-file: cannot read {str(p)!r}: {e.strerror or e}") from None
    key = raw.strip()
    if len(key) < MIN_KEY_CHARS:
        raise ValueError(f"key-file: expected a key of at least {MIN_KEY_CHARS} characters "
                         f"in {str(p)!r} (e.g. the output of `python -c \"import secrets; "
                         f"print(secrets.token_hex(32))\"`), got {len(key)}")
    return key


def is_loopback(host: str) -> bool:
    """True when every address ``host`` resolves to is a loopback address.

    Parameters
    ----------
    host : str
        Address or host name.

    Returns
    -------
    bool

    Raises
    ------
    ValueError
        Naming ``host``: it does not resolve.
    """
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as e:
        raise ValueError(f"host: cannot resolve {host!r}: "
                         f"{getattr(e, 'strerror', None) or e}") from None
    addrs = {info[4][0].split("%")[0] for info in infos}
    return bool(addrs) and all(ipaddress.ip_address(a).is_loopback for a in addrs)


def late_us(seconds: float) -> int:
    """Lateness in whole microseconds for the STATE layout (clamped to uint32).

    Parameters
    ----------
    seconds : float
        Lateness (s); negative counts as 0.

    Returns
    -------
    int
    """
    return min(max(int(seconds * 1e6), 0), 0xFFFFFFFF)
