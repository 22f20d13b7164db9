"""A stand-in for a workbench page open on another machine (used by bench_workbench.py).

It does on the wire what the page does: the WebSocket with the token and the page's own
Origin, JSON-decoding every frame, ``/api/state`` every 0.5 s, ``/api/files`` every 5 s and
``/api/recordings`` every 3 s (the page's intervals), and nothing else. What it costs the loop
machine is the web side's share of a page: the serving, not the drawing, which happens on the
machine with the browser.

    python bench/_ws_client.py 'http://127.0.0.1:PORT/?token=TOKEN' SECONDS

Prints one JSON line: frames received and bytes of frames.
"""

from __future__ import annotations

import asyncio
import json
import sys
import time
from urllib.parse import parse_qs, urlsplit

import aiohttp

#: the page's polling intervals (s), from static/app.js
POLLS = {"/api/state": 0.5, "/api/files": 5.0, "/api/recordings": 3.0}
#: the bucket the page asks for: a 10 s window on a 1000-pixel plot
BUCKET_S = 0.01


async def poll(session: aiohttp.ClientSession, base: str, path: str, every: float,
               token: str, end: float) -> None:
    while time.monotonic() < end:
        try:
            async with session.get(base + path, params={"token": token}) as r:
                await r.read()
        except aiohttp.ClientError:
            return
        await asyncio.sleep(every)


async def frames(session: aiohttp.ClientSession, base: str, token: str, end: float,
                 out: dict) -> None:
    url = base.replace("http://", "ws://") + "/ws"
    async with session.ws_connect(url, params={"token": token, "bucket": str(BUCKET_S)},
                                  headers={"Origin": base}) as ws:
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            try:
                msg = await ws.receive(timeout=left)
            except TimeoutError:
                return
            if msg.type != aiohttp.WSMsgType.TEXT:
                return
            f = json.loads(msg.data)
            if f.get("type") == "frame":
                out["frames"] += 1
                out["bytes"] += len(msg.data)


async def main(url: str, seconds: float) -> dict:
    parts = urlsplit(url)
    base = f"{parts.scheme}://{parts.netloc}"
    token = parse_qs(parts.query)["token"][0]
    end = time.monotonic() + seconds
    out = {"frames": 0, "bytes": 0}
    async with aiohttp.ClientSession() as session:
        await asyncio.gather(frames(session, base, token, end, out),
                             *(poll(session, base, p, dt, token, end)
                               for p, dt in POLLS.items()))
    return out


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python bench/_ws_client.py URL SECONDS")
    print(json.dumps(asyncio.run(main(sys.argv[1], float(sys.argv[2])))), flush=True)
