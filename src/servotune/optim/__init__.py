"""Optimizers: the particle swarm of both seeds."""

from servotune.optim.pso import SwarmResult, SwarmState, minimize

__all__ = ["SwarmResult", "SwarmState", "minimize"]
