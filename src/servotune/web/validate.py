"""Server-side checks of every workbench command (the loop is only told valid commands).

Each ``check_*`` takes the decoded JSON body and what the check needs to know about the
session, returns the normalised command and raises ``ValueError`` with a one-line reason
that the page shows as it is. Nothing here touches the loop.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

__all__ = ["PID_GAINS", "PROFILES", "MAX_BODY", "check_fields", "check_gains",
           "check_setpoint", "check_profile", "check_record", "check_session_file",
           "check_stop"]

#: largest accepted request body (bytes)
MAX_BODY = 64 * 1024
#: gains the page may edit on a PID (and on each loop of a cascade)
PID_GAINS = ("kp", "ki", "kd", "n", "b", "c")
#: profile names besides a reference CSV of the session directory
PROFILES = ("step", "ramp", "speed", "multi-speed")
#: longest profile a user may start (s)
MAX_PROFILE_S = 3600.0


def check_fields(body: Any, allowed: tuple[str, ...], required: tuple[str, ...] = ()
                 ) -> dict[str, Any]:
    """``body`` must be a JSON object with only ``allowed`` keys and all ``required`` ones."""
    if body is None:
        body = {}
    if not isinstance(body, dict):
        raise ValueError(f"expected a JSON object, got {type(body).__name__}")
    unknown = sorted(set(body) - set(allowed))
    if unknown:
        raise ValueError(f"unknown field {unknown[0]!r} (expected "
                         f"{', '.join(allowed) if allowed else 'no fields'})")
    for key in required:
        if key not in body:
            raise ValueError(f"missing field {key!r}")
    return body


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name}: expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return v


def _pid_gains(body: Any, where: str, allowed: tuple[str, ...]) -> dict[str, float]:
    if not isinstance(body, dict) or not body:
        raise ValueError(f"{where or 'gains'}: expected an object of gain names to numbers")
    out = {}
    for key, value in body.items():
        name = f"{where}.{key}" if where else key
        if key not in allowed:
            raise ValueError(f"unknown gain {name!r} (expected {', '.join(allowed)})")
        v = _number(name, value)
        if v < 0:
            raise ValueError(f"{name}: expected >= 0, got {v:g} (a negative gain is positive "
                             f"feedback on the rig)")
        if key == "n" and v == 0:
            raise ValueError(f"{name}: expected > 0 (the derivative filter's bandwidth)")
        out[key] = v
    return out


def check_gains(body: Any, controller: dict[str, Any],
                allowed: tuple[str, ...] = PID_GAINS) -> dict[str, Any]:
    """Gains for the running controller: PID ``{"kp": ..}``; cascade ``{"outer": {..}, ..}``.

    Parameters
    ----------
    body : object
        The request's JSON.
    controller : dict
        ``controller.to_dict()`` of the running controller (its ``type`` decides the shape).
    allowed : tuple of str
        The gains the controller can change while running (of each loop for a cascade).

    Returns
    -------
    dict
        PID: gain -> value; cascade: ``{"outer": {...}, "inner": {...}}`` (either may be
        missing).
    """
    kind = controller.get("type") if isinstance(controller, dict) else None
    if kind == "pid":
        return _pid_gains(check_fields(body, PID_GAINS), "", allowed)
    if kind == "cascade":
        body = check_fields(body, ("outer", "inner"))
        if not body:
            raise ValueError("gains: expected 'outer' and/or 'inner' objects")
        return {loop: _pid_gains(v, loop, allowed) for loop, v in body.items()}
    raise ValueError(f"the running controller ({kind or 'unknown'}) has no editable gains "
                     f"(PID and cascade have)")


def check_setpoint(body: Any, y_min: float | None, y_max: float | None) -> float:
    """``{"r": cm}`` inside the rig's soft limits."""
    body = check_fields(body, ("r",), ("r",))
    r = _number("r", body["r"])
    if (y_min is not None and r < y_min) or (y_max is not None and r > y_max):
        raise ValueError(f"r: {r:g} is outside the soft limits [{y_min:g}, {y_max:g}]")
    return r


def check_profile(body: Any, session_dir: Path | None) -> tuple[str, float | None, Path | None]:
    """``{"name": step|ramp|speed|multi-speed|FILE.csv, "duration": s}``.

    Returns ``(name, duration or None, reference file or None)``; a CSV's duration is its
    own length unless given.
    """
    body = check_fields(body, ("name", "duration"), ("name",))
    name = body["name"]
    if not isinstance(name, str) or not name:
        raise ValueError(f"name: expected a profile name, got {name!r}")
    duration = None
    if "duration" in body:
        duration = _number("duration", body["duration"])
        if not 0 < duration <= MAX_PROFILE_S:
            raise ValueError(f"duration: expected 0 < duration <= {MAX_PROFILE_S:g} s, "
                             f"got {duration:g}")
    if name in PROFILES:
        return name, duration if duration is not None else 10.0, None
    if not name.lower().endswith(".csv"):
        raise ValueError(f"name: expected one of {', '.join(PROFILES)} or a .csv reference "
                         f"file of the session directory, got {name!r}")
    return name, duration, check_session_file(name, session_dir, ".csv")


def check_session_file(name: Any, session_dir: Path | None, suffix: str) -> Path:
    """A plain file name inside the session directory (no ``../``, no absolute path)."""
    if session_dir is None:
        raise ValueError("this session has no session directory")
    if not isinstance(name, str) or not name or "\x00" in name:
        raise ValueError(f"file: expected a file name, got {name!r}")
    if "/" in name or "\\" in name or name.startswith(".") or Path(name).is_absolute():
        raise ValueError(f"file: {name!r} is not a plain file name in the session directory")
    root = Path(session_dir).resolve()
    path = (root / name).resolve()
    if path.parent != root:
        raise ValueError(f"file: {name!r} is outside the session directory")
    if not path.name.lower().endswith(suffix):
        raise ValueError(f"file: expected a {suffix} file, got {name!r}")
    if not path.is_file():
        raise ValueError(f"file: {name!r} not found in the session directory")
    return path


def check_record(body: Any) -> tuple[bool, str]:
    """``{"on": true|false, "format": "csv"|"parquet"}`` -> (on, format)."""
    body = check_fields(body, ("on", "format"), ("on",))
    on = body["on"]
    if not isinstance(on, bool):
        raise ValueError(f"on: expected true or false, got {on!r}")
    fmt = body.get("format", "csv")
    if fmt not in ("csv", "parquet"):
        raise ValueError(f"format: expected 'csv' or 'parquet', got {fmt!r}")
    return on, fmt


def check_stop(body: Any) -> bool:
    """``{}`` stops the profile (hold); ``{"session": true}`` ends the session."""
    body = check_fields(body, ("session",))
    session = body.get("session", False)
    if not isinstance(session, bool):
        raise ValueError(f"session: expected true or false, got {session!r}")
    return session
