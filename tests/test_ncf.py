"""Normalized coprime factors, eps_max, ncfsyn, ncf_margin, nu-gap, and the robust CLI."""

import json

import control as ct
import numpy as np
import pytest
import scipy.linalg as sla

from servotune.cli import main
from servotune.models.hydraulic import ehs_plant, ehs_weights
from servotune.robust.hinf import freqresp, hinf_norm_grid
from servotune.robust.ncf import (
    eps_max,
    from_positive_feedback,
    gamma_min,
    lncf,
    ncf_margin,
    ncfsyn,
    nugap,
    rncf,
    shape_plant,
    shaped_margin,
    to_positive_feedback,
)

SP_G = ct.tf(200, [1]) * ct.tf(1, [10, 1]) * ct.tf(1, [0.05, 1]) ** 2
SP_W1 = ct.tf([1, 2], [1, 0])
W = np.logspace(-3, 4, 400)


def _hankel_eps(Gs):
    """Independent eps_max: sqrt(1 - ||[N; M]||_H^2) from the graph symbol's gramians."""
    N, M = rncf(Gs)
    A = np.asarray(N.A)
    B = np.asarray(N.B)
    C = np.vstack([N.C, M.C])
    P = sla.solve_continuous_lyapunov(A, -B @ B.T)
    Q = sla.solve_continuous_lyapunov(A.T, -C.T @ C)
    h = np.sqrt(np.max(np.abs(np.linalg.eigvals(P @ Q))))
    return np.sqrt(1 - h**2)


def test_skogestad_postlethwaite_example_9_3():
    Gs = shape_plant(SP_G, SP_W1)
    assert gamma_min(Gs) == pytest.approx(2.34, abs=0.005)
    assert eps_max(Gs) == pytest.approx(_hankel_eps(Gs), rel=1e-8)
    r = ncfsyn(SP_G, SP_W1, factor=1.1)
    assert r.gamma == pytest.approx(1.1 * r.gamma_min)
    assert r.eps >= 1 / r.gamma - 1e-9
    assert r.eps <= r.eps_max + 1e-9
    L = ct.feedback(ct.series(r.K, SP_G), 1)  # negative feedback
    assert np.all(np.real(ct.poles(L)) < 0)
    K, Kinf, gamma, eps = r  # unpacks like python-control results
    assert eps == r.eps


def test_coprime_factors_are_normalized():
    G = ehs_plant()
    W1, _ = ehs_weights()
    Gs = shape_plant(G, W1)
    N, M = rncf(Gs)
    n, m = freqresp(N, W), freqresp(M, W)
    gram = np.conj(np.swapaxes(n, 1, 2)) @ n + np.conj(np.swapaxes(m, 1, 2)) @ m
    assert np.allclose(gram, np.eye(2), atol=1e-8)
    # G = N M^-1, checked where M is well conditioned (|Gs| reaches 1e9 at 1e-3 rad/s)
    k = W > 0.1
    g = freqresp(Gs, W)
    assert np.allclose(n[k], g[k] @ m[k], rtol=1e-6, atol=1e-7)
    Nt, Mt = lncf(Gs)
    nt, mt = freqresp(Nt, W), freqresp(Mt, W)
    gram = nt @ np.conj(np.swapaxes(nt, 1, 2)) + mt @ np.conj(np.swapaxes(mt, 1, 2))
    assert np.allclose(gram, np.eye(2), atol=1e-8)
    assert np.allclose(nt[k], mt[k] @ g[k], rtol=1e-6, atol=1e-7)


def test_ehs_eps_max_and_bad_scaling():
    """Issue #5: about 0.484 on the stand-in; same answer in scaled units (MPa, cm)."""
    G = ehs_plant()
    W1, W2 = ehs_weights()
    e = eps_max(shape_plant(G, W1, W2))
    assert e == pytest.approx(0.484, abs=0.001)
    assert e == pytest.approx(_hankel_eps(shape_plant(G, W1, W2)), rel=1e-7)
    S = np.diag([1e6, 1e6, 1e-2, 1e-2])  # states in MPa, MPa, cm, cm/s
    A, B, C = np.asarray(G.A), np.asarray(G.B), np.asarray(G.C)
    Gsc = ct.ss(np.linalg.solve(S, A @ S), np.linalg.solve(S, B), C @ S, G.D)
    assert eps_max(shape_plant(Gsc, W1, W2)) == pytest.approx(e, rel=1e-8)
    S2 = np.diag([1e-5, 1e3, 1e7, 1e-4])  # deliberately worse
    Gb = ct.ss(np.linalg.solve(S2, A @ S2), np.linalg.solve(S2, B), C @ S2, G.D)
    assert eps_max(shape_plant(Gb, W1, W2)) == pytest.approx(e, rel=1e-8)
    r1 = ncfsyn(G, W1, W2, factor=0.5522 / 0.5217)
    r2 = ncfsyn(Gb, W1, W2, factor=0.5522 / 0.5217)
    assert r1.order == 8
    assert r1.eps == pytest.approx(r2.eps, rel=1e-6)
    assert r1.eps >= 1 / r1.gamma - 1e-9


def test_ncf_margin_against_python_control_interconnection():
    G = ehs_plant()
    W1, W2 = ehs_weights()
    r = ncfsyn(G, W1, W2)
    Gs, K = r.Gs, r.Kinf
    # [I; K](I + Gs K)^-1 [I, Gs] built by python-control, peak on a dense grid
    S_ = ct.feedback(ct.ss([], [], [], np.eye(2)), ct.series(K, Gs))
    SG = ct.series(Gs, S_)
    blocks = [[S_, SG], [ct.series(S_, K), ct.series(SG, K)]]
    w = np.logspace(-3, 6, 8000)
    fr = np.zeros((w.size, 4, 4), complex)
    for i in range(2):
        for j in range(2):
            fr[:, 2 * i:2 * i + 2, 2 * j:2 * j + 2] = freqresp(blocks[i][j], w)
    peak = np.linalg.svd(fr, compute_uv=False)[:, 0].max()
    assert ncf_margin(Gs, K) == pytest.approx(1 / peak, rel=1e-4)
    assert ncf_margin(Gs, K) == pytest.approx(r.eps, rel=1e-12)
    # sign helpers: the same loop written with positive feedback
    assert ncf_margin(Gs, to_positive_feedback(K), feedback="positive") == pytest.approx(r.eps)
    assert from_positive_feedback(to_positive_feedback(K)).D.tolist() == K.D.tolist()
    # the wrong sign destabilizes: margin 0
    assert ncf_margin(Gs, -K) == 0.0
    assert shaped_margin(G, r.K, W1, W2) == pytest.approx(r.eps, rel=1e-6)


def test_nugap_pointwise_and_properties():
    G1 = ct.tf([1], [1, 1])
    G2 = ct.tf([1.3], [0.8, 1])
    w = np.logspace(-4, 4, 20001)
    g1, g2 = freqresp(G1, w)[:, 0, 0], freqresp(G2, w)[:, 0, 0]
    chordal = np.abs(g1 - g2) / np.sqrt((1 + np.abs(g1) ** 2) * (1 + np.abs(g2) ** 2))
    assert nugap(G1, G2) == pytest.approx(chordal.max(), rel=1e-4)
    assert nugap(G2, G1) == pytest.approx(nugap(G1, G2), rel=1e-6)
    assert nugap(G1, G1) < 1e-8
    # sign reversal: the chordal distance reaches 1 at w = 0
    assert nugap(G1, -G1) == pytest.approx(1.0, abs=1e-6)
    # stable vs unstable with the same magnitude: winding condition fails
    assert nugap(ct.tf([1], [1, 1]), ct.tf([1], [1, -1])) == 1.0


def test_nugap_mimo_ehs_against_pointwise():
    G = ehs_plant()
    G2 = ehs_plant(M=60.0)
    w = np.logspace(-3, 5, 20001)
    a, b = freqresp(G, w), freqresp(G2, w)

    def inv_sqrt(X):
        e, V = np.linalg.eigh(X)
        return V @ (np.eye(2)[None] / np.sqrt(e)[:, None, :]) @ np.conj(np.swapaxes(V, 1, 2))

    I = np.eye(2)
    H = lambda X: np.conj(np.swapaxes(X, 1, 2))  # noqa: E731
    kappa = inv_sqrt(I + b @ H(b)) @ (b - a) @ inv_sqrt(I + H(a) @ a)
    pw = np.linalg.svd(kappa, compute_uv=False)[:, 0].max()
    assert nugap(G, G2) == pytest.approx(pw, rel=1e-3)


def test_errors():
    with pytest.raises(ValueError, match="factor"):
        ncfsyn(SP_G, SP_W1, factor=1.0)
    with pytest.raises(ValueError, match="continuous"):
        eps_max(ct.tf([1], [1, 0.5], 0.01))
    with pytest.raises(ValueError, match="W1"):
        shape_plant(ehs_plant(), ct.tf([1], [1, 1]))
    with pytest.raises(ValueError, match="feedback"):
        ncf_margin(SP_G, ct.tf([1], [1]), feedback="up")
    with pytest.raises(ValueError, match="G2"):
        nugap(SP_G, ehs_plant())


def test_grid_is_a_lower_bound_only():
    r = ncfsyn(SP_G, SP_W1)
    from servotune.robust.ncf import four_block
    grid, _ = hinf_norm_grid(four_block(r.Gs, r.Kinf), np.logspace(-2, 3, 50))
    assert 1 / grid >= r.eps - 1e-12


def test_cli_robust(tmp_path, capsys):
    assert main(["robust", "eps-max", "--plant", "ehs", "--w1", "ehs"]) == 0
    assert "0.4837" in capsys.readouterr().out
    k = tmp_path / "k.json"
    assert main(["robust", "ncfsyn", "--plant", "ehs", "--w1", "ehs", "--out", str(k)]) == 0
    d = json.loads(k.read_text())
    assert d["type"] == "lti" and d["domain"] == "continuous" and d["feedback"] == "negative"
    capsys.readouterr()
    assert main(["robust", "margin", "--plant", "ehs", "--w1", "ehs", "--controller",
                 str(k)]) == 0
    assert f"b = {d['eps']:.6g}" in capsys.readouterr().out
    from servotune.controllers.base import load_controller
    ctrl = load_controller(k)
    assert ctrl.n_states == 8 and ctrl.dt == 0.001
    plant = tmp_path / "p.json"
    plant.write_text(json.dumps({"type": "tf", "num": [1], "den": [1, 1]}))
    assert main(["robust", "nugap", "--plant", str(plant), "--plant2", str(plant)]) == 0
    # user errors: one line, exit 2
    capsys.readouterr()
    assert main(["robust", "margin", "--plant", "ehs", "--controller", "nope.json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not found" in err[0]
    assert main(["robust", "ncfsyn", "--plant", "ehs", "--factor", "0.5", "--out",
                 str(k)]) == 2
    assert "factor" in capsys.readouterr().err
    assert main(["robust", "eps-max"]) == 2


def test_cli_user_errors_one_line(tmp_path, capsys):
    from servotune.cli import main

    (tmp_path / "f").write_text("{}")
    pid = tmp_path / "pid.json"
    pid.write_text(json.dumps({"type": "pid", "kp": 1, "ki": 0, "kd": 0, "dt": 0.001}))
    bad = tmp_path / "badA.json"
    bad.write_text(json.dumps({"type": "lti", "domain": "continuous", "A": "x",
                               "B": [[1]], "C": [[1]], "D": [[0]]}))
    out = str(tmp_path / "k.json")
    cases = [
        (["ncfsyn", "--plant", "ehs", "--w1", "ehs", "--dt", "0", "--out", out],
         "--dt: expected a positive number, got 0.0"),
        (["structured", "--plant", "ehs", "--dt", "-1", "--out", out],
         "--dt: expected a positive number, got -1.0"),
        (["ncfsyn", "--plant", "ehs", "--out", str(tmp_path / "f" / "k.json")],
         "--out: cannot write"),
        (["structured", "--plant", "ehs", "--out", str(tmp_path)], "is a directory"),
        (["margin", "--plant", "ehs", "--controller", str(pid)],
         "expected a continuous controller (type 'lti'"),
        (["margin", "--plant", "ehs", "--controller", str(bad)],
         "lti controller: bad A, B, C, D matrices"),
    ]
    for argv, msg in cases:
        assert main(["robust", *argv]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], (argv, err)
    assert not (tmp_path / "k.json").exists()


def test_cli_discrete_plant_or_weight_names_the_flag(tmp_path, capsys):
    from servotune.cli import main

    d = tmp_path / "d.json"
    d.write_text(json.dumps({"type": "tf", "num": [1], "den": [1, -0.5], "dt": 0.01}))
    for argv, flag in ((["eps-max", "--plant", str(d)], "--plant"),
                       (["eps-max", "--plant", "ehs", "--w1", str(d)], "--w1"),
                       (["nugap", "--plant", str(d), "--plant2", str(d)], "--plant"),
                       (["margin", "--plant", "ehs", "--w2", str(d), "--controller", str(d)],
                        "--w2")):
        assert main(["robust", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"{flag}: {d} is discrete (dt = 0.01)" in err[0], err
