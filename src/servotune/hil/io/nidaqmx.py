"""NI DAQ card backend through NI's official ``nidaqmx`` package (extra ``daq``).

The pneumatic thesis' section 5.2: the rig's potentiometer goes to an analog input and the servo
valve is driven by an analog output of an NI card (16 AI, 2 AO, +/-10 V), sampled at 1 ms.
This backend opens one AI task (position sensor, ``ai_range`` volts) and one AO task (valve,
``ao_range`` volts, 0-10 V for the thesis' valve).

Timing
------
``timing="hw"`` configures the AI task for *hardware-timed single point*
(``AcquisitionType.HW_TIMED_SINGLE_POINT``) at ``rate_hz``: each ``read()`` then blocks
until the card's next sample clock, so the card paces the loop (``paces_loop`` is True and
the runner uses :class:`~servotune.hil.clock.ExternalClock`). ``timing="on-demand"`` leaves
the AI task software-timed: ``read()`` converts immediately and the runner's own
:class:`~servotune.hil.clock.Ticker` paces the loop. ``timing="auto"`` (default) tries
hardware timing and falls back to on-demand when the device refuses it (many USB devices
do not support hardware-timed single point). The AO task is always on-demand: a write is
converted as soon as it reaches the card.

What has run where: the channel configuration, scaling, timing fallback, safe-state
handling and the loop are tested against a fake ``nidaqmx.Task`` (tests/test_hil_nidaqmx.py).
No NI hardware or NI-DAQmx driver exists on the development machine, so nothing here has
run against a real card.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from servotune._checks import check_finite_float, check_positive_float
from servotune.hil.io.base import Calibration
from servotune.models.interface import SAFE_VOLTS, VALVE_MAX_VOLTS, VALVE_MIN_VOLTS

__all__ = ["NIDAQmxBackend"]


def _default_task_factory() -> Callable[[str], Any]:
    try:
        import nidaqmx  # optional extra (servotune[daq])
    except ImportError:
        raise ValueError("the nidaqmx backend needs NI's nidaqmx package: "
                         "pip install 'servotune[daq]'") from None
    return nidaqmx.Task


class NIDAQmxBackend:
    """IOBackend on an NI DAQ card: one AI channel (sensor) and one AO channel (valve).

    Parameters
    ----------
    ai, ao : str
        Physical channels, e.g. ``"Dev1/ai0"`` and ``"Dev1/ao0"``.
    calibration : Calibration
        Sensor volts -> engineering units (default identity in volts; give the rig's).
    rate_hz : float
        Loop rate, used for hardware timing.
    ai_range, ao_range : (float, float)
        Voltage ranges of the channels; ``ao_range`` also bounds every write.
    timing : {"auto", "hw", "on-demand"}
    safe_volts : float
        Valve centre (closed), written on open, on ``safe_state()`` and on close.
    task_factory : callable, optional
        ``name -> task`` with the ``nidaqmx.Task`` interface; default ``nidaqmx.Task``
        (tests pass a fake).
    read_timeout : float
        Seconds a hardware-timed read may wait for its sample clock.
    """

    def __init__(self, ai: str, ao: str, *, calibration: Calibration | None = None,
                 rate_hz: float = 1000.0, ai_range: tuple[float, float] = (-10.0, 10.0),
                 ao_range: tuple[float, float] = (VALVE_MIN_VOLTS, VALVE_MAX_VOLTS),
                 timing: str = "auto", safe_volts: float = SAFE_VOLTS,
                 task_factory: Callable[[str], Any] | None = None,
                 read_timeout: float = 0.1) -> None:
        for name, chan in (("ai", ai), ("ao", ao)):
            if not isinstance(chan, str) or "/" not in chan:
                raise ValueError(f"{name}: expected a physical channel like 'Dev1/{name}0', "
                                 f"got {chan!r}")
        if timing not in ("auto", "hw", "on-demand"):
            raise ValueError(f"timing: expected 'auto', 'hw' or 'on-demand', got {timing!r}")
        for name, rng in (("ai_range", ai_range), ("ao_range", ao_range)):
            lo, hi = (check_finite_float(name, x) for x in rng)
            if lo >= hi:
                raise ValueError(f"{name}: expected (low, high) with low < high, got {rng}")
        self.ai, self.ao = ai, ao
        self.calibration = calibration or Calibration()
        self.rate_hz = check_positive_float("rate_hz", rate_hz)
        self.ai_range = (float(ai_range[0]), float(ai_range[1]))
        self.ao_range = (float(ao_range[0]), float(ao_range[1]))
        self.timing = timing
        self.safe_volts = check_finite_float("safe_volts", safe_volts)
        if not self.ao_range[0] <= self.safe_volts <= self.ao_range[1]:
            raise ValueError(f"safe_volts: {self.safe_volts} V outside ao_range {self.ao_range}")
        self.read_timeout = check_positive_float("read_timeout", read_timeout)
        self._factory = task_factory
        self._ai_task = self._ao_task = None
        self.hw_timed = False
        self.n_channels = 1

    @property
    def paces_loop(self) -> bool:
        """True when the card's sample clock paces ``read()`` (hardware-timed single point)."""
        return self.hw_timed

    def open(self) -> None:
        factory = self._factory or _default_task_factory()
        from nidaqmx.constants import AcquisitionType  # optional extra (servotune[daq])

        try:
            self._ao_task = factory("servotune-ao")
            self._ao_task.ao_channels.add_ao_voltage_chan(
                self.ao, min_val=self.ao_range[0], max_val=self.ao_range[1])
            # the valve goes to its centre before anything else can move the piston
            self._ao_task.write(self.safe_volts)
            self._ai_task = factory("servotune-ai")
            self._ai_task.ai_channels.add_ai_voltage_chan(
                self.ai, min_val=self.ai_range[0], max_val=self.ai_range[1])
            self.hw_timed = False
            if self.timing in ("auto", "hw"):
                try:
                    self._ai_task.timing.cfg_samp_clk_timing(
                        self.rate_hz, sample_mode=AcquisitionType.HW_TIMED_SINGLE_POINT,
                        samps_per_chan=1)
                    self.hw_timed = True
                except Exception as e:  # DaqError: device has no HW-timed single point
                    if self.timing == "hw":
                        raise ValueError(f"{self.ai}: hardware-timed single point not "
                                         f"supported by the device ({e})") from None
            self._ai_task.start()
        except BaseException:
            self.close()
            raise

    def read(self) -> np.ndarray:
        v = self._ai_task.read(timeout=self.read_timeout)
        volts = np.asarray(v, dtype=float).reshape(-1)[:1]
        return self.calibration.to_units(volts)

    def write(self, u: float | np.ndarray) -> None:
        v = float(np.asarray(u, dtype=float).reshape(-1)[0])
        lo, hi = self.ao_range
        self._ao_task.write(min(max(v, lo), hi))

    def safe_state(self) -> None:
        if self._ao_task is None:
            return
        try:
            self._ao_task.write(self.safe_volts)
        except Exception:  # the safe path must never raise
            pass

    def close(self) -> None:
        self.safe_state()
        for attr in ("_ai_task", "_ao_task"):
            task = getattr(self, attr)
            if task is None:
                continue
            for method in ("stop", "close"):
                try:
                    getattr(task, method)()
                except Exception:  # a half-open task must still be released
                    pass
            setattr(self, attr, None)

    def __enter__(self) -> NIDAQmxBackend:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
