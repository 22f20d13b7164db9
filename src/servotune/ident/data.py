"""Input/output records for identification: CSV loading, checks, detrending, splitting.

A rig log (the pneumatic thesis' section 5.3: open-loop runs sampled at 1 ms) becomes an
:class:`IdentData` with uniformly spaced samples. Everything that would make the
estimate meaningless is refused with a message naming where it went wrong: a cell
that is not a number (first bad row, counted as in a spreadsheet, header = row 1), a
time column that is not uniform within 1 %, too few samples for the order.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from servotune._checks import check_1d_finite, check_positive_float

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = ["IdentData", "load_data", "as_data", "UNIFORM_TOL"]

#: allowed relative deviation of any time step from the median step
UNIFORM_TOL = 0.01


@dataclass(frozen=True)
class IdentData:
    """One uniformly sampled SISO record.

    Attributes
    ----------
    t : ndarray
        Sample times (s), ``t[0] + k ts`` when built from ``ts``.
    u, y : ndarray
        Input and output samples, same length as ``t``.
    ts : float
        Sampling period (s).
    u_name, y_name : str
        Column names (for plots and reports).
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    ts: float
    u_name: str = "u"
    y_name: str = "y"

    def __len__(self) -> int:
        return int(self.u.size)

    def detrend(self, kind: str = "mean") -> IdentData:
        """Remove the mean (``"mean"``) or a least-squares line (``"linear"``) from u and y.

        ``"none"`` returns the record unchanged. Mean removal matches MATLAB's
        ``detrend(data, 0)``; the model then describes deviations about the operating point.
        """
        if kind == "none":
            return self
        if kind == "mean":
            return replace(self, u=self.u - self.u.mean(), y=self.y - self.y.mean())
        if kind == "linear":
            k = np.arange(self.u.size, dtype=float)
            basis = np.column_stack([np.ones_like(k), k])

            def lin(x: np.ndarray) -> np.ndarray:
                coef, *_ = np.linalg.lstsq(basis, x, rcond=None)
                return x - basis @ coef

            return replace(self, u=lin(self.u), y=lin(self.y))
        raise ValueError(f"detrend: expected 'none', 'mean' or 'linear', got {kind!r}")

    def split(self, validate_fraction: float) -> tuple[IdentData, IdentData]:
        """Estimation part (first ``1 - f``) and validation part (last ``f``) of the record.

        The split is chronological, never shuffled: dynamics need contiguous samples.
        """
        f = float(validate_fraction)
        if not 0.0 < f < 1.0:
            raise ValueError(f"validate_fraction: expected a number in (0, 1), got {f!r}")
        n_val = int(round(f * self.u.size))
        n_est = self.u.size - n_val
        if n_val < 2 or n_est < 2:
            raise ValueError(
                f"validate_fraction: {f} leaves {n_est} estimation and {n_val} validation "
                f"samples of {self.u.size}; need at least 2 each"
            )
        head = replace(self, t=self.t[:n_est], u=self.u[:n_est], y=self.y[:n_est])
        tail = replace(self, t=self.t[n_est:], u=self.u[n_est:], y=self.y[n_est:])
        return head, tail


def _check_uniform(t: np.ndarray, name: str) -> float:
    """Median step of ``t``; ValueError naming the first step off by more than 1 %."""
    if t.size < 2:
        raise ValueError(f"{name}: need at least 2 samples to get a sampling period")
    d = np.diff(t)
    ts = float(np.median(d))
    if not ts > 0:
        raise ValueError(f"{name}: time must increase (median step {ts:g})")
    bad = np.flatnonzero(np.abs(d - ts) > UNIFORM_TOL * ts)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"{name}: not uniformly sampled: step {d[i]:g} s between samples {i} and {i + 1} "
            f"(t={t[i]:g} -> {t[i + 1]:g}) differs from the median {ts:g} s by more than "
            f"{100 * UNIFORM_TOL:g} %"
        )
    return ts


def as_data(u: ArrayLike, y: ArrayLike, *, ts: float | None = None,
            t: ArrayLike | None = None) -> IdentData:
    """Build an :class:`IdentData` from arrays (the API path of :func:`load_data`)."""
    u = check_1d_finite("u", u, min_len=2)
    y = check_1d_finite("y", y, min_len=2)
    if u.size != y.size:
        raise ValueError(f"y: expected {u.size} samples like u, got {y.size}")
    if (t is None) == (ts is None):
        raise ValueError("ts: give exactly one of t (time samples) or ts (sampling period)")
    if t is not None:
        t = check_1d_finite("t", t, min_len=2)
        if t.size != u.size:
            raise ValueError(f"t: expected {u.size} samples like u, got {t.size}")
        ts = _check_uniform(t, "t")
    else:
        ts = check_positive_float("ts", ts)
        t = np.arange(u.size) * ts
    return IdentData(t=t, u=u, y=y, ts=float(ts))


def _csv_rows(p: Path, text: str, dialect: Any) -> list[tuple[int, list[str]]]:
    """Non-blank rows with the file's own line numbers (header = row 1) for the messages.

    A stray double quote opens a quoted field that swallows the rest of the file (the csv
    module then fails with "field larger than field limit", or returns one huge cell): both
    are refused naming the row where the quote opened.
    """
    reader = csv.reader(text.splitlines(), dialect)
    rows = []
    last = 0
    try:
        for r in reader:
            if reader.line_num - last > 1:  # one record over several lines
                raise csv.Error("quoted field over several lines")
            if any(c.strip() for c in r):
                rows.append((reader.line_num, r))
            last = reader.line_num
    except csv.Error:
        raise ValueError(f"{p}: row {last + 1}: a double quote opens a field that is never "
                         f"closed (a stray '\"' in the file?)") from None
    return rows


def load_data(path: str | Path, u: str = "u", y: str = "y", t: str | None = None,
              ts: float | None = None) -> IdentData:
    """Read an identification record from a CSV file with a header row.

    Parameters
    ----------
    path : str or Path
        CSV file; the delimiter (comma, semicolon, tab) is sniffed.
    u, y : str
        Names of the input and output columns.
    t : str, optional
        Name of the time column (s); must be uniform within 1 % (:data:`UNIFORM_TOL`).
    ts : float, optional
        Sampling period (s) when there is no time column. Exactly one of ``t``/``ts``.

    Returns
    -------
    IdentData

    Raises
    ------
    FileNotFoundError
        No such file.
    ValueError
        Missing column (the message lists the available ones), empty or non-numeric cell
        (first bad row, header = row 1), non-uniform time, both or neither of ``t``/``ts``.
    """
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"data file: {p} is a directory, expected a CSV file")
    if not p.is_file():
        raise FileNotFoundError(f"data file not found: {p}")
    if (t is None) == (ts is None):
        raise ValueError("ts: give exactly one of a time column (t) or a sampling period (ts)")
    try:
        text = p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise ValueError(f"{p}: not a text (UTF-8) CSV file") from None
    try:
        dialect = csv.Sniffer().sniff(text[:4096], delimiters=",;\t")
    except csv.Error:
        dialect = csv.excel
    rows = _csv_rows(p, text, dialect)
    if not rows:
        raise ValueError(f"{p}: empty file")
    header = [h.strip() for h in rows[0][1]]
    wanted = {"u": u, "y": y} | ({"t": t} if t is not None else {})
    roles = list(wanted)
    for i, a in enumerate(roles):
        for b in roles[i + 1:]:
            if wanted[a] == wanted[b]:
                raise ValueError(f"--{b}: column {wanted[b]!r} is already the --{a} column; "
                                 f"expected different columns for {', '.join(roles)}")
    index = {}
    for role, col in wanted.items():
        if col not in header:
            raise ValueError(
                f"{p}: no column {col!r} (for --{role}); columns are {', '.join(header)}"
            )
        index[role] = header.index(col)
    n = len(rows) - 1
    if n < 2:
        raise ValueError(f"{p}: need at least 2 data rows, got {n}")
    cols = {role: np.empty(n) for role in index}
    for k, (lineno, row) in enumerate(rows[1:]):
        for role, j in index.items():
            cell = row[j].strip() if j < len(row) else ""
            try:
                v = float(cell)
            except ValueError:
                v = float("nan")
            if not np.isfinite(v):
                what = "empty cell" if cell == "" else f"bad value {cell!r}"
                raise ValueError(f"{p}: {what} in column {wanted[role]!r} at row {lineno}")
            cols[role][k] = v
    data = as_data(cols["u"], cols["y"], ts=ts, t=cols.get("t"))
    return replace(data, u_name=u, y_name=y)
