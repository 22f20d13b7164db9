"""CSV loading and record checks for identification."""

from __future__ import annotations

import numpy as np
import pytest

from servotune.ident import as_data, load_data


def write(tmp_path, text, name="d.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_load_with_time_column_and_named_columns(tmp_path):
    t = np.arange(50) * 0.001
    rows = "\n".join(f"{a:.6f},{np.sin(a):.9f},{np.cos(a):.9f}" for a in t)
    p = write(tmp_path, "time,valve,pos\n" + rows + "\n")
    d = load_data(p, u="valve", y="pos", t="time")
    assert len(d) == 50 and d.ts == pytest.approx(0.001)
    np.testing.assert_allclose(d.u, np.sin(t), atol=1e-9)
    np.testing.assert_allclose(d.y, np.cos(t), atol=1e-9)
    assert (d.u_name, d.y_name) == ("valve", "pos")


def test_load_with_ts_semicolon_and_blank_lines(tmp_path):
    p = write(tmp_path, "u;y\n1;2\n\n3;4\n5;6\n")
    d = load_data(p, ts=0.01)
    np.testing.assert_allclose(d.u, [1, 3, 5])
    np.testing.assert_allclose(d.t, [0, 0.01, 0.02])


@pytest.mark.parametrize("text, msg", [
    ("u,y\n1,2\n3,\n5,6\n", "empty cell in column 'y' at row 3"),
    ("u,y\n1,2\n3,4\nx,6\n", "bad value 'x' in column 'u' at row 4"),
    ("u,y\n1,2\n3,nan\n5,6\n", "bad value 'nan' in column 'y' at row 3"),
    ("u,z\n1,2\n3,4\n", "no column 'y' (for --y); columns are u, z"),
    ("u,y\n1,2\n", "at least 2 data rows"),
    ("", "empty file"),
])
def test_bad_cells_name_the_row(tmp_path, text, msg):
    with pytest.raises(ValueError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        load_data(write(tmp_path, text), ts=0.1)


def test_blank_line_keeps_file_row_numbers(tmp_path):
    p = write(tmp_path, "u,y\n1,2\n\n3,\n")
    with pytest.raises(ValueError, match="at row 4"):
        load_data(p, ts=1)


def test_non_uniform_time_says_where(tmp_path):
    t = np.arange(20) * 0.001
    t[12:] += 0.0005
    p = write(tmp_path, "t,u,y\n" + "\n".join(f"{v:.6f},1,2" for v in t))
    with pytest.raises(ValueError, match="between samples 11 and 12"):
        load_data(p, t="t")
    # within 1 % is accepted (timer jitter)
    t2 = np.arange(20) * 0.001 + np.r_[0, 5e-6, np.zeros(18)]
    p2 = write(tmp_path, "t,u,y\n" + "\n".join(f"{v:.7f},1,2" for v in t2), "ok.csv")
    assert load_data(p2, t="t").ts == pytest.approx(0.001)


def test_t_and_ts_exclusive_and_missing_file(tmp_path):
    p = write(tmp_path, "t,u,y\n0,1,2\n1,1,2\n")
    with pytest.raises(ValueError, match="exactly one"):
        load_data(p, t="t", ts=1.0)
    with pytest.raises(ValueError, match="exactly one"):
        load_data(p)
    with pytest.raises(FileNotFoundError, match="data file not found: .*nope.csv"):
        load_data(tmp_path / "nope.csv", ts=1)


def test_detrend_and_split():
    d = as_data(np.arange(10.0) + 3, np.arange(10.0) * 2 + 1, ts=0.5)
    m = d.detrend("mean")
    assert abs(m.u.mean()) < 1e-12 and abs(m.y.mean()) < 1e-12
    lin = d.detrend("linear")
    np.testing.assert_allclose(lin.u, 0, atol=1e-12)
    assert d.detrend("none") is d
    est, val = d.split(0.3)
    assert len(est) == 7 and len(val) == 3
    np.testing.assert_allclose(val.t, [3.5, 4.0, 4.5])
    with pytest.raises(ValueError, match="detrend"):
        d.detrend("quadratic")
    with pytest.raises(ValueError, match="validate_fraction"):
        d.split(1.0)
    with pytest.raises(ValueError, match="validate_fraction"):
        d.split(0.05)
    with pytest.raises(ValueError, match="samples like u"):
        as_data([1, 2, 3], [1, 2], ts=1)
    with pytest.raises(ValueError, match="ts"):
        as_data([1, 2], [1, 2], ts=-1)
