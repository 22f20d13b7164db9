"""Streaming logs: CSV and Parquet round trips, crash loss <= one chunk, summary JSON."""

from __future__ import annotations

import errno
import json
import math
import os
import subprocess
import sys
import textwrap
import threading
import time
import warnings

import numpy as np
import pytest

from servotune.hil.log import (
    LogWriteError,
    LogWriter,
    _csv_row,
    read_log,
    read_summary,
    summary_path_for,
    table57_stats,
    write_summary,
)

COLS = ["t", "r", "y", "u"]


def _rows(n):
    rng = np.random.default_rng(1)
    t = np.arange(n) * 1e-3
    return np.column_stack([t, np.sin(t), rng.normal(size=n), rng.normal(size=n) * 1e-7])


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_round_trip_is_exact(tmp_path, suffix):
    data = _rows(1234)
    data[5, 2] = math.nan
    path = tmp_path / f"run{suffix}"
    with LogWriter(path, COLS, rate_hz=1000) as w:
        for row in data:
            w.append(tuple(float(x) for x in row))
    assert w.rows == 1234 and w.chunk_rows == 100
    back = read_log(path)
    assert list(back) == COLS
    got = np.column_stack([back[c] for c in COLS])
    np.testing.assert_array_equal(np.isnan(got), np.isnan(data))
    ok = ~np.isnan(data)
    assert np.array_equal(got[ok], data[ok])  # bit-exact, also through CSV text
    if suffix == ".parquet":
        assert not (tmp_path / "run.parquet.arrows").exists()


_CRASH = textwrap.dedent("""
    import os, sys, time
    from servotune.hil.log import LogWriter
    w = LogWriter(sys.argv[1], ["t", "y"], rate_hz=1000)
    for k in range(int(sys.argv[2])):
        w.append((k * 1e-3, float(k)))
        if k % 100 == 99:  # a chunk handed over: the loop goes on (a real one for 0.1 s)
            time.sleep(0.05)
    os._exit(9)  # the process dies: no close, no atexit, no buffer flush
""")


@pytest.mark.parametrize("name,readable", [
    pytest.param("c.csv", "c.csv", marks=pytest.mark.slow),  # a process of its own each
    ("p.parquet", "p.parquet.arrows")])
def test_a_crash_loses_at_most_one_chunk(tmp_path, name, readable):
    path = tmp_path / name
    proc = subprocess.run([sys.executable, "-c", _CRASH, str(path), "1250"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 9, proc.stderr
    back = read_log(tmp_path / readable)
    # 1250 rows appended, chunks of 100 (0.1 s at 1 kHz): 1200 on disk, 50 lost
    assert back["t"].size == 1200
    np.testing.assert_array_equal(back["y"], np.arange(1200.0))


def test_truncated_spool_reads_up_to_last_complete_chunk(tmp_path):
    path = tmp_path / "p.parquet"
    w = LogWriter(path, ["t", "y"], rate_hz=1000)
    for k in range(300):
        w.append((k * 1e-3, float(k)))
    w.flush()  # all three chunks in the spool (append hands them to the writer thread)
    spool = w.spool_path
    size = os.path.getsize(spool)
    with open(spool, "r+b") as fh:  # cut the last chunk in half, as a crash mid-write would
        fh.truncate(size - 400)
    back = read_log(spool)
    assert back["t"].size == 200


def test_extra_columns_and_format_override(tmp_path):
    path = tmp_path / "x.log"
    with LogWriter(path, ["t", "y", "y1"], rate_hz=10, fmt="csv") as w:
        w.append((0.0, 1.0, 2.0))
    assert path.read_text().splitlines() == ["t,y,y1", "0.0,1.0,2.0"]


def test_log_errors(tmp_path):
    with pytest.raises(ValueError, match="columns"):
        LogWriter(tmp_path / "a.csv", ["t", "t"], rate_hz=1)
    with pytest.raises(ValueError, match="fmt"):
        LogWriter(tmp_path / "a.csv", ["t"], rate_hz=1, fmt="xlsx")
    with pytest.raises(ValueError, match="rate_hz"):
        LogWriter(tmp_path / "a.csv", ["t"], rate_hz=0)
    with pytest.raises(FileNotFoundError, match="log file not found: .*missing.csv"):
        read_log(tmp_path / "missing.csv")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(ValueError, match="empty"):
        read_log(tmp_path / "empty.csv")
    (tmp_path / "bad.csv").write_text("t,y\n0.0,abc\n")
    with pytest.raises(ValueError, match="malformed"):
        read_log(tmp_path / "bad.csv")
    (tmp_path / "hdr.csv").write_text("t,y\n")
    assert read_log(tmp_path / "hdr.csv")["t"].size == 0


def _special_values(rng, n):
    """Doubles of every magnitude and sign, the notation edges of repr, NaN/inf, -0.0."""
    bits = rng.integers(0, 2**64, size=n, dtype=np.uint64).view(np.float64)
    edges = [0.0, -0.0, 1.0, 5.0, 0.1, 1e-4, 9.999e-5, 1e-5, 1.5e-5, 1e-7, 1e15, 1e16,
             9999999999999998.0, 1.2345e17, 10.00001, -0.00012, math.nan, math.inf, -math.inf,
             2.0**-1074, 1.7976931348623157e308]
    return np.concatenate([bits, rng.uniform(-20, 20, n), rng.normal(0, 1e-4, n), edges])


def test_csv_rows_are_byte_for_byte_pythons_repr(tmp_path):
    # the fast formatting (orjson) must write exactly what "%s" % float wrote before, for
    # every kind of value, or the log's text would change
    rng = np.random.default_rng(7)
    vals = _special_values(rng, 20000)
    rng.shuffle(vals)
    cols = [f"c{j}" for j in range(8)]
    rows = [tuple(float(v) for v in vals[i:i + 8]) for i in range(0, vals.size - 7, 8)]
    path = tmp_path / "x.csv"
    with LogWriter(path, cols, rate_hz=1000) as w:
        for row in rows:
            w.append(row)
    line = ",".join(["%s"] * 8)
    expected = [",".join(cols)] + [line % row for row in rows]
    assert path.read_text().splitlines() == expected
    np.testing.assert_array_equal(read_log(path)["c0"], [r[0] for r in rows])
    odd = (True, 1, np.float64(0.1), np.float32(0.5), 2, -3, 0.25, None)
    assert _csv_row(odd, line + "\n") == (line % odd + "\n").encode()


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_a_row_of_the_wrong_length_is_refused(tmp_path, suffix):
    with LogWriter(tmp_path / f"x{suffix}", ["t", "y", "u"], rate_hz=10) as w:
        w.append((0.0, 1.0, 2.0))
        with pytest.raises(ValueError, match=r"row: expected 3 values \(t, y, u\), got 2"):
            w.append((0.0, 1.0))
    assert read_log(tmp_path / f"x{suffix}")["t"].tolist() == [0.0]


def test_table57_stats_against_numpy():
    x = np.array([3.0, -1.0, np.nan, 2.5, 7.0])
    s = table57_stats(x)
    f = x[np.isfinite(x)]
    assert s == {"min": f.min(), "max": f.max(), "mean": f.mean(), "std": f.std()}
    assert all(math.isnan(v) for v in table57_stats([np.nan]).values())


def test_summary_json_is_strict_and_sits_next_to_the_log(tmp_path):
    sp = summary_path_for(tmp_path / "run.parquet")
    assert sp == tmp_path / "run.summary.json"
    write_summary(sp, {"a": math.nan, "b": np.float64(2.5), "c": [np.int64(3), math.inf],
                       "p": tmp_path})
    text = sp.read_text()
    assert "NaN" not in text and "Infinity" not in text
    d = json.loads(text)
    assert d == {"a": None, "b": 2.5, "c": [3, None], "p": str(tmp_path)}
    assert read_summary(sp) == d
    with pytest.raises(FileNotFoundError, match="summary file not found: .*nope.json"):
        read_summary(tmp_path / "nope.json")


# -- full disk, write errors, partial rows -------------------------------------------------

class _DiskFillsUp:
    """Stands in for ``os.write`` in servotune.hil.log: the disk takes ``room`` more bytes
    (the write that crosses the limit is a short write, as the kernel does), then every
    write fails with ENOSPC."""

    def __init__(self, room):
        self.room = room
        self.real = os.write

    def __call__(self, fd, data):
        if self.room <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = self.real(fd, bytes(data[:self.room]))
        self.room -= n
        return n


@pytest.mark.parametrize("room", [7, 4000, 4001, 12345])
def test_full_disk_csv_keeps_whole_rows_and_raises_log_write_error(tmp_path, monkeypatch,
                                                                   room):
    import servotune.hil.log as log_mod

    path = tmp_path / "run.csv"
    monkeypatch.setattr(log_mod.os, "write", _DiskFillsUp(room))
    data = _rows(2000)
    if room < 10:  # not even the header fits: nothing is left behind
        with pytest.raises(LogWriteError) as ei:
            LogWriter(path, COLS, rate_hz=1000)
        assert ei.value.errno == errno.ENOSPC and not path.exists()
        return
    w = LogWriter(path, COLS, rate_hz=1000)
    with pytest.raises(LogWriteError) as ei:
        for row in data:
            w.append(tuple(float(x) for x in row))
    err = ei.value
    assert isinstance(err, OSError) and err.errno == errno.ENOSPC and err.path == path
    assert str(err).startswith(f"log {path}: write failed (No space left on device); ")
    assert f"{w.rows_written} complete rows kept" in str(err)
    w.append((1.0, 2.0, 3.0, 4.0))  # after the fault (the safe-state row): no second error
    w.close()
    text = path.read_bytes()
    assert text.endswith(b"\n") and len(text) <= room  # cut back to a row boundary
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no partial row to drop
        back = read_log(path)
    assert back["t"].size == w.rows_written > 0 and back.notes == []
    np.testing.assert_array_equal(back["y"], data[:w.rows_written, 2])


_FSIZE = textwrap.dedent("""
    import json, resource, signal, sys, time
    from servotune.hil.log import LogWriter, LogWriteError
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG from write(), not a kill
    resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[1]), int(sys.argv[1])))
    outs = []
    for path in sys.argv[2:]:
        w = LogWriter(path, ["t", "y", "u"], rate_hz=1000)
        out = {"error": None}
        try:
            for k in range(20000):
                w.append((k * 1e-3, k * 0.001 + 1 / 3, -k / 7))
                if k % 100 == 99:  # paced per chunk like a loop, not 200 chunks in 20 ms
                    time.sleep(0.005)
            w.close()
        except LogWriteError as e:
            out = {"error": str(e), "errno": e.errno, "rows_written": w.rows_written,
                   "rows": w.rows}
            w.close()  # quiet after the reported failure
        outs.append(out)
    print(json.dumps(outs))
""")


def test_file_size_limit_in_a_real_process(tmp_path):
    # the kernel refuses the writes (RLIMIT_FSIZE -> EFBIG, short write at the limit)
    names = ["run.csv", "run.parquet"]
    limit = 30000
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    proc = subprocess.run([sys.executable, "-c", _FSIZE, str(limit)] +
                          [str(tmp_path / n) for n in names],
                          capture_output=True, text=True, timeout=60, env=env)
    assert proc.returncode == 0, proc.stderr
    for name, out in zip(names, json.loads(proc.stdout), strict=True):
        path = tmp_path / name
        assert out["errno"] == errno.EFBIG and "File too large" in out["error"]
        assert 0 < out["rows_written"] < out["rows"]
        if name.endswith(".csv"):
            assert str(path) in out["error"]
            assert path.stat().st_size <= limit and path.read_bytes().endswith(b"\n")
            back = read_log(path)
            assert back["t"].size == out["rows_written"] and back.notes == []
        else:  # the spool keeps the complete chunks, cut back to the last, and is named
            spool = tmp_path / (name + ".arrows")
            assert str(spool) in out["error"] and spool.is_file() and not path.exists()
            assert spool.stat().st_size <= limit
            with warnings.catch_warnings():
                warnings.simplefilter("error")  # no cut chunk to drop
                back = read_log(spool)
            assert back["t"].size == out["rows_written"]
        np.testing.assert_array_equal(back["t"], np.arange(back["t"].size) * 1e-3)


def _stall_disk(w, gate, fail=None):
    """The spool's writes wait for ``gate`` (a disk that stalls), then write or ``fail``."""
    real = w._write_spool

    def slow(data):
        gate.wait(10)
        if fail is not None:
            raise fail
        real(data)

    w._write_spool = slow


def test_parquet_append_never_waits_for_the_disk(tmp_path):
    pytest.importorskip("pyarrow")
    w = LogWriter(tmp_path / "p.parquet", ["t", "y"], rate_hz=1000, queue_chunks=8)
    w.flush()  # the schema is on disk
    gate = threading.Event()
    _stall_disk(w, gate)
    t0 = time.perf_counter()
    for k in range(700):  # 7 chunks handed over while the disk is stalled
        w.append((k * 1e-3, float(k)))
    took = time.perf_counter() - t0
    assert took < 1.0  # (~1 ms; the stalled disk would be 10 s)
    assert w.rows_written == 0
    gate.set()
    w.close()
    back = read_log(tmp_path / "p.parquet")
    np.testing.assert_array_equal(back["y"], np.arange(700.0))


def test_parquet_writer_too_far_behind_is_a_log_write_error(tmp_path):
    pytest.importorskip("pyarrow")
    w = LogWriter(tmp_path / "p.parquet", ["t", "y"], rate_hz=1000, queue_chunks=3)
    w.flush()
    gate = threading.Event()
    _stall_disk(w, gate)
    with pytest.raises(LogWriteError, match="3 chunks behind"):
        for k in range(1000):
            w.append((k * 1e-3, float(k)))
    # the first chunk is taken by the (stalled) thread, three more wait: the fifth is refused
    assert k in (399, 499)
    gate.set()
    w.close()  # quiet: the error was raised once


def test_parquet_write_error_in_the_thread_reaches_the_loop(tmp_path):
    pytest.importorskip("pyarrow")
    path = tmp_path / "p.parquet"
    w = LogWriter(path, ["t", "y"], rate_hz=1000)
    for k in range(250):
        w.append((k * 1e-3, float(k)))
    w.flush()  # 250 rows in the spool
    gate = threading.Event()
    gate.set()
    _stall_disk(w, gate, fail=OSError(errno.ENOSPC, "No space left on device"))
    with pytest.raises(LogWriteError) as ei:
        for k in range(250, 2000):
            w.append((k * 1e-3, float(k)))
            if k % 100 == 99:
                time.sleep(0.02)
    assert ei.value.errno == errno.ENOSPC and str(w.spool_path) in str(ei.value)
    w.close()
    assert not path.exists()  # no Parquet file claims rows it has not got
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # whole chunks only: nothing to drop
        back = read_log(w.spool_path)
    np.testing.assert_array_equal(back["y"], np.arange(250.0))


def test_parquet_conversion_failure_keeps_the_spool(tmp_path, monkeypatch):
    pq = pytest.importorskip("pyarrow.parquet")
    path = tmp_path / "p.parquet"
    w = LogWriter(path, ["t", "y"], rate_hz=1000)
    for k in range(150):
        w.append((k * 1e-3, float(k)))

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pq, "write_table", full)
    with pytest.raises(LogWriteError, match=r"cannot write the Parquet file \(No space left "
                                            r"on device\); the 150 rows are kept in .*"
                                            r"p\.parquet\.arrows"):
        w.close()
    assert not path.exists() and not (tmp_path / "p.parquet.tmp").exists()
    assert read_log(w.spool_path)["t"].size == 150


def test_read_log_drops_a_cut_last_row_with_a_note(tmp_path):
    p = tmp_path / "cut.csv"
    p.write_text("t,y\n0.0,1.0\n0.001,2.0\n0.002,3.")
    with pytest.warns(UserWarning, match="dropped an incomplete last row"):
        back = read_log(p)
    np.testing.assert_array_equal(back["y"], [1.0, 2.0])
    assert len(back.notes) == 1 and "cut.csv" in back.notes[0]
    p.write_bytes(b"\xef\xbb\xbft,y\n0.0,1.0\n")  # a BOM, as spreadsheets write
    assert read_log(p)["y"].tolist() == [1.0]


def test_garbage_spool_and_parquet_are_named(tmp_path):
    pytest.importorskip("pyarrow")
    for name in ("junk.parquet.arrows", "junk.parquet"):
        p = tmp_path / name
        p.write_bytes(b"this is not arrow data at all" * 10)
        with pytest.raises(ValueError, match=f"{p}: not a"):
            read_log(p)


def test_summary_write_failure_is_a_log_write_error_and_keeps_the_old(tmp_path):
    sp = tmp_path / "run.summary.json"
    write_summary(sp, {"a": 1})
    (tmp_path / "run.summary.json.tmp").mkdir()  # the temporary file cannot be created
    with pytest.raises(LogWriteError, match="summary .*run.summary.json: write failed"):
        write_summary(sp, {"a": 2})
    assert read_summary(sp) == {"a": 1}
