"""What varies in a robustness study: parameter ranges per plant kind and the sample plan.

A ``--perturb`` spec is a comma-separated list of ``name=range`` items:

``name=±15%`` (or ``+-15%``)
    relative: the nominal value times a factor uniform in ``[0.85, 1.15]``;
``name=LO:HI[unit]``
    absolute, in the parameter's unit or with a suffix (``ms``, ``us``, ``s``; ``bar``,
    ``kPa``, ``MPa``, ``Pa``; ``g``, ``kg``), e.g. ``delay=0:2ms``, ``load_mass=0.5:2.0``;
``name=VALUE[unit]``
    held at one value.

Three kinds of plant take different names (:func:`parameters`): the nonlinear virtual rig
(``RigParams`` fields, by a short alias or as ``group.field``), a linear plant JSON
(``gain``, ``poles``, ``zeros``, ``delay``) and the EHS stand-in
(:class:`~servotune.models.hydraulic.EHSParameters` fields or their aliases). Each kind has
a default set of ranges (:data:`DEFAULTS`), each with the reason for its width.

The plan (:func:`sample_plan`) draws a Latin hypercube (``scipy.stats.qmc``) or plain
uniform points in the unit cube from ``SeedSequence(seed)`` and maps them to values; the
sample ``i`` also gets its own random stream ``SeedSequence(seed, spawn_key=(i,))`` (the
``i``-th child of ``SeedSequence(seed).spawn``), so a sample's result depends on its
index and the study's seed only, never on who computes it or in which chunk.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from servotune._checks import check_positive_int

__all__ = ["Range", "Perturbation", "parse_perturb", "sample_plan", "SamplePlan",
           "parameters", "DEFAULTS", "ALIASES", "sample_seed", "KINDS", "build_params"]

KINDS = ("virtual", "lti", "ehs")

#: short names of the virtual rig's parameters -> RigParams "group.field" (several: all move)
RIG_ALIASES: dict[str, tuple[str, ...]] = {
    "supply_pressure": ("gas.p_supply_gauge",),
    "load_mass": ("cylinder.payload",),
    "piston_mass": ("cylinder.piston_mass",),
    "friction": ("friction.static", "friction.coulomb"),
    "coulomb_friction": ("friction.coulomb",),
    "static_friction": ("friction.static",),
    "viscous_friction": ("friction.viscous",),
    "stribeck_velocity": ("friction.stribeck_velocity",),
    "valve_conductance": ("valve.sonic_conductance",),
    "line_conductance": ("valve.line_conductance",),
    "valve_bandwidth": ("valve.bandwidth_hz",),
    "valve_damping": ("valve.damping",),
    "valve_delay": ("valve.transport_delay",),
    "valve_overlap": ("valve.overlap",),
    "valve_leak": ("valve.leak_fraction",),
    "dead_volume": ("cylinder.dead_volume_a", "cylinder.dead_volume_b"),
    "piston_leak": ("cylinder.piston_leak",),
    "polytropic_n": ("gas.polytropic_n",),
    "temperature": ("gas.temperature",),
    "sensor_noise": ("sensor.noise_volts",),
}

#: short names of the EHS stand-in's parameters -> EHSParameters fields
EHS_ALIASES: dict[str, tuple[str, ...]] = {
    "bulk_modulus": ("beta_e",),
    "mass": ("M",),
    "viscous_friction": ("Bf",),
    "valve_gain": ("Kqp", "Kqf"),
    "valve_gain_position": ("Kqp",),
    "valve_gain_force": ("Kqf",),
    "leakage": ("Ctp", "Ctf"),
    "volume": ("Vp", "Vf"),
}

#: a linear plant's perturbations: gain factor, pole / zero frequency factors, added delay (s)
LTI_PARAMETERS = ("gain", "poles", "zeros", "delay")

ALIASES = {"virtual": RIG_ALIASES, "ehs": EHS_ALIASES, "lti": {}}

#: default ranges per kind: (spec, why this width). Ranges are uniform.
DEFAULTS: dict[str, list[tuple[str, str]]] = {
    "virtual": [
        ("supply_pressure=±15%", "assumed: shop-air regulator drift and line drop at a "
         "6 bar gauge set point (the pneumatic thesis gives no supply figure)"),
        ("friction=±30%", "assumed: seal friction (static and Coulomb levels together, "
         "so static stays above Coulomb) changes with lubrication, temperature and wear; "
         "same source class as the rig's friction values"),
        ("viscous_friction=±30%", "assumed, as friction"),
        ("load_mass=0.25:1.0", "assumed: the rig's 0.5 kg carriage halved to doubled "
         "(payload changes between jobs)"),
        ("valve_conductance=±10%", "assumed: unit-to-unit spread of a proportional valve's "
         "flow around its datasheet nominal"),
        ("valve_delay=1:3ms", "assumed: valve electronics and tube propagation, 2 ms "
         "nominal"),
    ],
    "lti": [
        ("gain=±20%", "assumed: the pneumatic thesis' RLS and PSO models of one rig differ "
         "by this order in their low-frequency gain"),
        ("poles=±20%", "assumed: pole frequencies of an identified low-order model, same "
         "order as the gain uncertainty"),
        ("delay=0:2ms", "assumed: up to two periods of unmodelled transport delay at 1 kHz"),
    ],
    "ehs": [
        ("mass=±50%", "the EHS paper's Figs. 9-10 perturb the moving mass (x1.5) without a "
         "range; +/-50 % as in models.hydraulic.perturbed_plants"),
        ("valve_gain=±20%", "the EHS paper's torque-motor gain variation (x0.8 in "
         "Figs. 9-10); +/-20 % as in perturbed_plants"),
        ("bulk_modulus=±30%", "entrained air and temperature change the oil's bulk modulus "
         "by this order; +/-30 % as in perturbed_plants"),
        ("viscous_friction=±30%", "assumed: viscous friction with oil temperature"),
    ],
}

_UNITS = {"": 1.0, "s": 1.0, "ms": 1e-3, "us": 1e-6, "pa": 1.0, "kpa": 1e3, "mpa": 1e6,
          "bar": 1e5, "kg": 1.0, "g": 1e-3, "n": 1.0}
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_REL = re.compile(rf"^(?:±|\+-|\+/-)\s*({_NUM})\s*%$")
_ABS = re.compile(rf"^({_NUM})\s*([a-zA-Z]*)\s*:\s*({_NUM})\s*([a-zA-Z]*)$")
_ONE = re.compile(rf"^({_NUM})\s*([a-zA-Z]*)$")


@dataclass(frozen=True)
class Range:
    """One perturbed parameter: relative (``factor`` in ``[lo, hi]``) or absolute values."""

    name: str
    lo: float
    hi: float
    relative: bool
    text: str

    def values(self, u: np.ndarray, nominal: float) -> np.ndarray:
        """Map unit-interval points ``u`` to values of this parameter."""
        v = self.lo + (self.hi - self.lo) * np.asarray(u, dtype=float)
        return v * nominal if self.relative else v


@dataclass(frozen=True)
class Perturbation:
    """The perturbed parameters of one study, in spec order, for one plant kind."""

    kind: str
    ranges: tuple[Range, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.ranges)

    def spec(self) -> str:
        """The canonical spec string (recorded in the study's files)."""
        return ",".join(f"{r.name}={r.text}" for r in self.ranges)


def _unit(name: str, suffix: str) -> float:
    try:
        return _UNITS[suffix.lower()]
    except KeyError:
        raise ValueError(f"--perturb {name}: unknown unit {suffix!r}, expected one of "
                         "s, ms, us, Pa, kPa, MPa, bar, kg, g") from None


def _parse_range(name: str, text: str) -> Range:
    t = text.strip()
    m = _REL.match(t)
    if m:
        p = float(m.group(1)) / 100.0
        if not math.isfinite(p) or p < 0:
            raise ValueError(f"--perturb {name}: expected ±P% with P >= 0, got {text!r}")
        return Range(name, 1.0 - p, 1.0 + p, True, f"±{float(m.group(1)):g}%")
    m = _ABS.match(t)
    if m:
        lo = float(m.group(1)) * _unit(name, m.group(2) or m.group(4))
        hi = float(m.group(3)) * _unit(name, m.group(4) or m.group(2))
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
            raise ValueError(f"--perturb {name}: expected LO:HI with LO <= HI, got {text!r}")
        return Range(name, lo, hi, False, f"{lo:.10g}:{hi:.10g}")
    m = _ONE.match(t)
    if m:
        v = float(m.group(1)) * _unit(name, m.group(2))
        return Range(name, v, v, False, f"{v:.10g}")
    raise ValueError(f"--perturb {name}: expected ±P%, LO:HI or a value, got {text!r}")


def _known(kind: str) -> list[str]:
    if kind == "virtual":
        # loaded on use: a worker imports only what its plant kind needs (start-up)
        from dataclasses import fields

        # loaded on use: a worker imports only what its plant kind needs (start-up)
        from servotune.models.pneumatic import RigParams

        groups = [f.name for f in fields(RigParams)]
        full = [f"{g}.{f.name}" for g in groups
                for f in fields(getattr(RigParams(), g)) if f.type != "int"]
        return [*RIG_ALIASES, *full]
    if kind == "ehs":
        # loaded on use: a worker imports only what its plant kind needs (start-up)
        from dataclasses import fields

        # loaded on use: a worker imports only what its plant kind needs (start-up)
        from servotune.models.hydraulic import EHSParameters

        return [*EHS_ALIASES, *(f.name for f in fields(EHSParameters))]
    return list(LTI_PARAMETERS)


def parameters(kind: str) -> list[str]:
    """Every name ``--perturb`` takes for a plant ``kind`` ("virtual", "lti", "ehs")."""
    if kind not in KINDS:
        raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")
    return _known(kind)


def targets(kind: str, name: str) -> tuple[str, ...]:
    """The model fields a perturbed name moves (an alias may move several)."""
    return ALIASES[kind].get(name, (name,))


def parse_perturb(spec: str | None, kind: str) -> Perturbation:
    """Parse a ``--perturb`` spec for a plant ``kind``; ``None`` or "default" gives
    :data:`DEFAULTS`.

    Parameters
    ----------
    spec : str or None
        ``"name=±15%,name=LO:HI,..."``.
    kind : {"virtual", "lti", "ehs"}

    Returns
    -------
    Perturbation

    Raises
    ------
    ValueError
        Unknown names (the message lists the known ones), a malformed range, a name
        given twice, or a range that makes the parameter non-physical.
    """
    if kind not in KINDS:
        raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")
    if spec is None or spec.strip().lower() in ("", "default", "defaults"):
        spec = ",".join(s for s, _ in DEFAULTS[kind])
    known = _known(kind)
    ranges: list[Range] = []
    seen: set[str] = set()
    for item in spec.split(","):
        item = item.strip()
        if not item:
            continue
        name, eq, text = item.partition("=")
        name = name.strip()
        if not eq or not name:
            raise ValueError(f"--perturb: expected name=range, got {item!r}")
        if name not in known:
            shown = ", ".join(known[:24]) + (", ..." if len(known) > 24 else "")
            raise ValueError(f"--perturb: unknown parameter {name!r} for the "
                             f"{_KIND_TEXT[kind]}; expected one of {shown}")
        if name in seen:
            raise ValueError(f"--perturb: {name!r} given twice")
        seen.add(name)
        ranges.append(_parse_range(name, text))
    if not ranges:
        raise ValueError("--perturb: no parameter given")
    pert = Perturbation(kind, tuple(ranges))
    _check_physical(pert)
    return pert


_KIND_TEXT = {"virtual": "virtual rig", "lti": "linear plant", "ehs": "EHS stand-in"}


def _check_physical(p: Perturbation) -> None:
    """Each range's ends with the others nominal must give a valid model."""
    for r in p.ranges:
        for end in (r.lo, r.hi):
            try:
                build_params(p.kind, {r.name: end if not r.relative else None},
                             factors={r.name: end} if r.relative else None)
            except ValueError as e:
                raise ValueError(f"--perturb {r.name}={r.text}: {_physical_reason(p.kind, r, e)}"
                                 ) from None


def _physical_reason(kind: str, r: Range, e: Exception) -> str:
    if kind == "virtual" and r.name in ("supply_pressure", "gas.p_supply_gauge"):
        return "puts the supply pressure below atmospheric"
    return f"non-physical value ({e})"


def nominal_values(kind: str, plant: Any = None) -> dict[str, float]:
    """Nominal value of every name of ``kind`` (the first target field's)."""
    if kind == "lti":
        return {"gain": 1.0, "poles": 1.0, "zeros": 1.0, "delay": 0.0}
    if kind == "ehs":
        # loaded on use: a worker imports only what its plant kind needs (start-up)
        from dataclasses import asdict

        # loaded on use: a worker imports only what its plant kind needs (start-up)
        from servotune.models.hydraulic import EHSParameters

        d = asdict(plant if plant is not None else EHSParameters())
        return {n: d[targets(kind, n)[0]] for n in _known(kind)}
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from servotune.models.pneumatic import RigParams

    rp = plant if plant is not None else RigParams()
    out = {}
    for n in _known(kind):
        g, f = targets(kind, n)[0].split(".")
        out[n] = float(getattr(getattr(rp, g), f))
    return out


def build_params(kind: str, values: dict[str, float | None], *,
                 factors: dict[str, float] | None = None, base: Any = None) -> Any:
    """The model parameters of one sample: ``values`` set absolute, ``factors`` multiply.

    Returns ``RigParams`` (virtual), ``EHSParameters`` (ehs) or a dict of the four linear
    perturbations (lti); raises ValueError for a non-physical combination.
    """
    factors = factors or {}
    values = {k: v for k, v in values.items() if v is not None}
    if kind == "lti":
        out = {"gain": 1.0, "poles": 1.0, "zeros": 1.0, "delay": 0.0}
        for k, v in values.items():
            out[k] = float(v)
        for k, f in factors.items():
            # a relative delay is relative to the nominal 0 s: it stays 0
            out[k] = out[k] * float(f)
        for k in ("gain", "poles", "zeros"):
            if not out[k] > 0:
                raise ValueError(f"{k}: expected a factor > 0, got {out[k]:g}")
        if out["delay"] < 0:
            raise ValueError(f"delay: expected >= 0 s, got {out['delay']:g}")
        return out
    if kind == "ehs":
        # loaded on use: a worker imports only what its plant kind needs (start-up)
        import dataclasses

        # loaded on use: a worker imports only what its plant kind needs (start-up)
        from servotune.models.hydraulic import EHSParameters

        p = base or EHSParameters()
        repl: dict[str, float] = {}
        for k, v in values.items():
            for fld in targets(kind, k):
                repl[fld] = float(v)
        for k, f in factors.items():
            for fld in targets(kind, k):
                repl[fld] = repl.get(fld, getattr(p, fld)) * float(f)
        for fld, v in repl.items():
            if fld not in ("Ctp", "Ctf", "Bf") and not v > 0:
                raise ValueError(f"{fld}: expected a positive value, got {v:g}")
        return dataclasses.replace(p, **repl)
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    import dataclasses

    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from servotune.models.pneumatic import RigParams

    rp = base or RigParams()
    groups: dict[str, dict[str, float]] = {}

    def put(fld: str, v: float) -> None:
        g, f = fld.split(".")
        groups.setdefault(g, {})[f] = v

    for k, v in values.items():
        for fld in targets(kind, k):
            put(fld, float(v))
    for k, fct in factors.items():
        for fld in targets(kind, k):
            g, f = fld.split(".")
            cur = groups.get(g, {}).get(f, getattr(getattr(rp, g), f))
            put(fld, cur * float(fct))
    if groups.get("gas", {}).get("p_supply_gauge", 0.0) < 0:
        raise ValueError("gas.p_supply_gauge: supply below atmospheric")
    for fld in ("cylinder.payload", "cylinder.piston_mass"):
        g, f = fld.split(".")
        if groups.get(g, {}).get(f, 0.0) < 0:
            raise ValueError(f"{fld}: negative mass")
    return dataclasses.replace(rp, **{g: dataclasses.replace(getattr(rp, g), **kv)
                                      for g, kv in groups.items()})


def sample_seed(seed: int, index: int) -> np.random.SeedSequence:
    """Sample ``index``'s own stream: the ``index``-th child of ``SeedSequence(seed)``."""
    return np.random.SeedSequence(seed, spawn_key=(int(index),))


@dataclass(frozen=True)
class SamplePlan:
    """Values of every perturbed parameter for every sample, and each sample's model."""

    perturbation: Perturbation
    values: np.ndarray          # (n, d), in the parameters' units (relative ones: absolute)
    seed: int
    sampling: str

    @property
    def n(self) -> int:
        return int(self.values.shape[0])

    def params(self, i: int, base: Any = None) -> Any:
        """Model parameters of sample ``i`` (see :func:`build_params`)."""
        return build_params(self.perturbation.kind,
                            dict(zip(self.perturbation.names, self.values[i], strict=True)),
                            base=base)


def sample_plan(perturbation: Perturbation, n: int, *, seed: int = 0, sampling: str = "lhs",
                nominal: dict[str, float] | None = None, base: Any = None) -> SamplePlan:
    """Draw ``n`` samples of ``perturbation`` (Latin hypercube by default).

    Parameters
    ----------
    perturbation : Perturbation
    n : int
        Number of samples (>= 1).
    seed : int
        Study seed; the design uses the stream ``SeedSequence(seed, spawn_key=(2**32 - 1,))``
        so that it does not share a stream with any sample.
    sampling : {"lhs", "random"}
        ``scipy.stats.qmc.LatinHypercube`` or plain uniform points.
    nominal : dict, optional
        Nominal values of relative parameters (default: the model's defaults).
    base : model parameters, optional
        The nominal model (RigParams or EHSParameters) the values are checked on.

    Returns
    -------
    SamplePlan
        Every sample checked to give a valid model (e.g. static >= Coulomb friction when
        both move); the first that does not raises ValueError naming the sample.
    """
    n = check_positive_int("--samples", n)
    if sampling not in ("lhs", "random"):
        raise ValueError(f"--sampling: expected 'lhs' or 'random', got {sampling!r}")
    seed = check_positive_int("--seed", seed, minimum=0)
    d = len(perturbation.ranges)
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(2**32 - 1,)))
    if sampling == "lhs":
        # loaded on use: a worker imports only what its plant kind needs (start-up)
        from scipy.stats import qmc

        u = qmc.LatinHypercube(d=d, seed=rng).random(n)
    else:
        u = rng.random((n, d))
    nom = nominal or nominal_values(perturbation.kind, base)
    cols = [r.values(u[:, j], nom.get(r.name, 1.0)) for j, r in enumerate(perturbation.ranges)]
    values = np.column_stack(cols) if cols else np.zeros((n, 0))
    plan = SamplePlan(perturbation, values, seed, sampling)
    for i in range(n):
        try:
            plan.params(i, base)
        except ValueError as e:
            row = ", ".join(f"{k}={v:.4g}" for k, v in zip(perturbation.names, values[i],
                                                            strict=True))
            raise ValueError(f"--perturb: sample {i} ({row}) is not a valid model: {e}"
                             ) from None
    return plan
