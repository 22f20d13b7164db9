"""Screenshot of the workbench during a speed profile -> docs/_static/workbench.png.

    PYTHONPATH=src python docs/_workbench_screenshot.py

Runs the virtual rig in real time at 1 kHz with the seed PID of the pneumatic thesis
(Table 5.4), starts the speed profile and a recording, opens the page in Debian's chromium
and saves the window once the profile's ramps are on screen.
"""

from __future__ import annotations

import json
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    sys.path.insert(0, str(ROOT / "tests"))
    from conftest import CHROMIUM_ARGS, chromium_path
    from playwright.sync_api import sync_playwright

    from servotune.controllers.base import save_controller
    from servotune.controllers.pid import PID
    from servotune.hil.io import open_backend
    from servotune.hil.safety import SafetyConfig
    from servotune.web.session import WorkbenchSession

    out = ROOT / "docs" / "_static" / "workbench.png"
    with tempfile.TemporaryDirectory() as td:
        d = Path(td)
        pid = PID(1.5, 4.7568, 0.00062219, dt=0.001, umin=-5, umax=5)
        save_controller(pid, d / "pid.json")
        save_controller(PID(2.5, 4.7568, 0.00062219, dt=0.001, umin=-5, umax=5),
                        d / "pid-stiffer.json")
        io = open_backend("virtual", rate_hz=1000, position=0.01, seed=0)
        s = WorkbenchSession(pid, io, reference=1.0, rate_hz=1000, session_dir=d, port=0,
                             safety=SafetyConfig(max_missed=10**6),
                             engine_kw={"handle_signals": False})
        s.start_web()
        th = threading.Thread(target=s.run, daemon=True)
        th.start()
        base, token = s.url.split("/?token=")

        def post(path, body):
            req = urllib.request.Request(base + path, data=json.dumps(body).encode(),
                                         headers={"Authorization": "Bearer " + token})
            return json.loads(urllib.request.urlopen(req, timeout=10).read())

        try:
            with tempfile.TemporaryDirectory() as prof, sync_playwright() as pw:
                ctx = pw.chromium.launch_persistent_context(
                    prof, executable_path=chromium_path(), args=CHROMIUM_ARGS,
                    headless=True, viewport={"width": 1400, "height": 900})
                page = ctx.new_page()
                page.goto(s.url)
                page.wait_for_function("window.__wb.frames > 10", timeout=30000)
                post("/api/record", {"on": True, "format": "csv"})
                time.sleep(1.0)
                post("/api/record", {"on": False})
                post("/api/record", {"on": True, "format": "csv"})
                post("/api/profile", {"name": "speed", "duration": 10})
                time.sleep(8.5)
                page.wait_for_timeout(300)
                out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(out))
                ctx.close()
        finally:
            s.channel.put(s.eng.Stop())
            th.join(10)
            s.close()
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
