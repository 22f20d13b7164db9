"""Benchmark of the frozen heap during a paced loop run (not a test).

A full (generation-2) garbage collection walks every object of the process. In a process
that has python-control, scipy and matplotlib loaded (a notebook, the test suite, the
workbench's loop process) that is about 150 000 objects and 90 ms on the two-core machine
the project is measured on: at 1 kHz, 90 deadlines. The engine therefore ticks inside
:func:`servotune.hil.clock.heap_frozen`, so a collection during the run walks only what the
run itself created.

The run: the virtual rig paced by the wall clock at 1 kHz (the engine's default clock, no
``--realtime``), a step profile, in this process after importing those libraries, with one
observer that keeps the last ``--window`` ticks as twenty small lists each (a stand-in
for what a live plot, a UI feed or the rest of a session keeps for a few seconds): objects
that outlive a young collection, so the collector promotes them and runs full collections
now and then, as it does in a long session.

Two ways, alternated ``--pairs`` times in the same process:

1. ``frozen``   -- the engine as shipped (``heap_frozen()`` around the ticks);
2. ``unfrozen`` -- the same run with ``heap_frozen`` replaced by a no-op: the engine before.

Printed per run: full collections during the ticks (counted with ``gc.callbacks``) and the
longest of them, missed deadlines, the longest gap between two executed ticks (a stall shows
there: the clock skips the deadlines it missed), lateness p99 and max; then the medians per
way and the ratio unfrozen / frozen of the longest collection.

    python bench/bench_gc.py                 # 3 pairs of 8 s runs
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import time
from collections import deque

import control  # noqa: F401  (loaded for the heap a real session has)
import matplotlib

matplotlib.use("Agg")  # a bench script is an application: it picks the backend
import matplotlib.pyplot  # noqa: E402,F401
import numpy as np  # noqa: E402
import scipy.signal  # noqa: E402,F401

from _results import write_results  # noqa: E402  (bench/ is the script's directory)
from servotune.controllers.pid import PID  # noqa: E402
from servotune.hil import engine as engine_mod  # noqa: E402
from servotune.hil.runner import run_profile  # noqa: E402
from servotune.hil.safety import SafetyConfig  # noqa: E402


class _FullCollections:
    """Counts generation-2 collections and their durations while ``armed``."""

    def __init__(self) -> None:
        self.armed = False
        self.durations: list[float] = []
        self._t0 = 0.0

    def __call__(self, phase: str, info: dict) -> None:
        if not self.armed or info["generation"] != 2:
            return
        if phase == "start":
            self._t0 = time.perf_counter()
        else:
            self.durations.append(time.perf_counter() - self._t0)


class _Window:
    """Keeps the last ``n`` ticks (survivors of young collections); arms the
    collection counter for the ticks only (set-up and tear-down are not loop time)."""

    def __init__(self, n: int, full: _FullCollections) -> None:
        self.rows: deque = deque(maxlen=n)
        self.full = full

    def on_tick(self, s) -> None:
        if s.safe:  # the safe-state row comes after the loop
            self.full.armed = False
            return
        self.full.armed = True
        # twenty small lists a tick, kept for --window ticks
        self.rows.append([[s.t, i] for i in range(20)])

    def on_stop(self, end) -> None:
        self.full.armed = False


def one_run(way: str, duration: float, window: int, full: _FullCollections) -> dict:
    """One paced run; ``way`` is "frozen" or "unfrozen"."""
    real = engine_mod.heap_frozen
    if way == "unfrozen":
        engine_mod.heap_frozen = contextlib.nullcontext
    full.durations.clear()
    try:
        res = run_profile(PID(1.5, 4.7568, 0.00062219, dt=0.001, umin=-5, umax=5), "step",
                          duration=duration, fast=False, rig="virtual",
                          safety=SafetyConfig(max_missed=10_000),
                          observers=[_Window(window, full)])
    finally:
        full.armed = False
        engine_mod.heap_frozen = real
    late_us = res.lateness * 1e6
    return {"way": way, "exit": res.exit_reason, "samples": res.samples,
            "full_collections": len(full.durations),
            "longest_collection_ms": 1e3 * max(full.durations, default=0.0),
            "misses": res.missed,
            # the longest stretch without an executed tick (skipped deadlines included)
            "longest_gap_ms": 1e3 * float(np.max(np.diff(res.t))) if res.samples > 1 else 0.0,
            "lateness_p99_us": float(np.percentile(late_us, 99)),
            "lateness_max_us": float(late_us.max())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=3, help="frozen/unfrozen pairs (default 3)")
    ap.add_argument("--duration", type=float, default=8.0, help="seconds per run (default 8)")
    ap.add_argument("--window", type=int, default=5000,
                    help="ticks the observer keeps (default 5000)")
    args = ap.parse_args()
    if args.pairs < 1 or args.duration <= 0 or args.window < 1:
        ap.error("--pairs, --duration and --window must be positive")
    t = time.perf_counter()
    gc.collect()
    heap = len(gc.get_objects())
    full_ms = 1e3 * (time.perf_counter() - t)
    print(f"heap: {heap} tracked objects; a full collection now: {full_ms:.1f} ms")
    full = _FullCollections()
    gc.callbacks.append(full)
    rows = []
    for i in range(args.pairs):
        order = ("unfrozen", "frozen") if i % 2 else ("frozen", "unfrozen")
        for way in order:
            r = one_run(way, args.duration, args.window, full)
            r["pair"] = i
            rows.append(r)
            print(f"pair {i} {way:8s}  full collections {r['full_collections']:2d} "
                  f"(longest {r['longest_collection_ms']:6.1f} ms)  misses {r['misses']:4d}  "
                  f"longest gap {r['longest_gap_ms']:6.1f} ms  "
                  f"lateness p99 {r['lateness_p99_us']:8.1f} us  "
                  f"max {r['lateness_max_us']:9.1f} us  {r['exit']}")
    med = {}
    for way in ("frozen", "unfrozen"):
        sel = [r for r in rows if r["way"] == way]
        med[way] = {k: float(np.median([r[k] for r in sel]))
                    for k in ("full_collections", "longest_collection_ms", "misses",
                              "longest_gap_ms", "lateness_p99_us", "lateness_max_us")}
        m = med[way]
        print(f"median {way:8s}  full collections {m['full_collections']:.0f} (longest "
              f"{m['longest_collection_ms']:.1f} ms)  misses {m['misses']:.0f}  longest gap "
              f"{m['longest_gap_ms']:.1f} ms  lateness max {m['lateness_max_us']:.0f} us")
    f, u = med["frozen"]["longest_collection_ms"], med["unfrozen"]["longest_collection_ms"]
    ratio = u / f if f > 0 else float("inf")
    print(f"longest full collection, unfrozen / frozen: x{ratio:.1f}")
    notes = [f"heap before the runs: {heap} tracked objects; one full collection then took "
             f"{full_ms:.1f} ms",
             f"medians: frozen {med['frozen']}, unfrozen {med['unfrozen']}",
             "each run is paced by the wall clock at 1 kHz without --realtime; the "
             "overrun limit is raised so a long stall is counted, not a fault"]
    write_results("bench_gc", "The frozen heap in a paced loop run",
                  "Full garbage collections during a 1 kHz wall-clock run in a process with "
                  "python-control, scipy and matplotlib loaded: the engine as shipped "
                  "(heap frozen for the ticks) against the same run without the freeze.",
                  rows, notes)


if __name__ == "__main__":
    main()
