"""The package's import layers: imports point down, and no module imports itself back.

A walk over the AST of every module under ``src/servotune``, counting the imports inside
functions and ``TYPE_CHECKING`` blocks too (a function-level import is still a dependency; it
only hides a cycle from the interpreter). The allowed edges are the table ``LAYERS`` below:
a module may import from its own layer or any layer below it, never above. To add a package,
give it a line in ``LAYERS`` (a dotted prefix; the longest matching prefix wins, so a
subpackage such as ``hil.rig`` belongs to ``hil`` unless it has a line of its own).
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
ROOT = SRC / "servotune"

#: layer of each package or module (relative to ``servotune``); higher imports lower
LAYERS: dict[str, int] = {
    # leaf helpers: numpy/scipy/python-control only
    "": 0,                      # servotune/__init__.py
    "_checks": 0,
    "lti": 0,
    "metrics": 0,
    "_plotting": 0,
    # building blocks
    "signals": 1,
    "models": 1,
    "controllers": 1,
    "sim": 1,
    "optim": 1,
    "report": 1,
    # the jobs: identify, tune, verify, run in the loop
    "ident": 2,
    "tune": 2,
    "robust": 2,
    "hil": 2,                   # hil.engine, hil.rig, hil.io, ... are inside it
    # on top of the loop: the live workbench, and the case studies
    "web": 3,
    "studies": 3,
    # the command line
    "commands": 4,
    "cli": 5,
    "__main__": 5,
}

#: edges forbidden even though the layers would allow them: (importer prefix, imported prefix)
FORBIDDEN: list[tuple[str, str]] = [
    ("models", "hil"),          # models describe the rig; the loop uses them, not back
]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES: dict[str, Path] = {module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _resolve(importer: str, is_pkg: bool, node: ast.ImportFrom) -> str | None:
    if node.level == 0:
        return node.module
    base = importer.split(".") if is_pkg else importer.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(name: str, path: Path) -> list[tuple[str, int, bool]]:
    """``(imported servotune module, line, inside a function)`` for every import in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_pkg = path.name == "__init__.py"
    out: list[tuple[str, int, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            nested = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            if isinstance(child, ast.Import):
                for a in child.names:
                    if a.name.split(".")[0] == "servotune":
                        out.append((_known(a.name), child.lineno, in_function))
            elif isinstance(child, ast.ImportFrom):
                target = _resolve(name, is_pkg, child)
                if target and target.split(".")[0] == "servotune":
                    for a in child.names:
                        # "from servotune.x import y": y may be a module or a name in x
                        sub = f"{target}.{a.name}"
                        out.append((sub if sub in MODULES else _known(target), child.lineno,
                                    in_function))
            visit(child, nested)

    visit(tree, False)
    return out


def _known(target: str) -> str:
    while target not in MODULES and "." in target:
        target = target.rsplit(".", 1)[0]
    return target


def layer_key(module: str) -> str:
    rel = module.split(".", 1)[1] if "." in module else ""
    if not rel:
        return ""
    parts = rel.split(".")
    for k in range(len(parts), 0, -1):  # the package itself ("") is no catch-all
        key = ".".join(parts[:k])
        if key in LAYERS:
            return key
    raise KeyError(module)


def _under(module: str, prefix: str) -> bool:
    rel = module.split(".", 1)[1] if "." in module else ""
    return rel == prefix or rel.startswith(prefix + ".")


def graph() -> dict[str, list[tuple[str, int, bool]]]:
    return {m: imports_of(m, p) for m, p in MODULES.items()}


GRAPH = graph()


def test_every_module_has_a_layer():
    missing = []
    for m in MODULES:
        try:
            layer_key(m)
        except KeyError:
            missing.append(m)
    assert not missing, f"modules without a line in LAYERS: {missing}"


def test_the_walk_sees_function_level_imports(tmp_path):
    # the walk is only worth something if it counts the hidden imports: check it on a
    # module written for the purpose
    probe = tmp_path / "_layers_probe.py"
    probe.write_text("import servotune.lti\n"
                     "def f():\n"
                     "    from servotune.sim import loop\n"
                     "    from . import metrics\n", encoding="utf-8")
    got = imports_of("servotune._layers_probe", probe)
    assert got == [("servotune.lti", 1, False), ("servotune.sim.loop", 3, True),
                   ("servotune.metrics", 4, True)]


def test_imports_point_down():
    bad = []
    for m, edges in GRAPH.items():
        lm = LAYERS[layer_key(m)]
        for target, line, in_fn in edges:
            lt = LAYERS[layer_key(target)]
            if lt > lm:
                where = "function-level " if in_fn else ""
                bad.append(f"{m}:{line} {where}imports {target} "
                           f"(layer {layer_key(target) or 'servotune'} = {lt} above "
                           f"{layer_key(m) or 'servotune'} = {lm})")
    assert not bad, "upward imports:\n" + "\n".join(bad)


@pytest.mark.parametrize(("importer", "imported"), FORBIDDEN)
def test_forbidden_edges(importer, imported):
    bad = [f"{m}:{line} imports {t}" for m, edges in GRAPH.items() if _under(m, importer)
           for t, line, _ in edges if _under(t, imported)]
    assert not bad, "\n".join(bad)


def test_only_the_cli_imports_commands():
    bad = [f"{m}:{line}" for m, edges in GRAPH.items()
           for t, line, _ in edges
           if _under(t, "commands") and not (_under(m, "commands") or m in (
               "servotune.cli", "servotune.__main__"))]
    assert not bad, "commands imported outside the CLI: " + ", ".join(bad)


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for root in edges:
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(edges.get(w, ())))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def test_cycle_finder_finds_a_planted_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles():
    edges: dict[str, set[str]] = defaultdict(set)
    for m, es in GRAPH.items():
        edges[m]
        for t, _, _ in es:
            if t != m:
                edges[m].add(t)
    cycles = _cycles(dict(edges))
    assert not cycles, "import cycles (function-level imports included):\n" + "\n".join(
        " <-> ".join(c) for c in cycles)


def _unexplained_function_imports(path: Path) -> list[int]:
    """Lines of function-level imports with no reason comment (on the line, on the line
    above, or above the run of imports it belongs to)."""
    src = path.read_text(encoding="utf-8").split("\n")
    tree = ast.parse("\n".join(src))
    lines: list[int] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            nested = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            if in_function and isinstance(child, ast.Import | ast.ImportFrom):
                lines.append(child.lineno)
            visit(child, nested)

    visit(tree, False)
    bad = []
    for n in lines:
        k = n
        while True:
            here, above = src[k - 1], src[k - 2].strip()
            if "#" in here or above.startswith("#"):
                break
            if above.startswith(("import ", "from ")) or above.endswith(","):
                k -= 1  # part of a run of imports: the run's comment counts
                continue
            bad.append(n)
            break
    return bad


def test_function_level_imports_say_why():
    bad = [f"{m}:{n}" for m, p in MODULES.items()
           for n in _unexplained_function_imports(p)]
    assert not bad, ("function-level imports are for optional dependencies and start-up "
                     "time, with a one-line reason comment: " + ", ".join(bad))
