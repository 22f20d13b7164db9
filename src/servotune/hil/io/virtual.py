"""The virtual rig backend: a rig model stepped in-process behind the IOBackend protocol.

The plant is any object with ``reset()`` and ``step(u_volts, dt) -> sensor_volts`` taking
the *absolute* actuator command in volts (default: the servo-pneumatic
:class:`~servotune.models.pneumatic.PneumaticRig` of the pneumatic thesis' section 5.2 with its
``RIG_CALIBRATION``, volts -> cm). Two modes:

``"realtime"``
    The model runs against the wall clock. Each ``read()`` first advances the model by as
    many periods as the wall clock has moved since the first ``read()`` (rounded to the
    nearest period), holding the last written command, like a zero-order-hold DAC in front
    of a real plant. A loop that is late sees the plant move on without it.
``"lockstep"``
    Each ``write(v)`` advances the model by exactly one period with ``v``; ``read()``
    returns the sensor after the last step. Paired with the runner's simulated clock this
    runs a HIL session as fast as possible and matches the sampling convention of
    :func:`servotune.sim.simulate` (``y_k`` read, ``u_k = C(r_k, y_k)``, plant stepped with
    ``u_k`` to ``y_{k+1}``).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from servotune._checks import check_finite_float, check_positive_float
from servotune.hil.io.base import Calibration, valve_command
from servotune.models.interface import SAFE_VOLTS, VALVE_MAX_VOLTS, VALVE_MIN_VOLTS
from servotune.models.pneumatic import RIG_CALIBRATION, PneumaticRig

__all__ = ["VirtualRig", "DeviationPlant", "default_rig"]


def default_rig(**kw: Any) -> tuple[Any, Calibration]:
    """The pneumatic thesis' servo-pneumatic rig model and its calibration (volts -> cm)."""
    return PneumaticRig(**kw), RIG_CALIBRATION


def _initial_volts(plant: Any, reset_value: Any) -> float:
    """Sensor volts right after ``reset()``: its return value or the model's own reading."""
    if reset_value is not None:
        return float(np.asarray(reset_value, dtype=float).reshape(-1)[0])
    for name in ("sensor_volts", "y"):
        val = getattr(plant, name, None)
        if val is not None:
            val = val() if callable(val) else val
            return float(np.asarray(val, dtype=float).reshape(-1)[0])
    if hasattr(plant, "output"):
        return float(np.asarray(plant.output(), dtype=float).reshape(-1)[0])
    raise TypeError("plant: reset() returned None and the plant has no sensor_volts / output()")


class VirtualRig:
    """IOBackend around an in-process rig model (see the module docstring for the modes).

    Parameters
    ----------
    plant : object, optional
        ``reset()`` / ``step(u_volts, dt) -> sensor_volts``; default the pneumatic thesis'
        pneumatic rig.
    calibration : Calibration, optional
        Sensor volts -> engineering units; default the rig's (required with a custom plant).
    dt : float
        Model step = loop period (s).
    mode : {"realtime", "lockstep"}
    safe_volts : float
        Command of the safe state (5 V, valve closed centre).
    rig_kw
        Passed to the default :class:`PneumaticRig` (e.g. ``seed=``).
    """

    def __init__(self, plant: Any = None, calibration: Calibration | None = None, *,
                 dt: float = 0.001, mode: str = "realtime", safe_volts: float = SAFE_VOLTS,
                 **rig_kw: Any) -> None:
        if mode not in ("realtime", "lockstep"):
            raise ValueError(f"mode: expected 'realtime' or 'lockstep', got {mode!r}")
        if plant is None:
            plant, default_cal = default_rig(**rig_kw)
            calibration = calibration or default_cal
        elif rig_kw:
            raise TypeError(f"VirtualRig: {sorted(rig_kw)} only apply to the default rig")
        if calibration is None:
            raise ValueError("calibration: required with a custom plant (volts -> units)")
        if not (hasattr(plant, "reset") and hasattr(plant, "step")):
            raise TypeError("plant: expected an object with reset() and step(u_volts, dt)")
        self.plant = plant
        self.calibration = calibration
        self.dt = check_positive_float("dt", dt)
        self.mode = mode
        self.lockstep = mode == "lockstep"
        self.safe_volts = check_finite_float("safe_volts", safe_volts)
        self.n_channels = 1
        self._open = False

    def open(self) -> None:
        # a model's first step in a process pays a one-off cost (~30 ms: lazy compilation
        # of its kernels); a plant that offers warm_up() pays it here, not in the first
        # real-time tick, where it trips the overrun fault. Not on a copy of the plant:
        # copying reads its __dict__, which on CPython 3.11 leaves every later attribute
        # read of the live plant slower (measured: +4 us per tick of the pneumatic rig)
        warm = getattr(self.plant, "warm_up", None)
        if callable(warm):
            try:
                warm(self.dt)
            except Exception:  # an optimisation only; the reset below reports real errors
                pass
        self._volts = _initial_volts(self.plant, self.plant.reset())
        self._v = self.safe_volts
        self._steps = 0
        self._t0: int | None = None
        self._open = True

    def _advance(self, v: float) -> None:
        self._volts = float(self.plant.step(v, self.dt))
        self._steps += 1

    def read(self) -> np.ndarray:
        if not self._open:
            raise RuntimeError("VirtualRig.read() before open()")
        if not self.lockstep:
            now = time.perf_counter_ns()
            if self._t0 is None:
                self._t0 = now
            target = int(math.floor((now - self._t0) / (self.dt * 1e9) + 0.5))
            while self._steps < target:
                self._advance(self._v)
        return np.array([self.calibration.to_units(self._volts)], dtype=float)

    def write(self, u: float | np.ndarray) -> None:
        if not self._open:
            raise RuntimeError("VirtualRig.write() before open()")
        v = float(np.asarray(u, dtype=float).reshape(-1)[0])
        self._v = v
        if self.lockstep:
            self._advance(v)

    def safe_state(self) -> None:
        # holding the valve centre is all a model needs; nothing here may raise
        self._v = self.safe_volts

    def close(self) -> None:
        self.safe_state()
        self._open = False

    def __enter__(self) -> VirtualRig:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def steps(self) -> int:
        """Model periods simulated since ``open()``."""
        return self._steps


class DeviationPlant:
    """The loop as the controller sees it, for off-line simulation of a HIL run.

    ``step(u, dt)`` applies ``clip(safe_volts + u, v_min, v_max)`` to the rig model and
    returns the calibrated measurement, i.e. exactly what the loop engine
    (:mod:`servotune.hil.engine`, through the same
    :func:`~servotune.hil.io.base.valve_command`) does between ``controller.step`` and
    the next ``read()``. A load disturbance is not
    held here: :func:`servotune.sim.simulate` adds its ``load_disturbance`` to ``u``
    before the call, as the runner adds ``d_k`` to the command.
    """

    def __init__(self, plant: Any, calibration: Calibration, *, safe_volts: float = SAFE_VOLTS,
                 v_min: float = VALVE_MIN_VOLTS, v_max: float = VALVE_MAX_VOLTS) -> None:
        self.plant = plant
        self.calibration = calibration
        self.safe_volts = float(safe_volts)
        self.v_min = float(v_min)
        self.v_max = float(v_max)

    def reset(self) -> float:
        return float(self.calibration.to_units(_initial_volts(self.plant, self.plant.reset())))

    def step(self, u: float, dt: float) -> float:
        v = valve_command(self.safe_volts, float(u), self.v_min, self.v_max)
        return float(self.calibration.to_units(self.plant.step(v, dt)))
