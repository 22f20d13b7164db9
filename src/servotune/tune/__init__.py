"""Tuning: criteria and robustness (criteria.py), classic rules (rules.py), PSO (pid.py)."""

from servotune.tune.criteria import Performance, Robustness, performance, robustness
from servotune.tune.pid import TuningResult, tune_cascade, tune_pid

__all__ = ["tune_pid", "tune_cascade", "TuningResult", "performance", "robustness",
           "Performance", "Robustness"]
