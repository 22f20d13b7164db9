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
from dataclasses import dataclass
from typing import Any

import numpy as np

from servotune.studies.robustness.perturb import build_params, sample_seed

__all__ = ["StudySetup", "evaluate_chunk", "evaluate_sample", "METRICS", "LOWER_IS_WORSE",
           "Trace", "NOMINAL_INDEX"]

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

_GRID = 2000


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
    rows = [evaluate_sample(setup, int(i), v)[0] for i, v in zip(idx, vals, strict=True)]
    cols: dict[str, Any] = {"index": idx}
    for j, name in enumerate(setup.names):
        cols[name] = vals[:, j].copy()
    for m in METRICS[setup.kind]:
        if m == "stable":
            cols[m] = np.array([r[m] for r in rows], dtype=bool)
        elif m == "fault":
            cols[m] = np.array([r[m] for r in rows], dtype=object)
        else:
            cols[m] = np.array([r[m] for r in rows], dtype=float)
    return cols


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

def _move_start(r: np.ndarray) -> int:
    ch = np.flatnonzero(r != r[0])
    return int(ch[0]) if ch.size else 0


def _performance(t: np.ndarray, r: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """ITAE, IAE, overshoot %, 2 % settling, max |e| of one channel (see module doc)."""
    from servotune.tune import criteria as cr

    k0 = _move_start(r)
    tt = t[k0:] - t[k0]
    e = r - y
    ee = e[k0:]
    r_f, r_0 = float(r[-1]), float(r[0])
    if not np.all(np.isfinite(y)):
        return {"itae": math.inf, "iae": math.inf, "overshoot": math.inf,
                "settling": math.inf, "max_abs_e": math.inf}
    if tt.size < 2:
        tt = np.array([0.0, t[1] - t[0]])
        ee = np.concatenate([ee, ee])[:2]
    return {"itae": cr.itae(tt, ee), "iae": cr.iae(tt, ee),
            "overshoot": cr.overshoot(y[k0:], r_f, r_0),
            "settling": cr.settling_time(tt, y[k0:], r_f, 0.02, r_0) if r_f != r_0 else 0.0,
            "max_abs_e": float(np.max(np.abs(e)))}


# -- virtual rig ---------------------------------------------------------------------------

def _virtual(setup: StudySetup, index: int, pvals: dict[str, float], record: bool):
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
    out = _performance(res.t, res.r, res.y) if res.samples > 1 else {
        k: math.inf for k in ("itae", "iae", "overshoot", "settling", "max_abs_e")}
    fault = res.fault.name if res.fault is not None else ""
    if fault:
        # a run stopped by the safety layer has no full response to integrate
        out.update(itae=math.inf, iae=math.inf, settling=math.inf)
    rail = (res.v <= cfg.v_min + 1e-9) | (res.v >= cfg.v_max - 1e-9)
    out["rail_time"] = float(np.count_nonzero(rail) * dt)
    amp = max(abs(float(r[-1]) - float(r[0])), 1.0)
    tail = res.y[int(0.8 * res.samples):] if res.samples else res.y
    out["stable"] = bool(not fault and res.samples == r.size and tail.size > 0
                         and float(np.ptp(tail)) < 0.1 * amp
                         and abs(float(res.r[-1] - res.y[-1])) < 0.5 * amp)
    out["fault"] = fault
    trace = Trace(res.t.copy(), res.r.copy(), res.y.copy()) if record else None
    return out, trace


# -- linear plant --------------------------------------------------------------------------

def lti_base(plant: Any, dt: float) -> tuple[np.ndarray, np.ndarray, float]:
    """``(nums, den, dt)`` of ``plant`` at the controller period (zero-order hold)."""
    from servotune.tune.criteria import plant_polys

    nums, den = plant_polys(plant, dt)
    lead = den[0]
    return nums / lead, den / lead, float(dt)


def _scale_roots(roots: np.ndarray, k: float) -> np.ndarray:
    """Roots ``z = exp(s dt)`` with their continuous frequencies ``s`` scaled by ``k``.

    ``z -> z**k`` on the principal branch; a negative real root keeps its sign (``-|z|**k``),
    so real roots stay real and conjugate pairs stay pairs; a root at z = 1 (an
    integrator) stays, a root at 0 stays.
    """
    out = np.array(roots, dtype=complex)
    nz = np.abs(out) > 0
    neg = nz & (np.abs(out.imag) <= 1e-12 * np.abs(out)) & (out.real < 0)
    pos = nz & ~neg
    out[pos] = np.exp(k * np.log(out[pos]))
    out[neg] = -np.abs(out[neg]) ** k
    return out


def _unit_roots(den: np.ndarray) -> int:
    r = np.roots(den) if den.size > 1 else np.array([])
    return int(np.count_nonzero(np.abs(r - 1.0) < 1e-7))


def _ratio_at_one(nums: np.ndarray, den: np.ndarray) -> np.ndarray:
    """Static gain of each output with the unit roots (integrators) of ``den`` divided out:
    ``lim_{z->1} (z - 1)^m G(z) = num(1) / d_rest(1)``."""
    m = _unit_roots(den)
    d_rest = np.polydiv(den, np.poly(np.ones(m)))[0] if m else den
    d1 = float(np.polyval(d_rest, 1.0))
    return np.array([np.polyval(n, 1.0) / d1 if d1 != 0 else math.nan for n in nums])


def _snap(roots: np.ndarray) -> np.ndarray:
    out = np.array(roots, dtype=complex)
    out[np.abs(out - 1.0) < 1e-7] = 1.0
    return out


def perturb_polys(nums: np.ndarray, den: np.ndarray, p: dict[str, float],
                  dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A linear plant's common-denominator polynomials with the perturbations ``p``.

    ``poles`` / ``zeros`` scale the continuous frequencies of the roots (:func:`_scale_roots`)
    at a fixed static gain (integrators excepted); ``gain`` multiplies every output;
    ``delay`` adds ``round(delay / dt)`` periods of delay.
    """
    nums = np.atleast_2d(np.asarray(nums, dtype=float))
    den = np.asarray(den, dtype=float)
    kp, kz = float(p.get("poles", 1.0)), float(p.get("zeros", 1.0))
    new_den, new_nums = den, nums
    if kp != 1.0 or kz != 1.0:
        g0 = _ratio_at_one(nums, den)
        if kp != 1.0 and den.size > 1:
            new_den = np.real(np.poly(_scale_roots(_snap(np.roots(den)), kp))) * den[0]
        rows = []
        for n in nums:
            nt = np.trim_zeros(n, "f")
            if kz != 1.0 and nt.size > 1:
                nt = np.real(np.poly(_scale_roots(_snap(np.roots(nt)), kz))) * nt[0]
            rows.append(np.pad(nt, (den.size - nt.size, 0)) if nt.size <= den.size else nt)
        new_nums = np.array(rows, dtype=float)
        g1 = _ratio_at_one(new_nums, new_den)
        fix = np.where(np.isfinite(g0) & np.isfinite(g1) & (np.abs(g1) > 1e-300),
                       g0 / np.where(g1 == 0, 1.0, g1), 1.0)
        new_nums = new_nums * fix[:, None]
    new_nums = new_nums * float(p.get("gain", 1.0))
    d = int(round(float(p.get("delay", 0.0)) / dt))
    if d > 0:
        new_den = np.concatenate([new_den, np.zeros(d)])
        new_nums = np.pad(new_nums, ((0, 0), (d, 0)))
    return np.ascontiguousarray(new_nums), np.ascontiguousarray(new_den)


def _loop_polys(ctrl: Any, nums: np.ndarray, den: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Loop gain at the plant input ``L = num / den`` (criteria.loop_tf, as polynomials)."""
    from servotune.controllers.pid import PID
    from servotune.tune import criteria as cr

    dt = ctrl.dt
    if isinstance(ctrl, PID):
        cn, cd = cr.pid_polys(np.array([ctrl.gains]), dt, ctrl.n)
        return cr._mul(cn, nums[0])[0], cr._mul(cd, den)[0]
    on, od = cr.pid_polys(np.array([ctrl.outer.gains]), dt, ctrl.outer.n)
    inn, ind = cr.pid_polys(np.array([ctrl.inner.gains]), dt, ctrl.inner.n)
    if ctrl.velocity == "measured":
        num = cr._mul(inn, cr._add(cr._mul(on, nums[0]), cr._mul(od, nums[1])))
        return num[0], cr._mul(cr._mul(ind, od), den)[0]
    vtf = ctrl.velocity_tf()
    vn, vd = np.ravel(vtf.num[0][0]), np.ravel(vtf.den[0][0])
    num = cr._mul(cr._mul(inn, cr._add(cr._mul(on, vd), cr._mul(od, vn))), nums[0])
    return num[0], cr._mul(cr._mul(cr._mul(ind, od), vd), den)[0]


def freq_grid(dt: float, n: int = _GRID) -> np.ndarray:
    """Log grid from ``1e-3 / dt`` to just below Nyquist (rad/s)."""
    return np.geomspace(1e-3 / dt, 0.999 * math.pi / dt, n)


def margins(Lz: np.ndarray) -> tuple[float, float, float]:
    """``(Ms, GM dB, PM deg)`` from a loop's frequency response on an increasing grid.

    Ms = max |1 / (1 + L)|; crossings located by linear interpolation between grid points;
    inf where a crossing does not occur. Only meaningful for a stable closed loop.
    """
    ms = float(np.max(1.0 / np.abs(1.0 + Lz)))
    mag = np.abs(Lz)
    # phase crossover: Im L changes sign with Re L < 0
    im = Lz.imag
    gm = math.inf
    k = np.flatnonzero(np.sign(im[:-1]) * np.sign(im[1:]) < 0)
    for j in k:
        a = im[j] / (im[j] - im[j + 1])
        re = Lz.real[j] + a * (Lz.real[j + 1] - Lz.real[j])
        if re < 0:
            gm = min(gm, -20.0 * math.log10(-re))
    pm = math.inf
    lm = np.log(np.maximum(mag, 1e-300))
    k = np.flatnonzero(np.sign(lm[:-1]) * np.sign(lm[1:]) < 0)
    for j in k:
        a = lm[j] / (lm[j] - lm[j + 1])
        ph = np.angle(Lz[j]) + a * np.angle(Lz[j + 1] / Lz[j])
        pm = min(pm, float(np.degrees(np.mod(ph, 2 * math.pi) - math.pi)))
    return ms, gm, abs(pm) if math.isfinite(pm) else pm


def nugap_siso_discrete(num1, den1, num2, den2, dt: float, n: int = _GRID) -> float:
    """Vinnicombe nu-gap of two SISO discrete plants on a frequency grid.

    ``max_w |G1 - G2| / sqrt((1 + |G1|^2)(1 + |G2|^2))`` when the winding condition holds:
    the winding number of ``1 + conj(G2) G1`` around the unit circle plus the difference of
    the plants' unstable pole counts is 0; otherwise 1. Poles on the unit circle (z = 1
    integrators) shared by both are taken as stable, as the indentation of the contour
    does for equal integrators.
    """
    w = freq_grid(dt, n)
    z = np.exp(1j * w * dt)
    g1 = np.polyval(num1, z) / np.polyval(den1, z)
    g2 = np.polyval(num2, z) / np.polyval(den2, z)
    k = np.abs(g1 - g2) / np.sqrt((1 + np.abs(g1) ** 2) * (1 + np.abs(g2) ** 2))
    f = 1.0 + np.conj(g2) * g1
    if np.min(np.abs(f)) < 1e-12:
        return 1.0
    # conjugate symmetry: the full circle winds twice the half circle's phase change
    wno = 2.0 * (np.unwrap(np.angle(f))[-1] - np.angle(f[0])) / (2 * math.pi)

    def unstable(den):
        r = np.roots(den) if np.size(den) > 1 else np.array([])
        return int(np.count_nonzero(np.abs(r) > 1.0 + 1e-9))

    if abs(wno + unstable(den1) - unstable(den2)) > 0.5:
        return 1.0
    return float(min(np.max(k), 1.0))


def _lti(setup: StudySetup, index: int, pvals: dict[str, float], record: bool):
    from servotune.controllers.base import controller_from_dict
    from servotune.controllers.pid import PID
    from servotune.sim.batch import simulate_batch
    from servotune.tune import criteria as cr

    ctrl = controller_from_dict(setup.controller)
    nums0, den0, dt = setup.base
    p = build_params("lti", pvals)
    nums, den = perturb_polys(nums0, den0, p, dt)
    r = lti_reference(setup.profile, setup.duration, dt)
    gains = np.array([ctrl.gains] if isinstance(ctrl, PID)
                     else [list(ctrl.outer.gains) + list(ctrl.inner.gains)])
    res = simulate_batch(ctrl, gains, None, r, record=True, initial=float(r[0]),
                         realization=_realization(nums, den))
    y, u = res.y[0], res.u[0]
    t = res.t
    out = _performance(t, r, y)
    lim = ctrl if isinstance(ctrl, PID) else ctrl.inner
    rail = np.zeros(u.size, dtype=bool)
    if lim.umax is not None:
        rail |= u >= lim.umax - 1e-9
    if lim.umin is not None:
        rail |= u <= lim.umin + 1e-9
    out["rail_time"] = float(np.count_nonzero(rail) * dt)
    ln, ld = _loop_polys(ctrl, nums, den)
    char = cr._add(ld, ln)[0]
    char = np.trim_zeros(char, "f")
    roots = np.roots(char) if char.size > 1 else np.array([])
    stable = bool(roots.size == 0 or np.max(np.abs(roots)) < 1.0) and \
        bool(res.features[0, list(_features()).index("diverged")] == 0)
    out["stable"] = stable
    z = np.exp(1j * freq_grid(dt) * dt)
    Lz = np.polyval(ln, z) / np.polyval(ld, z)
    if stable:
        out["ms"], out["gm_db"], out["pm_deg"] = margins(Lz)
    else:
        out["ms"], out["gm_db"], out["pm_deg"] = math.inf, -math.inf, -math.inf
    out["nugap"] = nugap_siso_discrete(nums0[0], den0, nums[0], den, dt)
    trace = Trace(t, r, y) if record else None
    return out, trace


def _features():
    from servotune.sim.batch import FEATURES

    return FEATURES


def _realization(nums: np.ndarray, den: np.ndarray):
    """A state-space realization of common-denominator polynomials (one input)."""
    from scipy.signal import tf2ss

    n = den.size
    nn = np.zeros((nums.shape[0], n))
    nn[:, n - nums.shape[1]:] = nums[:, -n:] if nums.shape[1] > n else nums
    A, B, C, D = tf2ss(nn, den)
    if A.size == 0:
        A, B, C = np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((nums.shape[0], 0))
    return (np.ascontiguousarray(A, dtype=float), np.ascontiguousarray(B, dtype=float),
            np.ascontiguousarray(C, dtype=float), np.ascontiguousarray(D, dtype=float))


def lti_reference(profile: str, duration: float, dt: float) -> np.ndarray:
    """The tuning reference of :func:`servotune.tune.pid.tune_pid`: a deviation profile."""
    from servotune.signals import reference

    r = reference(profile, duration, dt)[1]
    return r - r[0] if profile in ("speed", "multi-speed") else r


# -- EHS -----------------------------------------------------------------------------------

def ehs_controller(setup_controller: Any):
    """The continuous controller of an EHS setup as a python-control StateSpace."""
    import control as ct

    A, B, C, D = (np.asarray(m, dtype=float) for m in setup_controller)
    return ct.ss(A, B, C, D)


def _ehs(setup: StudySetup, index: int, pvals: dict[str, float], record: bool):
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
        import control as ct

        # unit steps on both references at once; input disturbance channels at 0
        U = np.zeros((4, n))
        U[:2] = 1.0
        resp = ct.forced_response(cl, T=t, U=U)
        y = np.asarray(resp.outputs)[:2]
        per = [_performance(t, np.ones(n), y[i]) for i in range(2)]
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
