"""Write a benchmark's results as ``bench/results/<script>.json`` for the manual.

Every bench script calls :func:`write_results` once at the end with its table (a list of
flat dicts, one per printed row); the manual's benchmark page renders these files
(``docs/_benchpage.py``), so it never holds hand-copied logs. Commit a results file when it
is refreshed, one per script.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def _plain(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if hasattr(v, "item"):  # numpy scalar
        return _plain(v.item())
    return v


def write_results(script: str, title: str, description: str, rows: list[dict],
                  notes: list[str] | None = None, argv: list[str] | None = None,
                  out: Path | None = None) -> Path:
    """Write the results file of one bench run; returns its path.

    ``script`` is the file name without ``.py``; ``argv`` the options of the run (default:
    ``sys.argv[1:]``), recorded as the command that reproduces it.
    """
    argv = sys.argv[1:] if argv is None else argv
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    data = {
        "script": script, "title": title, "description": description,
        "command": " ".join(["python", f"bench/{script}.py", *argv]),
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": {"cpus": os.cpu_count(), "load": load, "python": platform.python_version(),
                    "platform": f"{platform.machine()}, {platform.system()}"},
        "rows": [{k: _plain(v) for k, v in r.items()} for r in rows],
        "notes": list(notes or []),
    }
    path = out or RESULTS / f"{script}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1) + "\n")
    root = RESULTS.parent.parent
    print(f"wrote {path.relative_to(root) if path.is_relative_to(root) else path}")
    return path
