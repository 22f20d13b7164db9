"""The I/O backend protocol of the HIL runner, and linear sensor/actuator calibration.

Every backend (virtual rig in-process, UDP rig server, NI-DAQmx card) provides
``open()``, ``read()``, ``write(u)``, ``safe_state()``, ``close()`` and works as a
context manager. ``read()`` returns measurements in engineering units through a
:class:`Calibration`; ``write(u)`` takes the actuator command in volts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["IOBackend", "Calibration", "LinkLost"]


class LinkLost(RuntimeError):
    """The rig did not answer in time (raised by network backends' ``read``)."""


@dataclass(frozen=True)
class Calibration:
    """``units = gain * volts + offset``; volts outside ``[v_min, v_max]`` are a sensor fault."""

    gain: float = 1.0
    offset: float = 0.0
    v_min: float = -10.0
    v_max: float = 10.0
    unit: str = "V"

    def to_units(self, volts: ArrayLike) -> np.ndarray | float:
        return self.gain * np.asarray(volts, dtype=float) + self.offset

    def to_volts(self, units: ArrayLike) -> np.ndarray | float:
        return (np.asarray(units, dtype=float) - self.offset) / self.gain

    def in_range(self, volts: ArrayLike) -> bool:
        v = np.asarray(volts, dtype=float)
        return bool(np.all(np.isfinite(v)) and np.all(v >= self.v_min) and np.all(v <= self.v_max))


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
