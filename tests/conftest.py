"""Fixtures shared across the suite.

``browser``: Debian's chromium driven through Playwright (Playwright's own browser download is
not reachable here, so the executable is passed explicitly). CI installs chromium before the
tests; a missing browser is an error, not a skip, so the browser tests cannot silently vanish.
"""

from __future__ import annotations

import shutil
import tempfile

import pytest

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
