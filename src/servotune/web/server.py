"""The workbench's web process: aiohttp serving the page, the JSON API and the frame stream.

It runs in its own process (:func:`serve`, started by :mod:`servotune.web.session`), so
nothing it does -- JSON, WebSocket writes, a slow page -- takes the loop's interpreter
lock. It talks to the loop process over a socket pair (requests out, replies in, one JSON
object per line) and reads the tick rows from the shared-memory ring
(:mod:`servotune.web.ring`) at ``frame_hz``.

Every request needs the session token (``?token=`` or ``Authorization: Bearer``), the
WebSocket also an ``Origin`` equal to the page's own; bodies are capped at 64 KB. The
commands' contents are checked in the loop process (:mod:`servotune.web.validate`), which
knows the running controller and limits; a refused command is a 400 with a one-line
``error`` and changes nothing.
"""

from __future__ import annotations

import asyncio
import hmac
import importlib.resources
import itertools
import json
import os
import socket
import sys
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from servotune.web.frames import CHANNELS, FrameBuilder
from servotune.web.ring import RingInfo, RingReader
from servotune.web.validate import MAX_BODY

__all__ = ["make_app", "serve", "COMMANDS"]

#: POST /api/<name> commands forwarded to the loop
COMMANDS = ("gains", "setpoint", "profile", "stop", "estop", "reset", "record", "controller")
#: replies slower than this are a 504 (the loop process is gone or stuck)
REPLY_TIMEOUT = 5.0
#: niceness of the web process: below the loop's priority when both want a core
WEB_NICE = 5
#: requests per second and burst per client address (the page needs about five a second)
RATE_PER_S, RATE_BURST = 50.0, 200.0
#: requests with a wrong or missing token per second and burst per address
FAILED_PER_S, FAILED_BURST = 5.0, 50.0
#: client addresses remembered by the rate limits
MAX_PEERS = 1024
#: frames per client waiting to be sent; a slow page loses the oldest
CLIENT_QUEUE = 8

_STATIC = {"app.js": "application/javascript", "app.css": "text/css",
           "index.html": "text/html"}
_UPLOT = {"uPlot.iife.js": "application/javascript", "uPlot.min.css": "text/css"}


def _asset(package: str, name: str) -> bytes:
    return importlib.resources.files(package).joinpath(name).read_bytes()


def _load_assets() -> dict[str, tuple[bytes, str]]:
    """Page files from servotune.web.static, uPlot from the uplot-python wheel (no CDN)."""
    assets = {name: (_asset("servotune.web.static", name), ctype)
              for name, ctype in _STATIC.items()}
    assets.update({name: (_asset("uplot.static", name), ctype)
                   for name, ctype in _UPLOT.items()})
    return assets


class _Bucket:
    """Token bucket: ``rate`` per second, at most ``burst`` at once."""

    __slots__ = ("rate", "burst", "tokens", "t")

    def __init__(self, rate: float, burst: float, now: float) -> None:
        self.rate, self.burst, self.tokens, self.t = rate, burst, burst, now

    def take(self, now: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class RateLimits:
    """Per-client request budgets: every request, and (stricter) requests with a wrong token.

    Written here rather than taken from a package: aiohttp has no limiter of its own, and
    two token buckets per address are a few lines. At most ``MAX_PEERS`` addresses are
    remembered (the least recently seen go first), so a flood of addresses cannot grow it.
    """

    def __init__(self, clock: Any = time.monotonic) -> None:
        self.clock = clock
        self._all: OrderedDict[str, _Bucket] = OrderedDict()
        self._failed: OrderedDict[str, _Bucket] = OrderedDict()

    def _take(self, table: OrderedDict, peer: str, rate: float, burst: float) -> bool:
        now = self.clock()
        b = table.get(peer)
        if b is None:
            if len(table) >= MAX_PEERS:
                table.popitem(last=False)
            b = table[peer] = _Bucket(rate, burst, now)
        else:
            table.move_to_end(peer)
        return b.take(now)

    def allow(self, peer: str) -> bool:
        """One more request from ``peer``: within its budget?"""
        return self._take(self._all, peer, RATE_PER_S, RATE_BURST)

    def allow_failure(self, peer: str) -> bool:
        """One more refused token from ``peer``: within its (small) budget?"""
        return self._take(self._failed, peer, FAILED_PER_S, FAILED_BURST)


def _too_many(message: str) -> web.Response:
    r = _error(429, f"too many requests: {message}; slow down")
    r.headers["Retry-After"] = "1"
    return r


def _error(status: int, message: str) -> web.Response:
    return web.json_response({"ok": False, "error": message}, status=status,
                             headers={"Cache-Control": "no-store"})


class LoopLink:
    """Request/reply to the loop process over its socket (one JSON object per line)."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer
        self._ids = itertools.count(1)
        self._waiting: dict[int, asyncio.Future] = {}
        self.closed = asyncio.Event()

    async def read_replies(self) -> str:
        """Resolve waiting requests until the loop process hangs up; returns why it ended."""
        why = "the loop process hung up"
        try:
            while True:
                line = await self.reader.readline()
                if not line:
                    break
                try:
                    msg = json.loads(line)
                    rid, status, payload = msg.get("id"), int(msg["status"]), msg.get("payload")
                except (ValueError, KeyError, TypeError, AttributeError):
                    continue  # one unreadable reply is that request's timeout, no more
                fut = self._waiting.pop(rid, None)
                if fut is not None and not fut.done():
                    fut.set_result((status, payload))
        except (ConnectionError, ValueError) as e:
            why = f"the loop process's socket failed ({type(e).__name__}: {e})"
        self.closed.set()
        return why

    async def ask(self, kind: str, body: Any = None) -> tuple[int, Any]:
        if self.closed.is_set():
            return 503, "the loop process is gone"
        rid = next(self._ids)
        fut = asyncio.get_running_loop().create_future()
        self._waiting[rid] = fut
        try:
            self.writer.write(json.dumps({"id": rid, "kind": kind, "body": body,
                                          "received": time.time()}).encode()
                              + b"\n")
            await self.writer.drain()
            return await asyncio.wait_for(fut, REPLY_TIMEOUT)
        except TimeoutError:
            return 504, "the loop did not answer in time"
        except (ConnectionError, RuntimeError):
            return 503, "the loop process is gone"
        finally:
            self._waiting.pop(rid, None)


def _token_of(request: web.Request) -> str:
    auth = request.headers.get("Authorization", "")
    if auth.startswith("Bearer "):
        return auth[len("Bearer "):].strip()
    return request.query.get("token", "")


def _same_origin(request: web.Request) -> bool:
    origin = request.headers.get("Origin")
    return origin is not None and origin == f"{request.scheme}://{request.host}"


class Broadcaster:
    """Reads the ring at ``frame_hz`` and hands each page its own decimated frames."""

    def __init__(self, reader: RingReader | None, frame_hz: float) -> None:
        self.reader = reader
        self.period = 1.0 / frame_hz
        self.clients: dict[web.WebSocketResponse, tuple[FrameBuilder, asyncio.Queue]] = {}
        self.frames_sent = 0

    def add(self, ws: web.WebSocketResponse, bucket: int) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue(maxsize=CLIENT_QUEUE)
        self.clients[ws] = (FrameBuilder(bucket), q)
        return q

    def remove(self, ws: web.WebSocketResponse) -> None:
        self.clients.pop(ws, None)

    async def run(self) -> None:
        lost_seen = 0
        while True:
            await asyncio.sleep(self.period)
            if self.reader is None:
                continue
            rows = self.reader.take()
            lost, lost_seen = self.reader.lost - lost_seen, self.reader.lost
            if not self.clients or (rows.shape[0] == 0 and not lost):
                continue
            for builder, q in list(self.clients.values()):
                frame = builder.push(rows, lost)
                if frame is None:
                    continue
                text = json.dumps(frame, separators=(",", ":"))
                if q.full():  # a slow page: drop its oldest frame, never wait
                    q.get_nowait()
                q.put_nowait(text)


def make_app(config: dict[str, Any], link: LoopLink | Any,
             reader: RingReader | None) -> web.Application:
    """The aiohttp application (routes, token and origin checks, frame broadcaster).

    Parameters
    ----------
    config : dict
        ``token``, ``mode`` ("workbench" or "scope"), ``rate_hz``, ``session_dir`` (str or
        None), ``frame_hz``, ``title``.
    link : LoopLink
        Request/reply to the loop process (``await link.ask(kind, body)``).
    reader : RingReader or None
        The tick rows.
    """
    token = config["token"]
    assets = _load_assets()
    session_dir = Path(config["session_dir"]).resolve() if config.get("session_dir") else None
    rate = float(config["rate_hz"])
    bc = Broadcaster(reader, float(config.get("frame_hz", 25.0)))

    limits = RateLimits()

    @web.middleware
    async def require_token(request: web.Request, handler):
        peer = request.remote or "?"
        if not limits.allow(peer):
            return _too_many(f"more than {RATE_PER_S:g} requests a second from {peer}")
        if not hmac.compare_digest(_token_of(request).encode(), token.encode()):
            if not limits.allow_failure(peer):
                return _too_many(f"more than {FAILED_PER_S:g} refused tokens a second from "
                                 f"{peer}")
            return _error(401, "missing or wrong token: open the address printed at start-up")
        if request.method == "POST" and "Origin" in request.headers and \
                not _same_origin(request):
            return _error(403, "cross-origin request refused")
        resp = await handler(request)
        resp.headers.setdefault("Cache-Control", "no-store")
        return resp

    async def index(request: web.Request) -> web.Response:
        html = assets["index.html"][0].decode().replace("{{TOKEN}}", token)
        html = html.replace("{{TITLE}}", config.get("title", "servotune workbench"))
        return web.Response(text=html, content_type="text/html")

    async def static(request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in assets or name == "index.html":
            return _error(404, f"no such file: {name}")
        body, ctype = assets[name]
        return web.Response(body=body, content_type=ctype)

    async def state(request: web.Request) -> web.Response:
        status, payload = await link.ask("state")
        if status != 200:
            return _error(status, str(payload))
        payload["frames_sent"] = bc.frames_sent
        payload["pages"] = len(bc.clients)
        return web.json_response(payload)

    async def command(request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in COMMANDS:
            return _error(404, f"no such command: {name}")
        if request.content_length is not None and request.content_length > MAX_BODY:
            return _error(400, f"request body over {MAX_BODY // 1024} KB")
        try:
            raw = await request.content.read(MAX_BODY + 1)
        except Exception as e:  # a client that hung up mid-body
            return _error(400, f"could not read the request body ({type(e).__name__})")
        if len(raw) > MAX_BODY:
            return _error(400, f"request body over {MAX_BODY // 1024} KB")
        body: Any = None
        if raw.strip():
            try:
                body = json.loads(raw)
            except (ValueError, UnicodeDecodeError) as e:
                return _error(400, f"body is not JSON ({str(e).splitlines()[0]})")
        status, payload = await link.ask(name, body)
        if status != 200:
            return _error(status, str(payload))
        return web.json_response({"ok": True, **(payload or {})})

    async def recordings(request: web.Request) -> web.Response:
        return web.json_response({"recordings": list_recordings(session_dir)})

    async def files(request: web.Request) -> web.Response:
        if session_dir is None:
            return web.json_response({"controllers": [], "references": []})
        names = sorted(p.name for p in session_dir.iterdir() if p.is_file())
        return web.json_response({
            "controllers": [n for n in names if n.lower().endswith(".json")
                            and not n.endswith(".summary.json")],
            "references": [n for n in names if n.lower().endswith(".csv")
                           and not n.startswith("rec-")]})

    async def download(request: web.Request) -> web.StreamResponse:
        name = request.match_info["name"]
        known = {r["log"] for r in list_recordings(session_dir)} | \
            {r["summary"] for r in list_recordings(session_dir)}
        if session_dir is None or name not in known:
            return _error(404, f"no such recording: {name}")
        return web.FileResponse(session_dir / name, headers={
            "Content-Disposition": f'attachment; filename="{name}"'})

    async def ws_handler(request: web.Request) -> web.StreamResponse:
        if not _same_origin(request):
            return _error(403, "WebSocket from another origin refused")
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=4096)
        await ws.prepare(request)
        q = bc.add(ws, _bucket_arg(request.query.get("bucket"), rate))
        await ws.send_str(json.dumps({"type": "hello", "rate_hz": rate,
                                      "channels": list(CHANNELS),
                                      "mode": config.get("mode", "workbench")}))
        sender = asyncio.create_task(_send_frames(ws, q, bc))
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    _client_message(msg.data, bc.clients.get(ws), rate)
                elif msg.type == WSMsgType.ERROR:
                    break
        finally:
            bc.remove(ws)
            sender.cancel()
        return ws

    app = web.Application(client_max_size=MAX_BODY + 1024,
                          middlewares=[require_token])
    app.router.add_get("/", index)
    app.router.add_get("/static/{name}", static)
    app.router.add_get("/api/state", state)
    app.router.add_post("/api/{name}", command)
    app.router.add_get("/api/recordings", recordings)
    app.router.add_get("/api/files", files)
    app.router.add_get("/recordings/{name}", download)
    app.router.add_get("/ws", ws_handler)

    async def start_background(app: web.Application):
        task = asyncio.create_task(bc.run())
        yield
        task.cancel()

    app.cleanup_ctx.append(start_background)
    app["broadcaster"] = bc
    return app


def _bucket_arg(value: Any, rate: float) -> int:
    """Ticks per bucket from the page's seconds per pixel column (clamped to 1..50 ms)."""
    try:
        seconds = float(value)
    except (TypeError, ValueError):
        seconds = 0.01
    if not seconds > 0:
        seconds = 0.01
    return int(max(1, min(round(seconds * rate), round(0.05 * rate))))


def _client_message(data: str, client: Any, rate: float) -> None:
    """``{"bucket": seconds}`` from the page when its window or width changes."""
    if client is None:
        return
    try:
        msg = json.loads(data)
    except ValueError:
        return
    if isinstance(msg, dict) and "bucket" in msg:
        client[0].set_bucket(_bucket_arg(msg["bucket"], rate))


async def _send_frames(ws: web.WebSocketResponse, q: asyncio.Queue, bc: Broadcaster) -> None:
    try:
        while not ws.closed:
            text = await q.get()
            await ws.send_str(text)
            bc.frames_sent += 1
    except (ConnectionError, RuntimeError):
        pass


def list_recordings(session_dir: Path | None) -> list[dict[str, Any]]:
    """Recordings of a session directory, newest first, from their summary JSONs."""
    if session_dir is None or not session_dir.is_dir():
        return []
    out = []
    for p in session_dir.glob("rec-*.summary.json"):
        try:
            s = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if not isinstance(s, dict) or not s.get("recording"):
            continue
        log = Path(str(s.get("log", ""))).name
        if not (session_dir / log).is_file():
            continue
        out.append({"log": log, "summary": p.name, "format": s.get("format"),
                    "samples": s.get("samples"), "duration_s": s.get("duration_s"),
                    "started": s.get("started"), "controller": s.get("controller"),
                    "tracking": s.get("tracking")})
    out.sort(key=lambda r: r["log"], reverse=True)
    return out


def serve(fd: int) -> int:
    """Entry point of the web process: read the config from the socket ``fd``, serve.

    The loop process (:class:`servotune.web.session.WorkbenchSession`) starts
    ``python -m servotune.web.server --fd N`` with one end of a socket pair. The first line
    on it is the config (:func:`make_app`'s, plus ``host``, ``port`` and ``ring``); this
    process answers ``{"ready": port}`` or ``{"error": message}``, then carries API
    requests and replies. When the loop process hangs up, this process exits.
    """
    sock = socket.socket(fileno=fd)

    async def main() -> int:
        reader, writer = await asyncio.open_connection(sock=sock, limit=1 << 20)
        config = json.loads(await reader.readline())
        ring = config.get("ring")
        rdr = RingReader(RingInfo(**ring)) if ring else None
        if rdr is not None:
            # the loop process owns (and removes) the segment; without this, this
            # process's resource tracker would remove it when this process exits
            from multiprocessing import resource_tracker

            resource_tracker.unregister(rdr._shm._name, "shared_memory")
        link = LoopLink(reader, writer)
        app = make_app(config, link, rdr)
        runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await runner.setup()
        site = web.TCPSite(runner, config["host"], int(config["port"]))
        try:
            await site.start()
        except OSError as e:
            writer.write(json.dumps({"error": f"--port: cannot listen on {config['host']}:"
                                              f"{config['port']} ({e.strerror or e})"}).encode()
                         + b"\n")
            await writer.drain()
            await runner.cleanup()
            return 2
        port = site._server.sockets[0].getsockname()[1]
        writer.write(json.dumps({"ready": port}).encode() + b"\n")
        await writer.drain()
        why = await link.read_replies()  # until the loop process hangs up
        await runner.cleanup()
        # the loop process stops this process with SIGTERM before hanging up, so getting
        # here means the loop side went away on its own: say so
        print(f"servotune web: stopping: {why}", file=sys.stderr, flush=True)
        return 0

    return asyncio.run(main())


if __name__ == "__main__":
    import argparse
    import faulthandler
    import signal

    faulthandler.enable()  # a crash of this process leaves its reason on stderr
    try:  # the page waits, the loop must not: the scheduler favours the loop process
        os.nice(WEB_NICE)
    except OSError:
        pass
    # the loop process owns Ctrl-C and stops this process itself
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    ap = argparse.ArgumentParser(prog="python -m servotune.web.server")
    ap.add_argument("--fd", type=int, required=True)
    sys.exit(serve(ap.parse_args().fd))
