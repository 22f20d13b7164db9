"""The particle swarm: convergence on standard functions, determinism, bounds, errors."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servotune.optim.pso import SwarmResult, _inertia_schedule, minimize


def sphere(X):
    return np.sum(X**2, axis=1)


def rosenbrock(X):
    return np.sum(100.0 * (X[:, 1:] - X[:, :-1] ** 2) ** 2 + (1 - X[:, :-1]) ** 2, axis=1)


def rastrigin(X):
    return 10.0 * X.shape[1] + np.sum(X**2 - 10.0 * np.cos(2 * np.pi * X), axis=1)


def sphere_one(x):
    return float(np.sum(x**2))


def test_sphere_10d():
    res = minimize(sphere, [(-5.12, 5.12)] * 10, n_particles=50, max_iter=500, seed=0)
    assert res.fun < 1e-8
    assert np.allclose(res.x, 0.0, atol=1e-4)
    assert res.success and res.nit == 500 and res.nfev == 50 * 501


def test_rosenbrock_4d_within_budget():
    # budget: 100 particles x 3000 iterations = 300,100 evaluations. The seeds' c = 2 with
    # inertia 0.9 -> 0.4 creeps along the valley (1e-4..1e-5 at this budget); c = 1.5 does not.
    res = minimize(rosenbrock, [(-5, 10)] * 4, n_particles=100, max_iter=3000, c1=1.5, c2=1.5,
                   seed=3)
    assert res.fun < 1e-4
    assert np.allclose(res.x, 1.0, atol=1e-2)


def test_rastrigin_2d_global_minimum_in_90_percent_of_seeds():
    hits = 0
    for seed in range(20):
        res = minimize(rastrigin, [(-5.12, 5.12)] * 2, n_particles=50, max_iter=200, seed=seed)
        hits += res.fun < 1e-6
    assert hits >= 18


def test_history_is_monotone_and_matches_fun():
    res = minimize(rastrigin, [(-5.12, 5.12)] * 3, max_iter=60, seed=1)
    assert res.history.shape == (61,)
    assert np.all(np.diff(res.history) <= 0)
    assert res.history[-1] == res.fun
    assert rastrigin(res.x[None])[0] == pytest.approx(res.fun)


def test_same_seed_bit_identical():
    a = minimize(rosenbrock, [(-2, 2)] * 5, max_iter=50, seed=42)
    b = minimize(rosenbrock, [(-2, 2)] * 5, max_iter=50, seed=42)
    c = minimize(rosenbrock, [(-2, 2)] * 5, max_iter=50, seed=43)
    assert np.array_equal(a.x, b.x) and a.fun == b.fun
    assert np.array_equal(a.history, b.history)
    assert not np.array_equal(a.x, c.x)
    assert a.seed == 42


def test_workers_path_equals_vectorized_path():
    bounds = [(-3, 3)] * 4
    ref = minimize(sphere, bounds, max_iter=40, seed=7)
    serial = minimize(sphere_one, bounds, max_iter=40, seed=7, vectorized=False)
    with ThreadPoolExecutor(2) as ex:
        mapped = minimize(sphere_one, bounds, max_iter=40, seed=7, vectorized=False,
                          workers=ex.map)
    pooled = minimize(sphere_one, bounds, max_iter=40, seed=7, vectorized=False, workers=2)
    for other in (serial, mapped, pooled):
        assert np.array_equal(other.x, ref.x)
        assert other.fun == ref.fun


def test_early_stop_on_stall():
    res = minimize(lambda X: np.ones(len(X)), [(0, 1)] * 2, max_iter=500, patience=10, seed=0)
    assert res.nit == 10
    assert "tol" in res.message


def test_no_early_stop_while_improving():
    res = minimize(sphere, [(-5, 5)] * 3, max_iter=100, patience=20, tol=1e-12, seed=0)
    assert res.nit == 100


def test_callback_sees_state_and_can_stop():
    seen = []

    def cb(state):
        seen.append((state.iteration, state.fun, state.positions.shape))
        return state.iteration == 5

    res = minimize(sphere, [(-1, 1)] * 3, n_particles=10, max_iter=100, callback=cb, seed=0)
    assert res.nit == 5 and res.message == "stopped by callback"
    assert [s[0] for s in seen] == [1, 2, 3, 4, 5]
    assert seen[-1][1] == res.fun and seen[0][2] == (10, 3)


def test_nonfinite_costs_never_crash_or_win():
    def cost(X):
        f = np.sum((X - 0.5) ** 2, axis=1)
        f[X[:, 0] < 0] = np.nan
        f[X[:, 1] < 0] = np.inf
        return f

    res = minimize(cost, [(-1, 1)] * 2, max_iter=80, seed=0)
    assert np.isfinite(res.fun) and res.fun < 1e-6
    all_bad = minimize(lambda X: np.full(len(X), np.nan), [(0, 1)], max_iter=3, seed=0)
    assert not all_bad.success and all_bad.fun == np.inf


def test_init_particles_are_used():
    target = np.array([0.123, -0.456])
    res = minimize(lambda X: np.sum((X - target) ** 2, axis=1), [(-1, 1)] * 2, n_particles=5,
                   max_iter=1, init=target, seed=0)
    assert np.array_equal(res.x, target) and res.fun == 0.0


def test_constant_inertia_and_schedule():
    assert np.array_equal(_inertia_schedule(1.0, 4), np.ones(4))
    w = _inertia_schedule((0.9, 0.6), 100)
    # the EHS paper's eq. (9): Q_i = Qmax - (Qmax - Qmin) i / imax
    assert w[0] == 0.9 and w[50] == pytest.approx(0.75) and w[-1] == pytest.approx(0.603)
    res = minimize(sphere, [(-1, 1)] * 2, inertia=0.7, max_iter=50, seed=0)
    assert res.fun < 1e-6


@settings(max_examples=25, deadline=None)
@given(
    lo=st.lists(st.floats(-100, 99), min_size=1, max_size=4),
    width=st.floats(0.01, 50),
    seed=st.integers(0, 2**16),
    v_max=st.one_of(st.none(), st.floats(0.01, 1.0)),
)
def test_bounds_respected_every_iteration(lo, width, seed, v_max):
    lo = np.array(lo)
    hi = lo + width
    bounds = np.column_stack([lo, hi])
    outside = []

    def cost(X):
        outside.append(bool(np.any(X < lo) or np.any(X > hi)))
        return np.sum(np.sin(3 * X) * X, axis=1)

    def cb(state):
        outside.append(bool(np.any(state.positions < lo) or np.any(state.positions > hi)))

    res = minimize(cost, bounds, n_particles=8, max_iter=15, v_max=v_max, callback=cb, seed=seed)
    assert not any(outside)
    assert np.all(res.x >= lo) and np.all(res.x <= hi)


def test_velocity_limit_is_a_fraction_of_range():
    steps = []
    prev = {}

    def cb(state):
        if "x" in prev:
            steps.append(np.max(np.abs(state.positions - prev["x"]), axis=0))
        prev["x"] = state.positions

    minimize(lambda X: -np.sum(X, axis=1), [(0, 100), (0, 1)], n_particles=6, max_iter=20,
             v_max=0.05, callback=cb, seed=0)
    steps = np.max(steps, axis=0)
    assert steps[0] <= 5.0 + 1e-12 and steps[1] <= 0.05 + 1e-12


def test_result_summary_plot_and_unpacking():
    res = minimize(sphere, [(-1, 1)] * 2, max_iter=10, seed=0, names=["kp", "ki"])
    assert isinstance(res, SwarmResult)
    x, fun = res
    assert fun == res.fun and np.array_equal(x, res.x)
    text = res.summary()
    assert "kp" in text and "evaluations 550" in text
    import matplotlib

    matplotlib.use("Agg")
    fig = res.plot(maximize=True)
    assert fig.axes[0].get_xlabel() == "iteration"


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"bounds": [1, 2, 3]}, r"bounds: expected shape \(n_dims, 2\)"),
        ({"bounds": [(0, 1, 2)]}, r"bounds: expected shape"),
        ({"bounds": [(1, 0)]}, r"bounds: lower >= upper for parameter 0"),
        ({"bounds": [(0, 1), (2, 2)], "names": ["kp", "ki"]},
         r"lower >= upper for parameter 1 \(ki\)"),
        ({"bounds": [(0, np.inf)]}, r"bounds: non-finite bound for parameter 0"),
        ({"bounds": [("a", "b")]}, r"bounds: expected a sequence"),
        ({"n_particles": 1}, r"n_particles: expected an integer >= 2"),
        ({"max_iter": 0}, r"max_iter: expected an integer >= 1"),
        ({"c1": -1.0}, r"c1: expected a non-negative number"),
        ({"c2": -0.1}, r"c2: expected a non-negative number"),
        ({"inertia": (0.9, -0.4)}, r"inertia: expected non-negative"),
        ({"inertia": -1.0}, r"inertia: expected a non-negative number"),
        ({"v_min": -0.1}, r"v_min: expected a non-negative number"),
        ({"v_max": 0.0}, r"v_max: expected > 0"),
        ({"init": [[1.0, 2.0, 3.0]]}, r"init: expected rows of length 2"),
        ({"workers": 2}, r"workers: only used with vectorized=False"),
        ({"patience": 0}, r"patience: expected an integer >= 1"),
        ({"seed": 1.5}, r"seed: expected an integer"),
    ],
)
def test_errors_name_the_parameter(kwargs, match):
    args = {"bounds": [(-1, 1), (-1, 1)]}
    args.update(kwargs)
    bounds = args.pop("bounds")
    with pytest.raises(ValueError, match=match):
        minimize(sphere, bounds, max_iter=args.pop("max_iter", 2), **args)


def test_cost_with_wrong_shape_is_an_error():
    with pytest.raises(ValueError, match=r"cost: expected 10 values for 10 particles"):
        minimize(lambda X: np.zeros(3), [(0, 1)], n_particles=10, max_iter=2)


def test_non_callable_cost_is_type_error():
    with pytest.raises(TypeError, match="cost: expected a callable"):
        minimize(3, [(0, 1)])
