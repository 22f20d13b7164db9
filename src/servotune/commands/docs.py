"""``servotune docs``: where the HTML manual is, or open it; it never builds anything.

The manual is the Sphinx site under ``docs/`` of a source checkout, built with
``python -m sphinx -b html docs docs/_build/html``. An editable install finds it next to the
package sources; a packager may install it under ``<prefix>/share/doc/servotune/html``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

#: the build command, run from the top of a source checkout
BUILD_COMMAND = "python -m sphinx -b html docs docs/_build/html"


def candidate_paths() -> list[Path]:
    """Where the built manual's ``index.html`` may be, most specific first.

    Returns
    -------
    list of pathlib.Path
        The source checkout's ``docs/_build/html/index.html`` (an editable install), then
        ``<prefix>/share/doc/servotune/html/index.html``.
    """
    # loaded on use: the CLI starts without it
    import servotune

    checkout = Path(servotune.__file__).resolve().parents[2]
    return [checkout / "docs" / "_build" / "html" / "index.html",
            Path(sys.prefix) / "share" / "doc" / "servotune" / "html" / "index.html"]


def find_docs() -> Path | None:
    """The built manual's ``index.html``, or None when it is not built.

    Returns
    -------
    pathlib.Path or None
        The first of :func:`candidate_paths` that exists.
    """
    return next((p for p in candidate_paths() if p.is_file()), None)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "docs", help="print the path of the HTML manual, or open it (--open)",
        description="Print the path of the built HTML manual (user guide, CLI and API "
                    "reference). Nothing is built: in a source checkout build it first with "
                    f"'{BUILD_COMMAND}'.")
    p.add_argument("--open", action="store_true",
                   help="open the manual in the default web browser instead of printing "
                        "its path")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    index = find_docs()
    if index is None:
        checkout = candidate_paths()[0].parents[2]
        print("servotune: the HTML manual is not built", file=sys.stderr)
        if (checkout / "docs" / "conf.py").is_file():
            print(f"build it from the source checkout ({checkout}) with: {BUILD_COMMAND}",
                  file=sys.stderr)
        else:
            print(f"build it from a source checkout of servotune with: {BUILD_COMMAND}",
                  file=sys.stderr)
        return 1
    if args.open:
        import webbrowser  # only when asked: it may start a browser

        if not webbrowser.open(index.as_uri()):
            print(f"servotune: no web browser found; open {index} by hand", file=sys.stderr)
            return 1
        print(f"opened {index}")
        return 0
    print(index)
    return 0
