"""Streaming run logs (CSV, or Parquet with the ``parquet`` extra) and the run summary JSON.

The loop hands one row per tick to :class:`LogWriter`; rows are formatted as they arrive
and written out in chunks of ``flush_every`` seconds of samples (default 0.1 s), so a crash
of the process loses at most the last 100 ms.

Guarantees (docs/reference/safety.md, "Logs"):

- **Whole rows only.** A CSV chunk goes to the operating system with unbuffered ``write``
  calls; when one fails (a full disk, ``ENOSPC``; a file-size limit) the file is cut back
  to the end of the last complete row, so no log ever ends in half a row, and the writer
  raises :class:`LogWriteError` (an ``OSError``) naming the file and the rows kept. The
  loop turns that into the ``log`` safety fault. The Parquet spool is cut back to its last
  whole chunk the same way.
- **No I/O on the loop's path (Parquet).** Once per chunk ``append`` serializes the rows
  into an Arrow IPC message in memory (about 20 us for 100 rows: the columns are
  contiguous, so no conversion copies them; pyarrow's lazy start-up, tens of ms, is done
  in the constructor) and hands the bytes to a background thread, which writes them. The
  thread holds the interpreter only around its ``write`` calls, so the loop never waits
  for it (a thread doing the conversion too would hold it for ~0.1 ms per chunk, and for
  a whole scheduler time slice when the machine preempts it meanwhile). At most
  ``queue_chunks`` chunks may wait; a writer that falls that far behind, or fails, is
  reported by the next ``append`` as a :class:`LogWriteError`.
- **Readable after a crash.** Parquet files only become readable once their footer is
  written, which a crash prevents; the chunks are therefore streamed as Arrow IPC record
  batches to a spool file ``<log>.arrows`` (self-delimiting, readable up to its last
  complete chunk) and converted to ``<log>`` on close. :func:`read_log` reads all three,
  and drops an incomplete last row or chunk with a warning instead of refusing the log.

Tracking statistics follow the pneumatic thesis' Table 5.7, which lists min, max, mean and std
of the simulated and experimental *responses* for each profile; the summary gives them for
the response ``y`` and for the absolute tracking error ``|e| = |r - y|``.
"""

from __future__ import annotations

import errno as _errno
import io
import json
import math
import os
import queue
import threading
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from servotune._checks import check_positive_float, check_positive_int, read_json_file

__all__ = ["LogWriter", "LogWriteError", "LogColumns", "read_log", "table57_stats",
           "write_summary", "read_summary", "summary_path_for"]


class LogWriteError(OSError):
    """A log or summary could not be written (full disk, file-size limit, I/O error).

    ``str(err)`` is one line naming the file, the reason and what was kept; ``errno`` is the
    operating system's error number when there was one (``errno.ENOSPC`` for a full disk).
    """

    def __init__(self, message: str, *, errno: int | None = None,
                 path: str | Path | None = None) -> None:
        super().__init__(errno, message)
        self.message = message
        self.path = None if path is None else Path(path)

    def __str__(self) -> str:
        return self.message

    def __reduce__(self):  # picklable across processes, with the keyword arguments
        return (_rebuild_log_error, (self.message, self.errno, self.path))


def _rebuild_log_error(message, errno, path):
    return LogWriteError(message, errno=errno, path=path)


def _reason(e: BaseException) -> str:
    """"No space left on device" from an OSError, else the exception's own text."""
    if isinstance(e, OSError) and e.strerror:
        return e.strerror
    return f"{type(e).__name__}: {e}"


#: seconds flush() and close() wait for the Parquet writer thread (a hung disk)
_FLUSH_TIMEOUT = 30.0
_ORJSON_OPT = orjson.OPT_SERIALIZE_NUMPY
_NUMBER_BYTES = b"0123456789.,-[]"  # all that orjson writes for a list of plain numbers


def _csv_row(row: Sequence[float], line: str) -> bytes:
    """One CSV line of ``row``, byte for byte ``(line % tuple(row)).encode()``.

    Python's float repr costs about 0.7 us a value (5.7 us for an eight-column row here,
    the largest part of a logged tick); orjson writes the same shortest round-trip digits
    for the whole row in 0.4 us, 1.5 us with the checks below. Its text differs from repr
    only in notation: exponents (an ``e``, or a positional ``0.0000x`` where repr writes
    ``x e-05``), NaN and inf as ``null``, booleans as ``true``/``false``. A row with any
    letter or ``0.0000`` in it (and anything orjson refuses) takes Python's formatting, so
    the file is the same.

    Parameters
    ----------
    row : sequence of float
    line : str
        ``"%s,%s,...\\n"`` with one ``%s`` per value.

    Returns
    -------
    bytes
    """
    try:
        text = orjson.dumps(row, option=_ORJSON_OPT)
    except TypeError:  # orjson.JSONEncodeError: a value it does not know
        text = b"e"
    # bytes.translate/find, not `in`: a third of the time on these short strings
    if text.translate(None, _NUMBER_BYTES) or text.find(b"0.0000") >= 0:
        return (line % tuple(row)).encode("ascii")
    return text[1:-1] + b"\n"


def summary_path_for(log_path: str | Path) -> Path:
    """``run.csv`` -> ``run.summary.json`` (the summary sits next to the log)."""
    p = Path(log_path)
    return p.with_name(p.stem + ".summary.json")


class LogWriter:
    """Append rows of floats to a CSV or Parquet log in crash-safe chunks of whole rows.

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
    queue_chunks : int
        Parquet: chunks that may wait for the background writer (the bound of its queue,
        64 = 6.4 s of rows at the defaults) before ``append`` reports it as behind.

    Raises
    ------
    LogWriteError
        From the constructor, :meth:`append`, :meth:`flush` or :meth:`close` when the file
        cannot be written; the rows on disk up to then stay readable. Each failure is raised
        once; after it the writer is closed and further calls do nothing.

    Attributes
    ----------
    rows : int
        Rows appended.
    rows_written : int
        Complete rows handed to the operating system (CSV) or the spool (Parquet).
    """

    def __init__(self, path: str | Path, columns: Sequence[str], *, rate_hz: float,
                 flush_every: float = 0.1, fmt: str | None = None,
                 queue_chunks: int = 64) -> None:
        self.path = Path(path)
        self.columns = tuple(columns)
        self._ncol = len(self.columns)
        if not self.columns or len(set(self.columns)) != len(self.columns):
            raise ValueError(f"columns: expected distinct names, got {self.columns}")
        rate_hz = check_positive_float("rate_hz", rate_hz)
        flush_every = check_positive_float("flush_every", flush_every)
        queue_chunks = check_positive_int("queue_chunks", queue_chunks)
        fmt = fmt or ("parquet" if self.path.suffix.lower() in (".parquet", ".pq") else "csv")
        if fmt not in ("csv", "parquet"):
            raise ValueError(f"fmt: expected 'csv' or 'parquet', got {fmt!r}")
        self.fmt = fmt
        self.chunk_rows = max(1, int(math.floor(rate_hz * flush_every)))
        self.rows = 0
        self.rows_written = 0
        self._closed = False
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if fmt == "csv":
            self._open_csv()
        else:
            self._open_parquet(queue_chunks)

    # -- CSV: unbuffered writes of whole rows, cut back to a row boundary on failure ------

    def _open_csv(self) -> None:
        self._line = ",".join(["%s"] * len(self.columns)) + "\n"  # str(float): exact repr
        self._pending: list[bytes] = []
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._size = 0  # bytes of whole rows in the file
        try:
            self._write_csv((",".join(self.columns) + "\n").encode("ascii"), 0)
        except LogWriteError:
            # not even the header fits: leave nothing behind
            try:
                os.remove(self.path)
            except OSError:
                pass
            raise

    def _write_csv(self, data: bytes, nrows: int) -> None:
        """Write ``data`` (whole rows); on failure cut the file back to its last row end."""
        view = memoryview(data)
        done = 0
        try:
            while done < len(data):
                n = os.write(self._fd, view[done:])
                if n <= 0:  # a device that accepts nothing: as good as full
                    raise OSError(_errno.ENOSPC, os.strerror(_errno.ENOSPC))
                done += n
        except OSError as e:
            keep = data.rfind(b"\n", 0, done) + 1  # the rows that landed whole
            kept_rows = data.count(b"\n", 0, keep)
            try:
                os.ftruncate(self._fd, self._size + keep)
            except OSError:  # the cut row stays; read_log drops it with a warning
                pass
            self._size += keep
            if nrows:  # not the header
                self.rows_written += kept_rows
            self._fail()
            raise LogWriteError(f"log {self.path}: write failed ({_reason(e)}); "
                                f"{self.rows_written} complete rows kept",
                                errno=e.errno, path=self.path) from e
        self._size += done
        self.rows_written += nrows

    # -- Parquet: Arrow IPC messages built in the loop, written by a background thread --

    def _open_parquet(self, queue_chunks: int) -> None:
        try:
            # optional: the parquet extra
            import pyarrow as pa
            import pyarrow.ipc  # noqa: F401
        except ImportError:
            raise ValueError("Parquet logs need pyarrow: pip install 'servotune[parquet]'"
                             ) from None
        self._pa = pa
        ncol = len(self.columns)
        self._schema = pa.schema([(c, pa.float64()) for c in self.columns])
        self.spool_path = self.path.with_name(self.path.name + ".arrows")
        # column-major, so each column is contiguous and becomes an Arrow array without a
        # copy; the chunk is serialized (copied) before the buffer is reused
        self._buf = np.empty((ncol, self.chunk_rows))
        self._n = 0
        # the first conversion and serialization initialise pyarrow lazily (tens of ms,
        # holding the interpreter): do it now, not in the loop
        self._message(np.zeros((ncol, 2)), 2)
        try:
            self._fd = os.open(self.spool_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as e:
            raise LogWriteError(f"log {self.spool_path}: cannot create the spool file "
                                f"({_reason(e)})", errno=e.errno, path=self.spool_path) from e
        self._spool_size = 0  # bytes of whole IPC messages in the spool
        self._queue_chunks = queue_chunks
        self._todo: queue.SimpleQueue = queue.SimpleQueue()
        self._pending_chunks = 0  # handed over, not yet written: bounded by queue_chunks
        self._lock = threading.Lock()
        self._idle = threading.Event()
        self._idle.set()
        self._thread_error: BaseException | None = None
        self._thread = threading.Thread(target=self._spool_loop, name="servotune-log",
                                        daemon=True)
        self._thread.start()
        self._hand_over(self._schema.serialize().to_pybytes(), 0)

    def _message(self, buf: np.ndarray, n: int) -> bytes:
        """One chunk as an encapsulated Arrow IPC record-batch message (what a stream
        writer writes for it), built in the caller's thread: about 20 us for 100 rows."""
        pa = self._pa
        batch = pa.RecordBatch.from_arrays([pa.array(buf[j, :n]) for j in
                                            range(buf.shape[0])], schema=self._schema)
        return batch.serialize().to_pybytes()

    def _spool_loop(self) -> None:
        """Background thread: write each handed-over message to the spool, whole.

        It holds the interpreter only around the ``write`` calls (the system call itself
        releases it), so the loop never waits for it; it owns the spool file and closes it
        on the stop sentinel.
        """
        while True:
            item = self._todo.get()
            if item is None:
                break
            data, n = item
            try:
                if self._thread_error is None:
                    self._write_spool(data)
                    self.rows_written += n
            except BaseException as e:  # reported to the loop by its next append
                self._thread_error = e
            finally:
                with self._lock:
                    self._pending_chunks -= 1
                    if not self._pending_chunks:
                        self._idle.set()
        try:
            os.close(self._fd)
        except OSError as e:
            if self._thread_error is None:
                self._thread_error = e

    def _write_spool(self, data: bytes) -> None:
        view = memoryview(data)
        done = 0
        try:
            while done < len(data):
                n = os.write(self._fd, view[done:])
                if n <= 0:
                    raise OSError(_errno.ENOSPC, os.strerror(_errno.ENOSPC))
                done += n
        except OSError:
            try:  # whole messages only: the spool stays readable to its end
                os.ftruncate(self._fd, self._spool_size)
            except OSError:  # a cut message; read_log drops it with a warning
                pass
            raise
        self._spool_size += done

    def _hand_over(self, data: bytes, n: int) -> None:
        """Queue ``data`` (``n`` rows) for the writer thread; never waits."""
        with self._lock:
            if self._pending_chunks >= self._queue_chunks:
                behind = True
            else:
                behind = False
                self._pending_chunks += 1
                self._idle.clear()
        if behind:
            self._fail(wait=False)
            raise LogWriteError(f"log {self.spool_path}: the writer is "
                                f"{self._queue_chunks} chunks behind (the disk is too slow "
                                f"for {self.chunk_rows} rows per chunk); {self.rows_written} "
                                f"rows written", path=self.spool_path)
        self._todo.put((data, n))

    def _chunk_out(self) -> None:
        """Serialize the rows in the buffer and hand them to the writer thread."""
        if self._thread_error is not None:
            self._fail(wait=False)
            raise self._spool_error()
        n = self._n
        data = self._message(self._buf, n)
        self._n = 0
        self._hand_over(data, n)

    def _spool_error(self) -> LogWriteError:
        e = self._thread_error
        return LogWriteError(f"log {self.spool_path}: write failed ({_reason(e)}); the "
                             f"{self.rows_written} rows of the complete chunks stay readable "
                             f"there", errno=getattr(e, "errno", None), path=self.spool_path)

    def _wait_written(self) -> None:
        if not self._idle.wait(timeout=_FLUSH_TIMEOUT):
            self._thread_error = TimeoutError(f"the disk took more than {_FLUSH_TIMEOUT:g} "
                                              f"s to take {self._pending_chunks} chunks")
        if self._thread_error is not None:
            self._fail(wait=False)
            raise self._spool_error()

    # -- the public API --------------------------------------------------------------

    def append(self, row: Sequence[float]) -> None:
        """One tick's values, in ``columns`` order. Never waits for the disk (Parquet).

        Raises :class:`LogWriteError` when the log can no longer be written.
        """
        if self._closed:
            return
        if len(row) != self._ncol:
            raise ValueError(f"row: expected {self._ncol} values ({', '.join(self.columns)}), "
                             f"got {len(row)}")
        if self.fmt == "csv":
            self._pending.append(_csv_row(row, self._line))
            self.rows += 1
            if len(self._pending) >= self.chunk_rows:
                self.flush()
            return
        self._buf[:, self._n] = row
        self._n += 1
        self.rows += 1
        if self._n >= self.chunk_rows:
            self._chunk_out()

    def flush(self) -> None:
        """Write the pending rows and hand them to the operating system.

        CSV: one unbuffered write. Parquet: hands the partial chunk to the writer thread
        and waits until it is written (call it from outside the loop; ``append`` does not
        wait).
        """
        if self._closed:
            return
        if self.fmt == "csv":
            if self._pending:
                n = len(self._pending)
                data = b"".join(self._pending)
                self._pending.clear()
                self._write_csv(data, n)
            return
        if self._n:
            self._chunk_out()
        self._wait_written()

    def close(self) -> Path:
        """Flush, close, and for Parquet convert the spool into the final file.

        Raises :class:`LogWriteError` when the last rows or the Parquet file cannot be
        written (the spool is then kept: :func:`read_log` reads it); a writer that has
        already raised closes quietly.
        """
        if self._closed:
            return self.path
        try:
            self.flush()
            if self.fmt == "parquet":  # the end-of-stream marker
                self._hand_over(b"\xff\xff\xff\xff\x00\x00\x00\x00", 0)
                self._wait_written()
        finally:
            self._fail(wait=True)  # release the file and the thread whatever happened
        if self.fmt == "parquet":
            if self._thread.is_alive():
                raise LogWriteError(f"log {self.spool_path}: the disk did not take the last "
                                    f"chunks within {_FLUSH_TIMEOUT:g} s",
                                    path=self.spool_path)
            if self._thread_error is not None:  # closing the spool failed; it stays
                raise self._spool_error()
            self._convert_spool()
        return self.path

    def _fail(self, *, wait: bool = False) -> None:
        """Close the file (CSV) or stop the writer thread (idempotent; after an error too).

        ``wait``: join the thread (close(), off the loop's path); the loop's own error
        paths do not wait for a stalled disk.
        """
        if self._closed:
            return
        self._closed = True
        if self.fmt == "csv":
            try:
                os.close(self._fd)
            except OSError:
                pass
            return
        self._todo.put(None)
        if wait:
            self._thread.join(timeout=_FLUSH_TIMEOUT)

    def _convert_spool(self) -> None:
        import pyarrow.parquet as pq  # optional: the parquet extra

        pa = self._pa
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            with pa.OSFile(str(self.spool_path), "rb") as src:
                table = pa.ipc.open_stream(src).read_all()
            pq.write_table(table, str(tmp))
            os.replace(tmp, self.path)
        except Exception as e:
            try:
                os.remove(tmp)
            except OSError:
                pass
            raise LogWriteError(f"log {self.path}: cannot write the Parquet file "
                                f"({_reason(e)}); the {self.rows_written} rows are kept in "
                                f"{self.spool_path}", errno=getattr(e, "errno", None),
                                path=self.path) from e
        os.remove(self.spool_path)

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LogColumns(dict):
    """What :func:`read_log` returns: column name -> float array, plus ``notes``.

    ``notes`` lists what was dropped on reading (an incomplete last row or chunk), each
    also issued as a warning.
    """

    notes: list[str]


def _note(cols: LogColumns, message: str) -> None:
    cols.notes.append(message)
    warnings.warn(message, UserWarning, stacklevel=3)


def read_log(path: str | Path) -> LogColumns:
    """Read a run log (``.csv``, ``.parquet`` or a crash-left ``.parquet.arrows`` spool).

    Returns a dict column name -> float array (:class:`LogColumns`). An incomplete last
    row (CSV) or chunk (spool), as a crash or a full disk leaves, is dropped with a warning
    and a note in ``.notes``; anything else malformed is refused with a ValueError naming
    the file.
    """
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"log file: {p} is a directory, expected a .csv or .parquet log")
    if not p.is_file():
        raise FileNotFoundError(f"log file not found: {p}")
    out = LogColumns()
    out.notes = []
    name = p.name.lower()
    if name.endswith(".arrows"):
        cols = _read_spool(p, out)
    elif p.suffix.lower() in (".parquet", ".pq"):
        cols = _read_parquet(p)
    else:
        cols = _read_csv(p, out)
    out.update(cols)
    return out


def _read_spool(p: Path, out: LogColumns) -> dict[str, np.ndarray]:
    try:
        # optional: the parquet extra
        import pyarrow as pa
        import pyarrow.ipc  # noqa: F401
    except ImportError:
        raise ValueError("reading Parquet spool files needs pyarrow: "
                         "pip install 'servotune[parquet]'") from None
    batches = []
    with pa.OSFile(str(p), "rb") as src:
        try:
            reader = pa.ipc.open_stream(src)
        except (pa.ArrowInvalid, OSError) as e:
            raise ValueError(f"{p}: not an Arrow IPC spool file of a servotune log "
                             f"({str(e).splitlines()[0] if str(e) else type(e).__name__})"
                             ) from None
        try:
            for batch in reader:
                batches.append(batch)
        except (pa.ArrowInvalid, OSError):  # a chunk cut short by the crash
            _note(out, f"{p}: dropped an incomplete last chunk (cut by a crash or a full "
                       f"disk); {sum(b.num_rows for b in batches)} complete rows read")
        table = pa.Table.from_batches(batches, schema=reader.schema)
    return {c: table.column(c).to_numpy() for c in table.column_names}


def _read_parquet(p: Path) -> dict[str, np.ndarray]:
    try:
        # optional: the parquet extra
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ValueError("reading Parquet logs needs pyarrow: "
                         "pip install 'servotune[parquet]'") from None
    try:
        table = pq.read_table(str(p))
    except (pa.ArrowInvalid, OSError) as e:
        spool = p.with_name(p.name + ".arrows")
        hint = f"; the rows of the run may be in {spool}" if spool.is_file() else ""
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ValueError(f"{p}: not a readable Parquet log ({first}){hint}") from None
    return {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}


def _read_csv(p: Path, out: LogColumns) -> dict[str, np.ndarray]:
    raw = p.read_bytes()
    if raw.startswith(b"\xef\xbb\xbf"):  # a UTF-8 BOM from a spreadsheet export
        raw = raw[3:]
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise ValueError(f"{p}: not a text (CSV) log file") from None
    header, nl, body = text.partition("\n")
    header = header.strip()
    if not header:
        raise ValueError(f"{p}: empty log file")
    cols = [c.strip() for c in header.split(",")]
    if body and not body.endswith("\n"):
        cut = body.rfind("\n") + 1
        _note(out, f"{p}: dropped an incomplete last row ({len(body) - cut} bytes without "
                   f"an end of line, cut by a crash or a full disk)")
        body = body[:cut]
    if not nl or not body.strip():
        return {c: np.empty(0) for c in cols}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # blank lines only
            data = np.loadtxt(io.StringIO(body), delimiter=",", ndmin=2)
    except ValueError as e:
        raise ValueError(f"{p}: malformed log ({e})") from None
    if data.size == 0:
        data = np.empty((0, len(cols)))
    if data.shape[1] != len(cols):
        raise ValueError(f"{p}: {data.shape[1]} values per row but {len(cols)} columns")
    return {c: data[:, j].copy() for j, c in enumerate(cols)}


def table57_stats(x: np.ndarray) -> dict[str, float]:
    """min, max, mean, std of the finite samples of ``x`` (the thesis' Table 5.7 columns)."""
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
    """Write the run summary as JSON (non-finite numbers become ``null``).

    Atomic: the file is written next to ``path`` and renamed over it, so a reader sees the
    old summary or the new one, never half of one. Raises :class:`LogWriteError` when it
    cannot be written (nothing is left behind then).
    """
    p = Path(path)
    text = json.dumps(_jsonable(summary), indent=2) + "\n"
    tmp = p.with_name(p.name + ".tmp")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, p)
    except OSError as e:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise LogWriteError(f"summary {p}: write failed ({_reason(e)})", errno=e.errno,
                            path=p) from e
    return p


def read_summary(path: str | Path) -> dict[str, Any]:
    """Read a summary JSON written by :func:`write_summary` (one-line errors, as every
    JSON file: :func:`servotune._checks.read_json_file`)."""
    return read_json_file(path, "summary")
