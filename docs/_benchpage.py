"""The ``bench-results`` directive (in a MyST page): tables from the JSON of ``bench/``.

Each ``bench/results/<script>.json`` holds ``{"script", "command", "date", "machine",
"description", "rows": [{column: value, ...}, ...], "notes": [...]}`` (written by
``bench/_results.py``). The directive renders one section per file, so the benchmark page
is never a hand-copied log.
"""

from __future__ import annotations

import json
from pathlib import Path

from docutils import nodes
from docutils.statemachine import StringList
from sphinx.util.docutils import SphinxDirective

RESULTS = Path(__file__).resolve().parent.parent / "bench" / "results"


def _cell(value) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if value == 0:
            return "0"
        return f"{value:.4g}" if 1e-3 <= abs(value) < 1e6 else f"{value:.3e}"
    return str(value).replace("|", "/")


def results_markdown(path: Path) -> list[str]:
    """Markdown (MyST) of one results file: heading, provenance, table, notes."""
    d = json.loads(path.read_text())
    title = d.get("title") or d.get("script", path.stem)
    lines = [f"## {title}", ""]
    if d.get("description"):
        lines += [d["description"], ""]
    m = d.get("machine", {})
    prov = [f"`{d['command']}`" if d.get("command") else None,
            f"run {d['date']}" if d.get("date") else None,
            f"{m.get('cpus')} CPUs" if m.get("cpus") else None,
            f"load average {m['load']:.2f} at the start" if m.get("load") is not None else None,
            f"Python {m['python']}" if m.get("python") else None]
    lines += ["Measured by " + ", ".join(p for p in prov if p) + ".", ""]
    rows = d.get("rows", [])
    if rows:
        cols = list(dict.fromkeys(k for r in rows for k in r))
        lines += ["| " + " | ".join(c.replace("_", " ") for c in cols) + " |",
                  "|" + "|".join(" --- " for _ in cols) + "|"]
        lines += ["| " + " | ".join(_cell(r.get(c)) for c in cols) + " |" for r in rows]
        lines += [""]
    lines += [f"- {note}" for note in d.get("notes", [])]
    return lines + [""]


class BenchResults(SphinxDirective):
    """Render every ``bench/results/*.json`` as a section with a table."""

    has_content = False

    def run(self):
        files = sorted(RESULTS.glob("*.json"))
        for f in files:
            self.env.note_dependency(str(f))
        lines = []
        for f in files:
            lines += results_markdown(f)
        if not files:
            lines = ["No results yet: run the scripts in `bench/`.", ""]
        node = nodes.section()
        node.document = self.state.document
        self.state.nested_parse(StringList(lines, source=str(RESULTS)), self.content_offset,
                                node, match_titles=True)
        return node.children


def setup(app):
    app.add_directive("bench-results", BenchResults)
    return {"parallel_read_safe": True}
