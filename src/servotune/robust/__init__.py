"""Robust control: exact H-infinity norms, normalized coprime factors, McFarlane-Glover loop
shaping (full order and fixed structure by PSO), and robustness analysis (the EHS paper).

Every controller in this package is for negative feedback, ``u = K (r - y)``;
see :mod:`servotune.robust.ncf` for the conversion helpers.
"""

from servotune.robust.analysis import (
    RobustnessTable,
    StepResponse,
    closed_loop,
    robustness_table,
    step_response,
)
from servotune.robust.hinf import (
    freqresp,
    hinf_norm,
    hinf_norm_bisection,
    hinf_norm_grid,
    sigma,
)
from servotune.robust.ncf import (
    FEEDBACK,
    NCFSynResult,
    eps_max,
    four_block,
    from_positive_feedback,
    gamma_min,
    lncf,
    ncf_margin,
    ncfsyn,
    nugap,
    rncf,
    shape_plant,
    shaped_margin,
    to_positive_feedback,
)
from servotune.robust.structured import (
    MIMOPI,
    PIDF,
    CallableStructure,
    DecentralizedPI,
    LeadLag,
    ShapedLoopCost,
    Structure,
    StructuredResult,
    loopsyn_structured,
)

__all__ = [
    "FEEDBACK", "NCFSynResult", "RobustnessTable", "StepResponse", "StructuredResult",
    "Structure", "MIMOPI", "DecentralizedPI", "PIDF", "LeadLag", "CallableStructure",
    "ShapedLoopCost", "closed_loop", "eps_max", "four_block", "freqresp",
    "from_positive_feedback", "gamma_min", "hinf_norm", "hinf_norm_bisection",
    "hinf_norm_grid", "lncf", "loopsyn_structured", "rncf", "ncf_margin", "ncfsyn", "nugap",
    "robustness_table", "shape_plant", "shaped_margin", "sigma", "step_response",
    "to_positive_feedback",
]
