"""c2d / d2c round trips on the printed models and the EHS stand-in; ``servotune model``."""

from __future__ import annotations

import json

import control as ct
import numpy as np
import pytest
import scipy.linalg as la

from servotune.cli import main
from servotune.models.catalog import TS_RIG, seed001_pso_model, seed001_rls_model
from servotune.models.convert import c2d, d2c, model_info
from servotune.models.hydraulic import ehs_plant
from servotune.models.io import load_plant


def tf_close(a, b, tol):
    """Monic-normalised coefficients of two SISO transfer functions agree to ``tol``."""
    na, da = np.asarray(a.num[0][0], float), np.asarray(a.den[0][0], float)
    nb, db = np.asarray(b.num[0][0], float), np.asarray(b.den[0][0], float)
    na, nb = na / da[0], nb / db[0]
    da, db = da / da[0], db / db[0]
    m = max(na.size, nb.size)
    na, nb = (np.r_[np.zeros(m - v.size), v] for v in (na, nb))
    np.testing.assert_allclose(da, db, atol=tol, rtol=0)
    np.testing.assert_allclose(na, nb, atol=tol * max(1.0, np.abs(nb).max()), rtol=0)


def test_zoh_d2c_of_g1_round_trips():
    g1 = seed001_rls_model()
    gc = d2c(g1)
    assert gc.dt == 0 and isinstance(gc, ct.TransferFunction)
    tf_close(c2d(gc, TS_RIG), g1, 1e-10)
    # c2d -> d2c -> c2d from the continuous model
    tf_close(c2d(d2c(c2d(gc, TS_RIG)), TS_RIG), g1, 1e-10)
    # the continuous poles are the logarithms of the discrete ones (independent check)
    s_true = np.sort_complex(np.log(g1.poles().astype(complex)) / TS_RIG)
    np.testing.assert_allclose(np.sort_complex(gc.poles()), s_true, rtol=1e-9)


def test_zoh_d2c_matches_the_augmented_logarithm_computed_directly():
    g = ct.tf([0.0, 0.02, 0.01], [1.0, -1.5, 0.6], 0.01)
    s = ct.ss(g)
    n = s.nstates
    M = np.block([[s.A, s.B], [np.zeros((1, n)), np.eye(1)]])
    L = la.logm(M).real / 0.01
    gc = ct.ss(d2c(s))
    np.testing.assert_allclose(gc.A, L[:n, :n], atol=1e-10)
    np.testing.assert_allclose(gc.B, L[:n, n:], atol=1e-10)


def test_g2_zoh_refused_tustin_round_trips():
    g2 = seed001_pso_model()
    with pytest.raises(ValueError, match=r"negative real axis.*tustin"):
        d2c(g2)
    gc = d2c(g2, "tustin")
    tf_close(c2d(gc, TS_RIG, "tustin"), g2, 1e-10)
    tf_close(c2d(d2c(c2d(gc, TS_RIG, "tustin"), "tustin"), TS_RIG, "tustin"), g2, 1e-10)


def test_ehs_round_trip_state_space():
    g = ehs_plant()
    gd = c2d(g, 1e-3)
    gc = d2c(gd)
    gd2 = c2d(gc, 1e-3)
    for a, b in ((gd.A, gd2.A), (gd.B, gd2.B), (gd.C, gd2.C), (gd.D, gd2.D)):
        np.testing.assert_allclose(b, a, atol=1e-10 * max(1.0, np.abs(a).max()), rtol=0)
    # and d2c recovers the continuous matrices (badly scaled: 1e-5 .. 1e10)
    np.testing.assert_allclose(gc.A, g.A, atol=1e-10 * np.abs(g.A).max(), rtol=0)
    np.testing.assert_allclose(gc.B, g.B, atol=1e-10 * np.abs(g.B).max(), rtol=0)


def test_matched_round_trip_with_an_integrator():
    g = ct.tf([50.0, 500.0], [1.0, 12.0, 20.0, 0.0])
    gd = c2d(g, 0.01, "matched")
    np.testing.assert_allclose(np.sort(gd.poles().real), np.sort(np.exp(g.poles().real * 0.01)))
    tf_close(d2c(gd, "matched"), g, 1e-9)
    # the low-frequency asymptote is kept: s G(s) -> 50*500/(20*...) at s -> 0
    w = 1e-3
    gc_val = g(1j * w)
    gd_val = gd(np.exp(1j * w * 0.01))
    assert abs(gd_val / gc_val - 1) < 1e-3


def test_pole_at_zero_refused():
    g = ct.tf([0.0, 0.0, 0.5], [1.0, -0.5, 0.0], 0.01)  # one pure sample delay
    with pytest.raises(ValueError, match=r"z = 0.*tustin"):
        d2c(g)
    assert d2c(g, "tustin").dt == 0


def test_wrong_domain_and_method():
    with pytest.raises(ValueError, match="already continuous"):
        d2c(ct.tf([1], [1, 1]))
    with pytest.raises(ValueError, match="already discrete"):
        c2d(seed001_rls_model(), 0.01)
    with pytest.raises(ValueError, match="method"):
        c2d(ct.tf([1], [1, 1]), 0.01, "foh")
    with pytest.raises(ValueError, match="SISO"):
        c2d(ehs_plant(), 0.01, "matched")


def test_model_info_figures():
    info = model_info(ct.tf([2.0], [1.0, 3.0, 2.0]))
    assert info.order == 2 and info.stable and info.dt == 0
    np.testing.assert_allclose(np.sort(info.poles.real), [-2, -1])
    assert info.dc_gain[0, 0] == pytest.approx(1.0)
    assert "order 2" in info.summary() and "DC gain: 1" in info.summary()
    assert model_info(ehs_plant()).n_inputs == 2


# ---- CLI


def write(path, d):
    path.write_text(json.dumps(d))
    return path


def test_cli_convert_and_info(tmp_path, capsys):
    g1 = seed001_rls_model()
    src = write(tmp_path / "g1.json", {"type": "tf", "num": list(g1.num[0][0]),
                                       "den": list(g1.den[0][0]), "dt": TS_RIG,
                                       "method": "rls"})
    ct_path = tmp_path / "g1c.json"
    assert main(["model", "convert", str(src), "--to", "continuous", "--out",
                 str(ct_path)]) == 0
    d = json.loads(ct_path.read_text())
    assert d["dt"] == 0 and d["method"] == "rls" and d["converted"]["method"] == "zoh"
    back = tmp_path / "g1d.json"
    assert main(["model", "convert", str(ct_path), "--to", "discrete", "--dt", "0.001",
                 "--out", str(back)]) == 0
    tf_close(load_plant(back), g1, 1e-10)
    assert main(["model", "info", str(ct_path)]) == 0
    out = capsys.readouterr().out
    assert "continuous" in out and "poles:" in out and "margins" in out
    # the converted model goes into robust
    assert main(["robust", "eps-max", "--plant", str(ct_path)]) == 0


def test_cli_convert_errors_are_one_line_exit_2(tmp_path, capsys):
    g2 = seed001_pso_model()
    src = write(tmp_path / "g2.json", {"type": "tf", "num": list(g2.num[0][0]),
                                       "den": list(g2.den[0][0]), "dt": TS_RIG})
    out = str(tmp_path / "o.json")
    cases = [
        (["model", "convert", str(src), "--to", "continuous", "--out", out],
         "negative real axis"),
        (["model", "convert", str(src), "--to", "discrete", "--dt", "0.01", "--out", out],
         "already discrete"),
        (["model", "convert", str(src), "--to", "continuous", "--dt", "0.01", "--out", out],
         "--dt: only for --to discrete"),
        (["robust", "eps-max", "--plant", str(src)], "servotune model convert"),
    ]
    for argv, text in cases:
        capsys.readouterr()
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert text in err and err.count("\n") == 1, err


def test_cli_convert_folds_a_whole_sample_delay(tmp_path):
    src = write(tmp_path / "d.json", {"type": "tf", "num": [10.0], "den": [1.0, 10.0],
                                      "dt": 0, "delay": 0.003})
    out = tmp_path / "dd.json"
    assert main(["model", "convert", str(src), "--to", "discrete", "--dt", "0.001",
                 "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["delay_samples"] == 3
    g = load_plant(out)
    assert np.sum(np.abs(g.poles()) < 1e-12) == 3
    assert main(["model", "convert", str(src), "--to", "discrete", "--dt", "0.002",
                 "--out", str(out)]) == 2
