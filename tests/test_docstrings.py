"""Every parameter of a public signature is documented (numpydoc), like python-control's test.

Public means: named in the ``__all__`` of a public module (``docs/_apigen.py`` decides, the
same list the API reference is written from). For a function, every parameter of its
signature must appear in its ``Parameters`` (or ``Other Parameters``) section; for a class,
every parameter of its constructor in the class docstring's ``Parameters`` (a frozen result
dataclass may list its fields under ``Attributes`` instead); the same for the public methods
a class defines. The failure lists every missing parameter as ``object: name``.

``tests/docstring_baseline.txt`` lists the gaps that existed when this test was written
(one ``object: name`` a line); only gaps outside it fail, and a fixed gap should be deleted
from it (the test prints the stale lines), so the list only shrinks.
"""

from __future__ import annotations

import importlib
import inspect
import sys
from pathlib import Path

import pytest
from numpydoc.docscrape import NumpyDocString

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "docs"))
import _apigen  # noqa: E402

ENTRIES = sorted(_apigen.collect().values(), key=lambda e: e.target)
SECTIONS = ("Parameters", "Other Parameters")
BASELINE = ROOT / "tests" / "docstring_baseline.txt"


def _baseline() -> set[str]:
    if not BASELINE.exists():
        return set()
    return {line.strip() for line in BASELINE.read_text().splitlines()
            if line.strip() and not line.startswith("#")}


def _documented(doc: str, sections=SECTIONS) -> set[str]:
    parsed = NumpyDocString(inspect.cleandoc(doc or ""))
    names = set()
    for section in sections:
        for p in parsed[section]:
            for name in p.name.split(","):
                names.add(name.strip().lstrip("*"))
    return names


def _params(func, skip_first: bool) -> list[str]:
    try:
        sig = inspect.signature(func)
    except (TypeError, ValueError):  # a builtin without a signature
        return []
    names = [p.name for p in sig.parameters.values()]
    return names[1:] if skip_first and names else names


def _methods(cls):
    for name, member in vars(cls).items():
        if name.startswith("_"):
            continue
        if isinstance(member, (staticmethod, classmethod)):
            yield name, member.__func__, isinstance(member, classmethod)
        elif inspect.isfunction(member):
            yield name, member, True


def missing_parameters(entry) -> list[str]:
    """``object: parameter`` for every undocumented parameter of one public object."""
    obj = getattr(importlib.import_module(entry.module), entry.name)
    missing = []
    if inspect.isclass(obj):
        sections = SECTIONS + ("Attributes",) if hasattr(obj, "__dataclass_fields__") else SECTIONS
        doc = _documented(obj.__doc__, sections) | _documented(
            obj.__init__.__doc__ if "__init__" in vars(obj) else "")
        init = obj.__init__ if "__init__" in vars(obj) or hasattr(
            obj, "__dataclass_fields__") else None
        if init is not None:
            missing += [f"{entry.target}: {p}" for p in _params(obj, False)
                        if p not in doc and p not in ("args", "kwargs")]
        for name, meth, bound in _methods(obj):
            if name.startswith("_"):
                continue
            params = [p for p in _params(meth, bound) if p not in ("args", "kwargs")]
            if not params:
                continue
            mdoc = _documented(meth.__doc__)
            missing += [f"{entry.target}.{name}: {p}" for p in params if p not in mdoc]
    elif callable(obj):
        doc = _documented(obj.__doc__)
        missing += [f"{entry.target}: {p}" for p in _params(obj, False)
                    if p not in doc and p not in ("args", "kwargs")]
    return missing


def test_the_public_api_is_found():
    # the list comes from __all__; an empty or tiny list would make the test below vacuous
    assert len(ENTRIES) > 100
    assert any(e.target == "servotune.tune.pid.tune_pid" for e in ENTRIES)


def test_a_missing_parameter_is_reported():
    def f(a, b):
        """Do it.

        Parameters
        ----------
        a : float
            The a.
        """

    class FakeEntry:
        module, name, target = __name__, "_probe", f"{__name__}._probe"

    globals()["_probe"] = f
    try:
        assert missing_parameters(FakeEntry) == [f"{__name__}._probe: b"]
    finally:
        del globals()["_probe"]


def test_every_public_parameter_is_documented():
    found = [m for e in ENTRIES if e.kind != "data" for m in missing_parameters(e)]
    known = _baseline()
    stale = sorted(known - set(found))
    if stale:  # documented since: the baseline should lose these lines
        print("documented now, delete from tests/docstring_baseline.txt:\n  "
              + "\n  ".join(stale))
    missing = [m for m in found if m not in known]
    if missing:
        pytest.fail(f"{len(missing)} parameters of public signatures have no entry in the "
                    "numpydoc Parameters section:\n  " + "\n  ".join(missing))
