"""Hostile and mistaken inputs: one-line error naming the problem, exit 2, nothing written.

Each case is a regression test of a traceback, hang, MemoryError or silently wrong result
found by trying bad files, absurd sizes and wrong shapes on the command line and the library.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from servotune.cli import main


@pytest.fixture
def pid_dict():
    from servotune.controllers.pid import PID

    return PID(1.71, 1.14, 0.0231, dt=0.001, umin=-5.0, umax=5.0).to_dict()


def _write(path, obj):
    path.write_text(json.dumps(obj))
    return path


def _exit2(argv, capsys, *needles):
    """Run the CLI; assert exit 2 with one line on stderr containing every needle."""
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert rc == 2, err
    assert len(lines) == 1 and lines[0].startswith("servotune: error: "), err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


# -- JSON files ----------------------------------------------------------------------------

DEEP = "[" * 200_000 + "]" * 200_000


@pytest.mark.parametrize("role", ["controller", "plant", "safety", "rig params", "summary",
                                  "results"])
def test_deeply_nested_json_is_one_line_from_the_one_reader(tmp_path, role):
    from servotune._checks import read_json_file

    p = tmp_path / "deep.json"
    p.write_text(DEEP)
    with pytest.raises(ValueError, match=f"{p}: JSON nested too deeply to read"):
        read_json_file(p, role)


def test_deeply_nested_json_on_every_cli_reader(tmp_path, pid_dict, capsys):
    deep = tmp_path / "deep.json"
    deep.write_text(DEEP)
    pid = _write(tmp_path / "pid.json", pid_dict)
    log = tmp_path / "run.csv"
    log.write_text("t,r,y,u,v,d\n0.0,5,5,0,5,0\n0.001,5,5,0,5,0\n")
    for argv in (["hil", "run", "--controller", deep],
                 ["hil", "run", "--controller", pid, "--safety", deep],
                 ["tune", "pid", "--plant", deep, "--out", tmp_path / "o.json"],
                 ["rig", "record", "--params", deep, "--out", tmp_path / "r.csv"],
                 ["hil", "compare", log, "--controller", pid, "--plant", deep]):
        _exit2(argv, capsys, "nested too deeply")
    # a study's results.json nested too deeply is treated as absent (start afresh), and a
    # run log's summary is read by the same reader
    from servotune.commands.reproduce import _previous
    from servotune.hil.log import read_summary

    assert _previous(deep) == {}
    with pytest.raises(ValueError, match="nested too deeply"):
        read_summary(deep)


def test_json_with_a_utf8_bom_is_accepted(tmp_path, pid_dict):
    from servotune._checks import read_json_file
    from servotune.controllers.base import load_controller
    from servotune.hil.safety import SafetyConfig

    p = tmp_path / "pid.json"
    p.write_bytes(b"\xef\xbb\xbf" + json.dumps(pid_dict).encode())
    assert load_controller(p).kp == pytest.approx(1.71)
    s = tmp_path / "safety.json"
    s.write_bytes(b"\xef\xbb\xbf" + b'{"rail_time": 1.0}')
    assert SafetyConfig.from_dict(read_json_file(s, "safety")).rail_time == 1.0


def test_huge_json_is_refused_by_size_before_reading(tmp_path):
    from servotune.models.io import load_plant

    p = tmp_path / "plant.json"
    with open(p, "wb") as fh:  # 200 MB, sparse: nothing is written or read
        fh.truncate(200 * 2**20)
    with pytest.raises(ValueError, match=r"200\.0 MB, larger than the 16 MB a plant file"):
        load_plant(p)


def test_huge_polynomial_order_is_refused(tmp_path):
    from servotune.models.io import MAX_ORDER, load_plant, plant_from_dict

    with pytest.raises(ValueError, match=f"den has 2,000,001 entries; the order is limited "
                                         f"to {MAX_ORDER}"):
        plant_from_dict({"type": "tf", "num": [1.0], "den": [0.0] * 2_000_000 + [1.0]})
    p = _write(tmp_path / "p.json", {"type": "tf", "num": [1.0], "den": [1.0] * 5000})
    with pytest.raises(ValueError, match="den has 5,000 entries"):
        load_plant(p)
    A = np.eye(1001).tolist()
    with pytest.raises(ValueError, match="each dimension is limited to 1000"):
        plant_from_dict({"type": "ss", "A": A, "B": [[0.0]] * 1001, "C": [[0.0] * 1001]})


def test_json_booleans_are_not_gains(tmp_path, pid_dict, capsys):
    from servotune.controllers.pid import PID
    from servotune.hil.safety import SafetyConfig

    with pytest.raises(ValueError, match="ki: expected a number, got the boolean True"):
        PID.from_dict({**pid_dict, "ki": True})
    with pytest.raises(ValueError, match="rail_time: expected a number, got the boolean"):
        SafetyConfig.from_dict({"rail_time": False})
    p = _write(tmp_path / "pid.json", {**pid_dict, "kd": True})
    _exit2(["hil", "run", "--fast", "--controller", p, "--log", tmp_path / "x.csv"], capsys,
           "kd: expected a number, got the boolean True")
    assert not (tmp_path / "x.csv").exists()


def test_pid_file_needs_kp_and_refuses_misspelt_keys(tmp_path, pid_dict, capsys):
    from servotune.controllers.base import controller_from_dict

    no_kp = {k: v for k, v in pid_dict.items() if k != "kp"}
    with pytest.raises(ValueError, match="pid: missing key 'kp'"):
        controller_from_dict(no_kp)
    for bad, good in (("kP", "kp"), ("Ki", "ki"), ("umax ", "umax"), ("antiwindp", "antiwindup")):
        d = dict(pid_dict)
        d[bad] = d.pop(good)
        with pytest.raises(ValueError, match=f"pid: unknown key '{bad}' \\(did you mean "
                                             f"'{good}'\\?\\)"):
            controller_from_dict(d)
    # metadata keys of tuned files stay allowed
    meta = {**pid_dict, "criterion": "itae", "ms": 1.6, "source": "x", "stable": True}
    assert controller_from_dict(meta).kp == pytest.approx(1.71)
    # a cascade names the loop
    cas = {"type": "cascade", "dt": 0.001, "outer": {"kp": 1.0}, "inner": {"kP": 2.0}}
    with pytest.raises(ValueError, match="cascade: inner: pid: unknown key 'kP'"):
        controller_from_dict(cas)
    p = _write(tmp_path / "pid.json", no_kp)
    _exit2(["hil", "run", "--fast", "--controller", p], capsys, "missing key 'kp'")


# -- sizes: checked before allocating --------------------------------------------------------

def test_absurd_run_lengths_are_refused_with_the_limit(tmp_path, pid_dict, capsys):
    pid = _write(tmp_path / "pid.json", pid_dict)
    model = _write(tmp_path / "g.json", {"type": "tf", "num": [0.0, 0.01], "den": [1.0, -0.99],
                                         "dt": 0.001})
    _exit2(["hil", "run", "--fast", "--controller", pid, "--duration", "1e9", "--log",
            tmp_path / "h.csv"], capsys, "1e+12 samples", "limit of 20,000,000")
    _exit2(["tune", "pid", "--plant", model, "--t-end", "1e9", "--out", tmp_path / "t.json"],
           capsys, "t_end, dt", "limit of 1,000,000")
    _exit2(["rig", "record", "--dt", "1e-9", "--out", tmp_path / "r.csv"], capsys,
           "2e+10 samples", "at most 2e+07")
    _exit2(["rig", "record", "--dt", "1e6", "--duration", "2e6", "--out", tmp_path / "r.csv"],
           capsys, "dt: expected a sampling period <= 1 s")
    assert list(tmp_path.iterdir()) and not any(
        (tmp_path / n).exists() for n in ("h.csv", "t.json", "r.csv"))


def test_library_size_limits():
    from servotune import signals
    from servotune.models.pneumatic import PneumaticRig
    from servotune.optim.pso import minimize

    with pytest.raises(ValueError, match=r"n_particles: 3e\+09 swarm coordinates "
                                         r"\(1,000,000,000 particles x 3 dimensions\), more "
                                         r"than the limit of 10,000,000"):
        minimize(lambda X: X.sum(axis=1), [(-1, 1)] * 3, n_particles=10**9)
    with pytest.raises(ValueError, match="duration, dt"):
        signals.time_vector(1e9, 1e-3)
    with pytest.raises(ValueError, match="n: .* more than the limit"):
        signals.prbs(10**10)
    with pytest.raises(ValueError, match="dt: 1e\\+06 s in one step of the rig model"):
        PneumaticRig().step(5.0, 1e6)


# -- files ----------------------------------------------------------------------------------

def test_csv_with_a_stray_double_quote_names_the_row(tmp_path, capsys):
    from servotune.ident.data import load_data

    rows = "".join(f"{k * 1e-3:.3f},1,2\n" for k in range(3, 50_000))  # > csv field limit
    for text in ('t,u,y\n0,1,2\n0.001,"1,2\n0.002,1,2\n', 't,u,y\n0,1,2\n0.001,"1,2\n' + rows):
        p = tmp_path / "q.csv"
        p.write_text(text)
        with pytest.raises(ValueError, match=r"q\.csv: row 3: a double quote opens a field "
                                             r"that is never closed"):
            load_data(p, t="t")
    _exit2(["identify", p, "--t", "t", "--out", tmp_path / "m.json"], capsys, "row 3")
    assert not (tmp_path / "m.json").exists()


# -- silent wrong results and misleading messages --------------------------------------------

def test_robust_margin_of_a_siso_controller_on_the_mimo_plant(tmp_path, capsys):
    k = _write(tmp_path / "k.json", {"type": "tf", "num": [1.0, 1.0], "den": [1.0, 0.0]})
    _exit2(["robust", "margin", "--plant", "ehs", "--controller", k], capsys,
           "K: a 1x1 controller (outputs x inputs) for a plant with 2 outputs and 2 inputs; "
           "expected 2x2")


def test_rls_update_never_turns_the_estimate_into_nan():
    from servotune.ident.arx import RLS

    rls = RLS(2, 2, 1, dt=0.001)
    rng = np.random.default_rng(0)
    for _ in range(50):
        rls.update(rng.normal(), rng.normal())
    theta, P = rls.params_.copy(), rls.P_.copy()
    with pytest.raises(ValueError, match="u_k: 1e\\+308 is too large for the recursion"):
        rls.update(1e308, 1e308)
    assert np.array_equal(rls.params_, theta) and np.array_equal(rls.P_, P)
    # P unbounded under forgetting without excitation: the overflowing update is undone
    rls = RLS(2, 2, 1, dt=0.001, forgetting=0.5)
    with pytest.raises(ValueError, match="overflows the recursion .* the estimate is "
                                         "unchanged"):
        for _ in range(2000):
            rls.update(0.0, 0.0)
    assert np.all(np.isfinite(rls.P_)) and np.all(np.isfinite(rls.params_))


def test_arx_overflow_is_not_reported_as_missing_excitation():
    from servotune.ident.arx import ARX

    rng = np.random.default_rng(0)
    u = rng.normal(size=400) * 1e200
    with pytest.raises(ValueError, match="overflow the regressor") as ei:
        ARX(2, 2, 1).fit(u, np.roll(u, 1) * 0.5)
    assert "persistently" not in str(ei.value)


def test_pid_step_refuses_nan():
    from servotune.controllers.pid import PID

    pid = PID(1.0, 1.0, dt=0.001)
    pid.step(1.0, 0.0)
    i = pid.i_state
    for r, y in ((math.nan, 0.0), (0.0, math.inf)):
        with pytest.raises(ValueError, match="pid.step: expected finite r and y"):
            pid.step(r, y)
    assert pid.i_state == i


def test_hil_compare_with_a_mimo_plant_says_so(tmp_path, pid_dict, capsys):
    import control as ct

    from servotune.models.io import save_plant

    plant = save_plant(ct.ss(-np.eye(2) * 0.5, np.eye(2), np.eye(2), np.zeros((2, 2)), 0.001),
                       tmp_path / "mimo.json")
    pid = _write(tmp_path / "pid.json", pid_dict)
    log = tmp_path / "run.csv"
    log.write_text("t,r,y,u,v,d\n0.0,5,5,0,5,0\n0.001,5,5,0,5,0\n")
    _exit2(["hil", "compare", log, "--controller", pid, "--plant", plant], capsys,
           "plant: 2 inputs, but the controller (PID) has 1 output")


def test_wrong_x0_shape_names_the_state_dimension():
    import control as ct

    from servotune.controllers.pid import PID
    from servotune.sim.loop import simulate

    G = ct.ss([[0.9, 0.1], [0.0, 0.8]], [[0.0], [1.0]], [[1.0, 0.0]], [[0.0]], 0.001)
    with pytest.raises(ValueError, match=r"x0: expected 2 initial state values \(the plant's "
                                         r"state dimension\), got shape \(3,\)"):
        simulate(PID(1.0, dt=0.001), G, np.ones(10), x0=[0.0, 1.0, 2.0])
    assert simulate(PID(1.0, dt=0.001), G, np.ones(10), x0=[[0.0], [1.0]]).y.shape[0] == 10


def test_reproduce_out_with_results_json_a_directory_fails_at_once(tmp_path, capsys):
    (tmp_path / "results.json").mkdir()
    _exit2(["reproduce", "pneumatic", "--quick", "--quiet", "--out", tmp_path], capsys,
           "results.json is a directory")
