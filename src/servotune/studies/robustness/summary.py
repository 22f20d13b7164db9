"""What a study's rows say: percentiles, worst samples, the fraction meeting a spec, figures."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from servotune.studies.robustness.evaluate import LOWER_IS_WORSE, METRICS

__all__ = ["parse_spec", "summarize", "spec_fraction", "clopper_pearson", "figures"]

_OPS = {"<=": np.less_equal, "<": np.less, ">=": np.greater_equal, ">": np.greater}
_SPEC = re.compile(r"^\s*([a-z_]+)\s*(<=|>=|<|>)\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)"
                   r"\s*$")
#: spec names that stand for a metric column
_SPEC_ALIASES = {"settling_time": "settling", "ms_max": "ms", "gm": "gm_db", "pm": "pm_deg",
                 "b": "ncf_margin", "margin": "ncf_margin"}


def parse_spec(spec: str | None, kind: str) -> list[tuple[str, str, float]]:
    """``"overshoot<=10,settling<=0.2"`` -> ``[(metric, op, value), ...]``.

    Raises ValueError naming an unknown metric or a malformed condition.
    """
    if spec is None or not spec.strip():
        return []
    numeric = [m for m in METRICS[kind] if m not in ("stable", "fault")]
    out = []
    for item in spec.split(","):
        if not item.strip():
            continue
        m = _SPEC.match(item)
        if not m:
            raise ValueError(f"--spec: expected METRIC<=VALUE (or <, >=, >), got {item.strip()!r}")
        name = _SPEC_ALIASES.get(m.group(1), m.group(1))
        if name not in numeric:
            raise ValueError(f"--spec: unknown metric {m.group(1)!r}; expected one of "
                             f"{', '.join(numeric)}")
        v = float(m.group(3))
        if not math.isfinite(v):
            raise ValueError(f"--spec: {item.strip()!r}: expected a finite value")
        out.append((name, m.group(2), v))
    return out


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) confidence interval of a binomial proportion ``k / n``."""
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from scipy.stats import beta

    a = 1.0 - level
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def spec_fraction(cols: dict[str, np.ndarray], conditions: list[tuple[str, str, float]]
                  ) -> dict[str, Any]:
    """Samples that are stable, fault-free and meet every condition; fraction and 95 % CI."""
    n = int(np.asarray(cols["index"]).size)
    ok = np.asarray(cols["stable"], dtype=bool).copy()
    if "fault" in cols:
        ok &= np.array([not f for f in cols["fault"]], dtype=bool)
    for name, op, v in conditions:
        x = np.asarray(cols[name], dtype=float)
        ok &= _OPS[op](np.where(np.isnan(x), np.inf if op in ("<=", "<") else -np.inf, x), v)
    k = int(np.count_nonzero(ok))
    lo, hi = clopper_pearson(k, n)
    return {"spec": ",".join(f"{a}{o}{v:g}" for a, o, v in conditions) or "stable",
            "met": k, "n": n, "fraction": k / n if n else math.nan, "ci95": [lo, hi],
            "ci_method": "Clopper-Pearson (exact binomial)"}


def _pct(x: np.ndarray) -> dict[str, float]:
    # the empirical quantile (no interpolation) stays defined with inf values in the column
    p5, p50, p95 = np.percentile(x, [5, 50, 95], method="inverted_cdf")
    return {"p5": float(p5), "p50": float(p50), "p95": float(p95),
            "min": float(np.min(x)), "max": float(np.max(x))}


def summarize(cols: dict[str, np.ndarray], kind: str, names: tuple[str, ...],
              conditions: list[tuple[str, str, float]]) -> dict[str, Any]:
    """Percentiles and the worst sample of each metric, stability and fault counts, spec."""
    idx = np.asarray(cols["index"])
    n = int(idx.size)
    metrics: dict[str, Any] = {}
    for m in METRICS[kind]:
        if m in ("stable", "fault"):
            continue
        x = np.asarray(cols[m], dtype=float)
        key = np.where(np.isnan(x), -np.inf, x) if m not in LOWER_IS_WORSE else \
            np.where(np.isnan(x), np.inf, x)
        w = int(np.argmin(key) if m in LOWER_IS_WORSE else np.argmax(key))
        entry = _pct(np.where(np.isnan(x), np.inf, x))
        entry["worst"] = {"index": int(idx[w]), "value": float(x[w]),
                          "params": {p: float(cols[p][w]) for p in names}}
        metrics[m] = entry
    stable = np.asarray(cols["stable"], dtype=bool)
    out: dict[str, Any] = {"samples": n, "stable": int(stable.sum()),
                           "stable_fraction": float(stable.mean()) if n else math.nan,
                           "metrics": metrics}
    if "fault" in cols:
        faults: dict[str, int] = {}
        for f in cols["fault"]:
            if f:
                faults[str(f)] = faults.get(str(f), 0) + 1
        out["faults"] = faults
    out["spec"] = spec_fraction(cols, conditions)
    return out


def figures(out_dir, cols: dict[str, np.ndarray], kind: str, names: tuple[str, ...],
            nominal, worst: list[tuple[str, int, Any]]) -> list[dict[str, str]]:
    """Histograms, metric-vs-parameter scatter and worst responses over the nominal one.

    ``nominal`` is the nominal Trace; ``worst`` a list of ``(metric, index, Trace)``.
    Returns ``[{"file", "caption"}]`` with paths relative to ``out_dir``.
    """
    # figures only: matplotlib loaded on use
    import matplotlib

    matplotlib.use("Agg")
    # figures only: matplotlib loaded on use
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    fdir = out_dir / "figures"
    fdir.mkdir(parents=True, exist_ok=True)
    made = []
    ms = [m for m in METRICS[kind] if m not in ("stable", "fault")]
    ncol = 4
    nrow = math.ceil(len(ms) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 2.6 * nrow), squeeze=False)
    for ax, m in zip(axes.flat, ms, strict=False):
        x = np.asarray(cols[m], dtype=float)
        fin = x[np.isfinite(x)]
        if fin.size:
            ax.hist(fin, bins=min(40, max(5, fin.size // 5)), color="C0", alpha=0.8)
        bad = x.size - fin.size
        ax.set_title(m + (f" ({bad} non-finite)" if bad else ""), fontsize=9)
        ax.grid(True, alpha=0.3)
    for ax in list(axes.flat)[len(ms):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(fdir / "histograms.png", dpi=100)
    plt.close(fig)
    made.append({"file": "figures/histograms.png", "caption": "Distribution of each metric"})

    main = "itae"
    y = np.asarray(cols[main], dtype=float)
    stable = np.asarray(cols["stable"], dtype=bool)
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 2.8), squeeze=False)
    for ax, p in zip(axes[0], names, strict=True):
        x = np.asarray(cols[p], dtype=float)
        fin = np.isfinite(y)
        ax.scatter(x[fin & stable], y[fin & stable], s=6, alpha=0.6, label="stable")
        if np.any(fin & ~stable):
            ax.scatter(x[fin & ~stable], y[fin & ~stable], s=8, c="C3", label="not stable")
        ax.set_xlabel(p, fontsize=9)
        ax.grid(True, alpha=0.3)
    axes[0, 0].set_ylabel(main)
    fig.tight_layout()
    fig.savefig(fdir / "scatter.png", dpi=100)
    plt.close(fig)
    made.append({"file": "figures/scatter.png", "caption": f"{main} against each perturbed "
                                                           "parameter"})

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    if nominal is not None:
        ax.plot(nominal.t, nominal.r, "k--", lw=0.8, label="reference")
        ax.plot(nominal.t, nominal.y, "k", lw=1.6, label="nominal")
    for j, (metric, i, tr) in enumerate(worst):
        if tr is not None:
            ax.plot(tr.t, tr.y, lw=1.0, color=f"C{j + 1}", label=f"worst {metric} (#{i})")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("output")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(fdir / "worst.png", dpi=100)
    plt.close(fig)
    made.append({"file": "figures/worst.png", "caption": "Worst-case responses overlaid on "
                                                         "the nominal one"})
    return made
