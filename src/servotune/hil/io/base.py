"""The I/O backend protocol of the HIL runner, and (re-exported from
:mod:`servotune.models.interface`) the linear sensor calibration.

Every backend (virtual rig in-process, UDP rig server, NI-DAQmx card) provides
``open()``, ``read()``, ``write(u)``, ``safe_state()``, ``close()`` and works as a
context manager. ``read()`` returns measurements in engineering units through a
:class:`Calibration`; ``write(u)`` takes the actuator command in volts.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

# re-exported: the calibration is the rig interface's, shared with the plant models
from servotune.models.interface import Calibration

__all__ = ["IOBackend", "Calibration", "LinkLost"]


class LinkLost(RuntimeError):
    """The rig did not answer in time (raised by network backends' ``read``)."""


@runtime_checkable
class IOBackend(Protocol):
    """One rig connection: real card, network rig, or in-process model."""

    safe_volts: float

    def open(self) -> None: ...

    def read(self) -> np.ndarray:
        """Latest measurements in engineering units (shape ``(n_channels,)``)."""

    def write(self, u: float | np.ndarray) -> None:
        """Command the actuator (volts)."""

    def safe_state(self) -> None:
        """Drive the actuator to its safe state (valve centre); must never raise."""

    def close(self) -> None: ...

    def __enter__(self): ...

    def __exit__(self, *exc) -> None: ...
