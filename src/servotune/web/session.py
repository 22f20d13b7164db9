"""The loop side of the workbench: observers, the command bridge and the web process.

:class:`WorkbenchSession` puts three things around one :class:`~servotune.hil.engine.Engine`:

- a :class:`~servotune.web.ring.Publisher` observer writing every tick into the shared-memory
  ring the web process reads (bounded, drop-oldest, never blocks);
- a :class:`Recorder` observer that writes a log (CSV or Parquet) while a recording is on,
  with the pneumatic thesis' Table 5.7 statistics as running sums (no re-reading of a file);
- a bridge thread that takes the web process's requests from its socket, checks them
  (:mod:`servotune.web.validate`), turns valid ones into engine commands
  (``CommandChannel.put``, applied at a tick boundary) and answers. It blocks only on the
  socket, outside the tick's path.

The web process (``python -m servotune.web.server``) is a fresh interpreter with its own
lock, so the page's traffic costs the loop nothing but the ring stores; it talks to the
bridge over a socket pair (JSON lines). If it dies, the loop goes on (a warning says so);
Ctrl-C stops the loop as in ``hil run`` (safe state, logs flushed), then the web process.
"""

from __future__ import annotations

import datetime as _dt
import importlib
import inspect
import json
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from servotune.controllers.base import load_controller
from servotune.hil.log import LogWriter, read_log, summary_path_for, write_summary
from servotune.hil.runner import profile_reference
from servotune.hil.safety import SafetyConfig
from servotune.web import require_web
from servotune.web import validate as V
from servotune.web.ring import (
    _K,
    _LATE,
    _MODE,
    _R,
    _T,
    _U,
    _WALL,
    _Y,
    MODE_NAMES,
    Publisher,
    SampleRing,
)

__all__ = ["LivePage", "WorkbenchSession", "Recorder", "LOCAL_HOSTS"]

#: hosts that keep the page on this machine (anything else gets a warning)
LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
#: commands `hil run --scope` accepts (the run's profile and log are fixed)
SCOPE_COMMANDS = ("gains", "estop", "reset")
#: seconds the bridge waits for a command to be applied at a tick
APPLY_TIMEOUT = 2.0
#: web process restarts allowed within a minute before the page is given up
MAX_RESTARTS = 3
#: the interpreter's thread switch interval while a page is open (s)
SWITCH_INTERVAL = 0.0005


class _Running:
    """Running min, max, mean and std of the finite values (Table 5.7 columns), O(1) a tick."""

    __slots__ = ("n", "lo", "hi", "shift", "s1", "s2")

    def __init__(self) -> None:
        self.n = 0
        self.lo = math.inf
        self.hi = -math.inf
        self.shift = 0.0
        self.s1 = 0.0
        self.s2 = 0.0

    def add(self, x: float) -> None:
        if x != x or x in (math.inf, -math.inf):
            return
        if self.n == 0:
            self.shift = x  # shifted sums: no cancellation for values far from zero
        self.n += 1
        if x < self.lo:
            self.lo = x
        if x > self.hi:
            self.hi = x
        d = x - self.shift
        self.s1 += d
        self.s2 += d * d

    def stats(self) -> dict[str, float]:
        if self.n == 0:
            return {"min": math.nan, "max": math.nan, "mean": math.nan, "std": math.nan}
        m = self.s1 / self.n
        var = max(self.s2 / self.n - m * m, 0.0)
        return {"min": self.lo, "max": self.hi, "mean": self.shift + m,
                "std": math.sqrt(var)}


class Recorder:
    """Engine observer: while a recording is on, one log row per tick, plus running stats.

    The log file is opened and closed outside the tick (by :meth:`start` / :meth:`stop`,
    called from the bridge thread); the tick only appends. Columns as ``hil run``'s log
    (``t, r, y, u, v, d, lateness_us``, the extra channels ``y1, ...``, ``safe``: 1 on the
    final safe-state row), then ``estop`` (1 while the E-stop is latched).

    Parameters
    ----------
    session_dir : Path
    rate_hz : float
    """

    def __init__(self, session_dir: Path, rate_hz: float) -> None:
        self.dir = Path(session_dir)
        self.rate_hz = rate_hz
        self.extra = 0
        self._w: Any = None
        self._closing = False
        self._handed = threading.Event()
        self._meta: dict[str, Any] = {}
        self._lock = threading.Lock()  # start/stop from the bridge vs. on_stop at the end

    @property
    def current(self) -> str | None:
        w = self._w
        return w.path.name if w is not None else None

    def on_start(self, info: Any) -> None:
        self.extra = max(0, len(getattr(info, "channels", None) or ("y",)) - 1)

    def on_tick(self, s: Any) -> None:
        w = self._w
        if w is None:
            return
        if self._closing:  # hand the writer back to the bridge thread, which closes it
            self._w = None
            self._handed.set()
            return
        row = (s.t, s.r, s.y, s.u, s.v, s.d, s.lateness * 1e6)
        if self.extra:
            ex = tuple(s.extra[:self.extra])
            row += ex + (math.nan,) * (self.extra - len(ex))
        w.append(row + (1.0 if s.safe else 0.0, 1.0 if s.mode == "estop" else 0.0))
        m = self._meta
        m["n"] += 1
        if s.safe:  # the final safe-state write: a row of the log, not of the statistics
            return
        if m["n"] == 1:
            m["t0"] = s.t
        m["t1"] = s.t
        m["y"].add(s.y)
        e = s.r - s.y
        m["e"].add(abs(e))
        if e == e:
            m["se2"] += e * e
            m["ne"] += 1

    def on_stop(self, end: Any) -> None:
        with self._lock:
            w, self._w = self._w, None
            if w is not None:
                self._finish(w)

    def start(self, fmt: str, controller: dict) -> str:
        """Open a new log ``rec-<time>.<fmt>`` in the session directory; returns its name."""
        with self._lock:
            if self._w is not None:
                raise ValueError(f"already recording {self._w.path.name}")
            stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
            name = f"rec-{stamp}.{fmt}"
            n = 1
            while (self.dir / name).exists():
                n += 1
                name = f"rec-{stamp}-{n}.{fmt}"
            # hil run's log columns, plus the E-stop latch
            cols = ["t", "r", "y", "u", "v", "d", "lateness_us",
                    *(f"y{j}" for j in range(1, self.extra + 1)), "safe", "estop"]
            w = LogWriter(self.dir / name, cols, rate_hz=self.rate_hz, fmt=fmt)
            self._meta = {"n": 0, "t0": math.nan, "t1": math.nan, "y": _Running(),
                          "e": _Running(), "se2": 0.0, "ne": 0, "fmt": fmt,
                          "controller": controller,
                          "started": _dt.datetime.now().isoformat(timespec="seconds")}
            self._closing = False
            self._handed.clear()
            self._w = w
            return name

    def stop(self, loop_running: bool) -> str:
        """Stop the recording: the tick hands the writer back, then it is closed here."""
        with self._lock:
            w = self._w
            if w is None:
                raise ValueError("not recording")
            self._closing = True
            if not (loop_running and self._handed.wait(1.0)):
                self._w = None  # the loop is not ticking: nobody else touches the writer
            self._finish(w)
            return w.path.name

    def _finish(self, w: Any) -> None:
        path = w.close()
        m = self._meta
        n = m.get("n", 0)
        write_summary(summary_path_for(path), {
            "recording": True, "log": path.name, "format": m.get("fmt"), "samples": n,
            "rate_hz": self.rate_hz, "t_start": m.get("t0"), "t_end": m.get("t1"),
            "duration_s": (m["t1"] - m["t0"]) if n else 0.0, "started": m.get("started"),
            "controller": m.get("controller"),
            "tracking": {"y": m["y"].stats(), "abs_e": m["e"].stats(),
                         "rms_e": math.sqrt(m["se2"] / m["ne"]) if m.get("ne") else math.nan},
        })


class LivePage:
    """The live page of one run, loop side: ring, recorder, command bridge, web process.

    Hand :attr:`observers` and :attr:`channel` to the engine; :meth:`start_web` starts the
    web process and the bridge. Nothing here runs in the tick except the observers'
    ``on_tick`` (a ring store; a log row while recording).

    Parameters
    ----------
    controller : Controller
        The running controller (its gains are shown and checked; replaced on a swap).
    rate_hz : float
    backend : IOBackend, optional
        For its ``safe_volts`` and link figures.
    safety : SafetyConfig, optional
        Its soft limits bound the set-points and profiles.
    mode : {"workbench", "scope"}
        ``"scope"`` (``hil run --scope``) accepts only gains, E-stop and reset.
    session_dir : path, optional
        Controller files, reference CSVs and recordings (workbench); ``events.jsonl``.
    host, port : str, int
        Where the web process listens (port 0: any free port).
    engine_module : module, optional
        Where CommandChannel and the commands come from (default
        :mod:`servotune.hil.engine`; tests pass a stand-in).
    frame_hz : float
        Frames per second to each page (20-50; 25 by default: each frame costs the
        browser a redraw, on the machine that runs the loop when the page is local).
    title : str, optional
    """

    def __init__(self, controller: Any, *, rate_hz: float, backend: Any = None,
                 safety: Any = None, mode: str = "workbench",
                 session_dir: str | Path | None = None, host: str = "127.0.0.1",
                 port: int = 8765, engine_module: Any = None, frame_hz: float = 25.0,
                 title: str | None = None) -> None:
        if mode not in ("workbench", "scope"):
            raise ValueError(f"mode: expected 'workbench' or 'scope', got {mode!r}")
        if not 20 <= frame_hz <= 50:
            raise ValueError(f"frame_hz: expected 20 to 50, got {frame_hz!r}")
        self.eng = engine_module or importlib.import_module("servotune.hil.engine")
        self.controller = controller
        self.backend = backend
        self.rate_hz = float(rate_hz)
        self.safety = safety or SafetyConfig()
        self.mode = mode
        self.session_dir = Path(session_dir).resolve() if session_dir is not None else None
        self.host, self.port = host, int(port)
        self.token = secrets.token_urlsafe(24)
        self.frame_hz = frame_hz
        self.title = title or ("servotune workbench" if mode == "workbench"
                               else "servotune hil run")
        self.ring = SampleRing()
        self.publisher = Publisher(self.ring, velocity=self._derived_velocity)
        self.channel = self.eng.CommandChannel()
        self.recorder = Recorder(self.session_dir, self.rate_hz) \
            if self.session_dir is not None and mode == "workbench" else None
        self.url: str | None = None
        self.proc: Any = None
        self._bridge: threading.Thread | None = None
        self._stop = threading.Event()
        self._events = (self.session_dir / "events.jsonl") if self.session_dir else None
        self._sock = None

    def _derived_velocity(self) -> float:
        """A cascade's derived velocity (cm/s) for the scope; nan for other controllers."""
        v = getattr(self.controller, "v_state", None)
        return float(v) if isinstance(v, float) else math.nan

    @property
    def observers(self) -> list:
        """The engine observers of the page (publisher, and the recorder in a workbench)."""
        return [self.publisher] + ([self.recorder] if self.recorder else [])

    @property
    def _running(self) -> bool:
        return self.publisher.started and self.publisher.end is None

    # -- web process -----------------------------------------------------------------
    def start_web(self, timeout: float = 30.0) -> str:
        """Start the web process and the bridge; returns the page's address (with token)."""
        if self.host not in LOCAL_HOSTS:
            warnings.warn(f"--host {self.host}: the page is reachable from other machines; "
                          f"anyone with the address (token) can drive the rig", stacklevel=2)
        self._send_lock = threading.Lock()
        self._spawn_web(timeout)
        shown = f"[{self.host}]" if ":" in self.host else self.host
        self.url = f"http://{shown}:{self.port}/?token={self.token}"
        # a command waits for the interpreter lock while the tick thread runs; at the
        # default 5 ms switch interval that wait is several periods on a busy machine, at
        # 0.5 ms it is under one (restored when the page closes)
        self._switch = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch, SWITCH_INTERVAL))
        self._bridge = threading.Thread(target=self._serve_requests, name="workbench-bridge",
                                        daemon=True)
        self._bridge.start()
        return self.url

    def _spawn_web(self, timeout: float) -> None:
        """Start ``python -m servotune.web.server`` on a new socket pair; wait until ready."""
        ours, theirs = socket.socketpair()
        ring = self.ring.info
        config = {"token": self.token, "mode": self.mode, "rate_hz": self.rate_hz,
                  "session_dir": str(self.session_dir) if self.session_dir else None,
                  "frame_hz": self.frame_hz, "title": self.title, "host": self.host,
                  "port": self.port, "ring": {"name": ring.name, "capacity": ring.capacity,
                                              "ncols": ring.ncols}}
        env = dict(os.environ)
        # the child imports this very servotune (a source checkout on sys.path included)
        src = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join([src] + [p for p in
                                                     env.get("PYTHONPATH", "").split(os.pathsep)
                                                     if p])
        # its own session: Ctrl-C in the terminal reaches the loop only, which then stops
        # the web process itself
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "servotune.web.server", "--fd", str(theirs.fileno())],
            pass_fds=(theirs.fileno(),), env=env, start_new_session=True,
            stdin=subprocess.DEVNULL)
        theirs.close()
        self._sock = ours
        self._rfile = ours.makefile("rb")
        ours.sendall(json.dumps(config).encode() + b"\n")
        ours.settimeout(timeout)
        try:
            line = self._rfile.readline()
        except (TimeoutError, OSError):
            line = b""
        ours.settimeout(None)
        msg = json.loads(line) if line.strip() else {}
        if "ready" not in msg:
            self.close_web()
            if "error" in msg:
                raise ValueError(msg["error"])
            raise RuntimeError(f"the web process did not start within {timeout:g} s")
        self.port = int(msg["ready"])  # a restart listens on the same port, same token
        # the bridge learns of an exit from its socket's EOF; that EOF never comes while
        # some other process still holds the web side of the socket, so a watcher waits
        # on the process itself and closes the bridge's read side when it ends
        threading.Thread(target=self._watch_web, args=(self.proc, ours), daemon=True,
                         name="workbench-web-watch").start()

    def _watch_web(self, proc: Any, sock: socket.socket) -> None:
        proc.wait()
        if not self._stop.is_set() and self._sock is sock:
            try:
                sock.shutdown(socket.SHUT_RD)  # the bridge's readline returns b""
            except OSError:
                pass

    def _restart_web(self) -> bool:
        """After the web process died: start another (same address), at most a few times."""
        now = time.monotonic()
        self._restarts = [t for t in getattr(self, "_restarts", []) if now - t < 60.0]
        if len(self._restarts) >= MAX_RESTARTS or self._stop.is_set():
            return False
        self._restarts.append(now)
        old_sock, old_rfile = self._sock, self._rfile
        try:
            self._spawn_web(30.0)
        except (OSError, ValueError, RuntimeError) as e:
            print(f"servotune: warning: could not restart the web process ({e})",
                  file=sys.stderr, flush=True)
            return False
        finally:
            old_rfile.close()
            old_sock.close()
        print("servotune: the web process is back at the same address", file=sys.stderr,
              flush=True)
        return True

    def close_web(self) -> None:
        """Stop the web process (by its own handle), then the bridge; free the socket."""
        self._stop.set()
        p = self.proc
        if p is not None and p.poll() is None:
            p.terminate()
            try:
                p.wait(3.0)
            except Exception:
                p.kill()
                p.wait(2.0)
        sock = getattr(self, "_sock", None)
        if sock is not None:
            try:
                sock.shutdown(2)
            except OSError:
                pass
        if self._bridge is not None:
            self._bridge.join(2.0)
            sys.setswitchinterval(self._switch)
        if sock is not None:
            self._rfile.close()
            sock.close()
            self._sock = None

    def close(self) -> None:
        self.close_web()
        self.ring.close()

    # -- bridge ----------------------------------------------------------------------
    def _serve_requests(self) -> None:
        """Bridge thread: one request line in, one reply line out; restarts a dead web side."""
        while not self._stop.is_set():
            try:
                line = self._rfile.readline()
            except (OSError, ValueError):
                line = b""
            if not line:
                if self._stop.is_set():
                    break
                code = self.proc.wait() if self.proc is not None else None
                print(f"servotune: warning: the web process {_exit_text(code)}; the loop "
                      f"goes on, Ctrl-C stops it", file=sys.stderr, flush=True)
                if self._restart_web():
                    continue
                break
            req: Any = {}
            try:
                req = json.loads(line)
                status, payload = self.handle(req["kind"], req.get("body"),
                                              received=req.get("received"))
            except Exception as e:  # a bug here must not take the bridge down
                req = req if isinstance(req, dict) else {}
                status, payload = 500, f"{type(e).__name__}: {e}"
            reply = json.dumps({"id": req.get("id"), "status": status, "payload": payload},
                               default=str).encode() + b"\n"
            try:
                with self._send_lock:
                    self._sock.sendall(reply)
            except OSError:
                pass  # the web side went away: the next readline says so

    def state(self) -> dict[str, Any]:
        """``GET /api/state``, from the newest ring rows (no call into the engine)."""
        ring, pub = self.ring, self.publisher
        n = ring.written
        out: dict[str, Any] = {"t": None, "r": None, "y": None, "u": None, "ticks": 0,
                               "missed": 0, "lateness_p99_us": None}
        mode = "starting"
        if n:
            row = ring.rows[(n - 1) % ring.capacity].copy()
            m = min(n, int(self.rate_hz), ring.capacity)
            last = ring.rows[np.arange(n - m, n) % ring.capacity]
            ticks = int(row[_K]) + 1
            out.update(t=float(row[_T]), r=float(row[_R]), y=float(row[_Y]),
                       u=float(row[_U]), ticks=ticks,
                       missed=max(0, ticks - (n - (1 if pub.end is not None else 0))),
                       lateness_p99_us=float(np.percentile(last[:, _LATE], 99)) * 1e6)
            mode = MODE_NAMES.get(int(row[_MODE]), "run")
            if mode == "run":
                mode = "hold" if self.mode == "workbench" else "run"
        end = pub.end
        fault = getattr(end, "fault", None) if end is not None else None
        if fault is not None:
            mode = "fault"
        elif end is not None:
            mode = "stopped"
        cfg = self.safety
        out.update({
            "mode": mode, "fault": str(fault) if fault is not None else None,
            "exit_reason": getattr(end, "exit_reason", None) if end is not None else None,
            "controller": _controller_dict(self.controller),
            "editable_gains": list(editable_gains(self.controller)),
            "recording": self.recorder.current if self.recorder else None,
            "session": self.mode, "rate_hz": self.rate_hz,
            "limits": {"y_min": cfg.y_min, "y_max": cfg.y_max, "v_min": cfg.v_min,
                       "v_max": cfg.v_max},
            "safe_volts": float(getattr(self.backend, "safe_volts", None) or
                                getattr(pub.info, "safe_volts", None) or 5.0),
            "link": _link_text(self.backend), "running": self._running,
        })
        return _finite(out)

    def handle(self, kind: str, body: Any, received: float | None = None
               ) -> tuple[int, Any]:
        """One API request -> ``(HTTP status, payload)``; 400 with the reason when refused.

        ``received`` is the web server's wall-clock time of the request's arrival; the
        events log records it as the newest tick written before then (``arrived_tick``).
        """
        if kind == "state":
            return 200, self.state()
        if self.mode == "scope" and kind not in SCOPE_COMMANDS:
            return 400, (f"/api/{kind} is not available in `hil run --scope` (its profile and "
                         f"log are fixed): use `servotune workbench`")
        # the tick of arrival is looked up in the ring's history after the hand-over: the
        # command reaches the engine first (this thread shares the interpreter lock with the
        # tick, so every bit of work before the put can cost the command a period)
        now = self._tick_now() if received is None else None

        def arrival() -> int | None:
            return self._tick_at(received) if received is not None else now

        try:
            if kind == "record":
                return 200, self._record(body)
            cmd = self._command(kind, body)
        except (ValueError, TypeError, OSError, KeyError) as e:
            reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            self._log_event(kind, body, arrival(), None, reason)
            return 400, reason
        if not self.publisher.started or self.publisher.end is not None:
            return 409, "the loop is not running"
        queued = self._tick_now()  # one row read
        self.channel.put(cmd)
        applied = cmd.wait(APPLY_TIMEOUT)
        arrived = arrival()
        if not applied:
            self._log_event(kind, body, arrived, None, "not applied in time", queued)
            return 504, f"the loop did not apply the command within {APPLY_TIMEOUT:g} s"
        if cmd.error:
            self._log_event(kind, body, arrived, cmd.applied_at, cmd.error, queued)
            return 400, str(cmd.error).splitlines()[0]
        if kind == "controller":
            self.controller = cmd.controller
        self._log_event(kind, body, arrived, cmd.applied_at, None, queued)
        return 200, {"arrived_tick": arrived, "queued_tick": queued,
                     "applied_at": cmd.applied_at}

    def _tick_now(self) -> int | None:
        """Index of the newest executed tick (the arrival time of a command)."""
        n = self.ring.written
        return int(self.ring.rows[(n - 1) % self.ring.capacity][_K]) if n else None

    def _tick_at(self, wall: float) -> int | None:
        """The newest tick written at or before wall-clock time ``wall`` (from the ring).

        A walk back from the newest row: the time asked for is a few periods old, so this
        reads a handful of rows (at most four seconds of them) and copies none.
        """
        ring = self.ring
        n = ring.written
        if n == 0:
            return None
        rows, cap = ring.rows, ring.capacity
        j = n - 1
        stop = max(0, n - min(n, cap, 4 * int(self.rate_hz)))
        while j > stop and rows[j % cap, _WALL] > wall:
            j -= 1
        return int(rows[j % cap, _K])

    def _executed_between(self, a: int | None, b: int | None) -> int | None:
        """Ticks executed after tick ``a`` and before tick ``b`` (missed ones do not count)."""
        if a is None or b is None:
            return None
        ring = self.ring
        n = ring.written
        m = min(n, ring.capacity, 4 * int(self.rate_hz))
        k = ring.rows[np.arange(n - m, n) % ring.capacity][:, _K]
        return int(np.count_nonzero((k > a) & (k < b)))

    def _command(self, kind: str, body: Any) -> Any:
        eng = self.eng
        if kind == "gains":
            d = _controller_dict(self.controller)
            gains = V.check_gains(body, d, editable_gains(self.controller))
            if d.get("type") == "cascade":  # CascadePID.set_gains(outer_kp=..., inner_ki=...)
                gains = {f"{loop}_{g}": v for loop, sub in gains.items() for g, v in sub.items()}
            return eng.SetGains(gains)
        if kind == "setpoint":
            return eng.SetPoint(V.check_setpoint(body, self.safety.y_min, self.safety.y_max))
        if kind == "profile":
            name, duration, path = V.check_profile(body, self.session_dir)
            t, r = self._profile(name, duration, path)
            return eng.StartProfile(t, r, name)
        if kind == "stop":
            return eng.Stop("stopped") if V.check_stop(body) else eng.StopProfile()
        if kind == "estop":
            V.check_fields(body, ())
            return eng.EStop()
        if kind == "reset":
            V.check_fields(body, ())
            return eng.Reset()
        if kind == "controller":
            body = V.check_fields(body, ("file",), ("file",))
            path = V.check_session_file(body["file"], self.session_dir, ".json")
            return eng.SwapController(self._load_controller(path))
        raise ValueError(f"unknown command {kind!r}")

    def _record(self, body: Any) -> dict[str, Any]:
        on, fmt = V.check_record(body)
        if self.recorder is None:
            raise ValueError("recording needs a session directory")
        if on:
            if fmt == "parquet":
                try:
                    import pyarrow  # noqa: F401  (optional: the parquet extra)
                except ImportError:
                    raise ValueError("Parquet recordings need pyarrow: pip install "
                                     "'servotune[parquet]'") from None
            name = self.recorder.start(fmt, _controller_dict(self.controller))
            self._log_event("record", body, self._tick_now(), None, None)
            return {"recording": name}
        name = self.recorder.stop(self._running)
        self._log_event("record", body, self._tick_now(), None, None)
        return {"recorded": name}

    def _profile(self, name: str, duration: float | None, path: Path | None
                 ) -> tuple[np.ndarray, np.ndarray]:
        period = 1.0 / self.rate_hz
        if path is None:
            t, r = profile_reference(name, float(duration), period)
        else:
            t, r = _reference_csv(path, duration)
        lo, hi = self.safety.y_min, self.safety.y_max
        if (lo is not None and float(np.min(r)) < lo) or \
                (hi is not None and float(np.max(r)) > hi):
            raise ValueError(f"profile {name}: reference {float(np.min(r)):g} .. "
                             f"{float(np.max(r)):g} leaves the soft limits [{lo:g}, {hi:g}]")
        return np.asarray(t, dtype=float), np.asarray(r, dtype=float)

    def _load_controller(self, path: Path) -> Any:
        c = load_controller(path)
        dt = getattr(c, "dt", None)
        if dt is None or abs(float(dt) * self.rate_hz - 1.0) > 1e-9:
            raise ValueError(f"{path.name}: dt = {dt} s but the loop runs at "
                             f"{self.rate_hz:g} Hz (dt = {1 / self.rate_hz:g} s)")
        if getattr(c, "n_outputs", 1) != 1:
            raise ValueError(f"{path.name}: {c.n_outputs} outputs; the rig has one valve")
        d = _controller_dict(c)
        loops = [d] if d.get("type") == "pid" else \
            [d["outer"], d["inner"]] if d.get("type") == "cascade" else []
        for loop in loops:
            for g in ("kp", "ki", "kd"):
                if loop.get(g, 0) < 0:
                    raise ValueError(f"{path.name}: {g} = {loop[g]:g}; expected >= 0 (a "
                                     f"negative gain is positive feedback on the rig)")
        return c

    def _log_event(self, kind: str, body: Any, arrived: int | None, applied: int | None,
                   error: str | None, queued: int | None = None) -> None:
        """One line of ``events.jsonl``: the command, when it arrived and was applied.

        ``arrived_tick``: the newest tick at the web server's receipt; ``queued_tick``: at
        the hand-over to the engine's command channel; ``applied_at``: the tick it took
        effect; ``*_between``: ticks executed in between (skipped deadlines not counted).
        """
        if self._events is None:
            return
        rec = {"wall": time.time(), "command": kind, "body": body, "arrived_tick": arrived,
               "queued_tick": queued, "applied_at": applied,
               "ticks_between": self._executed_between(arrived, applied),
               "ticks_between_queued": self._executed_between(queued, applied),
               "error": error}
        try:
            with open(self._events, "a", encoding="utf-8") as fh:
                fh.write(json.dumps(rec, default=str) + "\n")
        except OSError:
            pass  # the events log is a record, not a safety function


def _exit_text(code: int | None) -> str:
    """How a child process ended, for a message: ``exited (code 1)``, ``was killed by
    SIGKILL``."""
    if code is None:
        return "ended"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"was killed by {name}"
    return f"exited (code {code})"


def _reference_csv(path: Path, duration: float | None) -> tuple[np.ndarray, np.ndarray]:
    cols = read_log(path)
    if "t" not in cols or "r" not in cols:
        raise ValueError(f"{path.name}: a reference needs columns t and r")
    t, r = cols["t"], cols["r"]
    if t.size < 2 or not np.all(np.diff(t) > 0) or not np.all(np.isfinite(r)):
        raise ValueError(f"{path.name}: expected >= 2 rows, t increasing, r finite")
    t = t - t[0]
    if duration is not None:
        keep = t <= duration
        t, r = t[keep], r[keep]
        if t.size < 2:
            raise ValueError(f"{path.name}: fewer than 2 samples within {duration:g} s")
    return t, r


def editable_gains(controller: Any) -> tuple[str, ...]:
    """The gains ``controller.set_gains`` takes while running (of each loop for a cascade)."""
    inner = getattr(controller, "inner", None)
    target = inner if inner is not None else controller
    setter = getattr(target, "set_gains", None)
    if not callable(setter) or not callable(getattr(controller, "set_gains", None)):
        return ()
    try:
        params = inspect.signature(setter).parameters
    except (TypeError, ValueError):
        return ()
    if inner is not None:  # CascadePID.set_gains(outer_kp=..., inner_kd=...)
        return ("kp", "ki", "kd")
    return tuple(g for g in V.PID_GAINS if g in params)


def _controller_dict(c: Any) -> dict:
    try:
        return c.to_dict()
    except Exception:
        return {"type": type(c).__name__}


def _link_text(backend: Any) -> str | None:
    stats = getattr(backend, "stats", None)
    try:
        return stats.summary() if stats is not None and callable(stats.summary) else None
    except Exception:
        return None


def _finite(obj: Any) -> Any:
    """NaN and inf -> None, recursively (JSON has neither)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, np.generic):
        return _finite(obj.item())
    return obj


class WorkbenchSession(LivePage):
    """A :class:`LivePage` with its own open-ended engine (``servotune workbench``).

    Parameters
    ----------
    controller, backend
        The controller and the unopened backend (the engine opens and closes it).
    reference : float or None
        The reference held at the start (None: the engine holds the first measurement).
    engine_kw : dict, optional
        More Engine arguments (``clock=``, ...).
    **kw
        :class:`LivePage` arguments (``rate_hz``, ``safety``, ``session_dir``, ``port``, ...).
    """

    def __init__(self, controller: Any, backend: Any, *, reference: Any = None,
                 engine_kw: dict | None = None, observers: list | None = None,
                 **kw: Any) -> None:
        super().__init__(controller, backend=backend, **kw)
        self.engine = self.eng.Engine(controller, backend, reference=reference,
                                      safety=self.safety,
                                      observers=self.observers + list(observers or []),
                                      commands=self.channel, rate_hz=self.rate_hz,
                                      **(engine_kw or {}))

    def run(self, duration: float | None = None) -> Any:
        """Run the engine (blocking; open-ended by default); returns its result."""
        return self.engine.run(duration=duration)


def parse_scope(spec: str) -> tuple[str, int]:
    """``--scope [HOST:]PORT`` -> ``(host, port)``; host defaults to 127.0.0.1."""
    text = str(spec).strip()
    host, sep, port_s = text.rpartition(":")
    if not sep:
        host, port_s = "127.0.0.1", text
    host = host.strip("[]") or "127.0.0.1"
    try:
        port = int(port_s)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise ValueError(f"--scope: expected [HOST:]PORT with PORT 0-65535, got {spec!r}")
    return host, port


def open_scope(spec: str, controller: Any, *, rate_hz: float, backend: Any = None,
               safety: Any = None) -> LivePage:
    """The live page of a ``hil run`` (gains, E-stop and reset only), started.

    Prints ``scope: http://HOST:PORT/?token=TOKEN`` on stderr; hand ``page.observers`` and
    ``page.channel`` to the run, and ``page.close()`` afterwards.
    """
    require_web()
    host, port = parse_scope(spec)
    page = LivePage(controller, rate_hz=rate_hz, backend=backend, safety=safety,
                    mode="scope", host=host, port=port)
    try:
        url = page.start_web()
    except BaseException:
        page.close()
        raise
    print(f"scope: {url}", file=sys.stderr, flush=True)
    return page
