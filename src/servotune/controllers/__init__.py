"""Runtime control laws sharing the Controller protocol (``base.py``)."""

from servotune.controllers.base import (
    CONTROLLER_TYPES,
    Controller,
    controller_from_dict,
    load_controller,
    save_controller,
)
from servotune.controllers.pid import PID, CascadePID


def __getattr__(name: str):
    if name == "LTIController":
        # needs python-control: loaded on first use, so that processes running only PID
        # laws (the rig server, the CLI's parser) start without it (start-up)
        from servotune.controllers.lti import LTIController

        return LTIController
    raise AttributeError(f"module 'servotune.controllers' has no attribute {name!r}")


__all__ = ["Controller", "PID", "CascadePID", "LTIController", "controller_from_dict",
           "load_controller", "save_controller", "CONTROLLER_TYPES"]
