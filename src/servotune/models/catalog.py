"""Named reference plants printed in the seeds.

The pneumatic thesis' section 5.5 (READING.md): the servo-pneumatic rig identified at Ts = 1 ms,
once by RLS on an ARX model and once by PSO output-error. Coefficients as printed.
"""

from __future__ import annotations

import control as ct

__all__ = ["TS_RIG", "seed001_rls_model", "seed001_pso_model"]

#: Sampling period of the pneumatic thesis' rig (s).
TS_RIG = 0.001

_RLS_NUM = [0.0070699, -0.017738, 0.019649, 0.00027783, 0.0]
_RLS_DEN = [1.0, -1.9827, 1.2989, -0.43504, 0.12436]
_PSO_NUM = [-0.2996, 0.3617, 0.3330, 0.9908, 0.0]
_PSO_DEN = [7.7268, 1.3517, -2.1390, -3.7872, -2.2386]


def seed001_rls_model() -> ct.TransferFunction:
    """G1(z) of the pneumatic thesis (5.3, 5.5: RLS on ARX(4, 4)), valve volts -> position volts."""
    return ct.tf(_RLS_NUM, _RLS_DEN, TS_RIG)


def seed001_pso_model() -> ct.TransferFunction:
    """G2(z) of the pneumatic thesis (5.4-5.5: PSO output error), as printed (den lead 7.7268)."""
    return ct.tf(_PSO_NUM, _PSO_DEN, TS_RIG)
