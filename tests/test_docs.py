"""The manual and the user-facing text: API coverage, forbidden strings, commands, the build.

- every public object (the ``__all__`` of every public module) is in the API reference;
- no user-facing text names a development machine's path, an internal issue number, or the
  two source documents by anything but their names: the help of every command, the README,
  the manual's pages, ``rig info`` output (the report is checked in test_reproduce.py);
- every ``servotune`` command shown in the README and the manual parses;
- the README is a front door: at most 200 lines, both documents cited, its links resolve;
- (slow) the manual builds with warnings as errors and documents every public object.
"""

from __future__ import annotations

import argparse
import importlib
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "docs"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import _apigen  # noqa: E402

import docs_examples  # noqa: E402
from servotune.cli import build_parser, main  # noqa: E402

#: what no user-facing text may contain: machine paths, internal tickets, document codes
FORBIDDEN = re.compile(r"/work/|/root/|/tmp/\S*venv|\bissue #\d|\bissue reference\b"
                       r"|\bseed 00[01]\b", re.I)

PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md"),
                *(ROOT / "docs" / "guide").glob("*.md"),
                *(ROOT / "docs" / "reference").glob("*.md")])


def forbidden_in(text: str) -> list[str]:
    """The lines of ``text`` with a forbidden string."""
    return [line.strip() for line in text.splitlines() if FORBIDDEN.search(line)]


def _parsers(parser: argparse.ArgumentParser, path=("servotune",)):
    yield " ".join(path), parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield from _parsers(child, (*path, name))


def test_forbidden_pattern_catches_what_it_should():
    bad = ["see issue #5", "/work/venv/bin/python", "seed 001 Table 5.4", "Seed 000",
           "/tmp/x/.venv/bin/servotune", "/root/.cache"]
    assert all(forbidden_in(b) for b in bad)
    assert not forbidden_in("--seed 1; the pneumatic thesis; /tmp/out/index.html")


def test_every_public_object_is_in_the_api_reference():
    pages = "\n".join(_apigen.pages().values())
    documented = set(re.findall(r"^\.\. auto(?:class|function|data):: (\S+)", pages, re.M))
    modules = {}
    for block in re.split(r"^\.\. currentmodule:: ", pages, flags=re.M)[1:]:
        mod = block.split("\n", 1)[0].strip()
        for name in re.findall(r"^\.\. auto(?:class|function|data):: (\S+)", block, re.M):
            modules[f"{mod}.{name}"] = True
    aliases = _apigen.aliases()
    missing = []
    for modname in _apigen.public_modules():
        mod = importlib.import_module(modname)
        for name in mod.__all__:
            obj = getattr(mod, name)
            if name.startswith("__") or isinstance(obj, type(sys)):
                continue
            target = aliases.get(f"{modname}.{name}", f"{modname}.{name}")
            if target not in modules:
                missing.append(f"{modname}.{name}")
    assert documented and not missing, f"not in the API reference: {missing}"


def test_command_help_has_no_internal_references():
    bad = []
    for name, parser in _parsers(build_parser()):
        bad += [f"{name}: {line}" for line in forbidden_in(parser.format_help())]
    assert not bad, "\n".join(bad)


def test_every_option_names_its_default():
    missing = []
    for name, parser in _parsers(build_parser()):
        for a in parser._actions:
            if (a.option_strings and not a.required and a.nargs != 0
                    and a.help != argparse.SUPPRESS and "default" not in (a.help or "")):
                missing.append(f"{name} {a.option_strings[0]}")
    assert not missing, missing


def test_help_says_where_the_manual_is(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "servotune docs" in capsys.readouterr().out


def test_docs_command_prints_the_built_manual_or_how_to_build_it(capsys):
    from servotune.commands import docs

    rc = main(["docs"])
    out, err = capsys.readouterr()
    if docs.find_docs() is None:
        assert rc == 1 and "python -m sphinx -b html docs docs/_build/html" in err
    else:
        assert rc == 0 and out.strip().endswith("index.html") and Path(out.strip()).is_file()


def test_pages_have_no_internal_references():
    bad = [f"{p.relative_to(ROOT)}: {line}" for p in PAGES for line in forbidden_in(p.read_text())]
    assert not bad, "\n".join(bad)


def test_docstrings_name_the_documents():
    # help() and the API reference show docstrings as written: the documents by name there
    # too, and no internal references
    src = ROOT / "src" / "servotune"
    bad = [f"{p.relative_to(ROOT)}: {line}" for p in sorted(src.rglob("*.py"))
           for line in forbidden_in(p.read_text())]
    assert not bad, "\n".join(bad)


def test_rig_info_has_no_internal_references(capsys):
    assert main(["rig", "info"]) == 0
    assert not forbidden_in(capsys.readouterr().out)


def test_every_command_shown_in_readme_and_manual_parses():
    parser = build_parser()
    bad = []
    for page in PAGES:
        text = page.read_text()
        commands = [ex.command for ex in docs_examples.examples(page)]
        # ```bash blocks and the README's indented set-up commands too
        for block in re.findall(r"^```bash\n(.*?)^```", text, re.M | re.S):
            commands += [ln.split("#")[0].strip() for ln in block.splitlines()]
        for cmd in commands:
            words_all = shlex.split(cmd, comments=True)
            parts, cur = [], []
            for w in words_all:
                if w in ("&&", ";", "&", "|", "||"):
                    parts.append(cur)
                    cur = []
                else:
                    cur.append(w.rstrip(";&"))
            parts.append(cur)
            for words in parts:
                if not words:
                    continue
                part = " ".join(words)
                prog = Path(words[0]).name
                if prog == "python" and words[1:3] == ["-m", "servotune"]:
                    words, prog = words[2:], "servotune"
                if prog != "servotune" or any(w.startswith("[") for w in words):
                    continue  # not servotune, or a usage synopsis ("[--method ...]")
                try:
                    parser.parse_args(words[1:])
                except BaseException as e:  # UsageError, or SystemExit from --help
                    if not (isinstance(e, SystemExit) and e.code == 0):
                        bad.append(f"{page.relative_to(ROOT)}: {part}: {e}")
    assert not bad, "\n".join(bad)


def test_readme_is_a_front_door():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    assert ("P. Olranthichachat and S. Kaitwanidvilai, \"Design of Optimal Robust PI\n"
            "  Controller for Electro-Hydraulic Servo System\", *Engineering Letters* 19:3, 2011"
            in text)
    assert "B. S. Taha, \"Hardware-in-the-loop for the design and\n  implementation of servo " \
           "pneumatic system\", MSc thesis, University of Jordan, 2010" in text
    assert "source .venv/bin/activate" in text and ".venv/bin/servotune" in text
    links = re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", text)
    assert links and all((ROOT / link).exists() for link in links), links


@pytest.mark.slow
def test_the_manual_builds_without_warnings(tmp_path):
    out = tmp_path / "html"
    proc = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b",
                           "html", str(ROOT / "docs"), str(out)], capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    api = "\n".join(p.read_text() for p in (out / "api").glob("*.html"))
    targets = [e.target for e in _apigen.collect().values()]
    missing = [t for t in targets if f'id="{t}"' not in api]
    assert not missing, f"public objects without an entry in the built API pages: {missing}"
    cli = (out / "reference" / "cli.html").read_text()
    assert all(f'id="servotune-{c}"' in cli for c in ("identify", "tune-pid", "hil-run", "docs"))
    assert not forbidden_in((out / "index.html").read_text())
