"""PSO tuning: the issue's reference case on the thesis' RLS model, cascade modes, options."""

import math

import numpy as np
import pytest

from servotune.controllers import PID, CascadePID
from servotune.models.catalog import seed001_rls_model
from servotune.signals import reference
from servotune.sim import simulate
from servotune.tune import performance, robustness, tune_cascade, tune_pid
from servotune.tune.pid import parse_bounds

DT = 0.001
G = seed001_rls_model()
SEED_GAINS = (1.5, 4.7568, 0.00062219)   # the pneumatic thesis' Table 5.4


@pytest.fixture(scope="module")
def seed_case():
    pid = PID(*SEED_GAINS, dt=DT, umin=-5, umax=5)
    _, r = reference("step", 2.0, DT)
    sim = simulate(pid, G, r)
    return performance(sim), robustness(pid, G)


@pytest.fixture(scope="module")
def tuned():
    return tune_pid(G, "step", criterion="itae", t_end=2.0, umin=-5, umax=5, ms_max=1.6,
                    n_particles=40, max_iter=200, patience=100, seed=7)


def test_reference_case_seed_gains(seed_case):
    perf, rob = seed_case
    assert rob.stable
    assert rob.ms == pytest.approx(1.23, abs=0.01)
    assert perf.settling_time == pytest.approx(1.1, abs=0.05)


def test_reference_case_servotune_beats_seed_by_three_orders(tuned, seed_case):
    perf, _ = seed_case
    assert tuned.stable and tuned.feasible
    assert tuned.ms <= 1.6
    assert tuned.value < perf.itae / 1000
    assert tuned.settling_time < 0.05
    # the reported figures are those of an independent evaluation
    sim = simulate(tuned.controller, G, reference("step", 2.0, DT)[1])
    assert performance(sim).itae == pytest.approx(tuned.value, rel=1e-12)
    rob = robustness(tuned.controller, G)
    assert (rob.ms, rob.gm_db, rob.pm_deg) == pytest.approx((tuned.ms, tuned.gm_db,
                                                             tuned.pm_deg))
    assert tuned.gm_db > 6 and tuned.pm_deg > 30
    rep = tuned.report()
    assert rep["criterion"] == "itae" and rep["feasible"] and rep["ms"] == tuned.ms
    assert "Ms" in tuned.summary()


def test_tuning_is_reproducible_and_pruning_changes_nothing():
    opts = dict(n_particles=20, max_iter=40, patience=None, seed=3)
    a = tune_pid(G, **opts)
    b = tune_pid(G, **opts)
    c = tune_pid(G, prune=False, **opts)
    np.testing.assert_array_equal(a.swarm.x, b.swarm.x)
    np.testing.assert_array_equal(a.swarm.x, c.swarm.x)
    np.testing.assert_array_equal(a.swarm.history, c.swarm.history)


def test_constraint_off_allows_higher_ms():
    free = tune_pid(G, ms_max=None, n_particles=30, max_iter=120, patience=None, seed=1)
    assert free.stable and free.feasible and free.ms_max is None
    assert free.ms > 1.6   # ITAE alone pushes the loop past the default constraint


def test_tight_constraint_is_met_or_reported():
    res = tune_pid(G, ms_max=1.3, n_particles=30, max_iter=100, seed=2)
    assert res.stable
    assert res.feasible == (res.ms <= 1.3)
    if not res.feasible:
        assert "WARNING" in res.summary()
    assert res.ms < 1.35


@pytest.mark.parametrize("mode", ["sequential", "simultaneous"])
def test_cascade_modes(mode):
    res = tune_cascade(G, mode=mode, n_particles=30, max_iter=80, patience=40, seed=1)
    assert isinstance(res.controller, CascadePID)
    assert res.mode == mode
    assert set(res.gains) == {"outer", "inner"}
    # only the sequential design runs a separate swarm for the inner loop
    assert (res.inner_swarm is not None) == (mode == "sequential")
    assert res.stable
    rob = robustness(res.controller, G)
    assert rob.stable and rob.ms == pytest.approx(res.ms)
    assert math.isfinite(res.value)


def test_bounds_parsing_and_errors():
    b = parse_bounds("kp=0:10, kd=0:0.01", {"kp": (0, 50), "ki": (0, 200), "kd": (0, 0.05)})
    np.testing.assert_array_equal(b, [[0, 10], [0, 200], [0, 0.01]])
    with pytest.raises(ValueError, match="unknown gain"):
        tune_pid(G, bounds="kq=0:1", max_iter=1)
    with pytest.raises(ValueError, match="lower >= upper"):
        tune_pid(G, bounds={"kp": (5, 1)}, max_iter=1)
    with pytest.raises(ValueError, match=">= 0"):
        tune_pid(G, bounds="kp=-1:1", max_iter=1)
    with pytest.raises(ValueError, match="ms_max"):
        tune_pid(G, ms_max=0.9, max_iter=1)
    with pytest.raises(ValueError, match="criterion"):
        tune_pid(G, criterion="speed", max_iter=1)
    with pytest.raises(ValueError, match="mode"):
        tune_cascade(G, mode="both", max_iter=1)
    with pytest.raises(TypeError, match="plant"):
        tune_pid(object(), max_iter=1)
    import control as ct
    with pytest.raises(ValueError, match="dt"):
        tune_pid(ct.tf([1], [1, 1]), max_iter=1)


def test_tuning_result_plot(tuned):
    import matplotlib

    matplotlib.use("Agg")
    fig = tuned.plot()
    assert len(fig.axes) == 3


def test_cascade_with_measured_velocity_channel():
    import control as ct

    # outputs [position, velocity] of a damped mass, with feedthrough on both channels
    A = np.array([[1.0, DT], [0.0, 0.98]])
    B = np.array([[0.0], [0.05]])
    plant = ct.ss(A, B, np.eye(2), np.array([[0.002], [0.01]]), DT)
    res = tune_cascade(plant, mode="simultaneous", velocity="measured", n_particles=20,
                       max_iter=30, seed=0, bounds_outer="kp=0:50,ki=0:10,kd=0:0.1",
                       bounds_inner="kp=0:5,ki=0:50,kd=0:0.01")
    assert res.stable and res.controller.velocity == "measured"
    assert res.simulation.y.shape[1] == 2
    with pytest.raises(ValueError, match="position, velocity"):
        tune_cascade(G, velocity="measured", max_iter=1)


@pytest.mark.slow
def test_default_budget_is_the_seeds_with_early_stop(seed_case):
    perf, _ = seed_case
    res = tune_pid(G, seed=0)          # 200 x 5000 (the pneumatic thesis' Table 5.3), patience 200
    assert res.swarm.nit < 5000 and "over 200 iterations" in res.swarm.message
    assert res.swarm.nfev == 200 * (res.swarm.nit + 1)
    assert res.feasible and res.value < perf.itae / 1000 and res.settling_time < 0.05


def test_speed_profile_reference_is_a_move_from_rest():
    res = tune_pid(G, "speed", t_end=3.0, n_particles=16, max_iter=20, seed=0)
    r = res.simulation.r
    assert r[0] == 0.0 and r[-1] == pytest.approx(6.0)   # 1 -> 7 cm, as a deviation
    assert res.stable


def test_horizon_shorter_than_ten_samples_is_refused():
    import control as ct

    g = ct.tf([0.001], [1, -1.9, 0.9], 0.001)
    with pytest.raises(ValueError, match=r"t_end: 0.0005 s is 0 samples at dt = 0.001 s; the "
                                         r"criterion needs at least 10 \(t_end >= 0.01 s\)"):
        tune_pid(g, "step", t_end=0.0005, n_particles=4, max_iter=2)


def test_bounds_list_of_wrong_length_is_named():
    import control as ct

    g = ct.tf([0.1], [1, -0.9], 0.01)
    with pytest.raises(ValueError, match=r"bounds: expected 3 \(lower, upper\) pairs, one for "
                                         r"each of kp, ki, kd, got 1"):
        tune_pid(g, bounds=[(0, 1)], n_particles=4, max_iter=2)


def test_load_disturbance_of_the_wrong_length_is_named():
    import control as ct

    g = ct.tf([0.1], [1, -0.9], 0.01)
    with pytest.raises(ValueError, match=r"load_disturbance: expected a scalar or 201 samples "
                                         r"\(one per reference sample\), got shape \(3,\)"):
        tune_pid(g, load_disturbance=np.ones(3), n_particles=4, max_iter=2)
