"""The EHS study contract: results.json layout, figures, tables, published-vs-run."""

import json

import numpy as np
import pytest

from servotune.studies import ehs


@pytest.fixture(scope="module")
def study(tmp_path_factory, request):
    out = tmp_path_factory.mktemp("ehs")
    mp = pytest.MonkeyPatch()
    # a small swarm keeps the test fast; the numbers' meaning does not depend on it
    mp.setattr(ehs, "QUICK", {"swarm": {"n_particles": 30, "max_evaluations": 800},
                              "seeds": 2})
    logs = []
    res = ehs.run(out, quick=True, seed=0, log=logs.append)
    mp.undo()
    return out, res, logs


def test_results_json_layout(study):
    out, res, _ = study
    d = json.loads((out / "ehs" / "results.json").read_text())
    assert set(d) == {"plant", "weights", "eps_max", "full_order", "structured", "feedback"}
    assert set(d["weights"]) == {"W1"}
    for m in (d["plant"], d["weights"]["W1"], d["full_order"]["K"], d["full_order"]["Kinf"]):
        assert set(m) == {"A", "B", "C", "D"}
    assert set(d["full_order"]) == {"K", "Kinf", "eps", "order"}
    assert set(d["structured"]) == {"params", "eps", "iterations", "evaluations", "seconds"}
    assert len(d["structured"]["params"]) == 8
    assert d["feedback"] == "negative"
    assert d["eps_max"] == pytest.approx(0.484, abs=0.001)
    assert d["full_order"]["order"] == 8
    assert 0 < d["structured"]["eps"] <= d["full_order"]["eps"] < d["eps_max"]
    assert d["structured"]["evaluations"] <= 800
    assert np.asarray(d["plant"]["A"]).shape == (4, 4)
    for k, v in d.items():
        assert res[k] == v


def test_results_are_consistent(study):
    """The matrices in results.json reproduce the reported margins."""
    out, _, _ = study
    import control as ct

    from servotune.models.hydraulic import ehs_weights
    from servotune.robust import MIMOPI, shaped_margin
    d = json.loads((out / "ehs" / "results.json").read_text())
    G = ct.ss(*(np.asarray(d["plant"][k]) for k in "ABCD"))
    W1, W2 = ehs_weights()
    K = ct.ss(*(np.asarray(d["full_order"]["K"][k]) for k in "ABCD"))
    assert shaped_margin(G, K, W1, W2) == pytest.approx(d["full_order"]["eps"], rel=1e-5)
    Kpi = MIMOPI().to_ss(d["structured"]["params"])
    assert shaped_margin(G, Kpi, W1, W2) == pytest.approx(d["structured"]["eps"], rel=1e-7)


def test_figures_tables_and_published(study):
    out, res, logs = study
    files = [f["file"] for f in res["figures"]]
    for n in (5, 6, 7, 8, 9, 10):
        assert any(f.startswith(f"ehs/fig{n}_") for f in files)
    for f in res["figures"]:
        assert (out / f["file"]).is_file() and f["caption"]
    titles = [t["title"] for t in res["tables"]]
    assert any("Table 1" in t for t in titles)
    assert any("seeds" in t for t in titles)
    assert any("nu-gap" in t for t in titles)
    for t in res["tables"]:
        assert all(len(r) == len(t["columns"]) for r in t["rows"])
    pvr = {p["quantity"]: p for p in res["published_vs_run"]}
    published = {p["published"] for p in res["published_vs_run"]}
    assert {0.5522, 0.3905, 56, 0.5217, 8} <= published
    assert all("stand-in" in p["note"] for p in res["published_vs_run"][:1])
    assert pvr["full-order controller order"]["this_run"] == 8
    assert res["status"] == "ok"
    assert any("eps_max" in line for line in logs)
    from servotune.report.results import non_finite
    assert not list(non_finite(json.loads(json.dumps(res["tables"]))))
