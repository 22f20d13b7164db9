"""The HTML report builder and the JSON results writer, on small synthetic study dicts."""

from __future__ import annotations

import base64
import json
import math
import re

import numpy as np
import pytest

from servotune.report import build_report, format_value, non_finite, to_jsonable, write_json
from servotune.report.figures import (
    plot_bode,
    plot_convergence,
    plot_pzmap,
    plot_time_series,
    save_figure,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _study(tmp_path, name="demo"):
    t = np.linspace(0, 1, 101)
    fig = plot_time_series(t, {"--reference": np.ones_like(t), "y": 1 - np.exp(-5 * t)},
                           title="step", ylabel="y", lower={"e": np.exp(-5 * t)})
    entry = save_figure(fig, tmp_path, f"{name}/step.png", "Fig. 1: step <response> & error")
    return {
        "title": "Demo study",
        "summary": "A synthetic study.",
        "notes": ["the plant is virtual"],
        "stages": [{"name": "ident", "status": "ok", "seconds": 0.5, "message": ""},
                   {"name": "loop", "status": "failed", "seconds": 0.1,
                    "message": "ImportError: no hil"}],
        "published_vs_run": [
            {"quantity": "GM (dB)", "published": 23.9, "this_run": 24.07, "note": "virtual"},
            {"quantity": "poles", "published": [[0.0976, 0.3837], [0.0976, -0.3837]],
             "this_run": [[0.1, 0.38], [0.1, -0.38]], "note": ""},
        ],
        "tables": [{"title": "Table 5.4", "columns": ["Kp", "Ki", "Kd"],
                    "rows": [[1.5, 4.7568, 0.00062219]]}],
        "figures": [entry],
        "numbers": {"gm_db": 24.07},
    }


def test_report_is_self_contained_and_has_every_part(tmp_path):
    study = _study(tmp_path)
    path = build_report({"demo": study}, tmp_path, meta={"seed": 0})
    assert path == tmp_path / "index.html"
    page = path.read_text()
    assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")
    # the figure is embedded: decoding the data URI gives back the PNG file byte for byte
    m = re.search(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert m
    png = base64.b64decode(m.group(1))
    assert png.startswith(PNG_MAGIC)
    assert png == (tmp_path / "demo/step.png").read_bytes()
    # no reference to anything outside the page (no src/href to files or servers)
    assert not re.search(r'(src|href)="(?!data:|#)', page)
    # captions and titles escaped, tables present
    assert "Fig. 1: step &lt;response&gt; &amp; error" in page
    assert "<response>" not in page
    for text in ("Published vs this run", "Table 5.4", "Stages", "ImportError: no hil",
                 "the plant is virtual", "4.7568", "0.00062219", "0.0976 + 0.3837i",
                 "0.0976 - 0.3837i", 'class="bad">failed'):
        assert text in page, text


def test_missing_figure_is_reported_in_place(tmp_path):
    study = {"title": "x", "figures": [{"file": "x/nothing.png", "caption": "lost"}]}
    page = build_report({"x": study}, tmp_path).read_text()
    assert "figure file missing: x/nothing.png" in page


def test_failed_and_unavailable_sections(tmp_path):
    page = build_report({"ehs": {"status": "unavailable", "error": "not available"},
                         "pneumatic": {"status": "failed", "error": "RuntimeError: boom"}},
                        tmp_path).read_text()
    assert 'id="ehs"' in page and 'id="pneumatic"' in page
    assert "RuntimeError: boom" in page and "not available" in page


@pytest.mark.parametrize("value, text", [
    (None, "\u2014"), (True, "yes"), (3, "3"), (1.23456789, "1.2346"),
    (0.00062219, "0.00062219"), (5.9563e-5, "5.9563e-05"),
    (float("inf"), "inf"), (float("nan"), "nan"), ([1.5, 2], "1.5, 2"), ("abc", "abc"),
    ([[1.0, 2.0], [1.0, -2.0]], "1 + 2i, 1 - 2i"), (np.float64(2.5), "2.5"), (1 + 0j, "1"),
    ({"kp": 1.5}, "kp=1.5"), (np.array([1.0, 2.5]), "1, 2.5"),
    (np.array([0.5 + 1j, 0.5 - 1j]), "0.5 + 1i, 0.5 - 1i"),
])
def test_format_value(value, text):
    assert format_value(value) == text


def test_to_jsonable_round_trips_through_strict_json(tmp_path):
    obj = {"a": np.arange(3), "b": np.float32(1.5), "c": complex(1, -2), "d": (1, 2),
           "e": float("inf"), "f": [np.nan, -np.inf], "g": np.bool_(True), "h": tmp_path}
    j = to_jsonable(obj)
    assert j == {"a": [0, 1, 2], "b": 1.5, "c": [1.0, -2.0], "d": [1, 2], "e": None,
                 "f": [None, None], "g": True, "h": tmp_path.as_posix()}
    p = write_json(obj, tmp_path / "r.json")
    assert json.loads(p.read_text()) == j
    assert non_finite(j) == []
    assert sorted(non_finite(obj)) == ["$.e", "$.f[0]", "$.f[1]"]
    assert non_finite({"x": ["inf", "ok"]}) == ["$.x[0]"]
    assert non_finite({"x": [1.0, 2], "y": {"z": math.pi}}) == []
    with pytest.raises(TypeError, match="cannot store a object"):
        to_jsonable({"x": object()})


def test_save_figure_rejects_paths_outside(tmp_path):
    fig = plot_convergence({"a": [3, 2, 1]})
    for bad in ("../x.png", "/abs.png", "x.jpg"):
        with pytest.raises(ValueError, match="rel_path"):
            save_figure(fig, tmp_path, bad, "c")


def test_plot_helpers_draw_what_they_are_given(tmp_path):
    z = np.array([0.9, 0.1 + 0.4j, 0.1 - 0.4j])
    fig = plot_pzmap(z, [0.0, 1.2 + 1.1j, 1.2 - 1.1j], title="pz",
                     locus=np.vstack([z, z * 0.9]))
    ax = fig.axes[0]
    poles = [ln for ln in ax.get_lines() if ln.get_label() == "poles"][0]
    np.testing.assert_allclose(poles.get_xdata(), z.real)
    np.testing.assert_allclose(poles.get_ydata(), z.imag)
    w = np.logspace(-1, 3, 50)
    fig = plot_bode(w, 1 / (1 + w), -np.degrees(np.arctan(w)), gm_db=float("inf"), pm_deg=90.0)
    assert "GM = inf dB" in fig.axes[0].get_title() and "PM = 90 deg" in fig.axes[0].get_title()
    np.testing.assert_allclose(fig.axes[0].get_lines()[0].get_ydata(),
                               20 * np.log10(1 / (1 + w)))
    entry = save_figure(fig, tmp_path, "s/bode.png", "bode")
    assert (tmp_path / "s/bode.png").read_bytes().startswith(PNG_MAGIC)
    assert entry == {"file": "s/bode.png", "caption": "bode"}
