"""The I/O backend protocol of the HIL runner, and (re-exported from
:mod:`servotune.models.interface`) the linear sensor calibration.

Every backend (virtual rig in-process, UDP rig server, NI-DAQmx card) provides
``open()``, ``read()``, ``write(u)``, ``safe_state()``, ``close()`` and works as a
context manager. ``read()`` returns measurements in engineering units through a
:class:`Calibration`; ``write(u)`` takes the actuator command in volts.

Optional capabilities (declared on :class:`IOBackend`, read in one place by
:func:`capabilities` with these defaults):

================  ========  ================================================================
attribute         default   meaning
================  ========  ================================================================
``lockstep``      False     each ``write`` advances the rig by one period (simulated clock)
``paces_loop``    False     ``read`` blocks until the hardware sample clock (external clock)
``calibration``   identity  sensor volts -> engineering units, and the sensor's volt range
``n_channels``    1         measured channels per ``read()``
``stats``         None      link figures (a dataclass with ``summary()``) for the run summary
================  ========  ================================================================

:func:`valve_command` is the one place where a controller's deviation becomes the absolute
command written to the valve, ``clip(safe_volts + u, v_min, v_max)``: the loop engine and
the off-line :class:`~servotune.hil.io.virtual.DeviationPlant` both use it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, is_dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

# re-exported: the calibration is the rig interface's, shared with the plant models
from servotune.models.interface import Calibration

__all__ = ["IOBackend", "Calibration", "LinkLost", "Capabilities", "capabilities",
           "valve_command"]


class LinkLost(RuntimeError):
    """The rig did not answer in time (raised by network backends' ``read``)."""


@runtime_checkable
class IOBackend(Protocol):
    """One rig connection: real card, network rig, or in-process model.

    Required: ``safe_volts``, ``open()``, ``read()``, ``write(u)``, ``safe_state()``,
    ``close()``. Optional capabilities (module doc; a backend without them gets the
    defaults): ``lockstep: bool``, ``paces_loop: bool``, ``calibration: Calibration``,
    ``n_channels: int``, ``stats`` (link figures).
    """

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


@dataclass(frozen=True)
class Capabilities:
    """The optional capabilities of a backend, with their defaults filled in.

    Attributes
    ----------
    lockstep, paces_loop : bool
    calibration : Calibration
    n_channels : int
    """

    lockstep: bool = False
    paces_loop: bool = False
    calibration: Calibration = Calibration()
    n_channels: int = 1


#: the optional IOBackend attributes and their defaults (the module doc's table)
OPTIONAL_CAPABILITIES: dict[str, Any] = {"lockstep": False, "paces_loop": False,
                                         "calibration": None, "n_channels": 1}


def capabilities(io: Any) -> Capabilities:
    """The declared optional capabilities of ``io`` (defaults for the ones it lacks).

    Parameters
    ----------
    io : IOBackend

    Returns
    -------
    Capabilities

    Raises
    ------
    TypeError
        A capability of the wrong kind (e.g. ``n_channels`` not a positive integer).
    """
    vals = {name: getattr(io, name, default) for name, default in
            OPTIONAL_CAPABILITIES.items()}
    cal = vals["calibration"]
    if cal is None:
        cal = Calibration()
    n_ch = vals["n_channels"]
    if isinstance(n_ch, bool) or not isinstance(n_ch, int | np.integer) or n_ch < 1:
        raise TypeError(f"io: n_channels must be a positive integer, got {n_ch!r}")
    return Capabilities(lockstep=bool(vals["lockstep"]), paces_loop=bool(vals["paces_loop"]),
                        calibration=cal, n_channels=int(n_ch))


def link_stats(io: Any) -> dict | None:
    """A network backend's link figures (its ``stats`` capability) for the run summary."""
    try:
        stats = getattr(io, "stats", None)
        if stats is None or not is_dataclass(stats) or \
                not callable(getattr(stats, "summary", None)):
            return None
        return {**asdict(stats), "text": stats.summary()}
    except Exception:  # figures of a stand-in backend must not lose the run
        return None


def valve_command(safe_volts: float, u: float, v_min: float, v_max: float) -> float:
    """The absolute valve command for the deviation ``u``: ``clip(safe_volts + u)``.

    Parameters
    ----------
    safe_volts : float
        The valve's closed centre (5 V on the thesis' 5/3 valve).
    u : float
        Deviation from it (V): the controller's output plus any load disturbance.
    v_min, v_max : float
        Command limits (V).

    Returns
    -------
    float
    """
    v = safe_volts + u
    if v < v_min:
        return v_min
    if v > v_max:
        return v_max
    return v
