"""Write the API reference pages (``docs/api/*.rst``) from the ``__all__`` of the package.

Every public module (a module of ``servotune`` with an ``__all__``, outside ``commands``
and not private) contributes its ``__all__``; each object is documented once, under the
module that defines it when that module is public, else under the first public module
that exports it. One page per sub-package (``servotune.ident``, ``servotune.hil``, ...) plus
one for the top-level modules. The pages are generated at every build (``conf.py`` calls
:func:`write_pages`) and are not committed, so new code joins the reference by itself.
"""

from __future__ import annotations

import functools
import importlib
import inspect
import pkgutil
from dataclasses import dataclass, field
from pathlib import Path

PACKAGE = "servotune"
#: modules that are the command line, not the library (documented by the CLI reference)
EXCLUDED = ("servotune.commands", "servotune.cli", "servotune.__main__")


@dataclass
class Entry:
    """One documented object: where it is documented and how."""

    module: str          # the module it is documented under
    name: str            # its name in that module
    kind: str            # "class" | "function" | "data"
    exported_by: list[str] = field(default_factory=list)

    @property
    def target(self) -> str:
        return f"{self.module}.{self.name}"


def _public(name: str) -> bool:
    return (not any(name == e or name.startswith(e + ".") for e in EXCLUDED)
            and not any(part.startswith("_") for part in name.split(".")[1:]))


@functools.cache
def _public_modules() -> tuple[str, ...]:
    return tuple(_find_public_modules())


def public_modules() -> list[str]:
    """Names of the public modules with an ``__all__``, sorted (computed once)."""
    return list(_public_modules())


def _find_public_modules() -> list[str]:
    """Names of the public modules with an ``__all__``, sorted."""
    root = importlib.import_module(PACKAGE)
    names = [PACKAGE] + [m.name for m in pkgutil.walk_packages(root.__path__, PACKAGE + ".")]
    out = []
    for name in names:
        if not _public(name):
            continue
        try:
            mod = importlib.import_module(name)
        except ImportError:  # an optional dependency missing: not documented in this build
            continue
        if hasattr(mod, "__all__"):
            out.append(name)
    return sorted(out)


def _kind(obj) -> str:
    if inspect.isclass(obj):
        return "class"
    if inspect.isfunction(obj) or inspect.isbuiltin(obj) or callable(obj):
        return "function"
    return "data"


def collect() -> dict[str, Entry]:
    """Every public object, keyed by the dotted name it is documented under (computed once)."""
    return dict(_collect())


@functools.cache
def _collect() -> dict[str, Entry]:
    modules = public_modules()
    by_id: dict[int, Entry] = {}
    data: dict[str, Entry] = {}
    for modname in modules:
        mod = importlib.import_module(modname)
        for name in mod.__all__:
            if name.startswith("__"):
                continue
            obj = getattr(mod, name)
            kind = _kind(obj)
            if kind == "data" or inspect.ismodule(obj):
                if inspect.ismodule(obj):
                    continue
                e = data.setdefault(f"{modname}.{name}", Entry(modname, name, "data"))
                e.exported_by.append(modname)
                continue
            home = getattr(obj, "__module__", modname)
            qual = getattr(obj, "__qualname__", name)
            if home in modules and "." not in qual and getattr(
                    importlib.import_module(home), qual, None) is obj:
                e = by_id.setdefault(id(obj), Entry(home, qual, kind))
            else:
                e = by_id.setdefault(id(obj), Entry(modname, name, kind))
            e.exported_by.append(modname)
    entries = {e.target: e for e in by_id.values()}
    for target, e in data.items():
        # a constant re-exported by its package is documented where it is defined
        if any(o.module.startswith(e.module) and o.target != target and o.name == e.name
               and o.kind == "data" for o in data.values() if len(o.module) > len(e.module)):
            continue
        entries[target] = e
    return entries


def summary_line(obj) -> str:
    """The first sentence of ``obj``'s docstring, safe to drop into a table cell.

    Sphinx's autosummary cuts sentences inside inline literals (``a .. b``) and breaks the
    build with -W; this keeps whole literals and falls back to plain text when the markup is
    unbalanced.
    """
    doc = inspect.getdoc(obj) or ""
    para = " ".join(doc.split("\n\n", 1)[0].split())
    out, i, in_lit = [], 0, False
    while i < len(para):
        if para.startswith("``", i):
            in_lit = not in_lit
            out.append("``")
            i += 2
            continue
        ch = para[i]
        out.append(ch)
        i += 1
        if ch == "." and not in_lit and (i == len(para) or para[i] == " "):
            break
    text = "".join(out).strip()
    if text.count("``") % 2 or text.replace("``", "").count("`") % 2 or text.endswith(":"):
        text = text.replace("`", "").rstrip(":")
    return text


def _page_of(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2]) if len(parts) > 1 else PACKAGE


def _is_package(name: str) -> bool:
    return hasattr(importlib.import_module(name), "__path__")


def pages() -> dict[str, str]:
    """File name -> reStructuredText of every API page, and the API index."""
    entries = collect()
    modules = public_modules()
    groups: dict[str, list[str]] = {}
    for m in modules:
        page = _page_of(m) if _is_package(_page_of(m)) else PACKAGE
        groups.setdefault(page, []).append(m)
    out: dict[str, str] = {}
    for page, mods in sorted(groups.items()):
        title = f"``{page}``" if page != PACKAGE else "Top-level modules"
        lines = [title, "=" * len(title), ""]
        if page != PACKAGE:
            lines += [f".. automodule:: {page}", "   :no-members:", ""]
            mods = [m for m in mods if m != page]
        for m in mods:
            own = sorted((e for e in entries.values() if e.module == m),
                         key=lambda e: ({"class": 0, "function": 1, "data": 2}[e.kind], e.name))
            if not own and m not in groups.get(page, []):
                continue
            sub = f"``{m}``"
            lines += [sub, "-" * len(sub), "", f".. automodule:: {m}", "   :no-members:", ""]
            if not own:
                continue
            lines += [f".. currentmodule:: {m}", "", ".. list-table::", "   :widths: 30 70",
                      "   :class: api-summary", ""]
            for e in own:
                obj = getattr(importlib.import_module(m), e.name, None)
                lines += [f"   * - :py:obj:`{e.name}`",
                          f"     - {summary_line(obj) if e.kind != 'data' else ''}".rstrip()]
            lines += [""]
            for e in own:
                if e.kind == "class":
                    lines += [f".. autoclass:: {e.name}", "   :members:", "   "
                              ":show-inheritance:", ""]
                elif e.kind == "function":
                    lines += [f".. autofunction:: {e.name}", ""]
                else:
                    lines += [f".. autodata:: {e.name}", "   :no-value:", ""]
        filename = "toplevel.rst" if page == PACKAGE else page.replace(".", "_") + ".rst"
        out[filename] = "\n".join(lines)
    names = sorted(out)
    index = ["API reference", "=============", "",
             "Generated from the docstrings of every public module (its ``__all__``). "
             "Each object is documented once, under the module that defines it.", "",
             ".. toctree::", "   :maxdepth: 1", ""] + [f"   {n[:-4]}" for n in names] + [""]
    out["index.rst"] = "\n".join(index)
    return out


def write_pages(directory: Path) -> list[Path]:
    """Write :func:`pages` into ``directory``, rewriting only files whose text changed."""
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    wanted = pages()
    for name, text in wanted.items():
        p = directory / name
        if not p.exists() or p.read_text() != text:
            p.write_text(text)
        written.append(p)
    for stale in directory.glob("*.rst"):
        if stale.name not in wanted:
            stale.unlink()
    return written


def aliases() -> dict[str, str]:
    """Every ``module.name`` of a public ``__all__`` -> where that object is documented."""
    entries = collect()
    by_id = {}
    for e in entries.values():
        if e.kind != "data":
            by_id[id(getattr(importlib.import_module(e.module), e.name))] = e.target
    data = {e.target: e for e in entries.values() if e.kind == "data"}
    out = {}
    for modname in public_modules():
        mod = importlib.import_module(modname)
        for name in getattr(mod, "__all__", []):
            obj = getattr(mod, name, None)
            if id(obj) in by_id and not isinstance(obj, int | float | str | bool | tuple):
                out[f"{modname}.{name}"] = by_id[id(obj)]
            elif f"{modname}.{name}" in data:
                out[f"{modname}.{name}"] = f"{modname}.{name}"
            else:  # a constant re-exported by its package: documented where it is defined
                home = [t for t, e in data.items() if e.name == name
                        and e.module.startswith(modname + ".")
                        and getattr(importlib.import_module(e.module), name, None) is obj]
                if home:
                    out[f"{modname}.{name}"] = home[0]
    return out


def canonical(dotted: str) -> str | None:
    """Where the object at ``dotted`` (e.g. ``servotune.hil.io.udp.LinkLost``) is documented.

    Imports the longest module prefix and walks the attributes; methods and attributes of a
    documented class map to the class's documented name plus the member.
    """
    parts = dotted.split(".")
    if parts[0] != PACKAGE:
        return None
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        rest = parts[i:]
        try:
            for j, attr in enumerate(rest):
                owner = obj
                obj = getattr(obj, attr)
                if inspect.isclass(owner) and j:
                    # a member of a class: documented under the class's documented name
                    home = canonical(".".join(parts[:i] + rest[:j]))
                    return f"{home}.{'.'.join(rest[j:])}" if home else None
        except AttributeError:
            return None
        if inspect.ismodule(obj):
            return obj.__name__
        home = getattr(obj, "__module__", None)
        qual = getattr(obj, "__qualname__", None)
        if home and qual and (inspect.isclass(obj) or inspect.isfunction(obj)):
            return _documented_name(obj) or f"{home}.{qual}"
        return None
    return None


def _documented_name(obj) -> str | None:
    global _BY_ID
    if _BY_ID is None:
        _BY_ID = {}
        for e in collect().values():
            if e.kind != "data":
                _BY_ID[id(getattr(importlib.import_module(e.module), e.name))] = e.target
    return _BY_ID.get(id(obj))


_BY_ID: dict[int, str] | None = None
