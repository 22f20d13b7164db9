"""The HTML report in a real browser at 1400 px: wide tables stay in their box, images load.

A small report built from a synthetic study (fast); the full quick reproduce report is
checked the same way, and strictly (every table fits), in test_reproduce.py.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402

from report_checks import measure_report, report_problems  # noqa: E402
from servotune.report.html import build_report  # noqa: E402


def _study(tmp_path):
    fig, ax = plt.subplots(figsize=(4, 3))
    ax.plot([0, 1], [0, 1])
    (tmp_path / "s").mkdir()
    fig.savefig(tmp_path / "s" / "fig.png", dpi=60)
    plt.close(fig)
    cols = ["profile"] + [f"column number {i} (cm)" for i in range(16)]
    wide = {"title": "Table 5.7: seventeen columns", "columns": cols,
            "rows": [["multi-speed+disturbance", *[1234.56789 + i for i in range(16)]]]}
    narrow = {"title": "Table 5.1: three columns", "columns": ["a", "b", "c"],
              "rows": [[1, 2.5, "x"]]}
    return {"title": "Synthetic", "status": "ok",
            "stages": [{"name": "a", "status": "ok", "seconds": 6.8e-5, "message": ""}],
            "tables": [wide, narrow],
            "figures": [{"file": "s/fig.png", "caption": "Fig. 5.2: a line"},
                        {"file": "s/missing.png", "caption": "Fig. 5.1: not there"}]}


def test_wide_table_scrolls_in_its_box_and_images_load(tmp_path, browser):
    path = build_report({"synthetic": _study(tmp_path)}, tmp_path, meta={"elapsed_s": 1.5})
    m = measure_report(browser, path)
    assert report_problems(m, tables_fit=False) == []
    # the 17-column table is wider than its box: it scrolls inside it, the page does not
    wide = [t for t in m["tables"] if t["caption"].startswith("Table 5.7")]
    assert wide and wide[0]["table_width"] > wide[0]["box_width"]
    assert report_problems(m, tables_fit=True) == [
        f"table 'Table 5.7: seventeen columns' is {wide[0]['table_width']} px wide in a "
        f"{wide[0]['box_width']} px box"]
    # one embedded image; the missing file is reported in place, not as a broken image
    assert len(m["images"]) == 1 and m["images"][0]["loaded"]
    html = path.read_text()
    assert "figure file missing: s/missing.png" in html
    # document order: Table 5.1 before 5.7, Fig. 5.1 before 5.2; run facts labelled
    assert html.index("Table 5.1") < html.index("Table 5.7")
    assert html.index("Fig. 5.1") < html.index("Fig. 5.2")
    assert "elapsed (s)" in html and "elapsed_s" not in html
    assert "&lt; 0.001" in html and "6.8e-05" not in html
