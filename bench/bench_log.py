"""Benchmark of the run log's per-row cost (not a test).

The log writer runs inside every logged tick, so its cost per row is loop time. Measured
side by side on the same rows (the eight columns of a one-channel run: ``t, r, y, u, v, d,
lateness_us, safe``, taken from a lockstep run of the virtual rig, so the values have the
digits a real run has):

1. ``LogWriter csv``      -- servotune's CSV writer (orjson's shortest round-trip digits,
                             Python's repr for rows it would write in another notation);
2. ``%-format csv``       -- the same file written with Python's float repr (``"%s,..." %
                             row``), in the same 100-row chunks: what the writer did before;
3. ``csv.writer``         -- the standard library's CSV module to a buffered file (also
                             repr), the peer a user would reach for;
4. ``LogWriter parquet``  -- servotune's Parquet writer (rows into a column buffer, chunks
                             serialized by a background thread).

Printed: microseconds per row, opening and closing the file included (the best of
``--repeat`` passes), the ratio against the writer, and whether files 1-3 are byte for byte
the same (the exit status is 1 when they are not).

    python bench/bench_log.py                # 100 000 rows, best of 5
"""

from __future__ import annotations

import argparse
import csv
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from _results import write_results  # noqa: E402  (bench/ is the script's directory)
from servotune.controllers.pid import PID
from servotune.hil.engine import ArrayRecorder, Engine
from servotune.hil.io.virtual import VirtualRig
from servotune.hil.log import LogWriter
from servotune.hil.safety import SafetyConfig

COLUMNS = ["t", "r", "y", "u", "v", "d", "lateness_us", "safe"]
RATE = 1000.0


def run_rows(n: int) -> list[tuple[float, ...]]:
    """The rows of an n-tick lockstep run of the virtual rig on a 0.2 Hz sine."""
    rec = ArrayRecorder(n)
    t = np.arange(n) / RATE
    r = 5.0 + np.sin(2 * np.pi * 0.2 * t)
    pid = PID(1.5, 4.7568, 0.00062219, dt=1 / RATE, umin=-5, umax=5)
    rig = VirtualRig(mode="lockstep")  # the default pneumatic rig
    safety = SafetyConfig(max_missed=10**6, frozen_time=0.0, rail_time=0.0, max_reversals=0)
    Engine(pid, rig, r, rate_hz=RATE, safety=safety, observers=[rec],
           handle_signals=False).run(ticks=n)
    a = rec.arrays()
    late = a["lateness"] * 1e6
    return [(a["t"][k].item(), a["r"][k].item(), a["y"][k].item(), a["u"][k].item(),
             a["v"][k].item(), a["d"][k].item(), late[k].item(), 0.0) for k in range(n)]


def with_log_writer(rows, path: Path) -> None:
    with LogWriter(path, COLUMNS, rate_hz=RATE) as w:
        append = w.append
        for row in rows:
            append(row)


def with_percent_format(rows, path: Path) -> None:
    line = ",".join(["%s"] * len(COLUMNS)) + "\n"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.write(fd, (",".join(COLUMNS) + "\n").encode())
        pending = []
        for row in rows:
            pending.append(line % row)
            if len(pending) >= 100:
                os.write(fd, "".join(pending).encode("ascii"))
                pending.clear()
        if pending:
            os.write(fd, "".join(pending).encode("ascii"))
    finally:
        os.close(fd)


def with_csv_module(rows, path: Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(COLUMNS)
        writerow = w.writerow
        for row in rows:
            writerow(row)


def best_us_per_row(fn, rows, path: Path, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn(rows, path)
        best = min(best, time.perf_counter() - t0)
    return best / len(rows) * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", type=Path, default=None, help="results file (default: "
                    "bench/results/bench_log.json)")
    args = ap.parse_args()
    if args.rows < 100 or args.repeat < 1:
        ap.error("--rows must be >= 100 and --repeat >= 1")
    rows = run_rows(args.rows)
    cases = [("LogWriter csv", with_log_writer, "a.csv"),
             ("%-format csv", with_percent_format, "b.csv"),
             ("csv.writer", with_csv_module, "c.csv")]
    try:
        import pyarrow  # noqa: F401  (optional: the parquet extra)
        cases.append(("LogWriter parquet", with_log_writer, "d.parquet"))
    except ImportError:
        pass
    out = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for name, fn, fname in cases:
            out.append({"writer": name, "us_per_row": best_us_per_row(fn, rows, tmp / fname,
                                                                      args.repeat)})
        same = (tmp / "a.csv").read_bytes() == (tmp / "b.csv").read_bytes() == \
            (tmp / "c.csv").read_bytes()
    base = out[0]["us_per_row"]
    print(f"{args.rows} rows of a one-channel run, best of {args.repeat}")
    print(f"{'writer':20s} {'us/row':>8s} {'x LogWriter csv':>16s}")
    for r in out:
        r["ratio"] = r["us_per_row"] / base
        print(f"{r['writer']:20s} {r['us_per_row']:8.2f} {r['ratio']:16.2f}")
    print(f"CSV files 1-3 byte for byte the same: {same}")
    for r in out:
        r["same_text"] = same if r["writer"] != "LogWriter parquet" else None
    write_results("bench_log", "Run log writer",
                  f"Cost per row of the run log, {args.rows} rows of a one-channel run "
                  f"(best of {args.repeat}), against Python's repr formatting and the csv "
                  "module on the same rows; ratio against servotune's CSV writer.",
                  out, out=args.json)
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
