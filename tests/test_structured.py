"""Fixed-structure loop shaping: structures, the batched margin estimate, the PSO design."""

import control as ct
import numpy as np
import pytest

from servotune.models.hydraulic import ehs_plant, ehs_weights
from servotune.robust.hinf import freqresp, hinf_norm
from servotune.robust.ncf import four_block, shaped_margin
from servotune.robust.structured import (
    MIMOPI,
    PIDF,
    CallableStructure,
    DecentralizedPI,
    LeadLag,
    ShapedLoopCost,
    loopsyn_structured,
)
from servotune.robust.structured.design import _auto_init

G = ehs_plant()
W1, W2 = ehs_weights()
BOUNDS = np.array([[-60.0, 60.0]] * 8)


@pytest.fixture(scope="module")
def cost():
    return ShapedLoopCost(G, W1, W2, MIMOPI())


@pytest.fixture(scope="module")
def stable_particles(cost):
    init = _auto_init(G, cost, MIMOPI(), BOUNDS)
    rng = np.random.default_rng(0)
    X = init[rng.integers(0, len(init), 400)] * (1 + 0.4 * rng.standard_normal((400, 8)))
    X = np.vstack([X, [[0.2, 60, 0.18, 32, 1.46, 60, -0.63, 1.8]]])  # near the optimum
    ok = np.all(cost.closed_loop_poles(X).real < 0, axis=1)
    return X[ok][:120]


def test_mimo_pi_matches_eq14():
    p = np.arange(1.0, 9.0)
    st = MIMOPI()
    K = st.to_ss(p)
    s = 1j * np.array([0.1, 3.0, 200.0])
    for (i, j), (a, b) in zip([(0, 0), (0, 1), (1, 0), (1, 1)], p.reshape(4, 2), strict=True):
        ref = (a * s + b) / (s + 0.001)
        assert np.allclose(freqresp(K, s.imag)[:, i, j], ref, rtol=1e-10)
    assert np.allclose(st.freqresp(p[None], s[None])[0], freqresp(K, s.imag), rtol=1e-10)
    assert st.names == tuple(f"p{k}" for k in range(1, 9))


@pytest.mark.parametrize("st,p", [
    (DecentralizedPI(2), [1.0, 2.0, -0.5, 3.0]),
    (PIDF(2, tf=0.01), [1.0, 5.0, 0.1, 2.0, 1.0, 0.05]),
    (LeadLag(2), [2.0, 1.0, 10.0, 0.5, 3.0, 30.0]),
])
def test_structures_state_space_vs_closed_form(st, p):
    P = np.asarray(p)[None]
    s = 1j * np.logspace(-1, 3, 9)[None]
    generic = super(type(st), st).freqresp(P, s) if type(st).freqresp is not \
        type(st).__mro__[-2].freqresp else None
    ours = st.freqresp(P, s)
    ref = np.moveaxis(np.asarray(st.to_ss(p)(s[0])), -1, 0)
    assert np.allclose(ours[0], ref, rtol=1e-9, atol=1e-12)
    if generic is not None:
        assert np.allclose(generic, ours, rtol=1e-9)
    mu, Cv, Bv, D = st.modal_batch(P)
    km = D[0][None] + np.einsum("fk,pk,km->fpm", 1 / (s[0][:, None] - mu[0]), Cv[0], Bv[0])
    assert np.allclose(km, ref, rtol=1e-9, atol=1e-12)


def test_closed_loop_poles_match_python_control(cost, stable_particles):
    for p in stable_particles[:5]:
        K = MIMOPI().to_ss(p)
        ref = np.sort_complex(ct.poles(ct.feedback(ct.series(K, G), np.eye(2))))
        ours = np.sort_complex(cost.closed_loop_poles(p[None])[0])
        assert np.allclose(ours, ref, rtol=1e-6)


def test_estimate_agrees_with_exact(cost, stable_particles):
    """The swarm's estimate is an upper bound on eps, and tight (issue #5)."""
    est = cost.eps_estimate(stable_particles)
    exact = np.array([cost.eps_exact(p) for p in stable_particles])
    assert np.all(exact > 0)
    assert np.all(est >= exact * (1 - 1e-9))
    assert np.max((est - exact) / exact) < 1e-5
    # independent path: the NCF module's margin of the final controller
    for p in stable_particles[:3]:
        assert cost.eps_exact(p) == pytest.approx(
            shaped_margin(G, MIMOPI().to_ss(p), W1, W2), rel=1e-7)


def test_fixed_grid_is_fooled_but_estimate_is_not(cost, stable_particles):
    """A 400-point grid over-reads eps where the peak falls between its points."""
    w = np.logspace(-2, 4, 400)
    n = len(stable_particles)
    grid = 1 / np.sqrt(np.max(cost._sigma2(stable_particles, np.broadcast_to(1j * w, (n, 400))),
                              axis=1).clip(1.0))
    exact = np.array([cost.eps_exact(p) for p in stable_particles])
    est = cost.eps_estimate(stable_particles)
    worst = int(np.argmax(grid - exact))
    assert grid[worst] > exact[worst] * 1.001   # the grid is optimistic somewhere
    assert est[worst] == pytest.approx(exact[worst], rel=1e-6)


def test_numpy_path_agrees_with_kernel(cost, stable_particles):
    X = stable_particles[:30]
    poles = cost.closed_loop_poles(X)
    s2 = np.maximum(cost._estimate_numpy(X, cost._pole_frequencies(poles)), cost._sigma2_inf(X))
    est_np = 1 / np.sqrt(np.maximum(s2, 1.0))
    exact = np.array([cost.eps_exact(p) for p in X])
    assert np.all(est_np >= exact * (1 - 1e-9))
    assert np.max((est_np - exact) / exact) < 1e-3


def test_unstable_gets_graded_penalty(cost):
    X = np.array([[60.0] * 8, [-60.0] * 8, [-20.0] * 8, [-5.0] * 8, [-1.0] * 8, [1.0] * 8])
    f = cost(X)
    # growth rate of each closed loop from python-control, not the cost's own pole path
    a = np.array([np.max(ct.poles(ct.feedback(ct.series(MIMOPI().to_ss(p), G), np.eye(2))).real)
                  for p in X])
    unstable = a >= 0
    assert unstable.tolist() == [False, True, True, True, True, False]
    np.testing.assert_allclose(f[unstable], np.log1p(1e3 * a[unstable] / cost.bandwidth),
                               rtol=1e-6)
    # graded: a faster-growing loop costs strictly more, and any unstable loop more than
    # any stable one (whose cost is -eps <= 0)
    order = np.argsort(a[unstable])
    assert np.all(np.diff(f[unstable][order]) > 0)
    assert f[~unstable].max() <= 0 < f[unstable].min()


def test_siso_general_path():
    """Non-2x2 sizes use the general kernel: check it against AB13DD too."""
    Gp = ct.ss(ct.tf(200, [1]) * ct.tf(1, [10, 1]) * ct.tf(1, [0.05, 1]) ** 2)
    W = ct.tf([1, 2], [1, 0.01])
    c = ShapedLoopCost(Gp, W, None, DecentralizedPI(1, pole=0.01))
    rng = np.random.default_rng(1)
    X = np.column_stack([rng.uniform(0.01, 2, 200), rng.uniform(0.01, 3, 200)])
    ok = np.all(c.closed_loop_poles(X).real < 0, axis=1)
    X = X[ok][:40]
    est = c.eps_estimate(X)
    exact = np.array([c.eps_exact(p) for p in X])
    assert np.all(exact > 0)
    assert np.max(np.abs(est - exact) / exact) < 1e-5
    Kinf = c.kinf(X[0])
    assert 1 / hinf_norm(four_block(c.Gs, Kinf)) == pytest.approx(exact[0], rel=1e-9)


def test_callable_structure():
    def fn(p):
        return ct.tf([p[0], p[1]], [1, 0.001])
    Gp = ct.ss(ct.tf(200, [1]) * ct.tf(1, [10, 1]) * ct.tf(1, [0.05, 1]) ** 2)
    W = ct.tf([1, 2], [1, 0.001])
    c = ShapedLoopCost(Gp, W, None, CallableStructure(fn, ["a", "b"]))
    d = ShapedLoopCost(Gp, W, None, DecentralizedPI(1))
    X = np.array([[0.5, 1.0], [1.0, 0.2], [0.1, 0.5]])
    assert np.allclose(c.eps_estimate(X), d.eps_estimate(X), rtol=1e-8)


def test_loopsyn_structured_small_budget():
    r = loopsyn_structured(G, W1, W2, MIMOPI(), n_particles=60, max_evaluations=3000, seed=3)
    assert r.evaluations <= 3000
    assert r.eps > 0.2
    assert r.eps == pytest.approx(shaped_margin(G, r.K, W1, W2), rel=1e-7)
    assert np.all(np.diff(r.history) >= -1e-12)
    assert r.eps >= r.stages["swarm"] >= r.stages["init"] * 0 and r.history[-1] <= r.eps + 1e-12
    assert len(r.history) == r.iterations + 1
    r2 = loopsyn_structured(G, W1, W2, MIMOPI(), n_particles=60, max_evaluations=3000, seed=3)
    assert np.array_equal(r.params, r2.params)
    params, eps = r
    assert eps == r.eps
    assert "exact" in r.summary()


def test_exact_norm_option():
    r = loopsyn_structured(G, W1, W2, MIMOPI(), n_particles=20, max_iter=3,
                           max_evaluations=None, refine=False, norm="exact", seed=0)
    assert r.eps == pytest.approx(shaped_margin(G, r.K, W1, W2), rel=1e-7)


def test_errors():
    with pytest.raises(ValueError, match="structure"):
        ShapedLoopCost(G, W1, W2, DecentralizedPI(1))
    with pytest.raises(ValueError, match="bounds"):
        loopsyn_structured(G, W1, W2, MIMOPI(), bounds=[(-1, 1)] * 3)
    with pytest.raises(ValueError, match="norm"):
        loopsyn_structured(G, W1, W2, norm="grid")
    with pytest.raises(ValueError, match="init"):
        loopsyn_structured(G, W1, W2, init="best")
    with pytest.raises(TypeError, match="structure"):
        loopsyn_structured(G, W1, W2, structure="pi")
    with pytest.raises(ValueError, match="W1"):
        ShapedLoopCost(G, ct.ss(ct.append(ct.ss(ct.tf([1, 2], [1, 0])),
                                          ct.ss(ct.tf([1, 2], [1, 0])))), W2, MIMOPI())
    with pytest.raises(ValueError, match="pole"):
        MIMOPI(pole=-1.0)


@pytest.mark.slow
def test_issue_goal_best_of_10_seeds():
    """Issue #5: eps >= 0.3155 within 50,000 evaluations as the best of 10 seeds."""
    eps = []
    for s in range(10):
        r = loopsyn_structured(G, W1, W2, MIMOPI(), seed=s)
        assert r.evaluations <= 50_000
        eps.append(r.eps)
    assert max(eps) >= 0.3155


def test_badly_scaled_plant_same_margins(cost, stable_particles):
    """Issue #5: the same transfer function in a deliberately worse realization."""
    S = np.diag([1e-5, 1e3, 1e7, 1e-4])
    A, B, C = (np.asarray(m) for m in (G.A, G.B, G.C))
    Gb = ct.ss(np.linalg.solve(S, A @ S), np.linalg.solve(S, B), C @ S, G.D)
    cb = ShapedLoopCost(Gb, W1, W2, MIMOPI())
    X = stable_particles[:20]
    assert np.allclose(cb.eps_estimate(X), cost.eps_estimate(X), rtol=1e-7)
    for p in X[:3]:
        assert cb.eps_exact(p) == pytest.approx(cost.eps_exact(p), rel=1e-7)
    from servotune.robust import step_response
    t = np.linspace(0, 0.1, 201)
    K = MIMOPI().to_ss(X[0])
    ya = step_response(G, K, t, reference=[0.0, 1.0]).y
    yb = step_response(Gb, K, t, reference=[0.0, 1.0]).y
    assert np.allclose(ya, yb, rtol=1e-6, atol=1e-9)


def test_closed_loop_against_python_control_feedback():
    from servotune.robust import closed_loop, robustness_table

    rng = np.random.default_rng(2)
    A = rng.standard_normal((3, 3)) - 3 * np.eye(3)
    Gd = ct.ss(A, rng.standard_normal((3, 2)), rng.standard_normal((2, 3)),
               0.1 * rng.standard_normal((2, 2)))
    Kd = ct.ss(-np.eye(2), np.eye(2), 0.5 * np.eye(2), 0.2 * np.eye(2))
    cl = closed_loop(Gd, Kd)
    w = np.logspace(-1, 2, 7)
    fr = freqresp(cl, w)
    ry = freqresp(ct.feedback(ct.series(Kd, Gd), np.eye(2)), w)
    dy = freqresp(ct.feedback(Gd, Kd), w)
    assert np.allclose(fr[:, :2, :2], ry, rtol=1e-9, atol=1e-12)
    assert np.allclose(fr[:, :2, 2:], dy, rtol=1e-9, atol=1e-12)
    tab = robustness_table(G, {"nominal": G, "heavy": ehs_plant(M=60.0)},
                           {"PI": MIMOPI().to_ss([0.25, 60, 0.17, 38, 1.39, 60, -0.55, 6.7])},
                           W1, W2)
    assert tab.nu_gap[0] < 1e-8 and 0 < tab.nu_gap[1] < 1
    assert tab.margins[0, 0] == pytest.approx(tab.nominal[0])
    assert len(tab.rows()[0]) == len(tab.columns())
    assert "nu-gap" in tab.summary()
