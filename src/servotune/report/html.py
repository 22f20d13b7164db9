"""The self-contained HTML report of ``servotune reproduce``.

:func:`build_report` turns the studies' result dicts into ``DIR/index.html``: one section
per study with its stage log, the "published vs this run" table, the studies' tables and
every figure embedded as a base64 PNG, so the page opens from disk or as an e-mail
attachment without a server or the PNG files next to it.

A study dict (the contract of ``servotune.studies.<name>.run``) may hold:

- ``"title"`` (str) and ``"summary"`` (str, a paragraph), ``"notes"`` (list of str);
- ``"status"``: ``"ok"``, ``"partial"`` (some stage failed), ``"failed"`` or
  ``"unavailable"``; ``"error"`` (str) for the last two;
- ``"stages"``: ``[{"name", "status", "seconds", "message"}]``, status ``"ok"``, ``"warning"``
  (completed with a caveat in ``message``), ``"failed"`` or ``"skipped"``;
- ``"published_vs_run"``: ``[{"quantity", "published", "this_run", "note"}]``;
- ``"tables"``: ``[{"title", "columns", "rows", "note"?}]``;
- ``"figures"``: ``[{"file", "caption"}]`` with ``file`` relative to the output directory.

Every other key is data for ``results.json`` and is not rendered.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["build_report", "render_report", "format_value"]

_STATUS_CLASS = {"ok": "ok", "warning": "warn", "partial": "warn", "failed": "bad",
                 "unavailable": "warn",
                 "skipped": "warn"}

_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{border-bottom:2px solid #444}h2{border-bottom:1px solid #bbb;margin-top:2.2em}
table{border-collapse:collapse;margin:.6em 0 1.4em;font-size:.92em}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:left;vertical-align:top}
th{background:#f0f0f0}td.num{text-align:right;font-variant-numeric:tabular-nums}
caption{caption-side:top;font-weight:600;text-align:left;padding:.3em 0}
figure{margin:1.2em 0;page-break-inside:avoid}figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:.9em;color:#444}
.ok{color:#1a7f37;font-weight:600}.warn{color:#9a6700;font-weight:600}
.bad{color:#cf222e;font-weight:600}.note{font-size:.88em;color:#555}
nav ul{columns:2}code{background:#f4f4f4;padding:0 .2em}
.table-wrap{max-width:100%;overflow-x:auto;margin:.6em 0 1.4em}.table-wrap table{margin:0}
table.run th{text-align:left;font-weight:600}
"""


def format_value(v: Any) -> str:
    """Plain text of a table cell: numbers to 5 significant digits, lists joined.

    ``None`` is an em dash, ``[re, im]`` pairs inside a list of pairs print as complex
    numbers, non-finite floats (or the strings ``"inf"``/``"nan"`` that stand for them in
    JSON) print as ``inf``/``nan``.
    """
    if v is None:
        return "\u2014"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        if v != 0 and (abs(v) >= 1e6 or abs(v) < 1e-4):
            return f"{v:.4e}"
        return f"{v:.5g}"
    if isinstance(v, complex):
        return _complex(v.real, v.imag)
    if hasattr(v, "tolist") and getattr(v, "ndim", 0) > 0:  # numpy array
        return format_value(v.tolist())
    if isinstance(v, Mapping):
        return ", ".join(f"{k}={format_value(x)}" for k, x in v.items())
    if isinstance(v, Sequence) and not isinstance(v, str):
        if v and all(_is_pair(x) for x in v):
            return ", ".join(_complex(float(x[0]), float(x[1])) for x in v)
        return ", ".join(format_value(x) for x in v)
    if hasattr(v, "item"):  # numpy scalar
        return format_value(v.item())
    return str(v)


def _is_pair(x: Any) -> bool:
    return (isinstance(x, Sequence) and not isinstance(x, str) and len(x) == 2
            and all(isinstance(c, int | float) and not isinstance(c, bool) for c in x))


def _complex(re: float, im: float) -> str:
    if abs(im) < 1e-12:
        return format_value(float(re))
    sign = "-" if im < 0 else "+"
    return f"{format_value(float(re))} {sign} {format_value(abs(float(im)))}i"


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _td(v: Any) -> str:
    cls = ' class="num"' if _is_num(v) else ""
    return f"<td{cls}>{html.escape(format_value(v))}</td>"


def _table(columns: Sequence[Any], rows: Sequence[Sequence[Any]], title: str = "",
           note: str = "") -> str:
    # a wide table scrolls inside its own box instead of widening the page
    out = ['<div class="table-wrap"><table>']
    if title:
        out.append(f"<caption>{html.escape(str(title))}</caption>")
    out.append("<tr>" + "".join(f"<th>{html.escape(str(c))}</th>" for c in columns) + "</tr>")
    for row in rows:
        cells = list(row) if isinstance(row, Sequence) and not isinstance(row, str) else [row]
        cells += [None] * (len(columns) - len(cells))
        out.append("<tr>" + "".join(_td(c) for c in cells) + "</tr>")
    out.append("</table></div>")
    if note:
        out.append(f'<p class="note">{html.escape(str(note))}</p>')
    return "\n".join(out)


#: labels of the run facts at the top of the report (other keys print as they are)
_META_LABELS = {"command": "command", "servotune": "servotune version", "quick": "quick budgets",
                "seed": "seed", "python": "Python", "platform": "platform",
                "started": "started", "finished": "finished", "elapsed_s": "elapsed (s)",
                "generated": "generated"}


def _run_table(meta: Mapping[str, Any]) -> str:
    """The run facts as label / value rows (no empty header row)."""
    rows = []
    for key, value in meta.items():
        label = _META_LABELS.get(key, key.replace("_s", " (s)") if key.endswith("_s")
                                 else key.replace("_", " "))
        rows.append(f'<tr><th scope="row">{html.escape(label)}</th>{_td(value)}</tr>')
    return ('<div class="table-wrap"><table class="run"><caption>Run</caption>'
            + "".join(rows) + "</table></div>")


def _seconds(v: Any) -> Any:
    """A stage duration as a fixed-point string: 0.003, 12.417, < 0.001."""
    if not _is_num(v) or not math.isfinite(v):
        return v
    return "< 0.001" if 0 < v < 5e-4 else f"{v:.3f}"


_NUMBER = re.compile(r"\b(?:Table|Tables|Fig\.|Figs\.)\s*(\d+)\.(\d+)")


def _number_key(text: str) -> tuple[int, int] | None:
    m = _NUMBER.search(text)
    return (int(m.group(1)), int(m.group(2))) if m else None


def _in_document_order(items: Sequence[Mapping[str, Any]], key: str) -> list[Mapping[str, Any]]:
    """Tables or figures in the order of their numbers ("Table 5.3" before "Table 5.4").

    An item without a number keeps its place after the numbered item before it.

    Parameters
    ----------
    items : sequence of mapping
        Table or figure entries of a study dict.
    key : str
        The entry's text holding the number: ``"title"`` for tables, ``"caption"`` for
        figures.

    Returns
    -------
    list of mapping
        The same entries, reordered.
    """
    keyed = []
    last = (0, 0)
    for i, item in enumerate(items):
        number = _number_key(str(item.get(key, "")))
        if number is not None:
            last = number
        keyed.append(((number or last), number is None, i, item))
    return [k[-1] for k in sorted(keyed, key=lambda k: k[:3])]


def _status(s: str) -> str:
    s = str(s)
    return f'<span class="{_STATUS_CLASS.get(s, "warn")}">{html.escape(s)}</span>'


def _figure(out_dir: Path, entry: Mapping[str, Any]) -> str:
    rel = str(entry.get("file", ""))
    caption = html.escape(str(entry.get("caption", rel)))
    path = out_dir / rel
    try:
        data = path.read_bytes()
    except OSError:
        return (f'<figure><p class="bad">figure file missing: {html.escape(rel)}</p>'
                f"<figcaption>{caption}</figcaption></figure>")
    b64 = base64.b64encode(data).decode("ascii")
    return (f'<figure><img alt="{caption}" src="data:image/png;base64,{b64}">'
            f"<figcaption>{caption} <span class=\"note\">({html.escape(rel)})</span>"
            f"</figcaption></figure>")


def _section(name: str, study: Mapping[str, Any], out_dir: Path) -> str:
    title = study.get("title") or f"Study {name}"
    status = study.get("status", "ok")
    out = [f'<h2 id="{html.escape(name)}">{html.escape(str(title))} &mdash; {_status(status)}</h2>']
    if study.get("error"):
        out.append(f'<p class="bad">{html.escape(str(study["error"]))}</p>')
    if study.get("summary"):
        out.append(f"<p>{html.escape(str(study['summary']))}</p>")
    notes = study.get("notes") or []
    if notes:
        out.append("<ul>" + "".join(f"<li>{html.escape(str(n))}</li>" for n in notes) + "</ul>")
    stages = study.get("stages") or []
    if stages:
        out.append(_table(
            ["stage", "status", "time (s)", "message"],
            [[s.get("name"), s.get("status"), _seconds(s.get("seconds")), s.get("message", "")]
             for s in stages], title="Stages"))
        # colour the status cells: cheap post-pass instead of a special cell type
        for s in ("ok", "warning", "failed", "skipped"):
            out[-1] = out[-1].replace(f"<td>{s}</td>", f"<td>{_status(s)}</td>")
    pvr = study.get("published_vs_run") or []
    if pvr:
        out.append(_table(
            ["quantity", "published", "this run", "note"],
            [[r.get("quantity"), r.get("published"), r.get("this_run"), r.get("note", "")]
             for r in pvr], title="Published vs this run"))
    for t in _in_document_order(study.get("tables") or [], "title"):
        out.append(_table(t.get("columns", []), t.get("rows", []), t.get("title", ""),
                          t.get("note", "")))
    for f in _in_document_order(study.get("figures") or [], "caption"):
        out.append(_figure(out_dir, f))
    return "\n".join(out)


def render_report(studies: Mapping[str, Mapping[str, Any]], out_dir: str | Path, *,
                  title: str = "servotune reproduce", meta: Mapping[str, Any] | None = None
                  ) -> str:
    """The report page as a string (see :func:`build_report`)."""
    out_dir = Path(out_dir)
    meta = dict(meta or {})
    meta.setdefault("generated", _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"))
    head = (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>")
    parts = [head, f"<h1>{html.escape(title)}</h1>"]
    parts.append(_run_table(meta))
    if studies:
        parts.append("<nav><ul>" + "".join(
            f'<li><a href="#{html.escape(n)}">{html.escape(str(s.get("title") or n))}</a> '
            f'&mdash; {_status(s.get("status", "ok"))}</li>'
            for n, s in studies.items()) + "</ul></nav>")
    for name, study in studies.items():
        parts.append(_section(name, study, out_dir))
    parts.append("</body></html>\n")
    return "\n".join(parts)


def build_report(studies: Mapping[str, Mapping[str, Any]], out_dir: str | Path, *,
                 title: str = "servotune reproduce", meta: Mapping[str, Any] | None = None
                 ) -> Path:
    """Write ``out_dir/index.html`` from the studies' result dicts.

    Parameters
    ----------
    studies : mapping
        Study name -> result dict (module docstring), in the order of the sections.
    out_dir : path
        Output directory; figure files are read from it (relative paths in the dicts).
    title : str
        Page title.
    meta : mapping, optional
        Run facts printed at the top (command, seed, quick, version, times).

    Returns
    -------
    pathlib.Path
        The written ``index.html``. Figures are embedded, so the page is self-contained;
        a figure whose file is missing is reported in place, not an error.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "index.html"
    path.write_text(render_report(studies, out_dir, title=title, meta=meta), encoding="utf-8")
    return path
