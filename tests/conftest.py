"""Fixtures shared across the suite, and the ``realtime`` marker's retry.

- ``browser``: Debian's chromium driven through Playwright (Playwright's own browser download
  is not reachable here, so the executable is passed explicitly). CI installs chromium before
  the tests; a missing browser is an error, not a skip, so the browser tests cannot silently
  vanish.
- Shared plants and files: ``rls_plant`` (the pneumatic thesis' RLS model, Ts = 1 ms),
  ``ehs`` (the EHS paper's plant and weights), ``rls_plant_file`` (that model saved as JSON),
  ``seed_pid`` / ``seed_pid_json`` (the thesis' Table 5.4 PID, valve limits +/-5 V).
- ``@pytest.mark.realtime``: a test that asserts on wall-clock timing (a UDP link, a paced
  loop). On a loaded machine such a check can fail for reasons that are not the code's; the
  test is then run once more and the first failure's reason is printed (terminal and the
  report's "realtime retry" section). A second failure fails the test.
"""

from __future__ import annotations

import shutil
import tempfile

import pytest
from _pytest.runner import runtestprotocol

# -- the realtime marker: one retry, with the reason printed -----------------------------


def _reason(report) -> str:
    crash = getattr(report.longrepr, "reprcrash", None)
    text = crash.message if crash is not None else str(report.longrepr)
    return text.strip().splitlines()[0][:300] if text.strip() else "failed"


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_protocol(item, nextitem):
    if item.get_closest_marker("realtime") is None:
        return None
    hook = item.ihook
    hook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
    reports = runtestprotocol(item, nextitem=nextitem, log=False)
    failed = [r for r in reports if r.failed]
    if failed:
        reason = _reason(failed[0])
        line = f"[realtime] {item.nodeid}: wall-clock check failed, retried once: {reason}"
        tr = item.config.pluginmanager.get_plugin("terminalreporter")
        if tr is not None:
            tr.write_line("")
            tr.write_line(line, yellow=True)
        reports = runtestprotocol(item, nextitem=nextitem, log=False)
        for r in reports:
            r.sections.append(("realtime retry", line))
    for r in reports:
        hook.pytest_runtest_logreport(report=r)
    hook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)
    return True


# -- shared plants and controller files ------------------------------------------------


@pytest.fixture(scope="session")
def rls_plant():
    """The pneumatic thesis' identified RLS model (discrete, Ts = 1 ms)."""
    from servotune.models.catalog import seed001_rls_model

    return seed001_rls_model()


@pytest.fixture(scope="session")
def ehs():
    """``(G, W1, W2)``: the EHS paper's plant and loop-shaping weights."""
    from servotune.models.hydraulic import ehs_plant, ehs_weights

    return (ehs_plant(), *ehs_weights())


@pytest.fixture
def rls_plant_file(tmp_path, rls_plant):
    """The RLS model saved as a plant JSON file (path as str)."""
    from servotune.models.io import save_plant

    return str(save_plant(rls_plant, tmp_path / "model.json"))


@pytest.fixture
def seed_pid():
    """The pneumatic thesis' Table 5.4 PID, valve deviation limited to the 0-10 V range."""
    from servotune.controllers.pid import PID

    return PID(1.5, 4.7568, 0.00062219, dt=0.001, umin=-5, umax=5)


@pytest.fixture
def seed_pid_json(tmp_path, seed_pid):
    """:func:`seed_pid` saved as a controller JSON file."""
    from servotune.controllers.base import save_controller

    return save_controller(seed_pid, tmp_path / "pid.json")

#: flags for a headless chromium on a machine with a closed network: without the
#: background-networking ones chromium keeps trying (and failing) to reach its services
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def chromium_path() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        pytest.fail("chromium not found: install Debian's chromium (apt-get install chromium); "
                    ".ci/run does this")
    return path


@pytest.fixture(scope="session")
def browser():
    """A headless chromium (Playwright ``Browser``) for the whole session, closed at the end."""
    from playwright import sync_api  # the dev extra has it; imported here to keep start-up fast
    with tempfile.TemporaryDirectory(prefix="servotune-chromium-") as profile:
        with sync_api.sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(
                profile, executable_path=chromium_path(), args=CHROMIUM_ARGS, headless=True)
            try:
                yield ctx
            finally:
                ctx.close()
