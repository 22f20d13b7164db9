"""Fixed-structure H-infinity loop shaping by particle swarm (the EHS paper's sec. III.B).

The swarm chooses the parameters ``p`` of a controller of given structure ``K(p)`` (the
MIMO PI of the EHS paper's eq. (14), decentralized PI, PID with derivative filter, lead-lag, or any
user callable) to maximize the stability margin of the shaped loop,

    eps(p) = 1 / || [I; Kinf] (I + Gs Kinf)^-1 [I, Gs] ||_inf,  Kinf = W1^-1 K(p) W2^-1

(the EHS paper's eqs. (7), (8), (12), written here for negative feedback, see
:mod:`servotune.robust.ncf`).

How the swarm's cost is made fast without being fooled:

1. closed-loop stability of the loop (G, K(p)) by the eigenvalues of one batched
   ``(n_particles, n, n)`` array; unstable particles get a graded penalty, the spectral
   abscissa, so the swarm is pulled towards stability instead of stalling on a flat value;
2. for stable particles the largest singular value of T_zw on a fixed log grid *plus the
   imaginary parts of that particle's own closed-loop poles* (where resonance peaks sit, so
   a peak cannot hide between grid points), then a golden-section refinement of the peak.
   At each frequency ``sigma_max(T_zw)^2 = lambda_max((I + Gs Gs^H) S^H (I + Kinf^H Kinf) S)``
   with ``S = (I + Gs Kinf)^-1``: T_zw has rank p, so a p x p eigenvalue suffices;
3. every particle whose estimate would become the swarm's best is re-evaluated exactly
   (SLICOT ``AB13DD``) before the swarm sees it, so the swarm's best is always exact, and
   the reported ``eps`` is exact;
4. after the swarm, bounded Nelder-Mead searches from the best distinct particles it saw
   run in lockstep (one batched call per round) with successive halving; the winner is
   checked exactly. ``StructuredResult.stages`` says what each stage contributed.

The per-particle work of steps 1-2 is one fused numba kernel (``cache=True``): the first
call in a fresh environment compiles it (tens of seconds), later runs load it from cache.
"""

from servotune.robust.structured.cost import ShapedLoopCost
from servotune.robust.structured.design import StructuredResult, loopsyn_structured
from servotune.robust.structured.structures import (
    MIMOPI,
    PIDF,
    CallableStructure,
    DecentralizedPI,
    LeadLag,
    Structure,
)

__all__ = ["Structure", "MIMOPI", "DecentralizedPI", "PIDF", "LeadLag", "CallableStructure",
           "StructuredResult", "ShapedLoopCost", "loopsyn_structured"]
