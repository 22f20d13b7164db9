"""Study results as strict JSON: numpy and complex values in, plain JSON types out.

A study returns a dict that may hold numpy scalars and arrays, complex poles and the odd
non-finite margin (an infinite gain margin is a real answer). :func:`to_jsonable` turns it
into JSON types: complex numbers become ``[re, im]`` and non-finite floats become
``null`` (JSON has no such numbers, and ``json.dumps`` would otherwise write non-standard
``Infinity``/``NaN`` that strict parsers reject). A study says next to such a value why it
is missing (``"stable": false`` next to the Ms of an unstable loop, say), as the tuning
files of :mod:`servotune.tune.pid` do. :func:`non_finite` lists non-finite values left in
a tree (the check of the tests).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["to_jsonable", "non_finite", "iter_numbers", "write_json"]

_NONFINITE = {"inf", "-inf", "nan"}


def to_jsonable(obj: Any) -> Any:
    """A copy of ``obj`` made of dict/list/str/int/float/bool/None only.

    numpy arrays become (nested) lists, numpy scalars Python scalars, complex values
    ``[re, im]``, tuples and sets lists, paths strings, objects with ``to_dict()`` their
    dict; non-finite floats become ``None``.
    """
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return _float(float(obj))
    if isinstance(obj, complex | np.complexfloating):
        return [_float(float(obj.real)), _float(float(obj.imag))]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set | frozenset):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return obj.as_posix()
    if hasattr(obj, "to_dict"):
        return to_jsonable(obj.to_dict())
    raise TypeError(f"results: cannot store a {type(obj).__name__} in JSON")


def _float(x: float) -> float | None:
    return x if math.isfinite(x) else None


def iter_numbers(obj: Any, path: str = "$") -> Iterator[tuple[str, float]]:
    """Every number in a JSON-like tree as ``(json_path, value)`` (bools excluded)."""
    if isinstance(obj, bool):
        return
    if isinstance(obj, int | float | np.integer | np.floating):
        yield path, float(obj)
    elif isinstance(obj, Mapping):
        for k, v in obj.items():
            yield from iter_numbers(v, f"{path}.{k}")
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            yield from iter_numbers(v, f"{path}[{i}]")


def non_finite(obj: Any, path: str = "$") -> list[str]:
    """JSON paths of non-finite numbers, or of the strings ``"inf"``/``"nan"`` standing
    for them."""
    bad = [p for p, v in iter_numbers(obj, path) if not math.isfinite(v)]
    bad += _nonfinite_strings(obj, path)
    return bad


def _nonfinite_strings(obj: Any, path: str) -> list[str]:
    if isinstance(obj, str):
        return [path] if obj in _NONFINITE else []
    if isinstance(obj, Mapping):
        return [p for k, v in obj.items() for p in _nonfinite_strings(v, f"{path}.{k}")]
    if isinstance(obj, list | tuple):
        return [p for i, v in enumerate(obj) for p in _nonfinite_strings(v, f"{path}[{i}]")]
    return []


def write_json(obj: Any, path: str | Path) -> Path:
    """Write ``to_jsonable(obj)`` as strict, indented JSON (no NaN/Infinity literals)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n")
    return p
