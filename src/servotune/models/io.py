"""Plant files: JSON in, python-control objects out, and back.

Formats (README, "File formats"):

- ``{"type": "tf", "num": [...], "den": [...], "dt": 0.001}``: SISO transfer function,
  coefficients in descending powers of z (or s when ``dt`` is 0 or absent).
- ``{"type": "ss", "A": [[...]], "B": [[...]], "C": [[...]], "D": [[...]], "dt": 0}``:
  state space, any size.

Extra keys (``method``, ``fit_percent``, ...) are kept by the writers of those files and
ignored here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import control as ct
import numpy as np

from servotune._checks import read_json_file

__all__ = ["plant_from_dict", "plant_to_dict", "load_plant", "save_plant", "MAX_ORDER"]

#: highest plant order read from a file (states, or denominator degree). The identified
#: models are 4th order, the EHS paper's loop-shaping controllers a few tens; every
#: analysis is O(n^3), so a file with millions of coefficients is refused, not worked on.
MAX_ORDER = 1000


def _matrix(d: dict, key: str) -> np.ndarray:
    if key not in d:
        raise ValueError(f"plant: missing key {key!r}")
    v = d[key]
    if isinstance(v, list) and len(v) > MAX_ORDER + 1:  # before converting millions
        raise ValueError(f"plant: {key} has {len(v):,} entries; the order is limited to "
                         f"{MAX_ORDER} (servotune.models.io.MAX_ORDER)")
    try:
        m = np.atleast_2d(np.asarray(d[key], dtype=float))
    except (TypeError, ValueError):
        raise ValueError(f"plant: {key} must be a matrix of numbers") from None
    if not np.all(np.isfinite(m)):
        raise ValueError(f"plant: {key} has non-finite entries")
    return m


def _dt(d: dict) -> float:
    dt = d.get("dt", 0)
    if dt is None:
        return 0.0
    try:
        dt = float(dt)
    except (TypeError, ValueError):
        raise ValueError(f"plant: dt must be a number, got {dt!r}") from None
    if not np.isfinite(dt) or dt < 0:
        raise ValueError(f"plant: dt must be >= 0, got {dt}")
    return dt


def plant_from_dict(d: dict[str, Any]) -> ct.LTI:
    """Build a python-control ``TransferFunction`` or ``StateSpace`` from a plant dict."""
    if not isinstance(d, dict):
        raise ValueError("plant: expected a JSON object")
    kind = d.get("type")
    dt = _dt(d)
    if kind == "tf":
        num = _matrix(d, "num").ravel()
        den = _matrix(d, "den").ravel()
        for key, c in (("num", num), ("den", den)):
            if c.size > MAX_ORDER + 1:
                raise ValueError(f"plant: {key} has {c.size:,} coefficients; the order is "
                                 f"limited to {MAX_ORDER} (servotune.models.io.MAX_ORDER)")
        if not np.any(den):
            raise ValueError("plant: den must not be all zeros")
        if not np.any(num):
            raise ValueError("plant: num must have a nonzero coefficient (the plant would be "
                             "G = 0)")
        if np.flatnonzero(num).size and np.flatnonzero(den)[0] > np.flatnonzero(num)[0] + (
            den.size - num.size
        ):
            raise ValueError("plant: improper transfer function (numerator degree > denominator)")
        return ct.tf(num, den, dt)
    if kind == "ss":
        A, B, C = _matrix(d, "A"), _matrix(d, "B"), _matrix(d, "C")
        D = _matrix(d, "D") if "D" in d else np.zeros((C.shape[0], B.shape[1]))
        n = A.shape[0]
        if max(A.shape + B.shape + C.shape) > MAX_ORDER:
            raise ValueError(f"plant: state space of size A{A.shape} B{B.shape} C{C.shape}; "
                             f"each dimension is limited to {MAX_ORDER} "
                             f"(servotune.models.io.MAX_ORDER)")
        if A.shape != (n, n) or B.shape[0] != n or C.shape[1] != n or D.shape != (
            C.shape[0], B.shape[1]
        ):
            raise ValueError(
                f"plant: inconsistent sizes A{A.shape} B{B.shape} C{C.shape} D{D.shape}"
            )
        return ct.ss(A, B, C, D, dt)
    raise ValueError(f"plant: type must be 'tf' or 'ss', got {kind!r}")


def plant_to_dict(sys: ct.LTI, **extra: Any) -> dict[str, Any]:
    """Plant dict of a python-control system; SISO transfer functions stay ``tf``."""
    dt = 0.0 if sys.dt is None else float(sys.dt)
    if isinstance(sys, ct.TransferFunction) and sys.ninputs == 1 and sys.noutputs == 1:
        num, den = sys.num[0][0], sys.den[0][0]
        out = {"type": "tf", "num": [float(v) for v in num], "den": [float(v) for v in den],
               "dt": dt}
    else:
        s = ct.ss(sys)
        out = {"type": "ss", "A": s.A.tolist(), "B": s.B.tolist(), "C": s.C.tolist(),
               "D": s.D.tolist(), "dt": dt}
    out.update(extra)
    return out


def load_plant(path: str | Path) -> ct.LTI:
    """Read a plant JSON file (see module docstring)."""
    return plant_from_dict(read_json_file(path, "plant"))


def save_plant(sys: ct.LTI, path: str | Path, **extra: Any) -> Path:
    """Write ``sys`` as a plant JSON file, with ``extra`` keys (method, fit, ...)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(plant_to_dict(sys, **extra), indent=2) + "\n")
    return p
