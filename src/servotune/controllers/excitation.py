"""A proportional loop plus an excitation signal: the controller of identification records.

An open-loop cylinder is an integrator and drifts into an end stop within a second, so the
identification record of the pneumatic thesis' rig (``servotune rig record``) runs the valve
inside a low-gain proportional loop that holds the piston around the reference, and adds
the excitation ``e_k`` (PRBS, multisine, steps; :func:`servotune.signals.excitation`)::

    u_k = kp (r_k - y_k) + e_k

``u`` is the valve deviation from its centre (volts), as for every controller here. The
loop engine writes ``centre + u`` to the valve; :class:`ProportionalExcitation` forms
``u`` as ``((centre + kp (r - y)) + e) - centre`` so that this sum is, bit for bit, the
absolute command ``centre + kp (r - y) + e`` that the record loop has always written (the
subtraction is exact while the command stays within ``[centre / 2, 2 centre]``, 2.5-10 V
on the 5 V valve, by Sterbenz' lemma; a command below 2.5 V may differ in its last bit).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from servotune import signals
from servotune._checks import check_finite_float, check_positive_float

__all__ = ["ProportionalExcitation", "GuardExceeded"]


class GuardExceeded(ValueError):
    """The position left ``r +/- guard``: the excitation is too strong for the loop."""


class ProportionalExcitation:
    """``u_k = kp (r_k - y_k) + e_k`` with the excitation ``e`` given per tick.

    Parameters
    ----------
    kp : float
        Gain of the stabilizing loop (V per position unit), >= 0.
    excitation : array_like
        ``e_k`` in volts, one value per step after ``reset()``; zero after its end.
    dt : float
        Period (s).
    settle : int
        Leading ticks of ``excitation`` that are loop-only lead-in (zeros); the guard
        message counts time from their end.
    guard : float, optional
        Raise :class:`GuardExceeded` when ``|y - r| > guard`` (the loop engine turns it into
        a safety stop); None: no guard.
    centre : float
        The valve centre (V) the command is formed around (module doc).
    signal : dict, optional
        How ``excitation`` was made (``name``, ``n``, ``amplitude``, ``hold``, ``seed`` of
        :func:`servotune.signals.excitation`); then :meth:`to_dict` stores that recipe
        instead of the samples.
    """

    def __init__(self, kp: float, excitation: ArrayLike, *, dt: float, settle: int = 0,
                 guard: float | None = None, centre: float = 5.0,
                 signal: dict | None = None) -> None:
        self.kp = check_finite_float("kp", kp)
        if self.kp < 0:
            raise ValueError(f"kp: expected >= 0 (negative feedback), got {kp}")
        self.dt = check_positive_float("dt", dt)
        e = np.ascontiguousarray(excitation, dtype=float)
        if e.ndim != 1 or e.size == 0 or not np.all(np.isfinite(e)):
            raise ValueError("excitation: expected a 1-D array of finite volts per tick")
        self.excitation = e
        self.settle = int(settle)
        if not 0 <= self.settle <= e.size:
            raise ValueError(f"settle: expected 0..{e.size} ticks, got {settle}")
        self.guard = None if guard is None else check_positive_float("guard", guard)
        self.centre = check_finite_float("centre", centre)
        self.signal = dict(signal) if signal else None
        self.reset()

    @classmethod
    def from_signal(cls, kp: float, name: str, n: int, *, dt: float, amplitude: float = 0.5,
                    hold: float | None = None, seed: int | None = 0, settle: int = 0,
                    band: tuple[float, float] | None = None, period: float | None = None,
                    **kw: Any) -> ProportionalExcitation:
        """``settle`` ticks of loop only, then ``n`` samples of a named excitation.

        Parameters
        ----------
        kp : float
        name : {"prbs", "multisine", "chirp", "steps"}
            For :func:`servotune.signals.excitation`.
        n : int
            Excitation samples.
        dt : float
        amplitude : float
        hold : float, optional
        seed : int, optional
        settle : int
            Lead-in ticks.
        band, period : optional
            Multisine / chirp band (Hz) and period (s), for
            :func:`servotune.signals.excitation`.
        **kw
            ``guard``, ``centre`` of the constructor.
        """
        e = signals.excitation(name, n, dt, amplitude=amplitude, hold=hold, seed=seed,
                               band=band, period=period)
        spec = {"name": name, "n": int(n), "amplitude": float(amplitude),
                "hold": None if hold is None else float(hold), "seed": seed}
        if band is not None or period is not None:
            spec.update(band=None if band is None else [float(v) for v in band],
                        period=None if period is None else float(period))
        return cls(kp, np.concatenate([np.zeros(int(settle)), e]), dt=dt, settle=settle,
                   signal=spec, **kw)

    def reset(self) -> None:
        """Back to the first excitation sample."""
        self.k = 0

    def step(self, r: float, y: Any) -> float:
        """One period: ``kp (r - y) + e_k`` (volts of valve deviation).

        Parameters
        ----------
        r : float
            Reference (cm).
        y : float or array
            Measured position (its first element).

        Raises
        ------
        GuardExceeded
            ``|y - r| > guard``.
        """
        pos = y if type(y) is float else float(np.asarray(y, dtype=float).reshape(-1)[0])
        k = self.k
        if self.guard is not None and abs(pos - r) > self.guard:
            raise GuardExceeded(
                f"amplitude: the excitation drove the piston to {pos:.2f} cm at t = "
                f"{max(k - self.settle, 0) * self.dt:.3f} s (guard {r:g} +/- {self.guard:g} "
                "cm); lower --amplitude or raise --kp")
        e = self.excitation.item(k) if k < self.excitation.size else 0.0
        self.k = k + 1
        c = self.centre
        return ((c + self.kp * (r - pos)) + e) - c

    def bumpless_init(self, r: float, y: Any, u: float) -> None:
        """Nothing to initialise: a P loop has no state (the excitation restarts).

        Parameters
        ----------
        r, y, u : float
            Unused.
        """
        self.reset()

    def to_dict(self) -> dict[str, Any]:
        """The controller file: the signal recipe, or the samples of an array."""
        d: dict[str, Any] = {"type": "excitation", "kp": self.kp, "dt": self.dt,
                             "settle": self.settle, "guard": self.guard,
                             "centre": self.centre}
        if self.signal is not None:
            d["signal"] = dict(self.signal)
        else:
            d["excitation"] = self.excitation.tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ProportionalExcitation:
        """The controller a :meth:`to_dict` dict describes.

        Parameters
        ----------
        d : dict
        """
        for key in ("kp", "dt"):
            if key not in d:
                raise ValueError(f"controller: excitation needs {key!r}")
        kw = {"dt": d["dt"], "settle": d.get("settle", 0), "guard": d.get("guard"),
              "centre": d.get("centre", 5.0)}
        if "signal" in d:
            sig = d["signal"]
            if not isinstance(sig, dict) or "name" not in sig or "n" not in sig:
                raise ValueError("controller: excitation signal needs 'name' and 'n'")
            return cls.from_signal(d["kp"], sig["name"], sig["n"],
                                   amplitude=sig.get("amplitude", 0.5), hold=sig.get("hold"),
                                   seed=sig.get("seed", 0), **kw)
        if "excitation" not in d:
            raise ValueError("controller: excitation needs 'signal' or 'excitation'")
        return cls(d["kp"], d["excitation"], **kw)

    def __repr__(self) -> str:
        what = self.signal["name"] if self.signal else f"{self.excitation.size} samples"
        guard = "" if self.guard is None or math.isinf(self.guard) else f", guard={self.guard:g}"
        return f"ProportionalExcitation(kp={self.kp:g}, {what}{guard})"
