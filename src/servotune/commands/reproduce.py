"""``servotune reproduce``: the seeds' case studies end to end."""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path

#: study name -> module with ``run(out_dir, *, quick, seed, log) -> dict``
STUDIES = {"ehs": "servotune.studies.ehs", "pneumatic": "servotune.studies.pneumatic"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="run the seeds' case studies and write a report")
    p.add_argument("study", nargs="?", default="all", choices=[*STUDIES, "all"],
                   help="which study (default: all)")
    p.add_argument("--out", default="reproduce-out", help="output directory")
    p.add_argument("--quick", action="store_true", help="reduced budgets, shorter runs")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = list(STUDIES) if args.study == "all" else [args.study]

    def log(msg: str) -> None:
        if not args.quiet:
            print(msg, flush=True)

    ok = True
    for name in names:
        try:
            module = importlib.import_module(STUDIES[name])
        except ModuleNotFoundError as e:
            if e.name != STUDIES[name]:
                raise
            print(f"study {name}: not yet available in this version", file=sys.stderr)
            ok = False
            continue
        t0 = time.perf_counter()
        log(f"== study {name}")
        try:
            module.run(out, quick=args.quick, seed=args.seed, log=log)
        except Exception as e:  # one failed study must not stop the others
            print(f"study {name}: FAILED: {type(e).__name__}: {e}", file=sys.stderr)
            ok = False
            continue
        log(f"== study {name} done in {time.perf_counter() - t0:.1f} s")
    return 0 if ok else 1
