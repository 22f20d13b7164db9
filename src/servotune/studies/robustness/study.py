"""A robustness study end to end: plan, engine, Parquet partitions, summary, figures.

Files in the output directory:

``study.json``
    What was asked (kind, controller, plant, perturbation spec, samples, seed, sampling,
    profile, duration): ``resume`` refuses a directory whose study differs.
``samples.parquet/part-NNNNNNN.parquet``
    One partition per finished chunk, written to a temporary name and renamed, so an
    interrupted study leaves only whole partitions. Together (``pyarrow.parquet.
    read_table(DIR / "samples.parquet")``) one row per sample: ``index``, every perturbed
    parameter, every metric.
``summary.json``
    p5 / p50 / p95 of each metric, its worst sample, the stable fraction, the fault
    counts and the fraction meeting the spec with its 95 % confidence interval.
``figures/``
    ``histograms.png``, ``scatter.png``, ``worst.png``.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from servotune.studies.robustness.engine import chunk_size, chunks, open_engine
from servotune.studies.robustness.evaluate import (
    METRICS,
    NOMINAL_INDEX,
    StudySetup,
    evaluate_chunk,
    evaluate_sample,
    timed_chunk,
)
from servotune.studies.robustness.perturb import SamplePlan

__all__ = ["run_study", "StudyResult", "StudyInterrupted", "read_samples", "check_out_dir",
           "PARTITIONS"]

PARTITIONS = "samples.parquet"


class StudyInterrupted(KeyboardInterrupt):
    """Ctrl-C during a study: ``done`` of ``total`` samples are on disk in ``out_dir``."""

    def __init__(self, done: int, total: int, out_dir: Path) -> None:
        super().__init__(f"{done} of {total} samples done")
        self.done, self.total, self.out_dir = done, total, out_dir


@dataclass(frozen=True)
class StudyResult:
    """A finished study.

    Attributes
    ----------
    out_dir : Path
    samples : dict of arrays
        The rows, ordered by sample index.
    stats : dict
        Contents of ``summary.json``.
    engine : str
        Where the samples ran; ``workers`` how many processes; ``chunk`` samples per task.
    elapsed : float
        Wall time of the sample runs (s); ``computed`` how many ran this time.
    figures : list of dict
    compute_s : float
        The work in ``elapsed``: the sum of the tasks' own evaluation times, each measured
        inside its task where it ran (s). The linear kind's pilot samples, timed before
        the engine starts, are in ``computed`` but in neither ``elapsed`` nor this.
    task_s : tuple of float
        Each task's evaluation time (s), ordered by its first sample index.
    compute_cpu_s : float
        CPU time of the same evaluations (s, the evaluating threads' ``thread_time``):
        ``compute_s`` less the time they waited for a core or for the interpreter lock.
    write_s : float
        Time this process spent writing Parquet partitions during ``elapsed`` (s).
    """

    out_dir: Path
    samples: dict[str, np.ndarray]
    stats: dict[str, Any]
    engine: str
    workers: int
    chunk: int
    elapsed: float
    computed: int
    figures: list[dict[str, str]] = field(default_factory=list)
    compute_s: float = 0.0
    task_s: tuple[float, ...] = ()
    write_s: float = 0.0
    compute_cpu_s: float = 0.0

    @property
    def overhead(self) -> float:
        """The engine's own cost as a fraction of the work it ran.

        ``(workers * elapsed - compute_s) / compute_s``: the worker time the study held
        (each of ``workers`` processes for ``elapsed``) that was not spent evaluating
        samples, i.e. sending tasks, results coming back, writing partitions, the progress
        bar and workers idle at the end; nan when nothing ran.
        """
        if self.compute_s <= 0.0:
            return math.nan
        return (max(self.workers, 1) * self.elapsed - self.compute_s) / self.compute_s

    def summary(self) -> str:
        """Percentiles, worst samples and the spec fraction, as the CLI prints them."""
        s = self.stats
        sp = s["spec"]
        lines = [f"robustness study: {s['samples']} samples, {s['stable']} stable "
                 f"({100 * s['stable_fraction']:.1f} %); ran {self.computed} on "
                 f"{self.engine} ({self.workers} worker(s), {self.chunk} per task) in "
                 f"{self.elapsed:.2f} s",
                 f"  spec {sp['spec']}: {sp['met']}/{sp['n']} = {100 * sp['fraction']:.1f} % "
                 f"(95 % CI {100 * sp['ci95'][0]:.1f}-{100 * sp['ci95'][1]:.1f} %)",
                 "  metric            p5          p50         p95         worst (#sample)"]
        for m, e in s["metrics"].items():
            lines.append(f"  {m:<12} {e['p5']:11.4g} {e['p50']:11.4g} {e['p95']:11.4g}  "
                         f"{e['worst']['value']:11.4g} (#{e['worst']['index']})")
        if s.get("faults"):
            lines.append("  faults: " + ", ".join(f"{k} {v}" for k, v in s["faults"].items()))
        return "\n".join(lines)


def _pa():
    try:
        # optional dependency (pyarrow, servotune[dask]): loaded on use
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ValueError("the study's Parquet output needs pyarrow "
                         "(pip install 'servotune[dask]')") from None
    return pa, pq


def write_partition(part_dir: Path, cols: dict[str, Any]) -> Path:
    """Write one chunk's rows atomically as ``part-<first index>.parquet``."""
    pa, pq = _pa()
    arrays = {k: pa.array(list(v) if np.asarray(v).dtype == object else np.asarray(v))
              for k, v in cols.items()}
    first = int(np.asarray(cols["index"])[0])
    path = part_dir / f"part-{first:07d}.parquet"
    tmp = part_dir / f".part-{first:07d}.{os.getpid()}.tmp"
    pq.write_table(pa.table(arrays), tmp)
    os.replace(tmp, path)
    return path


def _parts(part_dir: Path) -> list[Path]:
    return sorted(part_dir.glob("part-*.parquet")) if part_dir.is_dir() else []


def done_indices(part_dir: Path) -> np.ndarray:
    """Sample indices already on disk."""
    _, pq = _pa()
    got = [pq.read_table(p, columns=["index"]).column("index").to_numpy()
           for p in _parts(part_dir)]
    return np.unique(np.concatenate(got)) if got else np.zeros(0, dtype=np.int64)


def read_samples(out_dir: str | Path) -> dict[str, np.ndarray]:
    """All rows of a study directory, ordered by sample index (one per index)."""
    _, pq = _pa()
    part_dir = Path(out_dir) / PARTITIONS
    tables = [pq.read_table(p) for p in _parts(part_dir)]
    if not tables:
        return {}
    cols: dict[str, list] = {}
    for t in tables:
        for name in t.column_names:
            cols.setdefault(name, []).append(t.column(name).to_numpy(zero_copy_only=False))
    out = {k: np.concatenate(v) for k, v in cols.items()}
    order = np.argsort(out["index"], kind="stable")
    idx = out["index"][order]
    keep = np.concatenate([[True], np.diff(idx) != 0]) if idx.size else order[:0]
    return {k: v[order][keep] for k, v in out.items()}


def check_out_dir(out_dir: str | Path, config: dict[str, Any], resume: bool) -> Path:
    """Validate the output directory before anything is computed or written."""
    p = Path(out_dir)
    if p.exists() and not p.is_dir():
        raise ValueError(f"--out: {p} exists and is not a directory")
    sj = p / "study.json"
    if resume:
        if not sj.is_file():
            raise ValueError(f"--resume: {p} holds no study (no study.json)")
        try:
            old = json.loads(sj.read_text())
        except ValueError:
            raise ValueError(f"--resume: {sj} is not valid JSON") from None
        for k, v in config.items():
            if old.get(k) != json.loads(json.dumps(v)):
                raise ValueError(f"--resume: the study in {p} differs in {k!r} "
                                 f"({old.get(k)!r} there, {v!r} now)")
    elif sj.exists() or (p / PARTITIONS).exists():
        raise ValueError(f"--out: {p} already holds a study; pass --resume to finish it or "
                         "choose another directory")
    for q in (p, *p.parents):
        if q.exists():
            if not os.access(q, os.W_OK):
                raise ValueError(f"--out: {q} is not writable")
            break
    return p


class _Progress:
    """Samples done, rate and time left on stderr (tqdm when installed)."""

    def __init__(self, total: int, initial: int, enabled: bool) -> None:
        self.bar = None
        self.enabled = enabled
        if not enabled:
            return
        try:
            # optional dependency: loaded on use, a plain progress line without it
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="sample", desc="samples",
                            file=sys.stderr, dynamic_ncols=True, smoothing=0.1)
        except ImportError:
            self.total, self.n, self.t0, self.n0 = total, initial, time.perf_counter(), initial

    def note(self, text: str) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.write(text, file=sys.stderr)
        else:
            print(text, file=sys.stderr, flush=True)

    def update(self, k: int) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(k)
            return
        self.n += k
        dt = time.perf_counter() - self.t0
        rate = (self.n - self.n0) / dt if dt > 0 else 0.0
        left = (self.total - self.n) / rate if rate > 0 else math.inf
        print(f"\rsamples {self.n}/{self.total}  {rate:.1f}/s  {left:.0f} s left",
              end="", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        elif self.enabled:
            print(file=sys.stderr, flush=True)


def run_study(setup: StudySetup, plan: SamplePlan, out_dir: str | Path, *,
              config: dict[str, Any] | None = None, scheduler: str | None = "local",
              workers: int | None = None, resume: bool = False,
              conditions: list | None = None, progress: bool | None = None,
              make_figures: bool = True, chunk: int | None = None, engine: Any = None,
              log: Any = None) -> StudyResult:
    """Run every sample of ``plan`` not yet in ``out_dir`` and summarize all of them.

    Parameters
    ----------
    setup : StudySetup
        What one sample runs (:mod:`servotune.studies.robustness.evaluate`).
    plan : SamplePlan
        The samples (:func:`~servotune.studies.robustness.perturb.sample_plan`).
    out_dir : path
        Study directory (see the module docstring).
    config : dict, optional
        Written to ``study.json``; ``resume`` compares it with the one there.
    scheduler, workers
        See :func:`~servotune.studies.robustness.engine.open_engine`.
    resume : bool
        Compute only the samples missing from ``out_dir``.
    conditions : list, optional
        Parsed ``--spec`` (:func:`~servotune.studies.robustness.summary.parse_spec`).
    progress : bool, optional
        Progress bar on stderr (default: when stderr is a terminal).
    make_figures : bool
    chunk : int, optional
        Samples per task (default: :func:`~servotune.studies.robustness.engine.chunk_size`).
    engine : Engine, optional
        An engine already open (left open); overrides ``scheduler``.
    log : callable, optional
        One-line notes (engine, dashboard link).

    Returns
    -------
    StudyResult

    Raises
    ------
    StudyInterrupted
        On Ctrl-C: the finished partitions stay; ``resume=True`` finishes the rest.
    """
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from servotune.studies.robustness.summary import figures, summarize

    config = dict(config or {})
    out = check_out_dir(out_dir, config, resume)
    # the nominal run before anything is written: it checks that the controller fits the
    # plant, and its time sets the engine and the chunk size
    nominal, nominal_trace = evaluate_sample(setup, NOMINAL_INDEX, None, record=True)
    # timed a second time: the first run pays for imports and compiled-kernel loading
    t0 = time.perf_counter()
    evaluate_sample(setup, NOMINAL_INDEX, None)
    t_one = time.perf_counter() - t0
    part_dir = out / PARTITIONS
    done = done_indices(part_dir) if resume else np.zeros(0, dtype=np.int64)
    missing = np.setdiff1d(np.arange(plan.n), done)
    show = sys.stderr.isatty() if progress is None else bool(progress)
    own = engine is None
    eng = engine
    computed = 0
    elapsed = 0.0
    size = 0
    task_times: dict[int, float] = {}
    cpu_s = 0.0
    write_s = 0.0
    pilot = None
    if missing.size > 40 and setup.kind == "lti":
        # one linear sample is cheaper than the fixed cost of a chunk: time a few real
        # samples (their rows are kept and written first)
        first = missing[:min(20, missing.size)]
        if np.array_equal(first, np.arange(first[0], first[0] + first.size)):
            t0 = time.perf_counter()
            pilot = evaluate_chunk(setup, first, plan.values[first])
            t_one = (time.perf_counter() - t0) / first.size
            missing = missing[first.size:]
    remote = str(scheduler or "").startswith("tcp://")
    if own and (missing.size or remote):
        # an unreachable scheduler fails here, before anything is written
        eng = open_engine(scheduler, workers=workers, estimate_s=t_one * missing.size)
    try:
        part_dir.mkdir(parents=True, exist_ok=True)
        (out / "study.json").write_text(json.dumps(_jsonable({**config, "nominal": nominal}),
                                                   indent=2) + "\n")
    except OSError as e:
        if own and eng is not None:
            eng.close()
        raise ValueError(f"--out: cannot write {out} ({e.strerror or e})") from None
    if own and eng is not None and not missing.size:
        eng.close()  # connected only to check the address: nothing left to run there
    if pilot is not None:
        write_partition(part_dir, pilot)
        computed += int(pilot["index"].size)
    if missing.size:
        size = chunk or chunk_size(t_one, int(missing.size), eng.workers)
        tasks = [(f"robustness-{os.getpid()}-{int(c[0])}-{int(c[-1])}",
                  (setup, c, plan.values[c])) for c in chunks(missing, size)]
        bar = _Progress(plan.n, int(done.size), show)
        if log is not None:
            log(f"engine: {eng.name}, {eng.workers} worker(s), {size} sample(s) per task, "
                f"{len(tasks)} task(s)" + (f"; dashboard {eng.dashboard}" if eng.dashboard
                                           else ""))
        elif eng.dashboard:
            bar.note(f"Dask dashboard: {eng.dashboard}")
        # each worker imports servotune and loads the compiled kernels once, before the
        # clock starts: that is start-up, not per-sample cost
        eng.warm(_warm, setup)
        t1 = time.perf_counter()
        try:
            for _, (cols, seconds, cpu) in eng.run(timed_chunk, tasks):
                task_times[int(np.asarray(cols["index"])[0])] = float(seconds)
                cpu_s += float(cpu)
                tw = time.perf_counter()
                write_partition(part_dir, cols)
                write_s += time.perf_counter() - tw
                k = int(np.asarray(cols["index"]).size)
                computed += k
                bar.update(k)
        except KeyboardInterrupt:
            bar.close()
            if own:
                eng.close()
            raise StudyInterrupted(int(done.size) + computed, plan.n, out) from None
        finally:
            elapsed = time.perf_counter() - t1
            bar.close()
            if own and eng is not None:
                eng.close()
    rows = read_samples(out)
    have = rows.get("index", np.zeros(0))
    if have.size != plan.n or not np.array_equal(have, np.arange(plan.n)):
        raise RuntimeError(f"study: {have.size} of {plan.n} rows on disk after the run")
    summ = summarize(rows, setup.kind, setup.names, conditions or [])
    summ["nominal"] = _jsonable(nominal)
    summ["config"] = config
    figs: list[dict[str, str]] = []
    if make_figures:
        worst = []
        for m in ("itae", "overshoot", "settling"):
            e = summ["metrics"].get(m)
            if e is None:
                continue
            i = e["worst"]["index"]
            if any(i == w[1] for w in worst):
                continue
            _, tr = evaluate_sample(setup, i, plan.values[i], record=True)
            worst.append((m, i, tr))
        figs = figures(out, rows, setup.kind, setup.names, nominal_trace, worst)
    summ["figures"] = figs
    (out / "summary.json").write_text(json.dumps(_jsonable(summ), indent=2) + "\n")
    name = eng.name if eng is not None else "none (all samples were on disk)"
    task_s = tuple(task_times[k] for k in sorted(task_times))
    return StudyResult(out, rows, summ, name, eng.workers if eng is not None else 0, size,
                       elapsed, computed, figs, compute_s=float(sum(task_s)), task_s=task_s,
                       write_s=write_s, compute_cpu_s=cpu_s)


def _warm(setup: StudySetup) -> bool:
    evaluate_sample(setup, NOMINAL_INDEX, None)
    return True


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return x


def metric_names(kind: str) -> tuple[str, ...]:
    """The metric columns of ``kind``."""
    return METRICS[kind]
