"""System identification from rig data (seed 001 chapters 3 and 5.3-5.5).

Estimators in scikit-learn style (``fit`` returns self, learned values end in ``_``):
:class:`ARX` (least squares), :class:`RLS` (recursive, forgetting, on-line ``update``),
:class:`OutputErrorPSO` (seed 001 eq. (3.1) by particle swarm, SRIV start, pole
parametrization, least-squares polish). Data: :func:`load_data`; metrics
(:mod:`~servotune.ident.metrics`): :func:`fit_percent`, :func:`mse`; validation:
:func:`validate`, :func:`residual_test`, :func:`model_fits`; order selection
(:mod:`~servotune.ident.selection`): :func:`order_scan`.
"""

from servotune.ident.arx import ARX, RLS
from servotune.ident.data import IdentData, as_data, load_data
from servotune.ident.metrics import fit_percent, mse
from servotune.ident.oe import OEStage, OutputErrorPSO, oe_cost, sriv
from servotune.ident.selection import OrderScan, order_scan, parse_orders
from servotune.ident.validate import (
    ResidualTest,
    ValidationReport,
    margins,
    model_fits,
    plot_model_fits,
    pole_zero_table,
    residual_test,
    simulate_ic,
    validate,
)

__all__ = [
    "ARX", "RLS", "OutputErrorPSO", "OEStage", "sriv", "oe_cost",
    "IdentData", "load_data", "as_data",
    "fit_percent", "mse", "validate", "ValidationReport", "residual_test", "ResidualTest",
    "simulate_ic", "model_fits", "plot_model_fits",
    "order_scan", "OrderScan", "parse_orders", "margins", "pole_zero_table",
]
