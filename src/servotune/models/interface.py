"""The rig's electrical interface: sensor calibration and the valve's command range.

One place for the numbers every layer that touches the rig shares (the pneumatic thesis
sec. 5.2): the valve takes 0-10 V and is closed at its 5 V centre, which is the safe state;
the position sensor is read through a linear :class:`Calibration`. The plant model, the I/O
backends, the rig server, the safety layer and the recorder all take them from here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["Calibration", "SAFE_VOLTS", "VALVE_MIN_VOLTS", "VALVE_MAX_VOLTS",
           "clip_valve"]

#: valve command of the closed centre (V): the rig's safe state
SAFE_VOLTS = 5.0
#: the valve's command range (V)
VALVE_MIN_VOLTS = 0.0
VALVE_MAX_VOLTS = 10.0


def clip_valve(volts: float) -> float:
    """A valve command clipped to ``[VALVE_MIN_VOLTS, VALVE_MAX_VOLTS]``.

    Parameters
    ----------
    volts : float
        The command (V).
    """
    return min(max(volts, VALVE_MIN_VOLTS), VALVE_MAX_VOLTS)


@dataclass(frozen=True)
class Calibration:
    """``units = gain * volts + offset``; volts outside ``[v_min, v_max]`` are a sensor fault."""

    gain: float = 1.0
    offset: float = 0.0
    v_min: float = -10.0
    v_max: float = 10.0
    unit: str = "V"

    def to_units(self, volts: ArrayLike) -> np.ndarray | float:
        """Engineering units of a reading in volts."""
        return self.gain * np.asarray(volts, dtype=float) + self.offset

    def to_volts(self, units: ArrayLike) -> np.ndarray | float:
        """Volts of a value in engineering units."""
        return (np.asarray(units, dtype=float) - self.offset) / self.gain

    def in_range(self, volts: ArrayLike) -> bool:
        """True when every reading is finite and inside ``[v_min, v_max]``."""
        v = np.asarray(volts, dtype=float)
        return bool(np.all(np.isfinite(v)) and np.all(v >= self.v_min) and np.all(v <= self.v_max))
