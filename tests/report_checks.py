"""Checks of a rendered report in a real browser (chromium at 1400 px), shared by the tests."""

from __future__ import annotations

from pathlib import Path

#: layout facts of every table and image, measured in the page
_MEASURE = """() => {
  const body = document.body.getBoundingClientRect();
  const tables = [...document.querySelectorAll('table')].map(t => {
    const box = t.closest('.table-wrap') || t.parentElement;
    const b = box.getBoundingClientRect();
    return {caption: t.caption ? t.caption.textContent.slice(0, 80) : '',
            table_width: t.scrollWidth, box_width: box.clientWidth,
            box_left: b.left, box_right: b.right, body_left: body.left, body_right: body.right};
  });
  const images = [...document.images].map(i => ({alt: i.alt.slice(0, 80),
      loaded: i.complete && i.naturalWidth > 0, width: i.getBoundingClientRect().width}));
  return {tables, images, page_width: document.documentElement.scrollWidth,
          window_width: window.innerWidth};
}"""


def measure_report(browser, path: Path, width: int = 1400) -> dict:
    """Open ``path`` at ``width`` px and measure its tables and images."""
    page = browser.new_page()
    try:
        page.set_viewport_size({"width": width, "height": 900})
        page.goto(Path(path).resolve().as_uri(), timeout=60_000)
        page.wait_for_load_state("load")
        return page.evaluate(_MEASURE)
    finally:
        page.close()


def report_problems(m: dict, *, tables_fit: bool) -> list[str]:
    """What a reader would trip over: the page scrolling sideways, a table sticking out of
    the page (or, with ``tables_fit``, not fitting its own box), an image that did not load."""
    problems = []
    if m["page_width"] > m["window_width"]:
        problems.append(f"the page scrolls sideways: {m['page_width']} > {m['window_width']} px")
    for t in m["tables"]:
        if t["box_right"] > t["body_right"] + 0.5 or t["box_left"] < t["body_left"] - 0.5:
            problems.append(f"table {t['caption']!r} sticks out of the page")
        if tables_fit and t["table_width"] > t["box_width"] + 1:
            problems.append(f"table {t['caption']!r} is {t['table_width']} px wide in a "
                            f"{t['box_width']} px box")
    problems += [f"image {i['alt']!r} did not load" for i in m["images"] if not i["loaded"]]
    return problems
