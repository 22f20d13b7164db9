"""``rig record --signal multisine | chirp``: band, period and crest factor on the record."""

from __future__ import annotations

import numpy as np
import pytest

from servotune.cli import main
from servotune.hil.record import record
from servotune.signals import crest_factor


def test_multisine_record_is_periodic_with_its_band():
    res = record("virtual", "multisine", 4.0, amplitude=0.3, band=(1.0, 20.0), period=1.0,
                 seed=1, settle=0.2)
    e = res.e
    np.testing.assert_allclose(e[:1000], e[3000:4000])
    assert np.max(np.abs(e)) == pytest.approx(0.3)
    assert crest_factor(e[:1000]) < 2.0
    X = np.abs(np.fft.rfft(e[:1000]))
    assert X[21:].max() < 1e-9 * X.max() and X[1:21].min() > 0.5 * X.max()


def test_chirp_record_and_errors():
    res = record("virtual", "chirp", 3.0, amplitude=0.3, band=(0.5, 10.0), seed=1, settle=0.2)
    assert crest_factor(res.e) == pytest.approx(np.sqrt(2), rel=0.05)
    with pytest.raises(ValueError, match="band: expected 0 < low < high"):
        record("virtual", "chirp", 1.0, band=(10.0, 1.0))
    with pytest.raises(ValueError, match="period: 5 s is longer than the record"):
        record("virtual", "multisine", 2.0, period=5.0)


def test_cli_multisine_to_frf(tmp_path, capsys):
    data, frf = tmp_path / "ms.csv", tmp_path / "frf.csv"
    assert main(["rig", "record", "--signal", "multisine", "--band", "1,10", "--period", "1",
                 "--duration", "4", "--settle", "0.2", "--out", str(data)]) == 0
    assert "excitation band 1 .. 10 Hz, period 1 s, crest factor" in capsys.readouterr().out
    assert main(["identify", str(data), "--t", "t", "--detrend", "mean", "--method", "frf",
                 "--period", "1", "--band", "1,10", "--out", str(frf)]) == 0
    assert "FRF (periodic, 3 averages): 10 lines 1 .. 10 Hz" in capsys.readouterr().out
    assert main(["rig", "record", "--signal", "chirp", "--band", "x", "--out",
                 str(data)]) == 2
    assert "--band: expected LO,HI" in capsys.readouterr().err
