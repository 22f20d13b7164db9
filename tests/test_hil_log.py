"""Streaming logs: CSV and Parquet round trips, crash loss <= one chunk, summary JSON."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from servotune.hil.log import (
    LogWriter,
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
    import os, sys
    from servotune.hil.log import LogWriter
    w = LogWriter(sys.argv[1], ["t", "y"], rate_hz=1000)
    for k in range(int(sys.argv[2])):
        w.append((k * 1e-3, float(k)))
    os._exit(9)  # the process dies: no close, no atexit, no buffer flush
""")


@pytest.mark.parametrize("name,readable", [("c.csv", "c.csv"),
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
