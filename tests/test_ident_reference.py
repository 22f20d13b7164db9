"""Pneumatic thesis 5.5: reference numbers of the printed models (Table 5.2, Figs. 5.10-5.11).

Both printed transfer functions (servotune.models.catalog) are checked as printed: the
margins are those of G itself as the loop gain under unity negative feedback (what MATLAB's
``margin(G)`` shows on the Bode plots of Figs. 5.10-5.11); no controller is involved.
"""

from __future__ import annotations

import numpy as np
import pytest

from servotune.ident import margins, pole_zero_table
from servotune.models.catalog import seed001_pso_model, seed001_rls_model

# Table 5.2, as printed
RLS_POLES = [0.9682, 0.8193, 0.0976 + 0.3837j, 0.0976 - 0.3837j]
RLS_ZEROS = [0.0, 1.2615 + 1.1060j, 1.2615 - 1.1060j, -0.0140]
PSO_POLES = [0.9637, -0.2673 + 0.6528j, -0.2673 - 0.6528j, -0.6041]
PSO_ZEROS = [0.0, 2.3090, -0.5508 + 1.0625j, -0.5508 - 1.0625j]


def rounded_set(v, decimals=4):
    v = np.round(np.asarray(v, complex), decimals)
    return sorted((float(z.real), float(z.imag)) for z in v)


@pytest.mark.parametrize("model, poles, zeros", [
    (seed001_rls_model, RLS_POLES, RLS_ZEROS),
    (seed001_pso_model, PSO_POLES, PSO_ZEROS),
])
def test_table_5_2_poles_and_zeros_to_4_decimals(model, poles, zeros):
    g = model()
    assert rounded_set(g.poles()) == rounded_set(poles)
    z = np.asarray(g.zeros(), complex)
    z = np.where(np.abs(z) < 1e-12, 0, z)  # the printed "0" is the trailing zero coefficient
    assert rounded_set(z) == rounded_set(zeros)


@pytest.mark.parametrize("model, gm_db, pm_deg", [
    (seed001_rls_model, 23.9, 112),
    (seed001_pso_model, 20.2, 128),
])
def test_section_5_5_margins(model, gm_db, pm_deg):
    gm, pm, wg, wp = margins(model())
    assert round(gm, 1) == gm_db
    assert round(pm) == pm_deg
    # and against an independent evaluation on a dense grid of the unit circle
    g = model()
    w = np.linspace(1e-3, np.pi / g.dt, 400001)
    h = g(np.exp(1j * w * g.dt))
    # phase crossover: Im h changes sign on the negative real axis
    cross = np.flatnonzero((np.diff(np.sign(h.imag)) != 0) & (h.real[:-1] < 0))
    assert cross.size >= 1
    assert -20 * np.log10(np.abs(h[cross[0]])) == pytest.approx(gm, abs=0.01)
    i = np.flatnonzero(np.diff(np.sign(np.abs(h) - 1)) != 0)[0]
    assert 180 + np.degrees(np.angle(h[i])) == pytest.approx(pm, abs=0.05)


def test_rls_model_is_lower_relative_stability():
    # section 5.5: "the poles in RLS method are closer to the unit circle"
    r = np.max(np.abs(seed001_rls_model().poles()))
    p = np.max(np.abs(seed001_pso_model().poles()))
    assert r > p


def test_pole_zero_table_prints_seed_format():
    txt = pole_zero_table(seed001_rls_model())
    assert "0.9682" in txt and "0.0976 + 0.3837i" in txt and "1.2615 - 1.1060i" in txt
