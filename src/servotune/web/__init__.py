"""The live workbench: a page served from the loop's host, with a scope, gains, profiles,
recordings and E-stop, all behind a small JSON API and a WebSocket frame stream.

Needs the ``web`` extra (aiohttp and uplot-python): ``pip install 'servotune[web]'``.

- :mod:`servotune.web.ring`: the bounded, drop-oldest shared-memory channel loop -> web;
- :mod:`servotune.web.frames`: min/max decimation per pixel column;
- :mod:`servotune.web.validate`: the server-side checks of every command;
- :mod:`servotune.web.server`: the aiohttp application (its own process);
- :mod:`servotune.web.session`: the loop side (observers, command bridge, web process).
"""

from __future__ import annotations

import importlib.util

__all__ = ["require_web", "MISSING_EXTRA"]

MISSING_EXTRA = ("the live page needs the web extra (aiohttp, uplot-python): "
                 "pip install 'servotune[web]'")


def require_web() -> None:
    """Raise ValueError naming the ``web`` extra when aiohttp or uplot-python is missing."""
    for module in ("aiohttp", "uplot"):
        if importlib.util.find_spec(module) is None:
            raise ValueError(f"{MISSING_EXTRA} ({module} is not installed)")
