"""LTIController: discretization, MIMO stepping, feedback sign, files."""

import json

import control as ct
import numpy as np
import pytest

from servotune.controllers.base import controller_from_dict, load_controller, save_controller
from servotune.controllers.lti import LTIController


def _run(ctrl, e):
    return np.array([ctrl.step(ek, np.zeros_like(ek)) for ek in e])


def test_tustin_siso_matches_python_control():
    K = ct.tf([2.0, 10.0], [1.0, 0.0])
    dt = 0.001
    c = LTIController.from_system(K, dt)
    Kd = ct.sample_system(K, dt, method="tustin")
    e = np.sin(np.arange(200) * 0.05)
    ref = ct.forced_response(Kd, T=np.arange(200) * dt, U=e).outputs
    assert np.allclose(_run(c, e), ref, rtol=1e-10, atol=1e-12)
    assert isinstance(c.step(0.0, 0.0), float)  # SISO: a plain float for the HIL loop


def test_zoh_and_mimo():
    A = np.array([[-1.0, 0.5], [0.0, -3.0]])
    B = np.array([[1.0, 0.0], [0.5, 1.0]])
    C = np.array([[1.0, 2.0], [0.0, 1.0], [1.0, 1.0]])
    D = np.array([[0.1, 0.0], [0.0, 0.2], [0.0, 0.0]])
    dt = 0.01
    c = LTIController.from_continuous(A, B, C, D, dt, method="zoh")
    assert c.n_outputs == 3 and c.n_inputs == 2 and c.method == "zoh"
    Kd = ct.sample_system(ct.ss(A, B, C, D), dt, method="zoh")
    r = np.column_stack([np.ones(50), np.linspace(0, 1, 50)])
    y = np.column_stack([0.1 * np.ones(50), np.zeros(50)])
    u = np.array([c.step(ri, yi) for ri, yi in zip(r, y, strict=True)])
    ref = ct.forced_response(Kd, T=np.arange(50) * dt, U=(r - y).T).outputs.T
    assert np.allclose(u, ref, rtol=1e-10, atol=1e-12)
    c.reset()
    assert np.all(c.x == 0)


def test_positive_feedback_sign():
    K = ct.tf([3.0], [1.0, 2.0])
    neg = LTIController.from_system(K, 0.01)
    pos = LTIController.from_system(-K, 0.01, feedback="positive")
    for k in range(20):
        r, y = 1.0, 0.1 * k
        assert neg.step(r, y) == pytest.approx(pos.step(r, y), rel=1e-12)
    assert np.allclose(pos.to_system().C, neg.to_system().C)


def test_dict_roundtrip_and_registry(tmp_path):
    c = LTIController.from_system(ct.tf([1.0, 4.0], [1.0, 0.5]), 0.002)
    d = c.to_dict()
    assert d["type"] == "lti" and d["dt"] == 0.002 and d["feedback"] == "negative"
    json.dumps(d)
    c2 = controller_from_dict(d)
    assert isinstance(c2, LTIController)
    e = np.linspace(-1, 1, 30)
    assert np.allclose(_run(c, e), _run(c2, e))
    p = save_controller(c, tmp_path / "k.json", eps=0.3)
    c3 = load_controller(p)
    c3.reset()
    c.reset()
    assert np.allclose(_run(c, e), _run(c3, e))
    # a continuous file is discretized on load (Tustin by default)
    cont = {"type": "lti", "domain": "continuous", "A": [[-1.0]], "B": [[1.0]],
            "C": [[2.0]], "D": [[0.5]], "dt": 0.01}
    c4 = controller_from_dict(cont)
    ref = LTIController.from_continuous([[-1.0]], [[1.0]], [[2.0]], [[0.5]], 0.01)
    assert np.allclose(c4.A, ref.A) and c4.method == "tustin"


def test_static_gain():
    c = LTIController([], [], [], [[2.0, 0.0], [0.0, 3.0]], 0.001)
    assert np.allclose(c.step([1.0, 1.0], [0.5, 0.0]), [1.0, 3.0])
    s = LTIController([], [], [], [[2.0]], 0.001)
    assert s.step(1.0, 0.25) == pytest.approx(1.5)


def test_errors():
    with pytest.raises(ValueError, match="dt"):
        LTIController([[0.0]], [[1.0]], [[1.0]], [[0.0]], 0.0)
    with pytest.raises(ValueError, match="method"):
        LTIController.from_continuous([[-1.0]], [[1.0]], [[1.0]], [[0.0]], 0.1, method="foh")
    with pytest.raises(ValueError, match="feedback"):
        LTIController([[0.0]], [[1.0]], [[1.0]], [[0.0]], 0.1, feedback="up")
    with pytest.raises(ValueError, match="r, y"):
        LTIController([], [], [], [[1.0, 1.0]], 0.1).step([1, 2, 3], [0, 0, 0])
    with pytest.raises(ValueError, match="dt"):
        LTIController.from_system(ct.tf([1.0], [1.0, 1.0]))
    with pytest.raises(ValueError, match="missing key"):
        LTIController.from_dict({"type": "lti", "A": []})
    with pytest.raises(ValueError, match="domain"):
        LTIController.from_dict({"type": "lti", "D": [[1.0]], "dt": 0.1, "domain": "z"})
    with pytest.raises(TypeError, match="sys"):
        LTIController.from_system(np.eye(2), 0.1)


def test_mimo_pi_in_sim_loop_converges_to_continuous():
    """The eq. (14) PI as an LTIController in sim.loop on the EHS plant approaches the
    continuous closed loop as dt -> 0 (its force loop has a pole near -6e4 rad/s, so it
    needs dt of a few microseconds; see readme_robust.md)."""
    from servotune.models.hydraulic import ehs_plant
    from servotune.robust import MIMOPI, step_response
    from servotune.sim.loop import simulate

    G = ehs_plant()
    p = [0.2515, 60.0, 0.1724, 38.97, 1.392, 60.0, -0.5541, 7.523]
    K = MIMOPI().to_ss(p)
    errs = []
    for dt in (1e-5, 5e-6):
        c = LTIController.from_system(K, dt)
        n = int(round(0.02 / dt))
        r = np.zeros((n, 2))
        r[:, 1] = 1.0                       # unit step on the position command
        y = np.asarray(simulate(c, G, r).y)
        ref = step_response(G, K, np.arange(n) * dt, reference=[0.0, 1.0])
        errs.append(np.max(np.abs(y - ref.y.T), axis=0))
    assert errs[1][1] < 5e-4                # position (cm), peak about 1.35
    assert errs[1][0] < 0.05                # force (kN), peak about 0.39
    assert np.all(errs[1] < 0.7 * errs[0])  # first-order convergence in dt


def test_inconsistent_matrix_sizes_are_named():
    with pytest.raises(ValueError, match=r"A, B, C: sizes A\(1, 2\) B\(1, 1\) C\(1, 1\) do not "
                                         r"fit D\(1, 1\); expected A 1x1"):
        LTIController([[0, 1]], [[1]], [[1]], [[0]], 0.01)
