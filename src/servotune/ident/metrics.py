"""Identification metrics on plain arrays: fit % (MATLAB ``compare``) and mean squared error.

A leaf of :mod:`servotune.ident`: the estimators (:mod:`~servotune.ident.oe`), validation
(:mod:`~servotune.ident.validate`) and model selection (:mod:`~servotune.ident.selection`)
all score with these, so none of them needs another.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from servotune._checks import check_1d_finite

__all__ = ["fit_percent", "mse"]


def fit_percent(y: ArrayLike, yhat: ArrayLike) -> float:
    r"""Normalized RMSE fit in percent, MATLAB ``compare``:
    :math:`100\,(1 - \|y - \hat y\| / \|y - \bar y\|)`.

    100 is a perfect fit, 0 is no better than the mean, negative is worse.
    """
    y = check_1d_finite("y", y)
    yhat = check_1d_finite("yhat", yhat)
    if y.size != yhat.size:
        raise ValueError(f"yhat: expected {y.size} samples like y, got {yhat.size}")
    den = np.linalg.norm(y - y.mean())
    if den == 0:
        raise ValueError("y: constant output, fit percent is undefined")
    return float(100.0 * (1.0 - np.linalg.norm(y - yhat) / den))


def mse(y: ArrayLike, yhat: ArrayLike) -> float:
    """Mean squared error."""
    e = check_1d_finite("y", y) - check_1d_finite("yhat", yhat)
    return float(e @ e / e.size)
