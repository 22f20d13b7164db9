"""Optimizers: the particle swarm of both papers, and a bounded lockstep Nelder-Mead."""

from servotune.optim.neldermead import lockstep_nelder_mead, nelder_mead_steps
from servotune.optim.pso import SwarmResult, SwarmState, minimize

__all__ = ["SwarmResult", "SwarmState", "minimize", "lockstep_nelder_mead",
           "nelder_mead_steps"]
