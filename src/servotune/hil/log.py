"""Streaming run logs (CSV, or Parquet with the ``parquet`` extra) and the run summary JSON.

The loop hands one row per tick to :class:`LogWriter`; rows are formatted as they arrive
and written out in chunks of ``flush_every`` seconds of samples (default 0.1 s), each chunk
followed by a flush to the operating system, so a crash of the process loses at most the
last 100 ms. Formatting a row costs about a microsecond, the chunk write a single
``write`` call, both after the actuator has been written, in the slack of the period.

Parquet files only become readable once their footer is written, which a crash prevents.
The Parquet writer therefore streams the chunks as Arrow IPC record batches to a spool file
``<log>.arrows`` (self-delimiting, readable up to the last complete chunk) and converts the
spool to ``<log>`` (Parquet) on close. :func:`read_log` reads all three.

Tracking statistics follow seed 001 Table 5.7, which lists min, max, mean and std of the
simulated and experimental *responses* for each profile; the summary gives them for the
response ``y`` and for the absolute tracking error ``|e| = |r - y|``.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from servotune._checks import check_positive_float

__all__ = ["LogWriter", "read_log", "table57_stats", "write_summary", "read_summary",
           "summary_path_for"]


def summary_path_for(log_path: str | Path) -> Path:
    """``run.csv`` -> ``run.summary.json`` (the summary sits next to the log)."""
    p = Path(log_path)
    return p.with_name(p.stem + ".summary.json")


class LogWriter:
    """Append rows of floats to a CSV or Parquet log in crash-safe chunks.

    Parameters
    ----------
    path : str or Path
        ``*.csv`` or ``*.parquet`` (the suffix picks the format unless ``fmt`` is given).
    columns : sequence of str
        Column names, first ``t``.
    rate_hz : float
        Rows per second, to size the chunks.
    flush_every : float
        Seconds of rows per chunk (the most a crash can lose).
    fmt : {"csv", "parquet"}, optional
    """

    def __init__(self, path: str | Path, columns: Sequence[str], *, rate_hz: float,
                 flush_every: float = 0.1, fmt: str | None = None) -> None:
        self.path = Path(path)
        self.columns = tuple(columns)
        if not self.columns or len(set(self.columns)) != len(self.columns):
            raise ValueError(f"columns: expected distinct names, got {self.columns}")
        rate_hz = check_positive_float("rate_hz", rate_hz)
        flush_every = check_positive_float("flush_every", flush_every)
        fmt = fmt or ("parquet" if self.path.suffix.lower() in (".parquet", ".pq") else "csv")
        if fmt not in ("csv", "parquet"):
            raise ValueError(f"fmt: expected 'csv' or 'parquet', got {fmt!r}")
        self.fmt = fmt
        self.chunk_rows = max(1, int(math.floor(rate_hz * flush_every)))
        self.rows = 0
        self._closed = False
        self.path.parent.mkdir(parents=True, exist_ok=True)
        ncol = len(self.columns)
        if fmt == "csv":
            self._line = ",".join(["%s"] * ncol) + "\n"  # str(float): shortest exact repr
            self._pending: list[str] = []
            self._fh = open(self.path, "w", encoding="ascii", newline="")
            self._fh.write(",".join(self.columns) + "\n")
            self._fh.flush()
        else:
            try:
                import pyarrow as pa
                import pyarrow.ipc  # noqa: F401
            except ImportError:
                raise ValueError("Parquet logs need pyarrow: pip install 'servotune[parquet]'"
                                 ) from None
            self._pa = pa
            self._schema = pa.schema([(c, pa.float64()) for c in self.columns])
            self._buf = np.empty((self.chunk_rows, ncol))
            self._n = 0
            self.spool_path = self.path.with_name(self.path.name + ".arrows")
            self._sink = pa.OSFile(str(self.spool_path), "wb")
            self._ipc = pa.ipc.new_stream(self._sink, self._schema)
            # the first batch conversion imports and initialises lazily (~1 ms): do it now,
            # not inside the loop
            pa.RecordBatch.from_arrays([pa.array(self._buf[:0, j]) for j in range(ncol)],
                                       schema=self._schema)

    def append(self, row: Sequence[float]) -> None:
        """One tick's values, in ``columns`` order."""
        if self.fmt == "csv":
            self._pending.append(self._line % tuple(row))
            if len(self._pending) >= self.chunk_rows:
                self.flush()
        else:
            self._buf[self._n] = row
            self._n += 1
            if self._n >= self.chunk_rows:
                self.flush()
        self.rows += 1

    def flush(self) -> None:
        """Write the pending rows and hand them to the operating system."""
        if self._closed:
            return
        if self.fmt == "csv":
            if self._pending:
                self._fh.write("".join(self._pending))
                self._pending.clear()
            self._fh.flush()
        else:
            if self._n:
                pa = self._pa
                arrays = [pa.array(self._buf[:self._n, j]) for j in range(len(self.columns))]
                self._ipc.write_batch(pa.RecordBatch.from_arrays(arrays, schema=self._schema))
                self._n = 0
            self._sink.flush()

    def close(self) -> Path:
        """Flush, close, and for Parquet convert the spool into the final file."""
        if self._closed:
            return self.path
        self.flush()
        self._closed = True
        if self.fmt == "csv":
            self._fh.close()
        else:
            import pyarrow.parquet as pq

            self._ipc.close()
            self._sink.close()
            with self._pa.OSFile(str(self.spool_path), "rb") as src:
                table = self._pa.ipc.open_stream(src).read_all()
            pq.write_table(table, str(self.path))
            os.remove(self.spool_path)
        return self.path

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_log(path: str | Path) -> dict[str, np.ndarray]:
    """Read a run log (``.csv``, ``.parquet`` or a crash-left ``.parquet.arrows`` spool).

    Returns a dict column name -> float array. A spool is read up to its last complete chunk.
    """
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"log file: {p} is a directory, expected a .csv or .parquet log")
    if not p.is_file():
        raise FileNotFoundError(f"log file not found: {p}")
    name = p.name.lower()
    if name.endswith(".arrows"):
        import pyarrow as pa

        batches = []
        with pa.OSFile(str(p), "rb") as src:
            reader = pa.ipc.open_stream(src)
            try:
                for batch in reader:
                    batches.append(batch)
            except (pa.ArrowInvalid, OSError):  # a chunk cut short by the crash
                pass
            table = pa.Table.from_batches(batches, schema=reader.schema)
        return {c: table.column(c).to_numpy() for c in table.column_names}
    if p.suffix.lower() in (".parquet", ".pq"):
        try:
            import pyarrow.parquet as pq
        except ImportError:
            raise ValueError("reading Parquet logs needs pyarrow: "
                             "pip install 'servotune[parquet]'") from None
        table = pq.read_table(str(p))
        return {c: table.column(c).to_numpy() for c in table.column_names}
    try:
        with open(p, encoding="ascii") as fh:
            header = fh.readline().strip()
    except UnicodeDecodeError:
        raise ValueError(f"{p}: not a text (CSV) log file") from None
    if not header:
        raise ValueError(f"{p}: empty log file")
    cols = [c.strip() for c in header.split(",")]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # header-only log: no rows yet
            data = np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as e:
        raise ValueError(f"{p}: malformed log ({e})") from None
    if data.size == 0:
        data = np.empty((0, len(cols)))
    if data.shape[1] != len(cols):
        raise ValueError(f"{p}: {data.shape[1]} values per row but {len(cols)} columns")
    return {c: data[:, j].copy() for j, c in enumerate(cols)}


def table57_stats(x: np.ndarray) -> dict[str, float]:
    """min, max, mean, std of the finite samples of ``x`` (seed 001 Table 5.7 columns)."""
    a = np.asarray(x, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"min": math.nan, "max": math.nan, "mean": math.nan, "std": math.nan}
    return {"min": float(a.min()), "max": float(a.max()), "mean": float(a.mean()),
            "std": float(a.std())}


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_summary(path: str | Path, summary: dict[str, Any]) -> Path:
    """Write the run summary as JSON (non-finite numbers become ``null``)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(_jsonable(summary), indent=2) + "\n")
    os.replace(tmp, p)
    return p


def read_summary(path: str | Path) -> dict[str, Any]:
    """Read a summary JSON written by :func:`write_summary`."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"summary file not found: {p}")
    return json.loads(p.read_text())
