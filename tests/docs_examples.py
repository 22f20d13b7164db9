"""Run the commands of the README and the manual's pages, check what they print.

A page's examples are MyST/Markdown ``console`` blocks: a line ``$ servotune ...`` (or
``$ python ...``; ``\\`` continues it) is a command, the lines after it up to the next
command are output the command must print. Every shown output line must appear in the
real output, in order, with numbers equal to 1 part in 1000 (a PSO result or a fit is
deterministic for a given seed, up to floating-point summation order); ``...`` stands for
lines left out. Commands run in one scratch directory per page, in page order, so a page
can use the files its earlier commands wrote.
"""

from __future__ import annotations

import math
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_BLOCK = re.compile(r"^```(?:console|shell-session)\s*\n(.*?)^```", re.M | re.S)
_NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")


@dataclass
class Example:
    """One command of a page and the output lines it must print."""

    command: str
    expected: list[str] = field(default_factory=list)
    line: int = 0

    def argv(self) -> list[str]:
        words = shlex.split(self.command)
        if words[0] == "servotune":
            return [sys.executable, "-m", "servotune", *words[1:]]
        if words[0] == "python":
            return [sys.executable, *words[1:]]
        raise ValueError(f"line {self.line}: only servotune and python commands run: "
                         f"{self.command!r}")


def examples(path: Path) -> list[Example]:
    """The commands of the ``console`` blocks of a Markdown page, in order."""
    text = path.read_text()
    out: list[Example] = []
    for block in _BLOCK.finditer(text):
        first = text.count("\n", 0, block.start()) + 2
        pending = None
        for i, raw in enumerate(block.group(1).splitlines()):
            if pending is not None:
                pending.command += " " + raw.strip().rstrip("\\").strip()
                if not raw.rstrip().endswith("\\"):
                    out.append(pending)
                    pending = None
                continue
            if raw.startswith("$ "):
                ex = Example(raw[2:].rstrip("\\").strip(), line=first + i)
                if raw.rstrip().endswith("\\"):
                    pending = ex
                else:
                    out.append(ex)
            elif out and raw.strip():
                out[-1].expected.append(raw.rstrip())
    return out


class _Num(float):
    """A number as printed: its value and the unit of its last printed digit."""

    def __new__(cls, text: str):
        self = super().__new__(cls, float(text))
        mantissa, _, exp = text.lower().partition("e")
        decimals = len(mantissa.split(".")[1]) if "." in mantissa else 0
        self.ulp = 10.0 ** (int(exp or 0) - decimals)
        return self


def _tokens(line: str):
    parts = []
    pos = 0
    for m in _NUMBER.finditer(line):
        parts.append(line[pos:m.start()])
        parts.append(_Num(m.group()))
        pos = m.end()
    parts.append(line[pos:])
    return [p for p in parts if p != ""]


def same_line(expected: str, actual: str, rel: float = 1e-3) -> bool:
    """``expected`` and ``actual`` agree: same words, numbers within ``rel``.

    An expected line ending in ``...`` only has to match the start of the actual line.
    """
    prefix = expected.rstrip().endswith("...")
    if prefix:
        expected = expected.rstrip()[:-3]
    a, b = _tokens(" ".join(expected.split())), _tokens(" ".join(actual.split()))
    if prefix:
        if len(b) < len(a):
            return False
        b = b[:len(a)]
        if a and isinstance(a[-1], str) and isinstance(b[-1], str):
            if not b[-1].startswith(a[-1].rstrip()):
                return False
            a, b = a[:-1], b[:-1]
    if len(a) != len(b):
        return False
    for x, y in zip(a, b, strict=True):
        if isinstance(x, float) and isinstance(y, float):
            # equal to 1 part in 1/rel, or at the precision the page shows the number with
            # (the page may show fewer digits than the command prints)
            half_unit = 0.5 * getattr(x, "ulp", 0.0) * 1.0001
            if not (math.isclose(x, y, rel_tol=rel, abs_tol=1e-12) or abs(x - y) <= half_unit):
                return False
        elif x != y:
            return False
    return True


def check_output(ex: Example, output: str) -> list[str]:
    """Problems: expected lines not found (in order) in ``output``."""
    lines = output.splitlines()
    at = 0
    problems = []
    for want in ex.expected:
        if want.strip() == "...":
            continue
        for j in range(at, len(lines)):
            if same_line(want, lines[j]):
                at = j + 1
                break
        else:
            problems.append(f"line {ex.line}: `{ex.command}` did not print {want!r}")
    return problems


def run_page(path: Path, workdir: Path, timeout: float = 900.0) -> list[str]:
    """Run every command of ``path`` in ``workdir``; the problems found (empty: all good)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep
               + os.environ.get("PYTHONPATH", ""), MPLBACKEND="Agg")
    problems = []
    for ex in examples(path):
        proc = subprocess.run(ex.argv(), cwd=workdir, env=env, capture_output=True, text=True,
                              timeout=timeout)
        if proc.returncode != 0:
            problems.append(f"line {ex.line}: `{ex.command}` exited {proc.returncode}: "
                            f"{proc.stderr.strip()[-500:]}")
            break
        problems += check_output(ex, proc.stdout)
    return problems
