"""One closed-loop run per sample and its metrics, for each plant kind.

``virtual``
    The nonlinear servo-pneumatic rig (:class:`~servotune.models.pneumatic.PneumaticRig`
    with the sample's ``RigParams`` and its own sensor-noise stream) behind the lockstep
    :class:`~servotune.hil.io.virtual.VirtualRig`, run by the HIL runner
    (:func:`servotune.hil.runner.run`) with the same safety checks as a loop run: a sample
    that trips a soft limit or freezes the sensor records the fault.
``lti``
    A linear plant JSON, discretized at the controller period, perturbed in gain, pole and
    zero frequencies and delay, simulated by the batched kernel
    (:func:`servotune.sim.batch.simulate_batch`); Ms, gain and phase margins and the
    nu-gap to the nominal plant from its frequency response.
``ehs``
    The MIMO EHS stand-in with the sample's physical parameters in closed loop with a
    continuous controller (:func:`servotune.robust.closed_loop`), unit steps on both
    channels; the NCF margin ``b(P, K)`` and the nu-gap to the nominal plant.

Every metric is one float per sample (``stable`` a bool, ``fault`` a string), see
:data:`METRICS`. Performance metrics are measured from the first change of the reference:
ITAE and IAE over the rest of the run (time counted from that change), overshoot and 2 %
settling time against the reference's final value (:mod:`servotune.tune.criteria`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from servotune.studies.robustness.perturb import build_params, sample_seed

__all__ = ["StudySetup", "evaluate_chunk", "timed_chunk", "evaluate_sample", "METRICS",
           "LOWER_IS_WORSE", "Trace", "NOMINAL_INDEX"]

#: metric columns per kind (after ``index`` and the perturbed parameters)
METRICS = {
    "virtual": ("stable", "itae", "iae", "overshoot", "settling", "max_abs_e", "rail_time",
                "fault"),
    "lti": ("stable", "itae", "iae", "overshoot", "settling", "max_abs_e", "rail_time",
            "ms", "gm_db", "pm_deg", "nugap"),
    "ehs": ("stable", "itae", "iae", "overshoot", "settling", "max_abs_e", "ncf_margin",
            "nugap"),
}
#: metrics where a smaller value is the worse case (the others: larger is worse)
LOWER_IS_WORSE = ("gm_db", "pm_deg", "ncf_margin")
#: the index that stands for the nominal plant (its own random stream, never a sample's)
NOMINAL_INDEX = 2**32 - 2



@dataclass(frozen=True)
class StudySetup:
    """Everything a worker needs to evaluate samples (picklable, small).

    Attributes
    ----------
    kind : {"virtual", "lti", "ehs"}
    controller : dict
        Controller file contents (virtual, lti) or the continuous ``(A, B, C, D)`` of K (ehs).
    names : tuple of str
        Perturbed parameters, in the order of the sample values.
    profile : str
        Reference profile (virtual, lti); the EHS runs unit steps.
    duration : float
        Seconds per run.
    seed : int
        Study seed (per-sample streams derive from it).
    base : Any
        Nominal model: RigParams (virtual), ``(nums, den, dt)`` of the discretized plant
        (lti), EHSParameters (ehs).
    """

    kind: str
    controller: Any
    names: tuple[str, ...]
    profile: str
    duration: float
    seed: int
    base: Any


@dataclass(frozen=True)
class Trace:
    """A recorded response for the figures: time, reference and output (first channel)."""

    t: np.ndarray
    r: np.ndarray
    y: np.ndarray


def evaluate_chunk(setup: StudySetup, indices: np.ndarray,
                   values: np.ndarray) -> dict[str, np.ndarray]:
    """Evaluate samples ``indices`` (rows of ``values``): the columns of their rows.

    Parameters
    ----------
    setup : StudySetup
    indices : int array (k,)
    values : array (k, d)
        Perturbed parameter values of these samples.

    Returns
    -------
    dict
        ``index``, one column per perturbed parameter, one per metric of the kind.
    """
    idx = np.asarray(indices, dtype=np.int64)
    vals = np.asarray(values, dtype=float).reshape(idx.size, len(setup.names))
    cols: dict[str, Any] = {"index": idx}
    for j, name in enumerate(setup.names):
        cols[name] = vals[:, j].copy()
    if setup.kind == "lti":
        met, _ = lti_chunk(setup, idx, vals)
        for m in METRICS["lti"]:
            cols[m] = np.asarray(met[m], dtype=bool if m == "stable" else float)
        return cols
    rows = [evaluate_sample(setup, int(i), v)[0] for i, v in zip(idx, vals, strict=True)]
    for m in METRICS[setup.kind]:
        if m == "stable":
            cols[m] = np.array([r[m] for r in rows], dtype=bool)
        elif m == "fault":
            cols[m] = np.array([r[m] for r in rows], dtype=object)
        else:
            cols[m] = np.array([r[m] for r in rows], dtype=float)
    return cols


def timed_chunk(setup: StudySetup, indices: np.ndarray,
                values: np.ndarray) -> tuple[dict[str, np.ndarray], float, float]:
    """:func:`evaluate_chunk` and the time it took where it ran (the study's task).

    The times are measured inside the task, around the evaluation only, so the study can
    tell the work from its own cost (sending tasks, results coming back, writing
    partitions).

    Parameters
    ----------
    setup : StudySetup
    indices : int array (k,)
    values : array (k, d)

    Returns
    -------
    cols : dict
        The rows, as :func:`evaluate_chunk` returns them.
    seconds : float
        Wall time of the evaluation (``time.perf_counter``).
    cpu_seconds : float
        CPU time of the evaluating thread (``time.thread_time``): less than ``seconds`` by
        the time the thread waited for a core or for the interpreter lock.
    """
    t0, c0 = time.perf_counter(), time.thread_time()
    cols = evaluate_chunk(setup, indices, values)
    return cols, time.perf_counter() - t0, time.thread_time() - c0


def evaluate_sample(setup: StudySetup, index: int, values: Any, *,
                    record: bool = False) -> tuple[dict[str, Any], Trace | None]:
    """Metrics of one sample (and its response when ``record``).

    ``values`` are the perturbed parameters in ``setup.names`` order; an empty dict or
    ``None`` gives the nominal plant.
    """
    if values is None:
        pvals: dict[str, float] = {}
    elif isinstance(values, dict):
        pvals = dict(values)
    else:
        pvals = dict(zip(setup.names, np.asarray(values, dtype=float).tolist(), strict=True))
    fn = {"virtual": _virtual, "lti": _lti, "ehs": _ehs}[setup.kind]
    return fn(setup, index, pvals, record)


# -- shared metrics ------------------------------------------------------------------------

def _performance(t: np.ndarray, r: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """:func:`performance_rows` of one response, as floats."""
    return {k: float(v[0]) for k, v in performance_rows(t, r, y).items()}


# -- virtual rig ---------------------------------------------------------------------------

def _virtual(setup: StudySetup, index: int, pvals: dict[str, float], record: bool):
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from servotune.controllers.base import controller_from_dict
    from servotune.hil.io.virtual import VirtualRig
    from servotune.hil.runner import profile_reference, run
    from servotune.hil.safety import SafetyConfig
    from servotune.models.pneumatic import RIG_CALIBRATION, PneumaticRig

    ctrl = controller_from_dict(setup.controller)
    params = build_params("virtual", pvals, base=setup.base)
    dt = float(ctrl.dt)
    t, r = profile_reference(setup.profile, setup.duration, dt)
    position = min(max(float(r[0]), 0.0), 10.0) / 100.0
    rig_seed = int(sample_seed(setup.seed, index).generate_state(1)[0])
    # the controller reads the sensor through the rig's nominal calibration, as on the
    # real rig, whatever the sample's physics
    io = VirtualRig(PneumaticRig(params, seed=rig_seed, position=position), RIG_CALIBRATION,
                    dt=dt, mode="lockstep")
    cfg = SafetyConfig()
    res = run(ctrl, io, (t, r), rate_hz=1.0 / dt, duration=setup.duration, safety=cfg,
              handle_signals=False)
    if res.exit_reason in ("interrupt", "terminate"):
        # the runner turns Ctrl-C into a safe stop; for a study it stops the study, and the
        # sample is not a result
        raise KeyboardInterrupt
    out = _performance(res.t, res.r, res.y) if res.samples > 1 else {
        k: math.inf for k in ("itae", "iae", "overshoot", "settling", "max_abs_e")}
    fault = res.fault.name if res.fault is not None else ""
    if fault:
        # a run stopped by the safety layer has no full response to integrate
        out.update(itae=math.inf, iae=math.inf, settling=math.inf)
    rail = (res.v <= cfg.v_min + 1e-9) | (res.v >= cfg.v_max - 1e-9)
    out["rail_time"] = float(np.count_nonzero(rail) * dt)
    # "stable" for the nonlinear loop: no safety fault, and over the last quarter of the
    # run after the move the error stays within half the move (no divergence, no limit
    # cycle of that size)
    amp = max(abs(float(r[-1]) - float(r[0])), 1.0)
    moved = np.flatnonzero(r != r[0])
    k0 = int(moved[0]) if moved.size else 0
    tail = slice(k0 + int(0.75 * (r.size - k0)), None)
    e_tail = np.abs(res.r[tail] - res.y[tail])
    out["stable"] = bool(not fault and res.samples == r.size and e_tail.size > 0
                         and np.all(np.isfinite(e_tail)) and float(e_tail.max()) <= 0.5 * amp)
    out["fault"] = fault
    trace = Trace(res.t.copy(), res.r.copy(), res.y.copy()) if record else None
    return out, trace


# -- linear plant --------------------------------------------------------------------------

#: frequency points of the linear margins and nu-gap (log grid up to Nyquist)
_GRID_LTI = 600


def lti_base(plant: Any, dt: float) -> dict[str, Any]:
    """The nominal linear plant at the controller period (zero-order hold), with its roots.

    ``nums`` (outputs, n+1) over a monic ``den`` (n+1,), the poles, each output's zeros and
    leading coefficient, and the static gain of each output with integrators divided out.
    """
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from servotune.tune.criteria import plant_polys

    nums, den = plant_polys(plant, dt)
    lead = den[0]
    nums, den = nums / lead, den / lead
    poles = _snap(np.roots(den)) if den.size > 1 else np.zeros(0, complex)
    zeros, leads = [], []
    for n in nums:
        nt = np.trim_zeros(n, "f")
        zeros.append(_snap(np.roots(nt)) if nt.size > 1 else np.zeros(0, complex))
        leads.append(float(nt[0]) if nt.size else 0.0)
    return {"nums": nums, "den": den, "dt": float(dt), "poles": poles, "zeros": zeros,
            "leads": leads, "g0": _static_gain(poles, zeros, leads)}


def _snap(roots: np.ndarray) -> np.ndarray:
    out = np.array(roots, dtype=complex)
    out[np.abs(out - 1.0) < 1e-7] = 1.0
    return out


def _static_gain(poles, zeros, leads) -> np.ndarray:
    """``lim_{z->1} (z - 1)^m G_i(z)`` for the ``m`` poles at 1 (integrators); nan if 0."""
    rest = poles[poles != 1.0]
    d1 = np.prod(1.0 - rest) if rest.size else 1.0
    out = []
    for zi, li in zip(zeros, leads, strict=True):
        n1 = li * (np.prod(1.0 - zi) if zi.size else 1.0)
        out.append(float(np.real(n1 / d1)) if d1 != 0 else math.nan)
    return np.array(out)


def _scale_roots(roots: np.ndarray, k: float) -> np.ndarray:
    """Roots ``z = exp(s dt)`` with their continuous frequencies ``s`` scaled by ``k``.

    ``z -> z**k`` on the principal branch; a negative real root keeps its sign (``-|z|**k``),
    so real roots stay real and conjugate pairs stay pairs; a root at z = 1 (an
    integrator) stays, a root at 0 stays, and ``|z| > 1`` stays ``> 1``.
    """
    out = np.array(roots, dtype=complex)
    if k == 1.0 or out.size == 0:
        return out
    nz = np.abs(out) > 0
    neg = nz & (np.abs(out.imag) <= 1e-12 * np.abs(out)) & (out.real < 0)
    pos = nz & ~neg
    out[pos] = np.exp(k * np.log(out[pos]))
    out[neg] = -np.abs(out[neg]) ** k
    return out


def perturb_polys(base: dict[str, Any], p: dict[str, float]) -> tuple[np.ndarray, np.ndarray,
                                                                     int]:
    """A perturbed linear plant: ``(nums, den, delay periods)`` without the delay applied.

    ``poles`` / ``zeros`` scale the continuous frequencies of the roots
    (:func:`_scale_roots`) at a fixed static gain (integrators divided out); ``gain``
    multiplies every output; ``delay`` is ``round(delay / dt)`` whole periods (returned, not
    applied: ``G(z) z^-d``).
    """
    kp, kz = float(p.get("poles", 1.0)), float(p.get("zeros", 1.0))
    den0, nums0 = base["den"], base["nums"]
    n1 = den0.size
    if kp == 1.0 and kz == 1.0:
        den, nums = den0, nums0.copy()
    else:
        poles = _scale_roots(base["poles"], kp)
        den = np.real(np.poly(poles)) if poles.size else np.array([1.0])
        zs = [_scale_roots(z, kz) for z in base["zeros"]]
        g1 = _static_gain(poles, zs, base["leads"])
        rows = []
        for zi, li, a, b in zip(zs, base["leads"], base["g0"], g1, strict=True):
            fix = a / b if math.isfinite(a) and math.isfinite(b) and b != 0 else 1.0
            row = li * fix * (np.real(np.poly(zi)) if zi.size else np.array([1.0]))
            rows.append(_lpad(row, n1))
        nums = np.array(rows, dtype=float)
    nums = nums * float(p.get("gain", 1.0))
    d = int(round(float(p.get("delay", 0.0)) / base["dt"]))
    return np.ascontiguousarray(nums), np.ascontiguousarray(den), d


def _lpad(a: np.ndarray, n: int) -> np.ndarray:
    """``a`` (1-D) with leading zeros up to length ``n`` (np.pad costs ~20x more)."""
    out = np.zeros(n)
    out[n - a.size:] = a
    return out


def _delayed(nums: np.ndarray, den: np.ndarray, d: int) -> tuple[np.ndarray, np.ndarray]:
    """``G(z) z^-d`` as polynomials (``d`` roots at the origin added to ``den``)."""
    if d <= 0:
        return nums, den
    nd = np.zeros((nums.shape[0], nums.shape[1] + d))
    nd[:, d:] = nums
    dd = np.zeros(den.size + d)
    dd[:den.size] = den
    return nd, dd


def _padd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Sum of two polynomials (highest power first)."""
    n = max(a.size, b.size)
    return _lpad(a, n) + _lpad(b, n)


def _loop_polys(ctrl: Any, nums: np.ndarray, den: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Loop gain at the plant input ``L = num / den`` (criteria.loop_tf, as polynomials)."""
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from servotune.controllers.pid import PID
    from servotune.tune import criteria as cr

    dt = ctrl.dt
    conv = np.convolve
    if isinstance(ctrl, PID):
        cn, cd = cr.pid_polys(np.array([ctrl.gains]), dt, ctrl.n)
        return conv(cn[0], nums[0]), conv(cd[0], den)
    on, od = (a[0] for a in cr.pid_polys(np.array([ctrl.outer.gains]), dt, ctrl.outer.n))
    inn, ind = (a[0] for a in cr.pid_polys(np.array([ctrl.inner.gains]), dt, ctrl.inner.n))
    if ctrl.velocity == "measured":
        num = conv(inn, _padd(conv(on, nums[0]), conv(od, nums[1])))
        return num, conv(conv(ind, od), den)
    vtf = ctrl.velocity_tf()
    vn, vd = np.ravel(vtf.num[0][0]), np.ravel(vtf.den[0][0])
    num = conv(conv(inn, _padd(conv(on, vd), conv(od, vn))), nums[0])
    return num, conv(conv(conv(ind, od), vd), den)


def freq_grid(dt: float, n: int = _GRID_LTI) -> np.ndarray:
    """Log grid from ``1e-3 / dt`` to just below Nyquist (rad/s)."""
    return np.geomspace(1e-3 / dt, 0.999 * math.pi / dt, n)


def margins(Lz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Ms, GM dB, PM deg)`` of each row of loop frequency responses on a rising grid.

    Ms = max |1 / (1 + L)|; the crossings are located by linear interpolation between grid
    points, the smallest margin over all crossings is kept, inf where there is none. Only
    meaningful for a stable closed loop.
    """
    L = np.atleast_2d(Lz)
    ms = np.max(1.0 / np.abs(1.0 + L), axis=1)
    im, re = L.imag, L.real
    cross = np.sign(im[:, :-1]) * np.sign(im[:, 1:]) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        a = im[:, :-1] / (im[:, :-1] - im[:, 1:])
        rex = re[:, :-1] + a * (re[:, 1:] - re[:, :-1])
        gmc = np.where(cross & (rex < 0), -20.0 * np.log10(np.abs(rex)), np.inf)
        lm = np.log(np.maximum(np.abs(L), 1e-300))
        cross = np.sign(lm[:, :-1]) * np.sign(lm[:, 1:]) < 0
        b = lm[:, :-1] / (lm[:, :-1] - lm[:, 1:])
        ph = np.angle(L[:, :-1]) + b * np.angle(L[:, 1:] / L[:, :-1])
        pmc = np.where(cross, np.abs(np.degrees(np.mod(ph, 2 * math.pi) - math.pi)), np.inf)
    return ms, np.min(gmc, axis=1), np.min(pmc, axis=1)


def nugap_grid(g1: np.ndarray, g2: np.ndarray) -> np.ndarray:
    """Vinnicombe nu-gap of SISO frequency responses ``g1`` (n,) and rows of ``g2`` (k, n).

    ``max_w |G1 - G2| / sqrt((1 + |G1|^2)(1 + |G2|^2))`` where the winding number of
    ``1 + conj(G2) G1`` over the half circle ``0 < w < pi / dt`` (doubled: conjugate
    symmetry) is 0, else 1. Valid for plants with the same number of unstable poles and
    the same poles on the unit circle, which the perturbations here keep (pole scaling
    keeps ``|z| > 1``, ``z = 1``; a delay adds poles at 0).
    """
    g2 = np.atleast_2d(g2)
    k = np.abs(g1 - g2) / np.sqrt((1 + np.abs(g1) ** 2) * (1 + np.abs(g2) ** 2))
    f = 1.0 + np.conj(g2) * g1
    ph = np.unwrap(np.angle(f), axis=1)
    wno = 2.0 * (ph[:, -1] - ph[:, 0]) / (2 * math.pi)
    bad = (np.abs(wno) > 0.5) | (np.min(np.abs(f), axis=1) < 1e-12)
    return np.where(bad, 1.0, np.minimum(np.max(k, axis=1), 1.0))


def performance_rows(t: np.ndarray, r: np.ndarray, Y: np.ndarray,
                     initial: float | None = None) -> dict[str, np.ndarray]:
    """ITAE, IAE, overshoot %, 2 % settling and max |e| of each row of ``Y``.

    The same definitions as :mod:`servotune.tune.criteria` (rectangle rule, time counted
    from the first sample where the reference leaves ``initial``; default ``r[0]``); a row
    with a non-finite sample gets inf everywhere.
    """
    Y = np.atleast_2d(np.asarray(Y, dtype=float))
    r = np.asarray(r, dtype=float)
    r0 = float(r[0]) if initial is None else float(initial)
    moved = np.flatnonzero(r != r0)
    k0 = int(moved[0]) if moved.size else 0
    tt = t[k0:] - t[k0]
    dt = float(t[1] - t[0])
    E = r[None, :] - Y
    Ek = np.abs(E[:, k0:])
    r_f = float(r[-1])
    amp = r_f - r0
    out = {"itae": np.sum(tt * Ek, axis=1) * dt, "iae": np.sum(Ek, axis=1) * dt}
    if amp != 0:
        peak = np.max((Y[:, k0:] - r_f) * np.sign(amp), axis=1)
        out["overshoot"] = np.maximum(0.0, peak / abs(amp) * 100.0)
        outside = ~(np.abs(Y[:, k0:] - r_f) <= 0.02 * abs(amp))
        last = outside.shape[1] - 1 - np.argmax(outside[:, ::-1], axis=1)
        any_out = outside.any(axis=1)
        ts = np.where(last + 1 >= tt.size, np.inf, tt[np.minimum(last + 1, tt.size - 1)])
        out["settling"] = np.where(any_out, ts, 0.0)
    else:
        out["overshoot"] = np.zeros(Y.shape[0])
        out["settling"] = np.zeros(Y.shape[0])
    out["max_abs_e"] = np.max(np.abs(E), axis=1)
    bad = ~np.all(np.isfinite(Y), axis=1)
    for k in out:
        out[k] = np.where(bad, np.inf, out[k])
    return out


def lti_chunk(setup: StudySetup, indices: np.ndarray, values: np.ndarray, *,
              record: bool = False) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """Metrics of a chunk of linear-plant samples, vectorized where the work allows.

    One batched-kernel run per sample (:func:`servotune.sim.batch.simulate_batch` with the
    sample's polynomials); stability by the Schur-Cohn-Jury test of all characteristic
    polynomials at once; margins and nu-gap on one frequency grid for the whole chunk.
    """
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from servotune.controllers.base import controller_from_dict
    from servotune.controllers.pid import PID
    from servotune.sim.batch import FEATURES, simulate_batch
    from servotune.tune import criteria as cr

    ctrl = controller_from_dict(setup.controller)
    base = setup.base
    dt = base["dt"]
    r = lti_reference(setup.profile, setup.duration, dt)
    gains = np.array([ctrl.gains] if isinstance(ctrl, PID)
                     else [list(ctrl.outer.gains) + list(ctrl.inner.gains)])
    lim = ctrl if isinstance(ctrl, PID) else ctrl.inner
    k = len(indices)
    z = np.exp(1j * freq_grid(dt) * dt)
    g0 = np.polyval(base["nums"][0], z) / np.polyval(base["den"], z)
    Y = np.empty((k, r.size))
    rail = np.zeros(k)
    diverged = np.zeros(k, dtype=bool)
    chars, Lz, Gz = [], np.empty((k, z.size), complex), np.empty((k, z.size), complex)
    div = FEATURES.index("diverged")
    for j in range(k):
        p = build_params("lti", dict(zip(setup.names, values[j], strict=True)))
        nums, den, d = perturb_polys(base, p)
        nd, dd = _delayed(nums, den, d)
        res = simulate_batch(ctrl, gains, None, r, record=True, initial=0.0, polys=(nd, dd))
        Y[j] = res.y[0]
        u = res.u[0]
        on_rail = np.zeros(u.size, dtype=bool)
        if lim.umax is not None:
            on_rail |= u >= lim.umax - 1e-9
        if lim.umin is not None:
            on_rail |= u <= lim.umin + 1e-9
        rail[j] = np.count_nonzero(on_rail) * dt
        diverged[j] = res.features[0, div] > 0
        ln, ld = _loop_polys(ctrl, nd, dd)
        chars.append(_padd(ld, ln))
        zd = z ** (-d) if d else 1.0
        Gz[j] = np.polyval(nums[0], z) / np.polyval(den, z) * zd
        Lz[j] = np.polyval(ln, z) / np.polyval(ld, z)
    width = max(c.size for c in chars)
    # trailing zeros multiply by z^m: roots at the origin, stability unchanged
    P = np.zeros((k, width))
    for j, c in enumerate(chars):
        P[j, :c.size] = c
    stable = cr.schur_stable(P) & ~diverged
    out = performance_rows(np.arange(r.size) * dt, r, Y, initial=0.0)
    out["rail_time"] = rail
    ms, gm, pm = margins(Lz)
    out["ms"] = np.where(stable, ms, np.inf)
    out["gm_db"] = np.where(stable, gm, -np.inf)
    out["pm_deg"] = np.where(stable, pm, -np.inf)
    out["nugap"] = nugap_grid(g0, Gz)
    out["stable"] = stable
    return out, (Y if record else None)


def _lti(setup: StudySetup, index: int, pvals: dict[str, float], record: bool):
    vals = np.array([[pvals.get(n, _LTI_NOMINAL[n]) for n in setup.names]])
    cols, Y = lti_chunk(setup, np.array([index]), vals, record=record)
    out = {k: (bool(v[0]) if k == "stable" else float(v[0])) for k, v in cols.items()}
    trace = None
    if record:
        dt = setup.base["dt"]
        r = lti_reference(setup.profile, setup.duration, dt)
        trace = Trace(np.arange(r.size) * dt, r, Y[0])
    return out, trace


_LTI_NOMINAL = {"gain": 1.0, "poles": 1.0, "zeros": 1.0, "delay": 0.0}


def lti_reference(profile: str, duration: float, dt: float) -> np.ndarray:
    """The tuning reference of :func:`servotune.tune.pid.tune_pid`: a deviation profile."""
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from servotune.signals import reference

    r = reference(profile, duration, dt)[1]
    return r - r[0] if profile in ("speed", "multi-speed") else r


# -- EHS -----------------------------------------------------------------------------------

def ehs_controller(setup_controller: Any):
    """The continuous controller of an EHS setup as a python-control StateSpace."""
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    import control as ct

    A, B, C, D = (np.asarray(m, dtype=float) for m in setup_controller)
    return ct.ss(A, B, C, D)


def _ehs(setup: StudySetup, index: int, pvals: dict[str, float], record: bool):
    # loaded on use: a worker imports only what its plant kind needs (start-up)
    from servotune.models.hydraulic import ehs_plant
    from servotune.robust import closed_loop, ncf_margin, nugap
    from servotune.robust.hinf import is_stable

    K = ehs_controller(setup.controller)
    G = ehs_plant(build_params("ehs", pvals, base=setup.base))
    G0 = ehs_plant(setup.base)
    cl = closed_loop(G, K)
    stable = bool(is_stable(np.asarray(cl.A))) if cl.nstates else True
    out: dict[str, Any] = {"stable": stable}
    n = 2001
    t = np.linspace(0.0, setup.duration, n)
    traces = None
    if stable:
        # loaded on use: a worker imports only what its plant kind needs (start-up)
        import control as ct

        # unit steps on both references at once; input disturbance channels at 0
        U = np.zeros((4, n))
        U[:2] = 1.0
        resp = ct.forced_response(cl, T=t, U=U)
        y = np.asarray(resp.outputs)[:2]
        per = [{k: float(v[0]) for k, v in performance_rows(t, np.ones(n), y[i],
                                                             initial=0.0).items()}
               for i in range(2)]
        for k in ("itae", "iae"):
            out[k] = float(per[0][k] + per[1][k])
        for k in ("overshoot", "settling", "max_abs_e"):
            out[k] = float(max(per[0][k], per[1][k]))
        traces = y
        out["ncf_margin"] = float(ncf_margin(G, K))
    else:
        for k in ("itae", "iae", "overshoot", "settling", "max_abs_e"):
            out[k] = math.inf
        out["ncf_margin"] = 0.0
    out["nugap"] = float(nugap(G0, G)) if pvals else 0.0
    trace = None
    if record:
        yy = traces[1] if traces is not None else np.full(n, np.nan)
        trace = Trace(t, np.ones(n), yy)
    return out, trace
