"""Benchmark of the HIL loop at 1 kHz against the UDP rig server (not a test).

Three loops in the same run, same controller (the pneumatic thesis' Table 5.4 PID), same
UDP rig server process on loopback, same logging, same duration:

1. ``sleep``   -- the plain ``time.sleep`` loop a user would write (sleep to each deadline,
                  no spin), through the same runner (``spin=0``);
2. ``hybrid``  -- servotune's scheduler: sleep, then spin the last 200-500 us (the margin
                  adapts to the measured sleep overshoot, ``Ticker``);
3. ``realtime``-- hybrid plus ``--realtime`` (SCHED_FIFO, pinned CPU, GC off).

Printed per loop: lateness p50 / p99 / max, deadline misses, work per tick (read +
controller + write + log) median / p99, resident memory at the start and end of the loop
(sampled once per second), and the link: samples lost on the way, reads that repeated the
previous sample ("held"), and ticks without a measurement ("no y": the backend raised
LinkLost, the runner held the command and logged y = nan).
Goals: lateness p99 <= 200 us without --realtime and <= 50 us with it, misses <=
0.5 %, work per tick <= 100 us median, memory flat. Safety thresholds are relaxed (overruns
and link losses counted, not stopping) so a loaded machine is measured rather than stopped.

The UDP link runs in push mode (the server sends each tick's sample, the loop never waits
for it) unless ``--mode request`` asks for the READ round trip per tick.

    python bench/bench_hil.py                 # 3 x 60 s
    python bench/bench_hil.py --mode request  # the same with one READ round trip per tick
    python bench/bench_hil.py --duration 600 --only realtime   # the 10-minute memory run
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time

import numpy as np

from _results import write_results  # noqa: E402  (bench/ is the script's directory)
from servotune.controllers.pid import PID
from servotune.hil.io import open_backend
from servotune.hil.io.base import LinkLost
from servotune.hil.rig.client import RigClient
from servotune.hil.runner import run
from servotune.hil.safety import SafetyConfig

RATE = 1000.0
PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * PAGE / 2**20


def other_realtime_processes() -> list[str]:
    """Other SCHED_FIFO/SCHED_RR processes: they share the CPU budget and skew the figures."""
    found = []
    for d in os.listdir("/proc"):
        if not d.isdigit() or int(d) == os.getpid():
            continue
        try:
            with open(f"/proc/{d}/stat") as fh:
                stat = fh.read()
            with open(f"/proc/{d}/cmdline", "rb") as fh:
                cmd = fh.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if int(fields[38]) in (1, 2) and cmd:  # field 41 of stat: policy (1 FIFO, 2 RR)
            found.append(f"{d} {cmd[:80]}")
    return found


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(port: int, realtime: bool) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "servotune.hil.rig.server", "--port", str(port), "--seed", "0"]
    if realtime:
        cmd.append("--realtime")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    with RigClient("127.0.0.1", port, timeout=0.2) as c:
        while True:
            try:
                c.read()
                return proc
            except LinkLost:
                if time.time() > deadline or proc.poll() is not None:
                    proc.kill()
                    raise SystemExit(f"rig server did not start: {proc.stderr.read()}") from None


def one_loop(name: str, port: int, duration: float, log_dir: str, mode: str,
             spin: float, spin_max: float | None, dodge: bool) -> dict:
    with RigClient("127.0.0.1", port, timeout=0.05) as c:
        c.reset()  # every loop starts from the same rest state
    n = int(round(duration * RATE)) + 1
    t = np.arange(n) / RATE
    r = 5.0 + 1.0 * np.sin(2 * np.pi * 0.2 * t)  # keeps the valve working, inside the stroke
    pid = PID(1.5, 4.7568, 0.00062219, dt=1 / RATE, umin=-5, umax=5)
    # the backend exactly as `hil run --rig udp://...` builds it (timeouts from the rate)
    io = open_backend(f"udp://127.0.0.1:{port}?mode={mode}", rate_hz=RATE)
    mem: list[tuple[float, float]] = []
    safety = SafetyConfig(max_missed=10**6, link_lost_periods=10**6, frozen_time=0.0)
    res = run(pid, io, r, rate_hz=RATE, safety=safety,
              log=os.path.join(log_dir, f"bench_{name}.csv"),
              spin=0.0 if name == "sleep" else spin,
              spin_max=None if name == "sleep" else spin_max, dodge=dodge,
              realtime_mode=name == "realtime",
              status=lambda *a: mem.append((a[0], rss_mb())), status_every=1.0)
    s = res.stats()
    link = io.stats
    return {
        "loop": name, "samples": res.samples, "exit": res.exit_reason,
        "lat_p50": s["lateness_us"]["p50"], "lat_p99": s["lateness_us"]["p99"],
        "lat_max": s["lateness_us"]["max"], "misses": res.missed,
        "miss_pct": 100 * s["miss_fraction"], "work_p50": s["work_us"]["p50"],
        "work_p99": s["work_us"]["p99"], "io_p50": s["io_us"]["p50"],
        "compute_p50": s["compute_us"]["p50"], "compute_p99": s["compute_us"]["p99"],
        "rss_start": mem[0][1] if mem else float("nan"),
        "rss_end": mem[-1][1] if mem else float("nan"),
        "rss_max": max(m for _, m in mem) if mem else float("nan"),
        "udp_lost": link.lost, "udp_held": link.held, "rtt_mean_us": 1e6 * link.rtt_mean,
        "udp_superseded": link.superseded, "mode": mode,
        "link_lost_ticks": int(np.isnan(res.y).sum()),
        "phase_shifts": int(res.info.get("phase_shifts", 0)),
        "realtime": res.realtime.to_dict(),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per loop")
    ap.add_argument("--only", choices=("sleep", "hybrid", "realtime"), action="append",
                    help="run only these loops (repeatable)")
    ap.add_argument("--server-realtime", action="store_true",
                    help="also run the rig server with --realtime")
    ap.add_argument("--mode", choices=("push", "request"), default="push",
                    help="UDP link mode (default push)")
    ap.add_argument("--spin", type=float, default=200.0,
                    help="smallest spin margin before each deadline of the hybrid/realtime "
                         "loops, us (200)")
    ap.add_argument("--spin-max", type=float, default=None,
                    help="largest (adaptive) spin margin, us (default half a period; "
                         "= --spin for a fixed margin)")
    ap.add_argument("--dodge", action="store_true",
                    help="let the Ticker shift its grid off a periodic disturbance")
    ap.add_argument("--log-dir", default="/tmp", help="where the bench logs go")
    ap.add_argument("--json", help="also write the rows as JSON")
    args = ap.parse_args()
    loops = args.only or ["sleep", "hybrid", "realtime"]
    port = free_port()
    server = start_server(port, args.server_realtime)
    rows = []
    try:
        for name in loops:
            print(f"-- {name}: {args.duration:g} s at {RATE:g} Hz ...", flush=True)
            others = [p for p in other_realtime_processes() if "servotune.hil.rig.server" not in p]
            rows.append(one_loop(name, port, args.duration, args.log_dir, args.mode,
                                 1e-6 * args.spin,
                                 None if args.spin_max is None else 1e-6 * args.spin_max,
                                 args.dodge))
            others += [p for p in other_realtime_processes()
                       if "servotune.hil.rig.server" not in p and p not in others]
            rows[-1]["other_rt"] = others
            for p in others:
                print(f"   note: another real-time process was running: {p}")
    finally:
        server.terminate()
        server.wait(timeout=10)
    print(f"\nHIL loop at {RATE:g} Hz against the UDP rig server ({args.mode} mode), "
          f"{args.duration:g} s each, spin {args.spin:g}-"
          f"{0.5e6 / RATE if args.spin_max is None else args.spin_max:g} us, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
    hdr = (f"{'loop':9s} {'lat p50':>8s} {'lat p99':>8s} {'lat max':>9s} {'misses':>8s} "
           f"{'miss %':>7s} {'work p50':>9s} {'work p99':>9s} {'RSS start':>10s} "
           f"{'RSS end':>8s} {'udp lost':>9s} {'held':>6s} {'no y':>5s} {'I/O p50':>8s} "
           f"{'ctl+log p50':>11s}")
    print(hdr)
    print(f"{'':9s} {'us':>8s} {'us':>8s} {'us':>9s} {'':>8s} {'':>7s} {'us':>9s} {'us':>9s} "
          f"{'MB':>10s} {'MB':>8s} {'':>9s} {'':>6s} {'':>5s} {'us':>8s} {'us':>11s}")
    for row in rows:
        print(f"{row['loop']:9s} {row['lat_p50']:8.1f} {row['lat_p99']:8.1f} "
              f"{row['lat_max']:9.1f} {row['misses']:8d} {row['miss_pct']:7.3f} "
              f"{row['work_p50']:9.1f} {row['work_p99']:9.1f} {row['rss_start']:10.1f} "
              f"{row['rss_end']:8.1f} {row['udp_lost']:9d} {row['udp_held']:6d} "
              f"{row['link_lost_ticks']:5d} "
              f"{row['io_p50']:8.1f} {row['compute_p50']:11.1f}")
    by = {r["loop"]: r for r in rows}
    if "sleep" in by:
        for name in ("hybrid", "realtime"):
            if name in by and by[name]["lat_p99"] > 0:
                print(f"lateness p99, sleep loop / {name}: "
                      f"{by['sleep']['lat_p99'] / by[name]['lat_p99']:.1f}x")
    for row in rows:
        if row["phase_shifts"]:
            print(f"{row['loop']}: grid shifted by half a period {row['phase_shifts']} time(s) "
                  "off a periodic disturbance")
    for row in rows:
        if row["realtime"]["warnings"]:
            print(f"{row['loop']}: {'; '.join(row['realtime']['warnings'])}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    # the manual's table: the flat figures of each loop
    flat = [{k: v for k, v in r.items() if not isinstance(v, dict | list)} for r in rows]
    write_results("bench_hil", "HIL loop at 1 kHz against the UDP rig server",
                  f"Loops of {args.duration:g} s each, the same controller and UDP rig server "
                  f"on loopback ({args.mode} mode): a plain sleep loop, servotune's hybrid "
                  "sleep-and-spin scheduler, and the hybrid with real-time scheduling. "
                  "Lateness and work per tick in microseconds.", flat)
    return 0


if __name__ == "__main__":
    sys.exit(main())
