"""Runtime control laws sharing the Controller protocol (``base.py``)."""

from servotune.controllers.base import (
    CONTROLLER_TYPES,
    Controller,
    controller_from_dict,
    load_controller,
    save_controller,
)
from servotune.controllers.lti import LTIController
from servotune.controllers.pid import PID, CascadePID

__all__ = ["Controller", "PID", "CascadePID", "LTIController", "controller_from_dict",
           "load_controller", "save_controller", "CONTROLLER_TYPES"]
