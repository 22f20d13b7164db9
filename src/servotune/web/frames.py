"""Frames for the page: min/max decimation of tick rows per displayed pixel column.

A frame covers the rows that arrived since the previous one, grouped into *buckets* of
``b`` consecutive ticks (``k // b``; the page chooses ``b`` so that a bucket is one pixel
column of its rolling window). For each complete bucket the frame carries the bucket's
start time and, per channel, the minimum and the maximum over the bucket, so a one-tick
spike survives any zoom level. The last, incomplete bucket waits for the next frame.
The wire format is in ``docs/reference/workbench-api.md``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from servotune.web.ring import _HELD, _K, _LATE, _MODE, _R, _T, _U, _V, _VEL, _WALL, _Y

__all__ = ["CHANNELS", "FrameBuilder", "decimate"]

#: channels of a frame, in order: reference, position, command (deviation V), error,
#: velocity (nan without a velocity channel), absolute valve command (V)
CHANNELS = ("r", "y", "u", "e", "vel", "v")


def _channels(rows: np.ndarray) -> np.ndarray:
    """rows (n, ncols) -> (n, len(CHANNELS)) in CHANNELS order."""
    out = np.empty((rows.shape[0], len(CHANNELS)))
    out[:, 0] = rows[:, _R]
    out[:, 1] = rows[:, _Y]
    out[:, 2] = rows[:, _U]
    out[:, 3] = rows[:, _R] - rows[:, _Y]
    out[:, 4] = rows[:, _VEL]
    out[:, 5] = rows[:, _V]
    return out


def decimate(k: np.ndarray, values: np.ndarray, b: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Group samples into buckets ``k // b``; min and max of each column per bucket.

    Parameters
    ----------
    k : ndarray (n,)
        Tick indices, increasing (gaps allowed: missed ticks).
    values : ndarray (n, m)
    b : int
        Ticks per bucket.

    Returns
    -------
    bucket : ndarray (nb,)
        Bucket numbers (``k // b``).
    first : ndarray (nb,)
        Index into ``k`` of each bucket's first sample.
    vmin, vmax : ndarray (nb, m)
        NaN-ignoring min and max (NaN where a bucket has no finite value of a column).
    """
    kb = np.floor_divide(k.astype(np.int64), b)
    if kb.size == 0:
        empty = np.empty((0, values.shape[1]))
        return kb, kb, empty, empty
    first = np.flatnonzero(np.r_[True, kb[1:] != kb[:-1]])
    finite = np.isfinite(values)
    lo = np.minimum.reduceat(np.where(finite, values, np.inf), first, axis=0)
    hi = np.maximum.reduceat(np.where(finite, values, -np.inf), first, axis=0)
    lo[~np.isfinite(lo)] = np.nan
    hi[~np.isfinite(hi)] = np.nan
    return kb[first], first, lo, hi


def _jsonable(a: np.ndarray, digits: int = 6) -> list:
    """Floats for JSON: rounded, NaN -> None (JSON has no NaN)."""
    out = np.round(a, digits).tolist()
    if np.isnan(a).any():
        return [None if (v is None or v != v) else v for v in out]
    return out


class FrameBuilder:
    """Turns successive batches of ring rows into frames for one page.

    Parameters
    ----------
    bucket : int
        Ticks per bucket (>= 1).
    """

    def __init__(self, bucket: int = 1) -> None:
        self.bucket = max(1, int(bucket))
        self._pending = np.empty((0, 0))

    def set_bucket(self, bucket: int) -> None:
        """Change the bucket size; pending rows are kept and regrouped."""
        self.bucket = max(1, int(bucket))

    def push(self, rows: np.ndarray, lost: int = 0) -> dict[str, Any] | None:
        """Add rows; return the frame of the buckets now complete (None when there is none)."""
        if self._pending.size:
            rows = np.concatenate([self._pending, rows]) if rows.size else self._pending
        if rows.shape[0] == 0:
            return None
        b = self.bucket
        k = rows[:, _K]
        last_k = int(k[-1])
        # the newest bucket is complete when its last tick is in; otherwise keep it back
        cut = rows.shape[0] if (last_k + 1) % b == 0 else \
            int(np.searchsorted(k, (last_k // b) * b, side="left"))
        done, self._pending = rows[:cut], rows[cut:]
        if done.shape[0] == 0:
            return None
        bucket, first, lo, hi = decimate(done[:, _K], _channels(done), b)
        t0 = done[first, _T]
        late = done[:, _LATE]
        frame = {
            "type": "frame",
            "bucket": b,
            "k": bucket.astype(np.int64).tolist(),
            "t": _jsonable(t0, 9),
            "min": {c: _jsonable(lo[:, j]) for j, c in enumerate(CHANNELS)},
            "max": {c: _jsonable(hi[:, j]) for j, c in enumerate(CHANNELS)},
            "last_k": int(done[-1, _K]),
            "last_t": float(done[-1, _T]),
            "wall": float(done[-1, _WALL]),
            "wall_first": float(done[0, _WALL]),
            "mode": int(done[-1, _MODE]) if math.isfinite(done[-1, _MODE]) else None,
            "held": int(np.nansum(done[:, _HELD])),
            "lateness_max": float(np.nanmax(late)) if np.isfinite(late).any() else None,
            "samples": int(done.shape[0]),
            "lost": int(lost),
        }
        return frame
