"""Input validation shared by the public functions.

Every message names the parameter and what was expected, so the CLI can print it as
one line (ARCHITECTURE.md, "Errors").
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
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
    """Return ``value`` as a finite float or raise ValueError naming ``name``.

    Booleans are refused: ``"ki": true`` in a JSON file is a mistake, not 1.0.
    """
    if isinstance(value, bool | np.bool_):
        raise ValueError(f"{name}: expected a number, got the boolean {value!r}")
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


#: the largest JSON file :func:`read_json_file` reads (bytes). Controller, plant, safety
#: and parameter files are kilobytes, a study's results.json well under a megabyte; a file
#: larger than this is a mistake (or an attack) that would take minutes to parse.
MAX_JSON_BYTES = 16 * 2**20


def read_json_file(path: Any, what: str, *, max_bytes: int = MAX_JSON_BYTES) -> Any:
    """Parse a JSON file; every way it can be wrong gets a one-line ValueError naming it.

    The one JSON reader of the package (plant, controller, safety, rig parameter, summary
    and results files). ``what`` names the file's role in the message ("plant file not
    found: ..."). A UTF-8 byte-order mark (as Windows editors write) is accepted; a file
    larger than ``max_bytes``, nested too deeply for the parser, not UTF-8 or not JSON is
    refused before anything is built from it.
    """
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{what} file: {p} is a directory, expected a JSON file")
    if not p.is_file():
        raise FileNotFoundError(f"{what} file not found: {p}")
    size = p.stat().st_size
    if size > max_bytes:
        raise ValueError(f"{what} file {p}: {size / 2**20:.1f} MB, larger than the "
                         f"{max_bytes / 2**20:g} MB a {what} file may have")
    try:
        text = p.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError:
        raise ValueError(f"{p}: not a text (UTF-8) JSON file") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: malformed JSON ({e.msg} at line {e.lineno})") from None
    except RecursionError:
        raise ValueError(f"{p}: JSON nested too deeply to read (a {what} file has a few "
                         f"levels)") from None
    except MemoryError:
        raise ValueError(f"{p}: JSON too large to read") from None


#: most samples of one signal or fixed-length run (20 million: 5.5 h at 1 kHz, 160 MB per
#: float array; a HIL run keeps nine). Longer runs are open-ended engine runs, which keep no
#: per-tick arrays.
MAX_SAMPLES = 20_000_000


def check_alloc(name: str, count: Any, limit: int, *, what: str = "samples") -> int:
    """Return ``count`` as an int, or raise ValueError when it exceeds ``limit``.

    Called with the number of elements an array will have *before* it is allocated, so an
    absurd duration or time step fails with the limit in the message instead of a
    MemoryError (or minutes of swapping).
    """
    try:
        n = float(count)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number of {what}, got {count!r}") from None
    if not math.isfinite(n) or n > limit:
        shown = f"{n:.3g}" if math.isfinite(n) else "an unbounded number of"
        raise ValueError(f"{name}: {shown} {what}, more than the limit of {limit:,}")
    return int(n)


def check_samples(duration: Any, dt: Any, *, names: tuple[str, str] = ("duration", "dt"),
                  limit: int = MAX_SAMPLES) -> int:
    """``round(duration / dt)`` samples, refused (naming both) above ``limit``.

    Both must be positive finite numbers; the count is checked before anything is allocated.
    """
    d = check_positive_float(names[0], duration)
    h = check_positive_float(names[1], dt)
    n = d / h
    if not math.isfinite(n) or n > limit:
        raise ValueError(f"{names[0]}, {names[1]}: {d:g} s at {h:g} s is {n:.3g} samples, "
                         f"more than the limit of {limit:,}")
    return int(round(n))


#: figure formats ``Figure.savefig`` writes with the Agg backend
FIGURE_FORMATS = ("png", "pdf", "svg", "svgz", "eps", "ps", "jpg", "jpeg", "tif", "tiff",
                  "webp", "pgf")


def check_output_path(name: str, path: Any, *, figure: bool = False,
                      mkdir: bool = True) -> Path:
    """Return ``path`` as a Path whose directory exists (created when ``mkdir``).

    Raises ValueError naming ``name`` (the flag) when the path is a directory, a file
    stands where a parent directory should be, the directory cannot be created or is not
    writable, or (``figure=True``) the suffix is not a figure format. Called before any
    long computation so a bad ``--out`` fails at once, not after the run.
    """
    p = Path(path)
    if figure:
        ext = p.suffix.lower().lstrip(".")
        if ext not in FIGURE_FORMATS:
            raise ValueError(f"{name}: expected a figure file ending in "
                             f".{', .'.join(FIGURE_FORMATS[:3])} (or another matplotlib "
                             f"format), got {str(p)!r}")
    if p.is_dir():
        raise ValueError(f"{name}: {p} is a directory, expected a file name")
    parent = p.parent
    for q in (parent, *parent.parents):
        if q.exists():
            if not q.is_dir():
                raise ValueError(f"{name}: cannot write {p}: {q} is a file, not a directory")
            break
    if not parent.exists():
        if not mkdir:
            raise ValueError(f"{name}: directory {parent} does not exist")
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ValueError(f"{name}: cannot create directory {parent} "
                             f"({e.strerror or e})") from None
    if not os.access(parent, os.W_OK):
        raise ValueError(f"{name}: directory {parent} is not writable")
    return p
