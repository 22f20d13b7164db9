"""Closed-loop simulation: object path vs python-control, batched kernels vs object path."""

import control as ct
import numpy as np
import pytest

from servotune.controllers import PID, CascadePID
from servotune.models.catalog import seed001_rls_model
from servotune.signals import load_step, step, time_vector
from servotune.sim import simulate, simulate_batch

DT = 0.001
G = seed001_rls_model()
T = time_vector(0.5, DT)
R = step(T, 1.0, t0=0.05)   # at rest before the step: no first-sample ambiguity


def _closed_loop(pid, plant):
    return ct.feedback(pid.tf() * plant, 1)


@pytest.mark.parametrize("gains", [(1.5, 4.7568, 0.00062219), (5.7, 149.0, 0.0172)])
def test_linear_loop_with_feedthrough_matches_python_control(gains):
    # the RLS model has D = b0 != 0: the exact algebraic-loop solution equals the
    # closed-loop transfer function C G / (1 + C G) (no extra delay)
    assert G.num[0][0][0] != 0
    pid = PID(*gains, dt=DT)
    res = simulate(pid, G, R)
    ref = ct.forced_response(_closed_loop(pid, G), T, R).outputs
    np.testing.assert_allclose(res.y, ref, atol=1e-10)
    np.testing.assert_allclose(res.e, R - res.y)


def test_load_disturbance_and_output_disturbance_superpose():
    pid = PID(2.0, 40.0, 0.001, dt=DT)
    d = load_step(T, 0.5, t0=0.2)
    od = 0.1 * np.sin(40 * T)
    res = simulate(pid, G, R, load_disturbance=d, output_disturbance=od)
    C = pid.tf()
    y_r = ct.forced_response(ct.feedback(C * G, 1), T, R).outputs
    y_d = ct.forced_response(ct.feedback(G, C), T, d).outputs
    y_o = ct.forced_response(ct.feedback(1, C * G), T, od).outputs
    np.testing.assert_allclose(res.y, y_r + y_d + y_o, atol=1e-10)


def test_noise_reaches_controller_only_and_is_seeded():
    pid = PID(2.0, 40.0, 0.0, dt=DT)
    a = simulate(pid, G, R, noise_std=0.01, seed=3)
    b = simulate(pid, G, R, noise_std=0.01, seed=3)
    np.testing.assert_array_equal(a.y, b.y)
    assert np.std(a.ym - a.y) == pytest.approx(0.01, rel=0.1)
    # linear: the noise response is -T n
    n = a.ym - a.y
    clean = simulate(pid, G, R)
    y_n = ct.forced_response(-ct.feedback(pid.tf() * G, 1), T, n).outputs
    np.testing.assert_allclose(a.y - clean.y, y_n, atol=1e-10)


def test_continuous_plant_is_zoh_discretized():
    gc = ct.tf([20.0], [1.0, 12.0, 20.0])
    pid = PID(3.0, 10.0, 0.0, dt=DT)
    a = simulate(pid, gc, R)
    b = simulate(pid, ct.c2d(gc, DT, "zoh"), R)
    np.testing.assert_allclose(a.y, b.y, atol=1e-12)


class FirstOrder:
    """Nonlinear-plant protocol with a linear law: y+ = a y + b u."""

    def __init__(self, a=0.95, b=0.1):
        self.a, self.b = a, b

    def reset(self):
        self.y = 0.0
        return self.y

    def step(self, u, dt):
        self.y = self.a * self.y + self.b * u
        return self.y


def test_nonlinear_plant_object_matches_lti():
    pid = PID(2.0, 20.0, 0.0, dt=DT, umin=-1, umax=1)
    a = simulate(pid, FirstOrder(), R)
    b = simulate(pid, ct.tf([0.1], [1, -0.95], DT), R)
    np.testing.assert_allclose(a.y, b.y, atol=1e-12)
    np.testing.assert_allclose(a.u, b.u, atol=1e-12)
    # u_offset is added only on the way to the plant
    c = simulate(pid, FirstOrder(), R, u_offset=5.0)
    assert np.max(np.abs(c.u)) <= 1.0


def test_actuator_limits_and_divergence_flag():
    res = simulate(PID(14, 6, 0.2, dt=DT), G, R, umin=-5, umax=5)
    # the limit is reached (not merely respected by a loop that never asks for more)
    assert np.max(np.abs(res.u)) == 5.0 and np.sum(np.abs(res.u) == 5.0) > 100
    assert not res.diverged and np.all(np.isfinite(res.y))
    wild = simulate(PID(14, 6, 0.2, dt=DT), G, time_vector(3.0, DT) * 0 + 1)
    assert wild.diverged and np.isnan(wild.y[-1])


BATCH_CASES = [
    dict(),
    dict(umin=-5.0, umax=5.0),
    dict(umin=-5.0, umax=5.0, n=400.0, b=0.7),
    dict(umin=-2.0, umax=2.0, antiwindup="backcalc", kt=200.0),
    dict(umin=-3.0, umax=3.0, derivative="measurement"),
    dict(umin=-5.0, umax=5.0, antiwindup="none", n=1000.0),
]
GAINS = np.array([[1.5, 4.7568, 0.00062219], [14.0, 6.0, 0.2], [5.7, 149.0, 0.0172],
                  [20.0, 300.0, 0.01], [0.5, 0.0, 0.0]])


@pytest.mark.parametrize("opts", BATCH_CASES)
def test_batch_kernel_agrees_with_object_path(opts):
    template = PID(1.0, dt=DT, **opts)
    r = step(T, 1.0)
    d = load_step(T, 0.3, t0=0.3)
    br = simulate_batch(template, GAINS, G, r, record=True, load_disturbance=d)
    for row, g in enumerate(GAINS):
        pid = PID(*g, dt=DT, **opts)
        res = simulate(pid, G, r, load_disturbance=d)
        ok = np.isfinite(br.y[row])
        assert ok.sum() > 10
        np.testing.assert_allclose(br.y[row, ok], res.y[ok], atol=1e-9)
        np.testing.assert_allclose(br.u[row, ok], res.u[ok], atol=1e-9)
        if ok.all():
            e = res.e
            assert br.feature("itae")[row] == pytest.approx(np.sum(T * np.abs(e)) * DT,
                                                            rel=1e-9, abs=1e-12)
            assert br.feature("ise")[row] == pytest.approx(np.sum(e * e) * DT, rel=1e-9)
            assert br.feature("effort")[row] == pytest.approx(np.sum(res.u**2) * DT, rel=1e-9)


@pytest.mark.parametrize("nv", [None, 100.0])
def test_batch_cascade_agrees_with_object_path(nv):
    gains = np.array([[37.993, 7.993, 0.03777, 0.321653, 0.5442, 5.9563e-4],
                      [60.0, 0.0, 0.0, 0.02, 1.7, 1e-4], [10.0, 5.0, 0.0, 0.05, 5.0, 0.0]])
    r = step(T, 1.0)
    for g in gains:
        cas = CascadePID(PID(*g[:3], dt=DT, umin=-30, umax=30),
                         PID(*g[3:], dt=DT, umin=-5, umax=5), nv=nv)
        br = simulate_batch(cas, g[None], G, r, record=True)
        res = simulate(cas, G, r)
        ok = np.isfinite(br.y[0])
        np.testing.assert_allclose(br.y[0, ok], res.y[ok], atol=1e-9)


def test_batch_cascade_measured_velocity():
    # a plant with outputs [position, velocity]: a mass-damper driven by a force
    A = np.array([[1.0, DT], [0.0, 0.98]])
    B = np.array([[0.0], [0.05]])
    C = np.eye(2)
    D = np.array([[0.002], [0.01]])   # feedthrough on both channels
    plant = ct.ss(A, B, C, D, DT)
    cas = CascadePID(PID(20.0, 2.0, 0.0, dt=DT), PID(0.5, 5.0, 0.0, dt=DT, umin=-5, umax=5),
                     velocity="measured")
    r = step(T, 1.0)
    res = simulate(cas, plant, r)
    br = simulate_batch(cas, np.array([[20.0, 2.0, 0.0, 0.5, 5.0, 0.0]]), plant, r,
                        record=True)
    np.testing.assert_allclose(br.y[0], res.y[:, 0], atol=1e-9)


def test_batch_pruning_and_skip():
    template = PID(1.0, dt=DT, umin=-5, umax=5)
    r = step(T, 1.0)
    full = simulate_batch(template, GAINS, G, r)
    w = np.array([0, 0, 1.0, 0, 0])       # ITAE
    lim = full.feature("itae") * 0.5
    pr = simulate_batch(template, GAINS, G, r, weights=w, limit=lim)
    assert np.all(pr.feature("pruned") == 1)
    assert np.all(pr.feature("itae") > lim)
    sk = simulate_batch(template, GAINS, G, r, skip=np.array([True] + [False] * 4))
    assert np.isinf(sk.feature("itae")[0]) and sk.feature("diverged")[0] == 1


def test_sim_errors():
    pid = PID(1.0, dt=DT)
    with pytest.raises(ValueError, match="dt"):
        simulate(pid, ct.tf([1], [1, -0.5], 0.01), R)
    with pytest.raises(ValueError, match="reference"):
        simulate(pid, G, [1.0])
    with pytest.raises(ValueError, match="load_disturbance"):
        simulate(pid, G, R, load_disturbance=np.ones(3))
    with pytest.raises(TypeError, match="plant"):
        simulate(pid, "plant", R)
    with pytest.raises(ValueError, match="3 gains"):
        simulate_batch(pid, np.ones((2, 6)), G, R)


def test_simresult_plot_and_summary():
    import matplotlib

    matplotlib.use("Agg")
    res = simulate(PID(1.5, 4.7568, 0.00062219, dt=DT), G, R, label="seed")
    fig = res.plot()
    assert len(fig.axes) == 3
    assert "ITAE" in res.summary()


def test_mimo_feedthrough_with_lti_controller_matches_python_control():
    from servotune.controllers import LTIController

    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    plant = ct.ss(A, 0.1 * np.eye(2), np.eye(2), [[0.01, 0.0], [0.002, 0.02]], DT)
    K = ct.ss([[1.0]], [[0.001, 0.001]], [[1.0], [0.5]], [[2.0, 0.1], [0.1, 1.5]], DT)
    r = np.zeros((500, 2))
    r[:, 0] = 1.0
    # no peek(): the loop is solved on copies of the controller (Newton, FD Jacobian)
    res = simulate(LTIController.from_system(K), plant, r)
    ref = ct.forced_response(ct.feedback(plant * K, np.eye(2)), res.t, r.T).outputs.T
    np.testing.assert_allclose(res.y, ref, atol=1e-12)
    assert res.e.shape == (500, 2)


@pytest.mark.parametrize("seed", range(4))
def test_batch_agrees_on_random_settings(seed):
    rng = np.random.default_rng(100 + seed)
    gains = rng.uniform([0, 0, 0], [30, 300, 0.03], (6, 3))
    lim = float(rng.uniform(0.5, 6.0))
    opts = dict(umin=-lim, umax=lim, n=[None, 300.0][seed % 2], b=float(rng.uniform(0.3, 1.0)),
                antiwindup=["clamping", "backcalc", "none", "clamping"][seed])
    template = PID(1.0, dt=DT, **opts)
    r = step(T, float(rng.uniform(0.2, 3.0)))
    d = load_step(T, float(rng.uniform(-1, 1)), t0=0.25)
    br = simulate_batch(template, gains, G, r, record=True, load_disturbance=d)
    for row, g in enumerate(gains):
        res = simulate(PID(*g, dt=DT, **opts), G, r, load_disturbance=d)
        ok = np.isfinite(br.y[row]) & np.isfinite(res.y) & (np.abs(res.y) < 1e6)
        np.testing.assert_allclose(br.y[row, ok], res.y[ok], atol=1e-9, rtol=1e-9)


def test_simulate_bad_reference_and_swapped_arguments():
    g = ct.tf([0.1], [1, -0.9], 0.01)
    pid = PID(1.0, 0.0, 0.0, dt=0.01)
    with pytest.raises(ValueError, match=r"reference: expected an array of samples .*'stepp'"):
        simulate(pid, g, "stepp")
    with pytest.raises(ValueError, match=r"reference: a \(t, r\) pair needs t and r of the "
                                         r"same length, got shapes \(5,\) and \(4,\)"):
        simulate(pid, g, (np.arange(5) * 0.01, np.ones(4)))
    with pytest.raises(ValueError, match="reference: expected an array of numbers"):
        simulate(pid, g, [1.0, "x", 2.0])
    with pytest.raises(TypeError, match=r"controller: expected a controller with dt, reset\(\)"
                                        r".*got TransferFunction"):
        simulate(g, pid, np.ones(10))
