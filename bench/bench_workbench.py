"""Benchmark of the live workbench (not a test): what the page costs the loop, and how fast
the page and the commands are.

1. Loop timing, side by side: ``hil run`` on the virtual rig in real time at 1 kHz (speed
   profile, CSV log), without and with ``--scope`` and one chromium page open on it,
   alternating the order over ``--pairs`` pairs. Compared: lateness p99 and work per tick
   p50 (goal: within +10 %), deadline misses (goal: within +0.1 percentage points).
   ``--realtime`` repeats the pairs with ``hil run --realtime``; ``--remote`` repeats them
   with a stand-in for a page on another machine instead of chromium (``_ws_client.py``:
   the page's WebSocket and polling, no drawing), which separates what serving a page costs
   the loop machine from what a browser drawing on the same two cores costs it.
2. A ``servotune workbench`` session (subprocess) with one page open:
   - sample-to-frame latency: the page notes ``Date.now()`` at each frame against the wall
     time the loop wrote the frame's newest (and oldest) sample (goal: p95 <= 100 ms);
   - command effect: gain changes and E-stops through the API; ``events.jsonl`` has the
     tick of arrival at the web server and the tick the command was applied at (goal:
     <= 2 periods);
   - memory: resident memory of the loop and the web process and the page's JS heap
     (Chromium DevTools protocol, after a forced GC) every 10 s for ``--minutes``
     (goal: flat within +-5 %: the last minute vs. the first after a 150 s warm-up, the
     time the page's 130 s buffer of decimated data takes to fill), with a
     speed profile restarted every 12 s so the page has something to draw.
   The session ends with SIGINT (Ctrl-C) and must exit 130 with its log closed.

    python bench/bench_workbench.py                      # 3 pairs x 20 s, 5 min session
    python bench/bench_workbench.py --minutes 30         # the 30-minute memory run
    python bench/bench_workbench.py --only-timing --remote --realtime --pairs 5
Writes bench/results/bench_workbench.json.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PAGE = os.sysconf("SC_PAGE_SIZE")
PID_JSON = {"type": "pid", "kp": 1.5, "ki": 4.7568, "kd": 0.00062219, "dt": 0.001,
            "umin": -5, "umax": 5}
# overruns and link losses are counted, not stopping the run: a loaded machine is measured
SAFETY = {"max_missed": 1000000, "frozen_time": 0, "rail_time": 0, "max_reversals": 0}
#: the loop timing comparisons: result key, what is attached besides --scope
TIMINGS = (("timing", "a page"), ("timing_realtime", "a page, --realtime"),
           ("timing_remote", "a remote-page stand-in"),
           ("timing_remote_realtime", "a remote-page stand-in, --realtime"))
#: seconds before the memory figures count (the page's 130 s data buffer fills first)
WARM_S = 150.0


def env() -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src")] + [p for p in
                                       e.get("PYTHONPATH", "").split(os.pathsep) if p])
    return e


def servotune(*args: str) -> list[str]:
    return [sys.executable, "-c", "import sys; from servotune.cli import main; "
            "sys.exit(main())", *args]


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/statm") as fh:
        pages = int(fh.read().split()[1])
    if pages == 0:  # a zombie: exited, not yet reaped by its parent
        raise OSError(f"process {pid} has exited")
    return pages * PAGE / 2**20


def web_child(pid: int) -> int | None:
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
            cmd = Path(f"/proc/{d}/cmdline").read_bytes()
        except OSError:
            continue
        state, ppid = stat.rsplit(")", 1)[1].split()[:2]
        if int(ppid) == pid and state != "Z" and b"servotune.web.server" in cmd:
            return int(d)
    return None


def wait_line(proc: subprocess.Popen, pattern: str, timeout: float = 60.0) -> str:
    """Read the child's stderr until a line matches (the address line)."""
    deadline = time.monotonic() + timeout
    rx = re.compile(pattern)
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            raise RuntimeError(f"process exited before printing {pattern!r}")
        m = rx.search(line)
        if m:
            return m.group(1)
    raise RuntimeError(f"no {pattern!r} within {timeout} s")


def drain(proc: subprocess.Popen) -> list[str]:
    """Keep reading the child's stderr (a full pipe would stall it); the lines so far."""
    import threading

    lines: list[str] = []

    def run():
        for line in proc.stderr:
            lines.append(line.rstrip())

    threading.Thread(target=run, daemon=True).start()
    return lines


def pct(a, q) -> float:
    a = np.asarray(a, dtype=float)
    return float(np.percentile(a, q)) if a.size else float("nan")


# ---------------------------------------------------------------------- channel choice

def channel_cost(n: int = 100_000) -> dict:
    """Cost in the tick of publishing one sample: the shared-memory ring (the choice) vs. a
    multiprocessing queue with non-blocking puts (its feeder thread pickles and writes in
    the loop process, taking the interpreter lock from the tick)."""
    import multiprocessing as mp
    import queue

    from servotune.hil.engine import TickSample
    from servotune.web.ring import Publisher, SampleRing

    samples = [TickSample(k=k, t=k * 1e-3, r=5.0, y=5.0, u=0.1, v=5.1, d=0.0, lateness=1e-5,
                          t_read=0.0, t_update=0.0, t_write=0.0, held=False, safe=False,
                          mode="hold") for k in range(n)]
    # CPU time of this thread: on a loaded machine wall time counts the waits for a core
    clock = time.thread_time_ns
    ring = SampleRing()
    pub = Publisher(ring)
    t0 = clock()
    for s in samples:
        pub.on_tick(s)
    ring_ns = (clock() - t0) / n
    ring.close()
    q = mp.get_context("spawn").Queue(maxsize=4096)
    dropped = 0
    t0 = clock()
    for k in range(n):
        try:
            q.put_nowait((k, k * 1e-3, 5.0, 5.0, 0.1, 5.1, 1e-5, float("nan"), 1, 0,
                          time.time()))
        except queue.Full:  # nobody reads: the producer cannot drop the oldest, only this
            dropped += 1
    queue_ns = (clock() - t0) / n  # the feeder thread's pickling and writes come on top
    q.cancel_join_thread()
    q.close()
    return {"ring_ns_per_tick": ring_ns, "mp_queue_ns_per_tick": queue_ns,
            "mp_queue_dropped_newest": dropped, "n": n}


# ------------------------------------------------------------------------------- timing

def one_run(tmp: Path, tag: str, duration: float, scope: bool, browser,
            realtime: bool = False, remote: bool = False) -> dict:
    """One ``hil run``; with ``scope``, a chromium page on it, or with ``remote`` the
    stand-in for a page on another machine (``_ws_client.py``, its own process)."""
    log = tmp / f"{tag}.csv"
    args = ["hil", "run", "--rig", "virtual", "--controller", str(tmp / "pid.json"),
            "--profile", "speed", "--duration", str(duration), "--log", str(log),
            "--safety", str(tmp / "safety.json"), "--no-status"]
    if realtime:
        args.append("--realtime")
    if scope:
        args += ["--scope", "0"]
    proc = subprocess.Popen(servotune(*args), env=env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    page = client = None
    frames = 0
    try:
        if scope:
            url = wait_line(proc, r"scope: (\S+)")
            drain(proc)
            if remote:
                client = subprocess.Popen(
                    [sys.executable, str(ROOT / "bench" / "_ws_client.py"), url,
                     str(duration + 5)], env=env(), stdout=subprocess.PIPE, text=True)
            else:
                page = browser.new_page()
                page.goto(url)
        proc.wait(duration + 120)
        if page is not None:
            frames = page.evaluate("window.__wb.frames")
        if client is not None:
            out, _ = client.communicate(timeout=30)
            if client.returncode != 0:
                raise RuntimeError(f"the WebSocket client of {tag} exited "
                                   f"{client.returncode}")
            frames = json.loads(out)["frames"]
    finally:
        if page is not None:
            page.close()
        if client is not None and client.poll() is None:
            client.kill()
            client.wait()
        if proc.poll() is None:
            proc.kill()
    if proc.returncode != 0:
        raise RuntimeError(f"hil run {tag} exited {proc.returncode}")
    s = json.loads((tmp / f"{tag}.summary.json").read_text())
    return {"lateness_p99_us": s["lateness_us"]["p99"], "lateness_p50_us":
            s["lateness_us"]["p50"], "work_p50_us": s["work_us"]["p50"],
            "work_p99_us": s["work_us"]["p99"], "miss_pct": 100 * s["miss_fraction"],
            "samples": s["samples"], "frames_seen": frames}


def timing(tmp: Path, browser, pairs: int, duration: float, realtime: bool = False,
           remote: bool = False) -> dict:
    rows = {"without": [], "with": []}
    for i in range(pairs):
        order = (False, True) if i % 2 == 0 else (True, False)
        for scope in order:
            key = "with" if scope else "without"
            tag = f"t{i}-{key}{'-rt' if realtime else ''}{'-remote' if remote else ''}"
            r = one_run(tmp, tag, duration, scope, browser, realtime, remote)
            rows[key].append(r)
            print(f"  pair {i} {key:7s} scope: late p99 {r['lateness_p99_us']:7.1f} us  work "
                  f"p50 {r['work_p50_us']:6.1f} us  misses {r['miss_pct']:.3f} %"
                  + (f"  frames {r['frames_seen']}" if scope else ""), flush=True)
    med = {k: {m: float(np.median([r[m] for r in v])) for m in v[0]} for k, v in rows.items()}
    a, b = med["without"], med["with"]
    out = {"runs": rows, "median": med,
           "lateness_p99_ratio": b["lateness_p99_us"] / a["lateness_p99_us"],
           "work_p50_ratio": b["work_p50_us"] / a["work_p50_us"],
           "miss_pp_delta": b["miss_pct"] - a["miss_pct"]}
    out["pass"] = bool(out["lateness_p99_ratio"] <= 1.10 and out["work_p50_ratio"] <= 1.10
                       and out["miss_pp_delta"] <= 0.1)
    return out


# ------------------------------------------------------------------------------ session

class Api:
    def __init__(self, url: str) -> None:
        self.base, self.token = url.split("/?token=")

    def post(self, path: str, body: dict) -> dict:
        req = urllib.request.Request(self.base + path, data=json.dumps(body).encode(),
                                     headers={"Authorization": "Bearer " + self.token})
        with urllib.request.urlopen(req, timeout=10) as f:
            return json.loads(f.read())


def session(tmp: Path, browser, minutes: float) -> dict:
    sdir = tmp / "session"
    sdir.mkdir()
    (sdir / "pid.json").write_text(json.dumps(PID_JSON))
    proc = subprocess.Popen(servotune("workbench", "--rig", "virtual", "--controller",
                                      str(sdir / "pid.json"), "--dir", str(sdir), "--port",
                                      "0", "--safety", str(tmp / "safety.json")),
                            env=env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    out: dict = {}
    page = None
    try:
        url = wait_line(proc, r"workbench: (\S+)")
        stderr_lines = drain(proc)
        api = Api(url)
        web_pid = web_child(proc.pid)
        print(f"  loop process {proc.pid}, web process {web_pid}", flush=True)
        page = browser.new_page()
        page.goto(url)
        cdp = page.context.new_cdp_session(page)
        page.wait_for_function("window.__wb.frames > 20", timeout=30000)
        api.post("/api/record", {"on": True, "format": "csv"})
        # commands: gain changes and E-stop / reset pairs, arrival -> applied ticks
        for i in range(20):
            api.post("/api/gains", {"kp": 1.5 if i % 2 else 1.6})
            time.sleep(0.05)
        for _ in range(5):
            api.post("/api/estop", {})
            time.sleep(0.1)
            api.post("/api/reset", {})
            time.sleep(0.2)
        api.post("/api/record", {"on": False})
        ev = [json.loads(x) for x in (sdir / "events.jsonl").read_text().splitlines()]
        ok = [e for e in ev if e["error"] is None and e["applied_at"] is not None]
        out["command_effect_periods"] = {}
        for k in ("gains", "estop"):
            mine = [e for e in ok if e["command"] == k]
            v = [e["applied_at"] - e["arrived_tick"] for e in mine]
            out["command_effect_periods"][k] = {
                "n": len(v), "max": int(max(v)), "p95": pct(v, 95), "values": v,
                # the parts: web server -> engine channel, channel -> effect (periods), and
                # the ticks the loop executed between arrival and effect
                "to_channel": [e["queued_tick"] - e["arrived_tick"] for e in mine],
                "channel_to_effect": [e["applied_at"] - e["queued_tick"] for e in mine],
                "executed_ticks_between": [e["ticks_between"] for e in mine]}
        # latency and memory while a speed profile plays again and again
        page.evaluate("window.__wb.latencies = []; window.__wb.latOldest = []")
        samples = []
        restarts: list[dict] = []
        t0 = time.monotonic()
        next_profile = 0.0
        while time.monotonic() - t0 < minutes * 60:
            el = time.monotonic() - t0
            if el >= next_profile:
                api.post("/api/profile", {"name": "speed", "duration": 10})
                next_profile += 12.0
            if not samples or el - samples[-1]["t"] >= 10:
                cdp.send("HeapProfiler.collectGarbage")
                heap = cdp.send("Runtime.getHeapUsage")["usedSize"] / 2**20
                try:
                    web_mb = rss_mb(web_pid)
                except OSError:  # gone (the workbench starts another at the same address)
                    web_pid = None
                    for _ in range(60):  # up to 30 s: a restart imports aiohttp afresh
                        time.sleep(0.5)
                        web_pid = web_child(proc.pid)
                        if web_pid is not None:
                            break
                    restarts.append({"t": el, "stderr": stderr_lines[-5:]})
                    print(f"  the web process was replaced at {el:.0f} s: "
                          f"{stderr_lines[-5:]}", flush=True)
                    if web_pid is None:
                        raise RuntimeError(f"the web process is gone after {el:.0f} s and not "
                                           f"back; stderr: {stderr_lines[-20:]}") from None
                    web_mb = rss_mb(web_pid)
                samples.append({"t": el, "loop_mb": rss_mb(proc.pid), "web_mb": web_mb,
                                "js_heap_mb": heap, "web_pid": web_pid})
                print(f"  {el:6.0f} s  loop {samples[-1]['loop_mb']:6.1f} MB  web "
                      f"{samples[-1]['web_mb']:6.1f} MB  JS heap {heap:6.2f} MB", flush=True)
            time.sleep(1.0)
        lat = page.evaluate("window.__wb.latencies")
        lat_old = page.evaluate("window.__wb.latOldest")
        out["latency_ms"] = {"newest_sample": {"p50": 1e3 * pct(lat, 50),
                                               "p95": 1e3 * pct(lat, 95),
                                               "max": 1e3 * float(np.max(lat))},
                             "oldest_sample": {"p50": 1e3 * pct(lat_old, 50),
                                               "p95": 1e3 * pct(lat_old, 95),
                                               "max": 1e3 * float(np.max(lat_old))},
                             "frames": len(lat)}
        # the page keeps 130 s of decimated data (for its largest window): its heap fills
        # for that long, then must stay flat
        warm = [s for s in samples if s["t"] >= WARM_S] or samples

        def drift(key):
            pts = warm
            if key == "web_mb":  # over the last web process (a restarted one starts afresh)
                pts = [s for s in warm if s["web_pid"] == warm[-1]["web_pid"]]
            m = max(1, min(6, len(pts) // 3))
            a = np.mean([s[key] for s in pts[:m]])
            b = np.mean([s[key] for s in pts[-m:]])
            return 100 * (b - a) / a

        out["web_restarts"] = restarts
        out["memory"] = {"minutes": minutes, "samples": samples,
                         "drift_pct": {k: float(drift(k)) for k in
                                       ("loop_mb", "web_mb", "js_heap_mb")}}
        st = json.loads(urllib.request.urlopen(urllib.request.Request(
            api.base + "/api/state", headers={"Authorization": "Bearer " + api.token}),
            timeout=10).read())
        out["loop_state"] = {k: st[k] for k in ("ticks", "missed", "lateness_p99_us")}
    finally:
        if page is not None:
            page.close()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    out["ctrl_c_exit_code"] = proc.returncode
    out["ctrl_c_output"] = proc.stdout.read().strip()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--realtime", action="store_true",
                    help="also the loop timing pairs with hil run --realtime (SCHED_FIFO)")
    ap.add_argument("--remote", action="store_true",
                    help="also the loop timing pairs with a stand-in for a page on another "
                    "machine (a WebSocket client process doing the page's traffic)")
    ap.add_argument("--only-timing", action="store_true",
                    help="only the loop timing pairs (no workbench session)")
    ap.add_argument("--skip-timing", action="store_true",
                    help="only the workbench session (latency, commands, memory)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "bench_workbench.json"))
    args = ap.parse_args()
    if args.only_timing and args.skip_timing:
        ap.error("--only-timing and --skip-timing leave nothing to run")
    sys.path.insert(0, str(ROOT / "tests"))
    from playwright.sync_api import sync_playwright

    from conftest import CHROMIUM_ARGS, chromium_path  # the test suite's chromium setup

    result: dict = {"machine": {"cpus": os.cpu_count(), "load_avg_start": os.getloadavg()}}
    result["channel"] = channel_cost()
    c = result["channel"]
    print(f"publishing a sample (CPU time in the tick's thread): shared-memory ring "
          f"{c['ring_ns_per_tick']:.0f} ns/tick, multiprocessing queue "
          f"{c['mp_queue_ns_per_tick']:.0f} ns/tick plus its feeder thread, and it drops the "
          f"newest samples when full ({c['mp_queue_dropped_newest']} of {c['n']} here)")
    with tempfile.TemporaryDirectory(prefix="bench-workbench-") as td, sync_playwright() as pw:
        tmp = Path(td)
        (tmp / "pid.json").write_text(json.dumps(PID_JSON))
        (tmp / "safety.json").write_text(json.dumps(SAFETY))
        browser = pw.chromium.launch_persistent_context(
            str(tmp / "profile"), executable_path=chromium_path(), args=CHROMIUM_ARGS,
            headless=True)
        try:
            if not args.skip_timing:
                for key, what in TIMINGS:
                    if ("realtime" in key and not args.realtime) or \
                            ("remote" in key and not args.remote):
                        continue
                    print(f"loop timing, {what}: {args.pairs} pairs x {args.duration:g} s "
                          f"(virtual rig, 1 kHz)")
                    result[key] = timing(tmp, browser, args.pairs, args.duration,
                                         realtime="realtime" in key, remote="remote" in key)
                    t = result[key]
                    print(f"  median: late p99 x{t['lateness_p99_ratio']:.3f}, work p50 "
                          f"x{t['work_p50_ratio']:.3f}, misses {t['miss_pp_delta']:+.3f} pp "
                          f"-> {'PASS' if t['pass'] else 'FAIL'}")
            if not args.only_timing:
                print(f"workbench session, {args.minutes:g} min with one page open")
                result["session"] = session(tmp, browser, args.minutes)
        finally:
            browser.close()
    if not args.only_timing:
        print_session(result["session"], args.minutes)
    result["machine"]["load_avg_end"] = os.getloadavg()
    # the manual's benchmark page reads bench/_results.py's format: figures as rows; the
    # raw runs and samples stay in the same file
    result.update(summary_fields(result, args))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


def print_session(s: dict, minutes: float) -> None:
    """The session's figures, as printed at the end of the run."""
    lat = s["latency_ms"]
    print(f"  sample -> page latency p95 {lat['newest_sample']['p95']:.1f} ms (newest sample "
          f"of a frame), {lat['oldest_sample']['p95']:.1f} ms (oldest); goal <= 100 ms")
    for k, v in s["command_effect_periods"].items():
        print(f"  {k}: applied {v['max']} periods after arrival at most (p95 {v['p95']:.1f}, "
              f"n {v['n']}); goal <= 2; of which web -> channel max "
              f"{max(v['to_channel'])}, channel -> effect max {max(v['channel_to_effect'])}; "
              f"ticks executed in between max {max(v['executed_ticks_between'])}")
    d = s["memory"]["drift_pct"]
    print(f"  memory drift over {minutes:g} min: loop {d['loop_mb']:+.2f} %, web "
          f"{d['web_mb']:+.2f} %, JS heap {d['js_heap_mb']:+.2f} %; goal +-5 %")
    print(f"  Ctrl-C: exit {s['ctrl_c_exit_code']} ({s['ctrl_c_output'].splitlines()[-1:]})")


def summary_fields(result: dict, args) -> dict:
    """``script``, ``title``, ``command``, ``date``, ``rows``, ``notes`` for the manual."""
    import datetime as _dt

    la = result["machine"]["load_avg_start"][0]
    rows = []
    for key, what in TIMINGS:
        t = result.get(key)
        label = f"loop with vs without {what}"
        if t:
            a, b = t["median"]["without"], t["median"]["with"]
            rows += [
                {"figure": f"{label}: lateness p99, us", "value": f"{a['lateness_p99_us']:.1f}"
                 f" / {b['lateness_p99_us']:.1f}", "goal": "+10 %", "met": t[
                     "lateness_p99_ratio"] <= 1.1},
                {"figure": f"{label}: work per tick p50, us", "value": f"{a['work_p50_us']:.1f}"
                 f" / {b['work_p50_us']:.1f}", "goal": "+10 %", "met": t["work_p50_ratio"] <= 1.1},
                {"figure": f"{label}: deadline misses, %", "value": f"{a['miss_pct']:.3f} / "
                 f"{b['miss_pct']:.3f}", "goal": "+0.1 pp", "met": t["miss_pp_delta"] <= 0.1}]
    s = result.get("session")
    if s is not None:  # not with --only-timing
        rows += session_rows(s)
    return {"script": "bench_workbench", "title": "Live workbench",
            "description": __doc__.split("\n\n")[0].replace("\n", " "),
            "command": " ".join(["python", "bench/bench_workbench.py", *sys.argv[1:]]),
            "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
            "rows": rows, "notes": ["values are 'without / with' a page where two are given",
                                    f"load average {la:.2f} at the start"]}


def session_rows(s: dict) -> list[dict]:
    """The manual's rows of a workbench session: latency, command effect, memory drift."""
    rows = []
    lat = s["latency_ms"]["newest_sample"]["p95"]
    rows.append({"figure": "sample -> page latency p95, ms", "value": round(lat, 1),
                 "goal": "<= 100", "met": lat <= 100})
    for k, v in s["command_effect_periods"].items():
        rows.append({"figure": f"{k} from the API: periods from arrival to effect (max)",
                     "value": v["max"], "goal": "<= 2", "met": v["max"] <= 2})
    for k, name in (("loop_mb", "loop process RSS"), ("web_mb", "web process RSS"),
                    ("js_heap_mb", "page JS heap")):
        d = s["memory"]["drift_pct"][k]
        rows.append({"figure": f"{name} drift over {s['memory']['minutes']:g} min, %",
                     "value": round(d, 2), "goal": "+-5", "met": abs(d) <= 5})
    return rows


if __name__ == "__main__":
    sys.exit(main())
