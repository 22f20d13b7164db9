"""Closed-loop simulation: the object path (:func:`simulate`) and the batched kernels."""

from servotune.sim.batch import FEATURES, BatchResult, simulate_batch
from servotune.sim.loop import SimResult, discrete_ss, simulate

__all__ = ["simulate", "SimResult", "discrete_ss", "simulate_batch", "BatchResult", "FEATURES"]
