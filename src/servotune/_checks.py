"""Input validation shared by the public functions.

Every message names the parameter and what was expected, so the CLI can print it as
one line (ARCHITECTURE.md, "Errors").
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def check_positive_int(name: str, value: Any, *, minimum: int = 1) -> int:
    """Return ``value`` as an int >= ``minimum`` or raise ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        if isinstance(value, float | np.floating) and float(value).is_integer():
            value = int(value)
        else:
            raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value}")
    return int(value)


def check_finite_float(name: str, value: Any) -> float:
    """Return ``value`` as a finite float or raise ValueError naming ``name``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return v


def check_nonneg_float(name: str, value: Any) -> float:
    """Return ``value`` as a finite float >= 0 or raise ValueError naming ``name``."""
    v = check_finite_float(name, value)
    if v < 0:
        raise ValueError(f"{name}: expected a non-negative number, got {value!r}")
    return v


def check_positive_float(name: str, value: Any) -> float:
    """Return ``value`` as a finite float > 0 or raise ValueError naming ``name``."""
    v = check_finite_float(name, value)
    if v <= 0:
        raise ValueError(f"{name}: expected a positive number, got {value!r}")
    return v


def check_1d_finite(name: str, value: Any, *, min_len: int = 1) -> np.ndarray:
    """Return ``value`` as a finite 1-D float array of at least ``min_len`` samples."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a 1-D array of numbers") from None
    if a.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array, got shape {a.shape}")
    if a.size < min_len:
        raise ValueError(f"{name}: expected at least {min_len} samples, got {a.size}")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise ValueError(f"{name}: non-finite value at index {bad[0]}")
    return a


def read_json_file(path: Any, what: str) -> Any:
    """Parse a JSON file; a missing file or malformed JSON gets a one-line error naming it.

    ``what`` names the file's role in the message ("plant file not found: ...").
    """
    import json
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what} file not found: {p}")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: malformed JSON ({e.msg} at line {e.lineno})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{p}: not a text (UTF-8) JSON file") from None
