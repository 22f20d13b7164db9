"""The Controller protocol and controller files.

One object runs in ``sim.loop`` and in the HIL runner (ARCHITECTURE.md): it is stepped at a
fixed period ``dt`` with ``u = step(r, y)``, reset with ``reset()`` and saved with
``to_dict()`` / ``from_dict()``. Controller files are JSON objects with a ``"type"`` key;
:func:`controller_from_dict` dispatches on it.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from servotune._checks import read_json_file

__all__ = ["Controller", "controller_from_dict", "load_controller", "save_controller",
           "CONTROLLER_TYPES"]


@runtime_checkable
class Controller(Protocol):
    """What every runtime control law provides."""

    dt: float

    def reset(self) -> None:
        """Return to the initial state (integrators, filters, previous samples)."""

    def step(self, r: Any, y: Any) -> Any:
        """Advance one period: reference ``r`` and measurement ``y`` in, command ``u`` out."""

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict with a ``"type"`` key that ``from_dict`` turns back into it."""


#: file "type" -> "module:Class"; imported lazily so each law lives in its own module.
CONTROLLER_TYPES: dict[str, str] = {
    "pid": "servotune.controllers.pid:PID",
    "cascade": "servotune.controllers.pid:CascadePID",
    "lti": "servotune.controllers.lti:LTIController",
    "excitation": "servotune.controllers.excitation:ProportionalExcitation",
}


def controller_from_dict(d: dict[str, Any]) -> Controller:
    """Build the controller a dict describes (dispatch on ``d["type"]``)."""
    if not isinstance(d, dict):
        raise ValueError("controller: expected a JSON object")
    kind = d.get("type")
    if kind not in CONTROLLER_TYPES:
        raise ValueError(
            f"controller: type must be one of {sorted(CONTROLLER_TYPES)}, got {kind!r}"
        )
    module, cls = CONTROLLER_TYPES[kind].split(":")
    return getattr(importlib.import_module(module), cls).from_dict(d)


def load_controller(path: str | Path) -> Controller:
    """Read a controller JSON file (``pid.json``, ``cascade.json``, ``lti.json``)."""
    return controller_from_dict(read_json_file(path, "controller"))


def save_controller(controller: Controller, path: str | Path, **extra: Any) -> Path:
    """Write ``controller.to_dict()`` plus ``extra`` keys (criterion, Ms, ...) as JSON."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    d = controller.to_dict()
    d.update(extra)
    p.write_text(json.dumps(d, indent=2) + "\n")
    return p
