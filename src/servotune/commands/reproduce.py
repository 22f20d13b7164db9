"""``servotune reproduce``: the source documents' case studies end to end, with a report.

``servotune reproduce [ehs|pneumatic|all] --out DIR [--quick] [--seed N] [--quiet]`` runs
each study's ``run(out_dir, *, quick, seed, log) -> dict`` (``servotune.studies.<name>``),
isolating failures: a study that raises, or is not installed in this build, is recorded
with its reason and the others still run. After every study ``DIR/results.json`` (all
numbers of all studies) and ``DIR/index.html`` (the self-contained report) are rewritten,
so an interrupted run still leaves a readable report. Entries of studies that were not
run this time but sit in an existing ``DIR/results.json`` are kept, so ``reproduce ehs``
then ``reproduce pneumatic`` into the same directory gives the full report.

Exit code 0 only when every requested study ran and every one of its stages succeeded.
"""

from __future__ import annotations

import argparse
import importlib
import platform
import sys
import time
import traceback
from pathlib import Path
from typing import Any

from servotune import __version__

#: study name -> module with ``run(out_dir, *, quick, seed, log) -> dict``
STUDIES = {"ehs": "servotune.studies.ehs", "pneumatic": "servotune.studies.pneumatic"}

#: a study's status when it did not say: "partial" as soon as one stage failed
_FAILED_STAGE = {"failed", "error"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="run the case studies of the EHS paper and the pneumatic "
                        "thesis and write a report")
    p.add_argument("study", nargs="?", default="all", choices=[*STUDIES, "all"],
                   help="which study (default: all)")
    p.add_argument("--out", default="reproduce-out", help="output directory (default: "
                   "reproduce-out)")
    p.add_argument("--quick", action="store_true", help="reduced budgets, shorter runs")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def study_status(result: dict[str, Any]) -> str:
    """``result["status"]`` if set, else ``"partial"`` when a stage failed, else ``"ok"``."""
    if result.get("status"):
        return str(result["status"])
    stages = result.get("stages") or []
    return "partial" if any(s.get("status") in _FAILED_STAGE for s in stages) else "ok"


def _previous(path: Path) -> dict[str, Any]:
    # loaded on use: the CLI starts without it
    from servotune._checks import read_json_file

    try:
        old = read_json_file(path, "results")
    except (OSError, ValueError):  # missing, malformed, too deep, too large: start afresh
        return {}
    studies = old.get("studies") if isinstance(old, dict) else None
    return studies if isinstance(studies, dict) else {}


def run(args: argparse.Namespace) -> int:
    # loaded on use: the CLI starts without it
    from servotune.report.html import build_report

    # loaded on use: the CLI starts without it
    from servotune.report.results import to_jsonable, write_json

    if args.seed < 0:
        raise ValueError(f"--seed: expected a non-negative integer, got {args.seed}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out: {out} exists and is not a directory")
    if (out / "results.json").is_dir():  # found now, not after the studies have run
        raise ValueError(f"--out: {out / 'results.json'} is a directory; the results file "
                         f"goes there")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"--out: cannot create directory {out} ({e.strerror or e})") from None
    names = list(STUDIES) if args.study == "all" else [args.study]

    def log(msg: str) -> None:
        if not args.quiet:
            print(msg, flush=True)

    results_path = out / "results.json"
    studies: dict[str, Any] = {k: v for k, v in _previous(results_path).items()
                               if k in STUDIES and k not in names}
    command = "servotune reproduce " + " ".join(
        [args.study, "--out", str(out)] + (["--quick"] if args.quick else [])
        + ["--seed", str(args.seed)])
    t_start = time.perf_counter()

    def write(done: bool) -> None:
        ordered = {k: studies[k] for k in STUDIES if k in studies}
        meta = {"command": command, "servotune": __version__, "quick": bool(args.quick),
                "seed": int(args.seed), "python": platform.python_version(),
                "machine": f"{platform.machine()}, {platform.system()}",
                "elapsed_s": round(time.perf_counter() - t_start, 2),
                "complete": done}
        write_json({**meta, "ok": all(study_status(s) == "ok" for s in ordered.values()),
                    "studies": ordered}, results_path)
        build_report(ordered, out, meta=meta)

    ok = True
    for name in names:
        t0 = time.perf_counter()
        try:
            module = importlib.import_module(STUDIES[name])
        except ModuleNotFoundError as e:
            if e.name != STUDIES[name]:
                raise
            msg = "not available in this version of servotune"
            print(f"study {name}: {msg}", file=sys.stderr)
            studies[name] = {"status": "unavailable", "error": msg}
            ok = False
            write(False)
            continue
        log(f"== study {name}{' (quick)' if args.quick else ''}, seed {args.seed}")
        try:
            result = to_jsonable(module.run(out, quick=args.quick, seed=args.seed, log=log))
        except Exception as e:  # one failed study must not stop the others
            tb = traceback.format_exc()
            (out / name).mkdir(exist_ok=True)
            (out / name / "error.txt").write_text(tb)
            print(f"study {name}: FAILED: {type(e).__name__}: {e} "
                  f"(traceback in {out / name / 'error.txt'})", file=sys.stderr)
            studies[name] = {"status": "failed", "error": f"{type(e).__name__}: {e}",
                             "seconds": round(time.perf_counter() - t0, 2)}
            ok = False
            write(False)
            continue
        result.setdefault("quick", bool(args.quick))
        result.setdefault("seed", int(args.seed))
        result["seconds"] = round(time.perf_counter() - t0, 2)
        status = study_status(result)
        result["status"] = status
        studies[name] = result
        for s in result.get("stages") or []:
            if s.get("status") in _FAILED_STAGE:
                print(f"study {name}: stage {s.get('name')} FAILED: {s.get('message', '')}",
                      file=sys.stderr)
        if status != "ok":
            ok = False
        log(f"== study {name}: {status} in {result['seconds']:.1f} s")
        write(False)
    write(True)
    log(f"report: {out / 'index.html'}\nresults: {results_path}")
    return 0 if ok else 1
