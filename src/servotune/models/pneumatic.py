"""Nonlinear servo-pneumatic positioning rig: the virtual twin of the pneumatic thesis' section 5.2.

A double-acting cylinder (27 mm bore, 8 mm rod, 100 mm stroke) driven by a proportional
5/3 servo valve with 1/8" ports (0-10 V, 5 V = closed centre), position read by a rotary
potentiometer (2-12 kOhm on a 10 V supply) through a 16-bit +/-10 V DAQ (the pneumatic thesis
sec. 5.2). The model has what makes the real rig hard to control (the pneumatic thesis' sec. 3.5:
"considerable nonlinearities ... poor damping and low stiffness"):

- two chambers with dead volumes, polytropic gas law (Richer & Hurmuzlu 2000, eq. 9-10):
  ``dp/dt = n / V (R T mdot - p dV/dt)``;
- valve mass flow through four metering edges in the ISO 6358 form, choked below the
  critical pressure ratio ``b`` and elliptic above it, with a laminar end near ``pr = 1``
  (ISO 6358-1:2013), conductance proportional to spool opening beyond an overlap, plus
  leakage across the centre lands and across the piston seal;
- piston dynamics with moving mass and payload, friction with stiction, Coulomb, viscous
  and Stribeck terms in Karnopp's stick-slip form (Karnopp 1985; Armstrong-Helouvry 1994),
  hard (inelastic by default) end stops;
- second-order spool dynamics and a transport delay on the command;
- 16-bit D/A quantization of the command, potentiometer noise and 16-bit A/D
  quantization of the sensor.

The integrator is a fixed-step semi-implicit (symplectic) Euler scheme with the
polytropic volume change applied exactly, jitted with numba, run in sub-steps of at most
``SimParams.max_substep`` (100 us by default) inside every call of
:meth:`PneumaticRig.step`: about 5 us per 1 ms step. It converges at first order (0.12 mm
worst position error against a 1 us reference on full-speed strokes) and the sealed air
spring's energy balance closes to 0.1 % of the dissipated energy (tests/test_pneumatic.py).
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numba import njit
from numpy.typing import ArrayLike

from servotune._checks import (
    check_finite_float,
    check_positive_float,
    check_positive_int,
    read_json_file,
)
from servotune._plotting import axes_for
from servotune.models.interface import SAFE_VOLTS, Calibration

if TYPE_CHECKING:
    from collections.abc import Sequence

    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "CylinderParams", "GasParams", "ValveParams", "FrictionParams", "SensorParams",
    "SimParams", "RigParams", "RigState", "RigLinearization", "PneumaticRig",
    "sensor_calibration", "RIG_CALIBRATION", "SAFE_VOLTS", "sensor_volts_to_cm",
]

#: longest single step of the rig model (s): 10 s is 100 000 substeps at the default 100 us
MAX_STEP = 10.0


def _p(default, unit: str, source: str):
    """Dataclass field carrying its unit and where the value comes from."""
    return field(default=default, metadata={"unit": unit, "source": source})


@dataclass(frozen=True)
class CylinderParams:
    """Double-acting cylinder and load. Chamber A is the cap side (x = 0: fully retracted)."""

    bore: float = _p(0.027, "m", "the pneumatic thesis sec. 5.2")
    rod: float = _p(0.008, "m", "the pneumatic thesis sec. 5.2")
    stroke: float = _p(0.100, "m", "the pneumatic thesis sec. 5.2")
    dead_volume_a: float = _p(7e-6, "m^3", "assumed: port + 0.5 m of 4 mm ID tube (6.3e-6)")
    dead_volume_b: float = _p(7e-6, "m^3", "assumed: port + 0.5 m of 4 mm ID tube (6.3e-6)")
    piston_mass: float = _p(0.15, "kg", "assumed: piston and rod of a 25-32 mm ISO 6432 "
                                        "class cylinder")
    payload: float = _p(0.5, "kg", "assumed: carriage and potentiometer linkage")
    piston_leak: float = _p(2e-12, "kg/(s Pa)", "assumed: laminar seal leakage A <-> B")
    stop_restitution: float = _p(0.0, "-", "assumed: cushioned (inelastic) end stops")

    @property
    def area_a(self) -> float:
        """Cap-side piston area (m^2)."""
        return math.pi / 4.0 * self.bore**2

    @property
    def area_b(self) -> float:
        """Rod-side annulus area (m^2)."""
        return math.pi / 4.0 * (self.bore**2 - self.rod**2)

    @property
    def mass(self) -> float:
        """Total moving mass (kg)."""
        return self.piston_mass + self.payload


@dataclass(frozen=True)
class GasParams:
    """Air and supply."""

    gas_constant: float = _p(287.0, "J/(kg K)", "dry air")
    temperature: float = _p(293.15, "K", "ISO 8778 reference temperature")
    polytropic_n: float = _p(1.2, "-", "between isothermal 1.0 and adiabatic 1.4; "
                                       "Richer & Hurmuzlu 2000 sec. 2")
    p_atm: float = _p(101325.0, "Pa", "standard atmosphere")
    p_supply_gauge: float = _p(6e5, "Pa", "assumed 6 bar gauge: the usual shop-air regulator "
                                          "setting (the pneumatic thesis gives none)")
    rho0: float = _p(1.185, "kg/m^3", "ISO 8778 reference density (ANR)")

    @property
    def p_supply(self) -> float:
        """Absolute supply pressure (Pa)."""
        return self.p_atm + self.p_supply_gauge


@dataclass(frozen=True)
class ValveParams:
    """Proportional 5/3 servo valve, 1/8" ports, 0-10 V (Festo MPYE-5-1/8-LF class)."""

    sonic_conductance: float = _p(1.4e-8, "m^3/(s Pa)", "ISO 6358 C from 350 l/min nominal "
                                                       "flow of an MPYE-5-1/8-LF datasheet")
    line_conductance: float = _p(8e-9, "m^3/(s Pa)", "assumed: 0.5 m of 4 mm ID tube and "
                                                     "fittings per port, in series (0: none)")
    critical_ratio: float = _p(0.30, "-", "ISO 6358 b, typical spool valve")
    laminar_ratio: float = _p(0.995, "-", "ISO 6358-1:2013 laminar end (keeps dm/dp finite)")
    overlap: float = _p(0.01, "-", "assumed: lap as a fraction of spool stroke (0.05 V)")
    leak_fraction: float = _p(0.015, "-", "assumed: centre-land leakage conductance / C")
    bandwidth_hz: float = _p(90.0, "Hz", "MPYE-class datasheet -3 dB frequency, order of")
    damping: float = _p(0.7, "-", "assumed spool damping ratio")
    transport_delay: float = _p(0.002, "s", "assumed: valve electronics + tube propagation")
    v_centre: float = _p(SAFE_VOLTS, "V", "the pneumatic thesis sec. 5.2 (5 V = closed centre)")
    v_span: float = _p(5.0, "V", "the pneumatic thesis sec. 5.2 (0-10 V input)")


@dataclass(frozen=True)
class FrictionParams:
    """Seal friction: Stribeck curve with stiction (Armstrong-Helouvry 1994)."""

    static: float = _p(30.0, "N", "assumed: ~9 % of the 344 N full-pressure force; order "
                                  "of magnitude of friction studies cited in the pneumatic "
                                  "thesis ch. 2")
    coulomb: float = _p(20.0, "N", "assumed, same source class")
    viscous: float = _p(40.0, "N s/m", "assumed, same source class")
    stribeck_velocity: float = _p(0.02, "m/s", "assumed")


@dataclass(frozen=True)
class SensorParams:
    """Rotary potentiometer on a 10 V supply, 16-bit +/-10 V DAQ (pneumatic thesis, 5.2)."""

    supply_volts: float = _p(10.0, "V", "the pneumatic thesis sec. 5.2")
    r_start: float = _p(2e3, "Ohm", "the pneumatic thesis sec. 5.2 (2 kOhm at x = 0)")
    r_end: float = _p(12e3, "Ohm", "the pneumatic thesis sec. 5.2 (12 kOhm at full stroke)")
    r_track: float = _p(12e3, "Ohm", "assumed: track = largest wiper resistance")
    noise_volts: float = _p(1e-3, "V rms", "assumed: wiper + cable noise, ~3 LSB")
    adc_bits: int = _p(16, "bit", "assumed: NI E-series card (the pneumatic thesis 5.2: '1036E')")
    adc_range: float = _p(10.0, "V", "the pneumatic thesis sec. 5.2 (+/-10 V)")
    dac_bits: int = _p(16, "bit", "assumed: NI E-series analog output")
    dac_range: float = _p(10.0, "V", "NI E-series analog output (+/-10 V)")

    def volts(self, x: ArrayLike, stroke: float) -> np.ndarray | float:
        """Noise-free potentiometer voltage at position ``x`` (m)."""
        r = self.r_start + (self.r_end - self.r_start) * np.asarray(x, dtype=float) / stroke
        return self.supply_volts * r / self.r_track


@dataclass(frozen=True)
class SimParams:
    """Integration settings."""

    max_substep: float = _p(1e-4, "s", "accuracy: 0.12 mm worst position error against a "
                                        "1 us reference on full-speed strokes")


_GROUPS = {"cylinder": CylinderParams, "gas": GasParams, "valve": ValveParams,
           "friction": FrictionParams, "sensor": SensorParams, "sim": SimParams}


@dataclass(frozen=True)
class RigParams:
    """All parameters of the virtual rig, grouped; ``RigParams()`` is the pneumatic thesis' rig."""

    cylinder: CylinderParams = field(default_factory=CylinderParams)
    gas: GasParams = field(default_factory=GasParams)
    valve: ValveParams = field(default_factory=ValveParams)
    friction: FrictionParams = field(default_factory=FrictionParams)
    sensor: SensorParams = field(default_factory=SensorParams)
    sim: SimParams = field(default_factory=SimParams)

    def __post_init__(self) -> None:
        for group in _GROUPS:
            sub = getattr(self, group)
            for f in fields(sub):
                v = getattr(sub, f.name)
                name = f"{group}.{f.name}"
                if f.type == "int":
                    if isinstance(v, bool) or not isinstance(v, int) or not 2 <= v <= 32:
                        raise ValueError(f"{name}: expected an integer in [2, 32], got {v!r}")
                    continue
                v = check_finite_float(name, v)
                if v < 0:
                    raise ValueError(f"{name}: expected a non-negative number, got {v!r}")
        c, v, fr, s = self.cylinder, self.valve, self.friction, self.sensor
        for name, val in (("cylinder.bore", c.bore), ("cylinder.stroke", c.stroke),
                          ("valve.sonic_conductance", v.sonic_conductance),
                          ("valve.bandwidth_hz", v.bandwidth_hz), ("valve.v_span", v.v_span),
                          ("sim.max_substep", self.sim.max_substep),
                          ("sensor.r_track", s.r_track), ("gas.temperature",
                                                          self.gas.temperature)):
            check_positive_float(name, val)
        if c.rod >= c.bore:
            raise ValueError(f"cylinder.rod: expected < bore ({c.bore}), got {c.rod}")
        if c.mass <= 0:
            raise ValueError("cylinder.piston_mass + payload: expected a positive mass")
        if not 0.0 < v.critical_ratio < v.laminar_ratio < 1.0:
            raise ValueError("valve: expected 0 < critical_ratio < laminar_ratio < 1, got "
                             f"{v.critical_ratio} and {v.laminar_ratio}")
        if not v.overlap < 1.0:
            raise ValueError(f"valve.overlap: expected < 1, got {v.overlap}")
        if fr.coulomb > fr.static:
            raise ValueError(f"friction.coulomb: expected <= static ({fr.static}), "
                             f"got {fr.coulomb}")
        if fr.static > fr.coulomb and fr.stribeck_velocity <= 0:
            raise ValueError("friction.stribeck_velocity: expected > 0 when static > coulomb")
        if s.r_end == s.r_start:
            raise ValueError("sensor.r_end: expected != r_start (the sensor must move)")
        if c.stop_restitution > 1:
            raise ValueError(f"cylinder.stop_restitution: expected in [0, 1], got "
                             f"{c.stop_restitution}")

    def to_dict(self) -> dict:
        """Nested plain dict (the JSON file format of ``servotune rig serve --params``)."""
        return {g: asdict(getattr(self, g)) for g in _GROUPS}

    @classmethod
    def from_dict(cls, d: dict) -> RigParams:
        """Build from a (possibly partial) nested dict; unknown names are an error."""
        if not isinstance(d, dict):
            raise TypeError(f"rig params: expected a JSON object, got {type(d).__name__}")
        groups = {}
        for g, sub in d.items():
            if g not in _GROUPS:
                raise ValueError(f"rig params: unknown group {g!r}, expected one of "
                                 f"{sorted(_GROUPS)}")
            if not isinstance(sub, dict):
                raise TypeError(f"rig params: {g}: expected an object")
            known = {f.name for f in fields(_GROUPS[g])}
            bad = sorted(set(sub) - known)
            if bad:
                raise ValueError(f"rig params: {g}: unknown parameter {bad[0]!r}, expected "
                                 f"one of {sorted(known)}")
            groups[g] = _GROUPS[g](**sub)
        return cls(**groups)

    @classmethod
    def load(cls, path: str | Path) -> RigParams:
        """Read a JSON parameter file (see :meth:`to_dict`)."""
        return cls.from_dict(read_json_file(path, "rig params"))

    def save(self, path: str | Path) -> None:
        """Write the JSON parameter file."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n", encoding="utf-8")

    def describe(self) -> str:
        """Table of every parameter: value, unit, source."""
        lines = [f"{'parameter':32s} {'value':>12s}  {'unit':12s} source"]
        for g in _GROUPS:
            sub = getattr(self, g)
            for f in fields(sub):
                lines.append(f"{g + '.' + f.name:32s} {getattr(sub, f.name):12.6g}  "
                             f"{f.metadata['unit']:12s} {f.metadata['source']}")
        return "\n".join(lines)


# --- the packed parameter vector handed to the jitted kernel --------------------------
(_AA, _AB, _L, _V0A, _V0B, _M, _KLEAK, _REST, _RT, _N, _PATM, _PS, _CRHO, _B, _PRL,
 _OVL, _CLEAK, _WV, _ZV, _FS, _FC, _FV, _VS, _NPAR) = range(24)


def _pack(p: RigParams) -> np.ndarray:
    c, g, v, f = p.cylinder, p.gas, p.valve, p.friction
    # ISO 6358 q = C rho0 p_up sqrt(T0 / T_up) phi(pr); the supply is at T0 here, and the
    # chambers are taken at the supply temperature too (polytropic model, no heat balance)
    # the port line (tube, fittings) is in series with every metering edge; series sonic
    # conductances combine as C^-2 = C1^-2 + C2^-2 (ISO 6358-3 approximation)
    c_eff = v.sonic_conductance
    if v.line_conductance > 0:
        c_eff = 1.0 / math.sqrt(v.sonic_conductance**-2 + v.line_conductance**-2)
    crho = c_eff * g.rho0 * math.sqrt(293.15 / g.temperature)
    out = np.zeros(_NPAR)
    out[[_AA, _AB, _L, _V0A, _V0B, _M, _KLEAK, _REST]] = (
        c.area_a, c.area_b, c.stroke, c.dead_volume_a, c.dead_volume_b, c.mass,
        c.piston_leak, c.stop_restitution)
    out[[_RT, _N, _PATM, _PS, _CRHO, _B, _PRL]] = (
        g.gas_constant * g.temperature, g.polytropic_n, g.p_atm, g.p_supply, crho,
        v.critical_ratio, v.laminar_ratio)
    out[[_OVL, _CLEAK, _WV, _ZV]] = (v.overlap, v.leak_fraction, 2 * math.pi * v.bandwidth_hz,
                                     v.damping)
    out[[_FS, _FC, _FV, _VS]] = (f.static, f.coulomb, f.viscous, max(f.stribeck_velocity,
                                                                      1e-12))
    return out


# state vector layout
_X, _V, _PA, _PB, _S, _SD, _STUCK, _NSTATE = range(8)


@njit(cache=True)
def _iso6358(crho, p_up, p_dn, b, prl):
    """Mass flow (kg/s, >= 0) from ``p_up`` to ``p_dn`` through conductance ``crho = C rho0``.

    ISO 6358: choked for ``pr <= b``, ``phi = sqrt(1 - ((pr - b)/(1 - b))^2)`` above, and
    linear in ``1 - pr`` for ``pr > prl`` (ISO 6358-1:2013 laminar region).
    """
    pr = p_dn / p_up
    if pr <= b:
        phi = 1.0
    elif pr < prl:
        r = (pr - b) / (1.0 - b)
        phi = math.sqrt(1.0 - r * r)
    else:
        r = (prl - b) / (1.0 - b)
        phi = math.sqrt(1.0 - r * r) * (1.0 - pr) / (1.0 - prl)
    return crho * p_up * phi


@njit(cache=True)
def _edge(cond, p1, p2, b, prl):
    """Signed mass flow from node 1 to node 2 through one metering edge."""
    if cond <= 0.0:
        return 0.0
    if p1 >= p2:
        return _iso6358(cond, p1, p2, b, prl)
    return -_iso6358(cond, p2, p1, b, prl)


@njit(cache=True)
def _flows(pa, pb, s, P):
    """Net mass flows into chambers A and B (kg/s) at spool position ``s`` in [-1, 1].

    Positive ``s`` connects supply -> A and B -> exhaust (extends the rod). Every edge
    also carries the centre-land leakage ``leak_fraction * C`` (closed-centre valve).
    """
    crho = P[_CRHO]
    ovl = P[_OVL]
    lk = P[_CLEAK] * crho
    op = max(s - ovl, 0.0) / (1.0 - ovl) * crho
    on = max(-s - ovl, 0.0) / (1.0 - ovl) * crho
    ps = P[_PS]
    pat = P[_PATM]
    b = P[_B]
    prl = P[_PRL]
    ma = _edge(op + lk, ps, pa, b, prl) - _edge(on + lk, pa, pat, b, prl)
    mb = _edge(on + lk, ps, pb, b, prl) - _edge(op + lk, pb, pat, b, prl)
    mab = P[_KLEAK] * (pa - pb)
    return ma - mab, mb + mab


@njit(cache=True)
def _pneumatic_force(pa, pb, P):
    """Net gas force on the piston (N), positive extending; atmosphere acts on the rod end."""
    return pa * P[_AA] - pb * P[_AB] - P[_PATM] * (P[_AA] - P[_AB])


@njit(cache=True)
def _integrate(st, s_cmd, f_ext, dt, n_sub, P):
    """Advance the state ``st`` in place by ``dt`` with ``n_sub`` semi-implicit Euler steps.

    Order within a sub-step: spool (2nd order); piston velocity from the current pressures
    with Karnopp stick-slip friction, position with the end stops; then the chamber
    pressures: the polytropic compression of that displacement exactly, the valve mass
    flow explicitly. For the sealed air spring this is symplectic Euler (the pressures
    are functions of position), so its lightly damped mode does not drift in energy.
    """
    h = dt / n_sub
    wv = P[_WV]
    zv = P[_ZV]
    aa = P[_AA]
    ab = P[_AB]
    L = P[_L]
    m = P[_M]
    nrt = P[_N] * P[_RT]
    n = P[_N]
    fs = P[_FS]
    fc = P[_FC]
    fv = P[_FV]
    vs = P[_VS]
    pmin = 0.01 * P[_PATM]
    for _ in range(n_sub):
        x = st[_X]
        v = st[_V]
        pa = st[_PA]
        pb = st[_PB]
        # spool: s'' = wv^2 (s_cmd - s) - 2 zv wv s', hard limit at full opening
        sd = st[_SD] + h * (wv * wv * (s_cmd - st[_S]) - 2.0 * zv * wv * st[_SD])
        s = st[_S] + h * sd
        if s > 1.0:
            s = 1.0
            sd = 0.0
        elif s < -1.0:
            s = -1.0
            sd = 0.0
        st[_S] = s
        st[_SD] = sd
        # piston: m a = F_p - F_friction - F_ext with the pressures at the start of the
        # sub-step; Karnopp stick-slip with the Stribeck curve
        fp = _pneumatic_force(pa, pb, P) - f_ext
        if st[_STUCK] > 0.5:
            if abs(fp) <= fs:
                v_new = 0.0
            else:
                st[_STUCK] = 0.0
                # breakaway: friction starts at the static level, against the force
                v_new = h * (fp - math.copysign(fs, fp)) / m
        else:
            sg = 1.0 if v > 0.0 else -1.0
            ff = sg * (fc + (fs - fc) * math.exp(-(v / vs) ** 2)) + fv * v
            v_new = v + h * (fp - ff) / m
            if v_new * v <= 0.0:
                # velocity reversal within the sub-step: stick for now; the next sub-step
                # breaks away again if the force exceeds static friction
                v_new = 0.0
                st[_STUCK] = 1.0
        x_new = x + h * v_new
        if x_new <= 0.0:
            x_new = 0.0
            if v_new < 0.0:
                v_new = -P[_REST] * v_new
                if v_new == 0.0:
                    st[_STUCK] = 1.0
        elif x_new >= L:
            x_new = L
            if v_new > 0.0:
                v_new = -P[_REST] * v_new
                if v_new == 0.0:
                    st[_STUCK] = 1.0
        st[_X] = x_new
        st[_V] = v_new
        # chambers: dp/dt = n/V (R T mdot - p dV/dt), Richer & Hurmuzlu 2000 eq. (9)-(10),
        # split: the volume change of the displacement just taken is applied exactly,
        # p (V_old / V_new)^n, so the air spring's energy does not drift with the step;
        # the mass flow is added explicitly
        ma, mb = _flows(pa, pb, s, P)
        va = P[_V0A] + aa * x
        vb = P[_V0B] + ab * (L - x)
        va_new = P[_V0A] + aa * x_new
        vb_new = P[_V0B] + ab * (L - x_new)
        st[_PA] = max(pa * (va / va_new) ** n + h * nrt * ma / va_new, pmin)
        st[_PB] = max(pb * (vb / vb_new) ** n + h * nrt * mb / vb_new, pmin)


def _rhs_smooth(z: np.ndarray, u_dev: float, P: np.ndarray, s0: float) -> np.ndarray:
    """Continuous dynamics with friction reduced to its viscous part (for linearization).

    ``z = [x, v, pa, pb, s, sd]``, ``u_dev`` spool command deviation (normalized) about
    ``s0``. Coulomb friction and stiction have no derivative at rest: they are left out.
    """
    x, v, pa, pb, s, sd = z
    ma, mb = _flows(pa, pb, s, P)
    va = P[_V0A] + P[_AA] * x
    vb = P[_V0B] + P[_AB] * (P[_L] - x)
    return np.array([
        v,
        (_pneumatic_force(pa, pb, P) - P[_FV] * v) / P[_M],
        (P[_N] * P[_RT] * ma - P[_N] * pa * P[_AA] * v) / va,
        (P[_N] * P[_RT] * mb + P[_N] * pb * P[_AB] * v) / vb,
        sd,
        P[_WV] ** 2 * (s0 + u_dev - s) - 2.0 * P[_ZV] * P[_WV] * sd,
    ])


@dataclass(frozen=True)
class RigState:
    """Physical state of the rig (SI units) at time ``t``."""

    t: float
    position: float
    velocity: float
    p_a: float
    p_b: float
    spool: float
    valve_volts: float
    stuck: bool


def sensor_calibration(params: RigParams | None = None) -> Calibration:
    """Linear map sensor volts -> position cm of the potentiometer (the pneumatic thesis' sec. 5.2).

    ``v_min``/``v_max`` bracket the stroke ends by 2 % of the span: readings outside are a
    sensor fault (broken wiper, cable).
    """
    p = params or RigParams()
    s, L = p.sensor, p.cylinder.stroke
    v0, v1 = (float(x) for x in s.volts([0.0, L], L))
    gain = 100.0 * L / (v1 - v0)
    lo, hi = sorted((v0, v1))
    margin = 0.02 * (hi - lo)
    return Calibration(gain=gain, offset=-gain * v0, v_min=lo - margin,
                       v_max=min(hi + margin, s.adc_range), unit="cm")


#: sensor volts -> position cm for the default rig: cm = 1.2 V - 2.0 (1.667 V .. 10 V)
RIG_CALIBRATION: Calibration = sensor_calibration()


def sensor_volts_to_cm(volts: ArrayLike) -> np.ndarray | float:
    """Position (cm) of the default rig from its sensor volts (``RIG_CALIBRATION``)."""
    return RIG_CALIBRATION.to_units(volts)


@dataclass(frozen=True)
class RigLinearization:
    """Linear model of the rig about a rest point, next to the thesis' identified model.

    Attributes
    ----------
    sys : control.StateSpace
        Continuous model, input valve deviation (V), output sensor deviation (V), states
        ``[x (m), v (m/s), p_a (Pa), p_b (Pa), spool (-), spool rate (1/s)]``; no delay.
    delay : float
        Transport delay (s) to append (``discrete`` includes it).
    position, u_eq, p_a, p_b : float
        The rest point: position (m), valve volts that hold it, chamber pressures (Pa).
    discrete : control.StateSpace or None
        ZOH discretization at ``dt`` with the delay as ``round(delay/dt)`` extra samples.
    """

    sys: object
    delay: float
    position: float
    u_eq: float
    p_a: float
    p_b: float
    discrete: object | None = None

    @property
    def poles(self) -> np.ndarray:
        """Continuous poles (1/s), sorted by magnitude."""
        p = np.linalg.eigvals(self.sys.A)
        return p[np.argsort(np.abs(p))]

    def modes(self) -> list[tuple[float, float]]:
        """``(natural frequency Hz, damping ratio)`` of each pole pair / real pole."""
        out = []
        for p in self.poles:
            if p.imag < 0:
                continue
            wn = float(abs(p))
            out.append((wn / (2 * math.pi), float(-p.real / wn) if wn > 0 else 1.0))
        return out

    def velocity_gain(self) -> float:
        """Low-frequency gain of the integrator, sensor V/s per valve V.

        The steady velocity per valve volt of the model with the position state dropped
        (position enters the other equations only through the chamber volumes), times
        the sensor's V/m.
        """
        A, B, C = (np.asarray(m, dtype=float) for m in (self.sys.A, self.sys.B, self.sys.C))
        z_ss = -np.linalg.solve(A[1:, 1:], B[1:, :])
        return float(C[0, 0] * z_ss[0, 0])

    def summary(self) -> str:
        """Rest point, poles and modes, and the pneumatic thesis' sec. 5.5 RLS model's poles."""
        # the catalog needs python-control, which the rig server starts without
        from servotune.models.catalog import TS_RIG, seed001_rls_model

        lines = [f"linearization at x = {100 * self.position:.2f} cm: u_eq = {self.u_eq:.4f} V, "
                 f"p_a = {self.p_a / 1e5:.3f} bar, p_b = {self.p_b / 1e5:.3f} bar (abs)",
                 f"velocity gain (integrator) = {self.velocity_gain():.3f} V/s per V",
                 f"transport delay = {1e3 * self.delay:.1f} ms"]
        for p in self.poles:
            if p.imag < -1e-9:
                continue
            zd = np.exp(p * TS_RIG)
            lines.append(f"  pole {p.real:12.2f} {p.imag:+10.2f}j 1/s  -> z = {zd.real:.4f} "
                         f"{zd.imag:+.4f}j at Ts = 1 ms")
        g1 = seed001_rls_model()
        for z in sorted(np.asarray(g1.poles()), key=lambda q: -abs(q)):
            if z.imag < -1e-12:
                continue
            s = np.log(complex(z)) / TS_RIG
            lines.append(f"  the pneumatic thesis G1 pole z = {z.real:.4f} {z.imag:+.4f}j -> s = "
                         f"{s.real:.1f} {s.imag:+.1f}j 1/s")
        return "\n".join(lines)

    def plot(self, ax: Sequence[Axes] | None = None, *, dt: float = 0.001) -> Figure:
        """Bode magnitude/phase of this model (with delay) and the pneumatic thesis' G1 and
        G2 (two axes).

        Parameters
        ----------
        ax : Axes or sequence of Axes, optional
            Axes to draw on (as many as the plot has); a new figure by default.

        Returns
        -------
        matplotlib.figure.Figure
        """
        import control as ct  # on use: the rig server starts without python-control

        from servotune.models.catalog import seed001_pso_model, seed001_rls_model  # (the same)

        fig, (ax1, ax2) = axes_for(ax, 2, sharex=True, figsize=(7, 6))
        w = np.logspace(-1, math.log10(math.pi / dt), 400)
        disc = self.discrete if self.discrete is not None else _discretize(self, dt)
        for sys, label in ((disc, "virtual rig (linearized)"),
                           (seed001_rls_model(), "the pneumatic thesis G1 (RLS)"),
                           (seed001_pso_model(), "the pneumatic thesis G2 (PSO)")):
            resp = ct.frequency_response(sys, w)
            mag = np.abs(np.squeeze(resp.complex))
            ph = np.unwrap(np.angle(np.squeeze(resp.complex)))
            ax1.loglog(w / (2 * math.pi), mag, label=label)
            ax2.semilogx(w / (2 * math.pi), np.degrees(ph))
        ax1.set_ylabel("|G| (V/V)")
        ax2.set_ylabel("phase (deg)")
        ax2.set_xlabel("frequency (Hz)")
        ax1.legend()
        ax1.grid(True, which="both", alpha=0.3)
        ax2.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        return fig


def _discretize(lin: RigLinearization, dt: float):
    import control as ct  # on use: the rig server starts without python-control

    d = ct.c2d(lin.sys, dt, method="zoh")
    nd = int(round(lin.delay / dt))
    if nd > 0:
        d = ct.series(ct.tf([1.0], [1.0] + [0.0] * nd, dt), d)
        d = ct.ss(d)
    return d


class PneumaticRig:
    """The virtual servo-pneumatic rig: valve volts in, potentiometer volts out.

    Parameters
    ----------
    params : RigParams, optional
        Physical parameters (default: the pneumatic thesis' rig, ``RigParams()``).
    seed : int, optional
        Seed of the sensor noise generator (``None``: fresh entropy).
    position : float, optional
        Initial piston position (m), default mid-stroke.

    Notes
    -----
    ``step(u_volts, dt)`` holds ``u_volts`` for ``dt`` like a D/A converter (zero-order
    hold): the command is quantized to the DAQ's output resolution, clipped to the valve's
    0-10 V, delayed by ``valve.transport_delay`` (rounded to whole periods), drives the
    spool, and the plant is integrated over ``dt``; the return value is the sensor sample at
    the end of the period, quantized by the 16-bit A/D converter. Physical states are in
    :attr:`state`. The object pickles (numba kernels are module functions).

    Examples
    --------
    >>> rig = PneumaticRig(seed=1)
    >>> v = rig.step(5.0, 0.001)
    >>> round(float(sensor_volts_to_cm(v)), 1)
    5.0
    """

    inputs = ({"name": "valve", "unit": "V", "range": (0.0, 10.0), "safe": SAFE_VOLTS},)
    outputs = ({"name": "position_sensor", "unit": "V", "range": (-10.0, 10.0),
                "calibration": "RIG_CALIBRATION (V -> cm)"},)

    def __init__(self, params: RigParams | None = None, seed: int | None = None, *,
                 position: float | None = None) -> None:
        if params is None:
            params = RigParams()
        if not isinstance(params, RigParams):
            raise TypeError(f"params: expected RigParams, got {type(params).__name__}")
        self.params = params
        self.seed = None if seed is None else check_positive_int("seed", seed, minimum=0)
        L = params.cylinder.stroke
        self.x0 = 0.5 * L if position is None else check_finite_float("position", position)
        if not 0.0 <= self.x0 <= L:
            raise ValueError(f"position: expected in [0, {L}] m, got {self.x0}")
        #: external load force (N), positive opposing extension; settable at run time
        self.load_force = 0.0
        self._P = _pack(params)
        s = params.sensor
        self._adc_lsb = 2.0 * s.adc_range / 2**s.adc_bits
        self._adc_max = (2 ** (s.adc_bits - 1) - 1) * self._adc_lsb
        self._dac_lsb = 2.0 * s.dac_range / 2**s.dac_bits
        self._dac_max = (2 ** (s.dac_bits - 1) - 1) * self._dac_lsb
        self.reset()

    def reset(self, position: float | None = None, *,
              pressures: tuple[float, float] | None = None) -> float:
        """Back to rest at ``position`` (m, default the constructor's), valve centred.

        Both chambers start at the centre-leakage equilibrium pressure of the closed valve
        (or at ``pressures = (p_a, p_b)`` in Pa, e.g. from :meth:`equilibrium`), the piston
        stuck. Returns the first sensor sample (V). The noise generator restarts from
        ``seed``, so a reset rig repeats its run exactly.
        """
        if position is not None:
            self.x0 = check_finite_float("position", position)
            if not 0.0 <= self.x0 <= self.params.cylinder.stroke:
                raise ValueError(f"position: expected in [0, {self.params.cylinder.stroke}] "
                                 f"m, got {self.x0}")
        if pressures is None:
            pa = pb = self._centre_pressure()
        else:
            pa, pb = (check_positive_float("pressures", p) for p in pressures)
        st = np.zeros(_NSTATE)
        st[_X] = self.x0
        st[_PA] = pa
        st[_PB] = pb
        st[_STUCK] = 1.0
        self._st = st
        self.t = 0.0
        self._u_applied = SAFE_VOLTS
        self._queue: deque[float] = deque([SAFE_VOLTS])
        self._rng = np.random.default_rng(self.seed)
        self._noise = self._rng.standard_normal(1024)
        self._k_noise = 0
        self._y = self._sense()
        return self._y

    def warm_up(self, dt: float = 0.001) -> None:
        """Pay the kernels' one-off first-call cost (lazy compilation, ~30 ms) now.

        Steps a fresh rig of the same parameters, never this one: this rig's state, noise
        stream and attributes are untouched. (A copy of this rig would do the same work,
        but ``copy``/``pickle`` read the instance's ``__dict__``, and on CPython 3.11 an
        object whose ``__dict__`` was read keeps slower attribute access: 2-3x on every
        later ``self.x``, about 4 us per :meth:`step`.)

        Parameters
        ----------
        dt : float
            Period of the warming step (s).
        """
        PneumaticRig(self.params, seed=0).step(SAFE_VOLTS, dt)

    def _centre_pressure(self) -> float:
        """Pressure where the leakage in from supply equals the leakage out (closed valve)."""
        P = self._P
        lo, hi = P[_PATM], P[_PS]
        for _ in range(80):  # bisection: net inflow decreases monotonically with pressure
            mid = 0.5 * (lo + hi)
            ma, _mb = _flows(mid, mid, 0.0, P)
            lo, hi = (mid, hi) if ma > 0 else (lo, mid)
        return 0.5 * (lo + hi)

    def _sense(self) -> float:
        s = self.params.sensor
        v = float(s.volts(self._st[_X], self.params.cylinder.stroke))
        if s.noise_volts > 0:
            if self._k_noise >= self._noise.size:
                self._noise = self._rng.standard_normal(1024)
                self._k_noise = 0
            v += s.noise_volts * self._noise[self._k_noise]
            self._k_noise += 1
        v = round(v / self._adc_lsb) * self._adc_lsb
        return min(max(v, -self._adc_max - self._adc_lsb), self._adc_max)

    def step(self, u_volts: float, dt: float) -> float:
        """Hold valve command ``u_volts`` (V, absolute, 5 = centre) for ``dt`` s.

        Returns the sensor voltage at the end of the period (V). Raises ValueError for a
        non-finite command or period.
        """
        u = float(u_volts)
        if not math.isfinite(u):
            raise ValueError(f"u_volts: expected a finite number, got {u_volts!r}")
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt: expected a positive number, got {dt!r}")
        if dt > MAX_STEP:  # the substeps below would run for hours
            raise ValueError(f"dt: {dt:g} s in one step of the rig model, more than "
                             f"{MAX_STEP:g} s (a sampling period, not a run length)")
        # D/A converter: 16-bit over +/-10 V, then the valve's own 0-10 V input range;
        # clamped to the converter's range first, so that a huge finite command (1e305 V)
        # cannot overflow the quantization (the same result for every in-range command)
        u = min(max(u, -self._dac_max - self._dac_lsb), self._dac_max)
        u = round(u / self._dac_lsb) * self._dac_lsb
        u = min(max(u, 0.0), min(10.0, self._dac_max))
        q = self._queue
        q.append(u)
        nd = int(round(self.params.valve.transport_delay / dt))
        while len(q) > nd + 1:
            q.popleft()
        u_del = q[0]
        self._u_applied = u_del
        v = self.params.valve
        s_cmd = min(max((u_del - v.v_centre) / v.v_span, -1.0), 1.0)
        n_sub = max(1, math.ceil(dt / self.params.sim.max_substep - 1e-9))
        _integrate(self._st, s_cmd, float(self.load_force), float(dt), n_sub, self._P)
        self.t += dt
        self._y = self._sense()
        return self._y

    @property
    def state(self) -> RigState:
        """Snapshot of the physical state."""
        st = self._st
        return RigState(t=self.t, position=float(st[_X]), velocity=float(st[_V]),
                        p_a=float(st[_PA]), p_b=float(st[_PB]), spool=float(st[_S]),
                        valve_volts=self._u_applied, stuck=bool(st[_STUCK] > 0.5))

    @property
    def y(self) -> float:
        """The last sensor sample (V)."""
        return self._y

    def mass_flows(self, p_a: float | None = None, p_b: float | None = None,
                   spool: float | None = None) -> tuple[float, float]:
        """Net mass flows into chambers A and B (kg/s) at the current or given state."""
        st = self._st
        pa = st[_PA] if p_a is None else float(p_a)
        pb = st[_PB] if p_b is None else float(p_b)
        s = st[_S] if spool is None else float(spool)
        ma, mb = _flows(pa, pb, s, self._P)
        return float(ma), float(mb)

    def pneumatic_force(self) -> float:
        """Net gas force on the piston now (N, positive extending)."""
        return float(_pneumatic_force(self._st[_PA], self._st[_PB], self._P))

    def equilibrium(self, position: float | None = None) -> tuple[float, float, float]:
        """Rest point at ``position``: ``(u_eq volts, p_a, p_b)`` with zero flows and force.

        Solves ``mdot_a = mdot_b = 0`` and ``F_p = load_force`` for the chamber pressures and
        the spool offset. Because the annulus is smaller than the cap area, the closed
        centre (5 V, equal pressures) pushes the rod out; holding needs a small offset.
        """
        # scipy.optimize loads only for the equilibrium solve (start-up time)
        from scipy.optimize import fsolve

        P = self._P
        x = 0.5 * P[_L] if position is None else float(position)
        pe = self._centre_pressure()

        def res(z):
            # pressures in bar, flows in mg/s, force in N: all residuals O(1)
            pa, pb, s = z[0] * 1e5, z[1] * 1e5, z[2]
            ma, mb = _flows(pa, pb, s, P)
            return np.array([ma * 1e6, mb * 1e6, _pneumatic_force(pa, pb, P) - self.load_force])

        best = None
        for s_guess in (-0.05, 0.05, -0.02, 0.02):
            z, info, ier, _msg = fsolve(res, [pe / 1e5 * 0.95, pe / 1e5, s_guess],
                                        full_output=True, xtol=1e-12)
            if ier == 1 and np.max(np.abs(res(z))) < 1e-6:
                best = z
                break
        if best is None:
            raise ValueError(f"position: no rest point found at x = {x} m")
        v = self.params.valve
        return v.v_centre + v.v_span * float(best[2]), float(best[0] * 1e5), float(best[1] * 1e5)

    def linearize(self, position: float | None = None, *, dt: float | None = None
                  ) -> RigLinearization:
        """Linear model about the rest point at ``position`` (m, default mid-stroke).

        Jacobian of the smooth part of the dynamics (friction reduced to viscous) by central
        differences; input valve deviation (V) about ``u_eq``, output sensor deviation (V).
        With ``dt`` the ZOH discretization including the transport delay is attached, ready
        to hold next to the pneumatic thesis' sec. 5.5's G1/G2 (``summary()``, ``plot()``).
        """
        import control as ct  # on use: the rig server starts without python-control

        P = self._P
        x = 0.5 * P[_L] if position is None else check_finite_float("position", position)
        if not 0.0 < x < P[_L]:
            raise ValueError(f"position: expected inside the stroke (0, {P[_L]}) m, got {x}")
        u_eq, pa, pb = self.equilibrium(x)
        v = self.params.valve
        s0 = (u_eq - v.v_centre) / v.v_span
        z0 = np.array([x, 0.0, pa, pb, s0, 0.0])
        h = np.array([1e-6, 1e-6, 1.0, 1.0, 1e-6, 1e-3])
        A = np.empty((6, 6))
        for j in range(6):
            e = np.zeros(6)
            e[j] = h[j]
            A[:, j] = (_rhs_smooth(z0 + e, 0.0, P, s0) - _rhs_smooth(z0 - e, 0.0, P, s0)) / (
                2 * h[j])
        du = 1e-6
        B = ((_rhs_smooth(z0, du, P, s0) - _rhs_smooth(z0, -du, P, s0)) / (2 * du))[:, None]
        B = B / v.v_span
        sens = self.params.sensor
        C = np.zeros((1, 6))
        C[0, 0] = sens.supply_volts * (sens.r_end - sens.r_start) / (
            sens.r_track * self.params.cylinder.stroke)
        sys = ct.ss(A, B, C, np.zeros((1, 1)))
        lin = RigLinearization(sys=sys, delay=v.transport_delay, position=x, u_eq=u_eq,
                               p_a=pa, p_b=pb)
        if dt is not None:
            dt = check_positive_float("dt", dt)
            lin = replace(lin, discrete=_discretize(lin, dt))
        return lin

    def __repr__(self) -> str:
        s = self.state
        return (f"PneumaticRig(t={s.t:.3f} s, x={100 * s.position:.3f} cm, "
                f"v={s.velocity:.4f} m/s, p_a={s.p_a / 1e5:.3f} bar, p_b={s.p_b / 1e5:.3f} bar)")
