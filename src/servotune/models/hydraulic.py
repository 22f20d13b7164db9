"""MIMO electro-hydraulic servo (EHS): position cylinder and force cylinder on one load.

The EHS paper's eq. (1): ``x' = A x + B u``, ``y = C x`` with states ``x = [Pp, Pf, y, v]`` (load
pressure of the position cylinder, of the force cylinder, actuator position, velocity),
inputs ``u1, u2`` (servo-valve commands of the position and force systems) and outputs
``F2`` (force, kN) and ``y1`` (position, cm).

The EHS paper gives the structure of A, B, C but not the numbers (it cites Zhang 1997). The
default :class:`EHSParameters` is a documented stand-in in SI units (README, "EHS
stand-in plant"); every parameter can be overridden. The realization spans 1e-2 .. 1e10,
which is why every routine in :mod:`servotune.robust` balances internally.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import control as ct
import numpy as np

from servotune._checks import check_nonneg_float, check_positive_float

__all__ = ["EHSParameters", "ehs_plant", "ehs_weights", "perturbed_plants",
           "SEED_DISTURBANCE", "STATE_NAMES", "INPUT_NAMES", "OUTPUT_NAMES"]

STATE_NAMES = ("Pp", "Pf", "y", "v")
INPUT_NAMES = ("u1", "u2")
OUTPUT_NAMES = ("F2", "y1")

#: the EHS paper's Figs. 9-10: input disturbance 0.3 u(t) (a step of 0.3 on each valve command)
SEED_DISTURBANCE = 0.3


@dataclass(frozen=True)
class EHSParameters:
    """Physical parameters of the EHS in SI units (the EHS paper's eq. (1)).

    Attributes
    ----------
    beta_e : float
        Effective bulk modulus of the oil [Pa].
    Ap, Af : float
        Piston areas of the position and force cylinders [m^2].
    Vp, Vf : float
        Total compressed oil volumes of the two cylinders [m^3].
    Ctp, Ctf : float
        Total leakage plus valve pressure-flow coefficients [m^3/(s Pa)].
    M : float
        Moving mass [kg].
    Bf : float
        Viscous friction [N s/m].
    Kqp, Kqf : float
        Valve flow gains [m^3/s per unit command].
    """

    beta_e: float = 7e8
    Ap: float = 2.0e-3
    Af: float = 1.5e-3
    Vp: float = 4e-4
    Vf: float = 3e-4
    Ctp: float = 3e-11
    Ctf: float = 3e-11
    M: float = 50.0
    Bf: float = 4000.0
    Kqp: float = 3e-3
    Kqf: float = 3e-3

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("Ctp", "Ctf", "Bf"):
                check_nonneg_float(f.name, v)
            else:
                check_positive_float(f.name, v)

    def scaled(self, **factors: float) -> EHSParameters:
        """Copy with parameters multiplied by factors, e.g. ``scaled(M=1.5, Kqp=0.8)``."""
        names = {f.name for f in dataclasses.fields(self)}
        for k, v in factors.items():
            if k not in names:
                raise ValueError(f"factors: unknown parameter {k!r}; expected one of "
                                 f"{sorted(names)}")
            check_positive_float(k, v)
        return dataclasses.replace(self, **{k: getattr(self, k) * v for k, v in factors.items()})

    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A, B, C, D of the EHS paper's eq. (1) in SI, outputs in kN and cm."""
        be = self.beta_e
        A = np.array([
            [-4 * be * self.Ctp / self.Vp, 0.0, 0.0, -4 * be * self.Ap / self.Vp],
            [0.0, -4 * be * self.Ctf / self.Vf, 0.0, 4 * be * self.Af / self.Vf],
            [0.0, 0.0, 0.0, 1.0],
            [self.Ap / self.M, -self.Af / self.M, 0.0, -self.Bf / self.M],
        ])
        B = np.array([
            [4 * be * self.Kqp / self.Vp, 0.0],
            [0.0, 4 * be * self.Kqf / self.Vf],
            [0.0, 0.0],
            [0.0, 0.0],
        ])
        # F2 = Af Pf in N -> kN; y1 = 100 y in cm
        C = np.array([[0.0, self.Af / 1000.0, 0.0, 0.0], [0.0, 0.0, 100.0, 0.0]])
        D = np.zeros((2, 2))
        return A, B, C, D


def ehs_plant(params: EHSParameters | None = None, **overrides: float) -> ct.StateSpace:
    """The EHS plant of the EHS paper's eq. (1) as a continuous python-control ``StateSpace``.

    Parameters
    ----------
    params : EHSParameters, optional
        Defaults to the documented stand-in.
    **overrides : float
        Replace single parameters, e.g. ``ehs_plant(M=80.0)``.

    Returns
    -------
    control.StateSpace
        2 inputs (u1, u2), 2 outputs (F2 [kN], y1 [cm]), 4 states (Pp, Pf, y, v) in SI.
        The realization is badly scaled on purpose (what the equations give); it is not
        balanced here so that users see the same matrices as in the paper.
    """
    p = params or EHSParameters()
    if overrides:
        p = dataclasses.replace(p, **overrides)
    A, B, C, D = p.matrices()
    return ct.ss(A, B, C, D, inputs=list(INPUT_NAMES), outputs=list(OUTPUT_NAMES),
                 states=list(STATE_NAMES), name="ehs")


def ehs_weights(k: float = 0.53, z: float = 62.0, p: float = 0.001) -> tuple[ct.StateSpace,
                                                                                 ct.StateSpace]:
    """The EHS paper's eq. (13): ``W1 = diag((k s + z)/(s + p))`` twice, ``W2 = I``."""
    k = check_positive_float("k", k)
    z = check_positive_float("z", z)
    p = check_nonneg_float("p", p)
    w = ct.tf([k, z], [1.0, p])
    W1 = ct.ss(ct.append(ct.ss(w), ct.ss(w)))
    W2 = ct.ss([], [], [], np.eye(2))
    return W1, W2


def perturbed_plants(params: EHSParameters | None = None) -> dict[str, ct.StateSpace]:
    """The perturbed-plant set used by the EHS study (the EHS paper's Figs. 9-10, margin table).

    The EHS paper names mass increase, torque-motor (valve) gain variation and disturbances
    without numbers; this set spans +/-50 % mass, +/-20 % valve gain, +/-30 % bulk modulus,
    x3 leakage, and a combined worst case.
    """
    p = params or EHSParameters()
    cases = {
        "nominal": {},
        "mass x1.5": {"M": 1.5},
        "mass x0.5": {"M": 0.5},
        "valve gain x1.2": {"Kqp": 1.2, "Kqf": 1.2},
        "valve gain x0.8": {"Kqp": 0.8, "Kqf": 0.8},
        "bulk modulus x0.7": {"beta_e": 0.7},
        "bulk modulus x1.3": {"beta_e": 1.3},
        "leakage x3": {"Ctp": 3.0, "Ctf": 3.0},
        "mass x1.5, valve x0.8": {"M": 1.5, "Kqp": 0.8, "Kqf": 0.8},
    }
    return {name: ehs_plant(p.scaled(**f) if f else p) for name, f in cases.items()}
