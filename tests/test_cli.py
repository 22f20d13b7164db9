"""The servotune command: version, help, and one-line user errors with exit code 2."""

from __future__ import annotations

import subprocess
import sys

import pytest

import servotune
from servotune.cli import main


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"servotune {servotune.__version__}"


def test_help_lists_reproduce(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    assert "reproduce" in capsys.readouterr().out


def test_no_command_prints_help_and_exits_2(capsys):
    assert main([]) == 2
    assert "usage" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv",
    [["--bogus"], ["reproduce", "nonsense"], ["reproduce", "--seed", "x"], ["no-such-command"]],
)
def test_bad_arguments_one_line_exit_2(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_console_script_user_error_has_no_traceback():
    proc = subprocess.run([sys.executable, "-m", "servotune.cli", "reproduce", "--seed", "x"],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1
    assert "invalid int value" in proc.stderr


def test_warnings_are_one_line(monkeypatch, capsys):
    import warnings

    import servotune.commands.reproduce as reproduce

    def fake_run(args):
        warnings.warn("--realtime: CPU pinning not granted", RuntimeWarning, stacklevel=1)
        return 0

    monkeypatch.setattr(reproduce, "run", fake_run)
    assert main(["reproduce", "ehs"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["servotune: warning: --realtime: CPU pinning not granted"]


def test_closed_stdout_pipe_is_not_a_traceback():
    # `servotune rig info | head -1`: the reader closes the pipe while the table is written
    proc = subprocess.Popen([sys.executable, "-m", "servotune.cli", "rig", "info"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 141
    assert "Traceback" not in err and "BrokenPipe" not in err
