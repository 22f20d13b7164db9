"""System identification from rig data (the pneumatic thesis' chapters 3 and 5.3-5.5).

Estimators in scikit-learn style (``fit`` returns self, learned values end in ``_``):
:class:`ARX` (least squares), :class:`RLS` (recursive, forgetting, on-line ``update``),
:class:`OutputErrorPSO` (the pneumatic thesis' eq. (3.1) by particle swarm, SRIV start, pole
parametrization, least-squares polish), :class:`ARMAX` (prediction error),
:class:`TFEst` (continuous-time transfer functions by SRIVC, from records or from an
FRF); frequency responses (:mod:`~servotune.ident.frf`): :func:`frf_welch`,
:func:`frf_periodic`. Data: :func:`load_data`; metrics (:mod:`~servotune.ident.metrics`):
:func:`fit_percent`, :func:`mse`; validation: :func:`validate`, :func:`residual_test`,
:func:`model_fits`; order selection (:mod:`~servotune.ident.selection`,
:mod:`~servotune.ident.order_ct`): :func:`order_scan`, :func:`tf_order_scan`.
"""

from servotune.ident.armax import ARMAX
from servotune.ident.arx import ARX, RLS
from servotune.ident.data import IdentData, as_data, load_data
from servotune.ident.frf import FRF, frf_periodic, frf_welch, read_frf
from servotune.ident.metrics import fit_percent, mse
from servotune.ident.oe import OEStage, OutputErrorPSO, oe_cost, sriv
from servotune.ident.order_ct import TFOrderScan, tf_order_scan
from servotune.ident.selection import OrderScan, order_scan, parse_orders
from servotune.ident.tfest import TFEst, TFStage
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
    "ARMAX", "TFEst", "TFStage", "FRF", "frf_welch", "frf_periodic", "read_frf",
    "tf_order_scan", "TFOrderScan",
    "IdentData", "load_data", "as_data",
    "fit_percent", "mse", "validate", "ValidationReport", "residual_test", "ResidualTest",
    "simulate_ic", "model_fits", "plot_model_fits",
    "order_scan", "OrderScan", "parse_orders", "margins", "pole_zero_table",
]
