"""``servotune tune pid | cascade | rules``."""

import json

import pytest

from servotune.cli import main


@pytest.fixture()
def plant_file(rls_plant_file):
    return rls_plant_file


def test_tune_pid_writes_controller_with_figures(tmp_path, plant_file, capsys):
    out = tmp_path / "pid.json"
    png = tmp_path / "pid.png"
    rc = main(["tune", "pid", "--plant", plant_file, "--particles", "20", "--iterations", "40",
               "--seed", "1", "--out", str(out), "--plot", str(png)])
    assert rc == 0
    d = json.loads(out.read_text())
    assert d["type"] == "pid" and d["dt"] == 0.001 and d["umax"] == 5.0
    for key in ("criterion", "criterion_value", "ms", "gm_db", "pm_deg", "overshoot_percent",
                "settling_time_s"):
        assert key in d
    assert d["ms"] <= 1.6 + 1e-9
    assert png.stat().st_size > 1000
    assert "Ms" in capsys.readouterr().out


def test_tune_cascade_cli(tmp_path, plant_file):
    out = tmp_path / "cascade.json"
    rc = main(["tune", "cascade", "--plant", plant_file, "--mode", "simultaneous",
               "--particles", "20", "--iterations", "30", "--seed", "2", "--quiet",
               "--out", str(out)])
    d = json.loads(out.read_text())
    assert d["type"] == "cascade" and "outer" in d and "inner" in d
    assert rc == (0 if d["stable"] else 1)


def test_tune_cascade_both_reports_winner(tmp_path, plant_file, capsys):
    out = tmp_path / "cascade.json"
    main(["tune", "cascade", "--plant", plant_file, "--mode", "both", "--particles", "16",
          "--iterations", "15", "--seed", "3", "--out", str(out)])
    text = capsys.readouterr().out
    assert "winner:" in text and "sequential" in text and "simultaneous" in text
    assert json.loads(out.read_text())["mode"] in ("sequential", "simultaneous")


def test_tune_pid_with_load_disturbance(tmp_path, plant_file):
    out = tmp_path / "pid.json"
    assert main(["tune", "pid", "--plant", plant_file, "--particles", "10", "--iterations",
                 "10", "--seed", "1", "--load", "0.5@1.0", "--quiet", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["stable"]


def test_tune_rules_prints_table(tmp_path, plant_file, capsys):
    js = tmp_path / "table.json"
    rc = main(["tune", "rules", "--plant", plant_file, "--seed-gains", "--no-pso",
               "--json", str(js)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "Cohen-Coon" in text and "UNSTABLE" in text and "thesis ZN (Table 5.8)" in text
    assert len(json.loads(js.read_text())["rows"]) == 8


@pytest.mark.parametrize("argv, msg", [
    (["tune", "pid", "--plant", "missing.json", "--out", "x.json"], "not found"),
    (["tune", "pid", "--plant", "{plant}", "--bounds", "kp=3:1", "--out", "x.json"],
     "bounds"),
    (["tune", "pid", "--plant", "{plant}", "--criterion", "nope", "--out", "x.json"],
     "criterion"),
    (["tune", "pid", "--plant", "{plant}", "--ms-max", "abc", "--out", "x.json"], "ms-max"),
    (["tune", "cascade", "--plant", "{plant}", "--mode", "x", "--out", "x.json"], "mode"),
    (["tune", "pid", "--plant", "{plant}", "--load", "big", "--out", "x.json"], "--load"),
    (["tune", "pid", "--plant", "{plant}", "--load", "0.5@nan", "--out", "x.json"],
     "--load: expected a finite VOLTS and 0 <= T0 < --t-end"),
    (["tune", "pid", "--plant", "{plant}", "--load", "0.5@5", "--out", "x.json"],
     "0 <= T0 < --t-end (2 s)"),
    (["tune", "pid", "--plant", "{plant}", "--out", "{file}/x.json"],
     "--out: cannot write"),
    (["tune", "pid", "--plant", "{plant}", "--out", "sub"], "--out: sub is a directory"),
    (["tune", "pid", "--plant", "{plant}", "--out", "x.json", "--plot", "x.txt"],
     "--plot: expected a figure file"),
    (["tune", "rules", "--plant", "{plant}", "--no-pso", "--json", "{file}/t.json"],
     "--json: cannot write"),
    (["tune", "cascade", "--plant", "{plant}", "--out", "x.json", "--plot", "{file}/p.png"],
     "--plot: cannot write"),
    (["tune", "pid", "--plant", "sub", "--out", "x.json"], "plant file: sub is a directory"),
])
def test_user_errors_are_one_line(argv, msg, plant_file, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "file").write_text("{}")
    (tmp_path / "sub").mkdir()
    argv = [a.replace("{plant}", plant_file).replace("{file}", "file") for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert msg in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("plant, msg", [
    ({"type": "tf", "num": [], "den": [1, 1], "dt": 0.001}, "plant: num must have a nonzero"),
    ({"type": "tf", "num": [0, 0], "den": [1, 1], "dt": 0.001}, "plant: num must have a nonzero"),
    ({"type": "tf", "num": [1, 2, 3], "den": [1, 1], "dt": 0.001}, "plant: improper"),
    ({"type": "tf", "num": [1], "den": [0, 0], "dt": 0.001}, "plant: den must not be all zeros"),
    ([1, 2], "plant: expected a JSON object"),
])
def test_bad_plant_files_are_one_line(plant, msg, tmp_path, capsys):
    p = tmp_path / "p.json"
    p.write_text(json.dumps(plant))
    rc = main(["tune", "pid", "--plant", str(p), "--out", str(tmp_path / "c.json")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and msg in err
