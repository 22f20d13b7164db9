"""Sphinx configuration of the servotune manual.

Build from the top of the source tree::

    python -m sphinx -W --keep-going -b html docs docs/_build/html

The API pages (``api/*.rst``) are written from the package's ``__all__`` at every build
(``_apigen.py``); the CLI reference is generated from ``servotune.cli.build_parser``; the
benchmark page from ``bench/results/*.json``.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
# the source tree's package first, so the manual documents this checkout
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(HERE))

import _apigen  # noqa: E402

import servotune  # noqa: E402

project = "servotune"
author = "the servotune authors"
copyright = "2026, the servotune authors"
release = version = servotune.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "numpydoc",
    "myst_parser",
    "sphinxarg.ext",
    "_benchpage",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store", "**/README.md"]
templates_path = []

# MyST: `(label)=` targets, $math$, definition lists, and anchors for every heading down to
# level 3 so pages can link to `page.md#a-heading` (other pages join the glob toctrees)
myst_enable_extensions = ["colon_fence", "dollarmath", "deflist", "attrs_inline",
                          "substitution"]
# the UDP protocol page is written by the rig-protocol work; link to it once it is there
myst_substitutions = {
    "rig_protocol": ("{doc}`the UDP rig protocol </reference/rig-protocol>`"
                     if (HERE / "reference" / "rig-protocol.md").exists()
                     else "the UDP rig protocol (``docs/reference/rig-protocol.md``)"),
}
myst_heading_anchors = 3

# numpydoc renders Parameters / Returns; the class member tables would duplicate :members:
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False
numpydoc_validation_checks: set[str] = set()

autodoc_default_options = {"member-order": "bysource"}
autodoc_typehints = "none"          # the numpydoc sections carry the types
autodoc_preserve_defaults = True    # show `dt=0.001`, not an evaluated repr


html_theme = "pydata_sphinx_theme"
html_title = f"servotune {release}"
html_static_path = ["_static"]
html_theme_options = {
    "navigation_depth": 3,
    "show_toc_level": 2,
    "secondary_sidebar_items": ["page-toc"],
}
html_last_updated_fmt = None

nitpicky = True
nitpick_ignore_regex = [
    # types named in prose of docstrings and in signatures of other libraries
    (r"py:.*", r"(numpy|np|scipy|control|ct|matplotlib|pathlib|argparse|collections|typing"
               r"|dask|distributed|aiohttp|pyarrow|nidaqmx)(\..*)?"),
    (r"py:.*", r"(array_like|ArrayLike|optional|callable|Callable|Any|Path|Figure|Axes"
               r"|ndarray|TransferFunction|StateSpace|LTI|Iterable|Sequence|Mapping)"),
    (r"py:.*", r"(int|float|str|bool|dict|list|tuple|bytes|None|object|type|complex)"),
    # private helpers, and fitted attributes (``stages_``) that are documented in prose
    (r"py:.*", r"servotune\._.*|.*\._\w+|.*\.\w+_"),
]

#: dotted name an object is reachable under -> the dotted name it is documented under
_ALIASES: dict[str, str] = {}


def _generate(app):
    _apigen.write_pages(HERE / "api")
    _ALIASES.clear()
    _ALIASES.update(_apigen.aliases())


def _resolve_alias(app, env, node, contnode):
    """Resolve ``ARX`` in ``servotune.ident``'s docstring, ``servotune.controllers.PID``, ...

    Docstrings name objects by the short or re-exported name a user imports; the reference
    documents each object once, where it is defined. Resolve through the import path.
    """
    if node.get("refdomain") != "py":
        return None
    target = node["reftarget"].lstrip("~.")
    module = node.get("py:module") or ""
    klass = node.get("py:class") or ""
    tries = [target]
    if module:
        parts = module.split(".")
        scopes = [f"{module}.{klass}"] if klass else []
        scopes += [".".join(parts[:i]) for i in range(len(parts), 0, -1)]
        tries = [f"{s}.{target}" for s in scopes] + tries
    if "." not in target:  # a short name documented exactly once, e.g. ``PneumaticRig``
        same = [t for t in set(_ALIASES.values()) if t.rsplit(".", 1)[-1] == target]
        tries += same if len(same) == 1 else []
    for name in tries:
        canonical = _ALIASES.get(name) or _apigen.canonical(name)
        if canonical and canonical != node["reftarget"]:
            py = env.get_domain("py")
            found = py.resolve_xref(env, node["refdoc"], app.builder, node["reftype"],
                                    canonical, node, contnode)
            if found is None:  # e.g. :func: naming a class: try any object type
                found = next((n for _, n in py.resolve_any_xref(
                    env, node["refdoc"], app.builder, canonical, node, contnode)), None)
            if found is not None:
                return found
    # an object that exists but is not part of the documented API (a module constant, a
    # helper outside __all__): show the name as written, without a link
    for name in tries:
        if _exists(name, attribute=node["reftype"] == "attr"):
            return contnode
    return None


def _exists(dotted: str, attribute: bool = False) -> bool:
    """Whether ``dotted`` names a servotune object; with ``attribute``, an attribute of an
    existing class counts (instance attributes set in ``__init__`` cannot be looked up)."""
    import importlib
    import inspect

    parts = dotted.split(".")
    if parts[0] != "servotune":
        return False
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        try:
            for attr in parts[i:]:
                obj = getattr(obj, attr)
        except AttributeError:
            # a dataclass field or an instance attribute set in __init__
            owner = obj
            last = parts[-1]
            fields = getattr(owner, "__dataclass_fields__", {}) or {}
            if attribute and inspect.isclass(owner) and parts.index(attr) == len(parts) - 1:
                return True
            return last in fields or last in getattr(owner, "__annotations__", {})
        return True
    return False


def setup(app):
    app.connect("builder-inited", _generate)
    app.connect("missing-reference", _resolve_alias)
    return {"parallel_read_safe": True}
