r"""Frequency-response estimation from input-output records (MATLAB ``tfestimate``, ``etfe``).

- :func:`frf_welch`: the H1 estimate :math:`\hat G(f) = \hat S_{uy}(f) / \hat S_{uu}(f)`
  with Welch-averaged spectra (``scipy.signal.csd`` and ``welch``, segments overlapped by
  half, a window against leakage) and the magnitude-squared coherence
  :math:`\gamma^2 = |S_{uy}|^2 / (S_{uu} S_{yy})`. H1 is unbiased under output noise
  (noise uncorrelated with u drops out of :math:`S_{uy}`); the coherence says where the
  estimate can be trusted (1: all of y is explained linearly by u).
- :func:`frf_periodic`: for a record of whole periods of a periodic excitation
  (:func:`servotune.signals.periodic_multisine`): the DFT of each period, averaged over
  periods, divided at the excited lines, no window and no leakage. The spread over
  periods gives the noise variance per line (of y, of u, and of the estimate).
- :class:`FRF`: frequencies (Hz), complex response, coherence and noise variance;
  ``to_csv``/:func:`read_frf` for the ``frf.csv`` file, ``plot`` for a Bode figure.

FRF file (``frf.csv``): a header row and columns ``f_hz, re, im, mag_db, phase_deg,
coherence`` and, for the periodic estimate, ``var_h`` (variance of the estimate per line).
A file for :func:`read_frf` needs ``f_hz`` and either ``re, im`` or ``mag_db, phase_deg``;
``coherence`` is optional (taken as 1). Frequencies must be non-negative and strictly
increasing. A first line ``# dt = 0.001`` records the sampling period of the records (a
zero-order hold that :meth:`servotune.ident.tfest.TFEst.fit_frf` then models).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import control as ct
import numpy as np
import scipy.signal as sig
from numpy.typing import ArrayLike

from servotune._checks import check_1d_finite, check_positive_float, check_positive_int
from servotune._plotting import axes_for

if TYPE_CHECKING:
    from collections.abc import Sequence

    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["FRF", "frf_welch", "frf_periodic", "read_frf", "check_frequencies"]


@dataclass(frozen=True)
class FRF:
    """A measured frequency response.

    Attributes
    ----------
    f : ndarray
        Frequencies (Hz), strictly increasing, >= 0.
    h : ndarray of complex
        Response ``y/u`` at ``f``.
    coherence : ndarray
        Magnitude-squared coherence in [0, 1].
    var_h : ndarray or None
        Variance of ``h`` per line (periodic estimate), else None.
    method : str
        ``"welch"``, ``"periodic"`` or ``"file"``.
    n_averages : int
        Segments (Welch) or periods (periodic) averaged.
    dt : float
        Sampling period (s) of the records it came from (0: unknown / continuous).
    """

    f: np.ndarray
    h: np.ndarray
    coherence: np.ndarray
    var_h: np.ndarray | None = None
    method: str = "welch"
    n_averages: int = 1
    dt: float = 0.0

    @property
    def mag_db(self) -> np.ndarray:
        """Magnitude in dB."""
        with np.errstate(divide="ignore"):
            return 20 * np.log10(np.abs(self.h))

    @property
    def phase_deg(self) -> np.ndarray:
        """Unwrapped phase in degrees."""
        return np.degrees(np.unwrap(np.angle(self.h)))

    @property
    def w(self) -> np.ndarray:
        """Angular frequencies (rad/s)."""
        return 2 * np.pi * self.f

    def summary(self) -> str:
        good = self.coherence > 0.9
        lines = [f"FRF ({self.method}, {self.n_averages} averages): {self.f.size} lines "
                 f"{self.f[0]:.4g} .. {self.f[-1]:.4g} Hz; coherence > 0.9 at "
                 f"{int(good.sum())} lines"]
        if good.any():
            lines.append(f"  trusted band (coherence > 0.9): {self.f[good][0]:.4g} .. "
                         f"{self.f[good][-1]:.4g} Hz")
        return "\n".join(lines)

    def to_csv(self, path: str | Path) -> Path:
        """Write the FRF file (module docstring).

        Parameters
        ----------
        path : str or Path
            CSV file to write (directories are created).

        Returns
        -------
        Path
        """
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        cols = [self.f, self.h.real, self.h.imag, self.mag_db, self.phase_deg, self.coherence]
        header = ["f_hz", "re", "im", "mag_db", "phase_deg", "coherence"]
        if self.var_h is not None:
            cols.append(self.var_h)
            header.append("var_h")
        with p.open("w", newline="") as fh:
            if self.dt:
                fh.write(f"# dt = {self.dt:.12g}\n")
            w = csv.writer(fh)
            w.writerow(header)
            for row in np.column_stack(cols):
                w.writerow([f"{v:.12g}" for v in row])
        return p

    def plot(self, ax: Sequence[Axes] | None = None, *, model: object | None = None) -> Figure:
        """Bode magnitude and phase with coherence; ``model`` (python-control) overlaid.

        Parameters
        ----------
        ax : sequence of three Axes, optional
            Magnitude, phase and coherence axes to draw on; a new figure by default.
        model : control.LTI, optional
            A model whose frequency response is drawn over the estimate.

        Returns
        -------
        matplotlib.figure.Figure
        """
        fig, ax = axes_for(ax, 3, figsize=(7, 8), sharex=True)
        f = np.where(self.f > 0, self.f, np.nan)
        ax[0].semilogx(f, self.mag_db, "C0", lw=1, label="estimate")
        ax[1].semilogx(f, self.phase_deg, "C0", lw=1)
        if self.var_h is not None:
            sd = np.sqrt(self.var_h)
            with np.errstate(divide="ignore", invalid="ignore"):
                ax[0].semilogx(f, 20 * np.log10(sd), "C3:", lw=1, label="noise (std of H)")
        if model is not None:
            w = 2 * np.pi * self.f[self.f > 0]
            resp = ct.frequency_response(model, w)
            hm = np.asarray(resp.complex).ravel()
            ax[0].semilogx(w / (2 * np.pi), 20 * np.log10(np.abs(hm)), "C1--", lw=1,
                           label="model")
            ph = np.degrees(np.unwrap(np.angle(hm)))
            # put the model's phase on the estimate's branch for comparison
            ref = self.phase_deg[self.f > 0]
            ph += 360 * np.round((ref[0] - ph[0]) / 360) if ref.size else 0
            ax[1].semilogx(w / (2 * np.pi), ph, "C1--", lw=1)
        ax[0].set_ylabel("|G| (dB)")
        ax[0].legend(fontsize=8)
        ax[1].set_ylabel("phase (deg)")
        ax[2].semilogx(f, self.coherence, "C2", lw=1)
        ax[2].axhline(0.9, color="k", lw=0.5, ls="--")
        ax[2].set_ylim(0, 1.05)
        ax[2].set_ylabel("coherence")
        ax[2].set_xlabel("Hz")
        for a in ax:
            a.grid(True, which="both", alpha=0.3)
        ax[0].set_title(f"frequency response ({self.method}, {self.n_averages} averages)")
        fig.tight_layout()
        return fig


def _check_pair(u: ArrayLike, y: ArrayLike, min_len: int) -> tuple[np.ndarray, np.ndarray]:
    u = check_1d_finite("u", u, min_len=min_len)
    y = check_1d_finite("y", y, min_len=min_len)
    if u.size != y.size:
        raise ValueError(f"y: expected {u.size} samples like u, got {y.size}")
    if not np.any(u - u.mean()):
        raise ValueError("u: constant input; a frequency response needs excitation")
    return u, y


def frf_welch(u: ArrayLike, y: ArrayLike, dt: float, *, segments: int = 8,
              window: str = "hann", overlap: float = 0.5, f_max: float | None = None) -> FRF:
    """H1 frequency-response estimate with Welch averaging and coherence.

    Parameters
    ----------
    u, y : array_like
        Input and output records (1-D, same length).
    dt : float
        Sampling period (s).
    segments : int, default 8
        Number of non-overlapped segment lengths the record is cut into; with 50 %
        overlap about ``2 * segments - 1`` segments are averaged. More segments: less
        variance, coarser resolution ``segments / (N dt)``.
    window : str, default "hann"
        Any ``scipy.signal.get_window`` name (``"boxcar"`` for none).
    overlap : float, default 0.5
        Fraction of a segment shared with the next one, in [0, 1).
    f_max : float, optional
        Keep lines up to this frequency (Hz); default: up to Nyquist.

    Returns
    -------
    FRF
        DC line dropped (the mean is not a dynamic response).
    """
    dt = check_positive_float("dt", dt)
    segments = check_positive_int("segments", segments)
    u, y = _check_pair(u, y, 16)
    nper = u.size // segments
    if nper < 8:
        raise ValueError(f"segments: {segments} segments of {u.size} samples leave {nper} "
                         f"samples each; need at least 8")
    if not 0 <= overlap < 1:
        raise ValueError(f"overlap: expected a number in [0, 1), got {overlap!r}")
    try:
        sig.get_window(window, 8)
    except ValueError:
        raise ValueError(f"window: unknown window {window!r} (e.g. hann, hamming, "
                         f"blackman, boxcar)") from None
    nover = int(round(overlap * nper))
    kw = dict(fs=1.0 / dt, window=window, nperseg=nper, noverlap=nover, detrend="constant")
    f, puu = sig.welch(u, **kw)
    _, pyy = sig.welch(y, **kw)
    _, puy = sig.csd(u, y, **kw)
    keep = f > 0
    if f_max is not None:
        keep &= f <= check_positive_float("f_max", f_max)
    f, puu, pyy, puy = f[keep], puu[keep], pyy[keep], puy[keep]
    with np.errstate(divide="ignore", invalid="ignore"):
        h = puy / puu
        coh = np.where(puu * pyy > 0, np.abs(puy) ** 2 / (puu * pyy), 0.0)
    h = np.where(np.isfinite(h), h, 0.0)
    n_avg = 1 + (u.size - nper) // max(nper - nover, 1)
    return FRF(f, h, np.clip(coh, 0.0, 1.0), None, "welch", int(n_avg), dt)


def frf_periodic(u: ArrayLike, y: ArrayLike, dt: float, period_samples: int, *,
                 discard: int = 1, lines: ArrayLike | None = None,
                 min_relative_power: float = 1e-3,
                 band: tuple[float, float] | None = None) -> FRF:
    """Frequency response from whole periods of a periodic excitation.

    Parameters
    ----------
    u, y : array_like
        Records; only whole periods after the first ``discard`` are used.
    dt : float
        Sampling period (s).
    period_samples : int
        Samples per period of the excitation.
    discard : int, default 1
        Leading periods dropped (transient from rest).
    lines : array_like of int, optional
        Excited DFT lines (``PeriodicMultisine.lines``); default: the lines whose input
        power exceeds ``min_relative_power`` times the largest.
    min_relative_power : float, default 1e-3
        Threshold of the automatic line detection.
    band : (float, float), optional
        Only lines inside ``[low, high]`` Hz are detected: on closed-loop or nonlinear
        records the measured input also carries lines the excitation did not.

    Returns
    -------
    FRF
        ``h = mean(Y_p) / mean(U_p)`` over periods ``p``; ``var_h`` the variance of that
        estimate from the spread over periods (first-order propagation of the sample
        variances of ``Y`` and ``U`` and their covariance, divided by the number of
        periods); ``coherence`` from the per-period spectra.
    """
    dt = check_positive_float("dt", dt)
    n = check_positive_int("period_samples", period_samples, minimum=4)
    discard = check_positive_int("discard", discard, minimum=0)
    u, y = _check_pair(u, y, 2 * n)
    n_per = u.size // n - discard
    if n_per < 2:
        raise ValueError(f"period_samples: the record holds {u.size // n} whole periods of "
                         f"{n} samples; need at least {discard + 2} (discard {discard}, then "
                         f"two to average and estimate the noise)")
    start = discard * n
    U = np.fft.rfft(u[start:start + n_per * n].reshape(n_per, n), axis=1)
    Y = np.fft.rfft(y[start:start + n_per * n].reshape(n_per, n), axis=1)
    Um, Ym = U.mean(axis=0), Y.mean(axis=0)
    if lines is None:
        pu = np.abs(Um) ** 2
        pu[0] = 0.0
        if band is not None:
            fk = np.arange(pu.size) / (n * dt)
            pu[(fk < band[0] * (1 - 1e-9)) | (fk > band[1] * (1 + 1e-9))] = 0.0
            if not pu.max() > 0:
                raise ValueError(f"band: no excited line in {band[0]:g} .. {band[1]:g} Hz")
        k = np.flatnonzero(pu > min_relative_power * pu.max())
    else:
        k = np.asarray(lines, dtype=int)
        if k.ndim != 1 or k.size == 0 or k.min() < 1 or k.max() >= Um.size:
            raise ValueError(f"lines: expected DFT line numbers in 1..{Um.size - 1}")
    Uk, Yk = U[:, k], Y[:, k]
    um, ym = Um[k], Ym[k]
    h = ym / um
    # sample (co)variances over periods, of one period's spectrum
    vy = np.sum(np.abs(Yk - ym) ** 2, axis=0) / (n_per - 1)
    vu = np.sum(np.abs(Uk - um) ** 2, axis=0) / (n_per - 1)
    cyu = np.sum((Yk - ym) * np.conj(Uk - um), axis=0) / (n_per - 1)
    var_h = (vy + np.abs(h) ** 2 * vu - 2 * np.real(np.conj(h) * cyu)) / (
        np.abs(um) ** 2 * n_per)
    suy = np.sum(np.conj(Uk) * Yk, axis=0)
    coh = np.abs(suy) ** 2 / (np.sum(np.abs(Uk) ** 2, axis=0) * np.sum(np.abs(Yk) ** 2, axis=0))
    f = k / (n * dt)
    return FRF(f, h, np.clip(coh, 0.0, 1.0), np.maximum(var_h, 0.0), "periodic", int(n_per),
               dt)


def check_frequencies(f: np.ndarray, name: str = "f_hz") -> np.ndarray:
    """ValueError unless ``f`` is finite, non-negative and strictly increasing.

    Parameters
    ----------
    f : array_like
        Frequencies (Hz).
    name : str, default "f_hz"
        Name used in the message (the file's column).

    Returns
    -------
    ndarray
    """
    f = check_1d_finite(name, f, min_len=1)
    neg = np.flatnonzero(f < 0)
    if neg.size:
        raise ValueError(f"{name}: negative frequency {f[neg[0]]:g} Hz at row {neg[0] + 2}; "
                         f"expected frequencies >= 0")
    bad = np.flatnonzero(np.diff(f) <= 0)
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{name}: frequencies must increase strictly: {f[i]:g} then "
                         f"{f[i + 1]:g} Hz at rows {i + 2}-{i + 3}")
    return f


def read_frf(path: str | Path) -> FRF:
    """Read an FRF file (module docstring): ``f_hz`` and ``re, im`` or ``mag_db, phase_deg``.

    Parameters
    ----------
    path : str or Path
        The CSV file.

    Returns
    -------
    FRF
        ``method = "file"``; ``dt`` from a ``# dt = ...`` first line, else 0.
    """
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"FRF file: {p} is a directory, expected a CSV file")
    if not p.is_file():
        raise FileNotFoundError(f"FRF file not found: {p}")
    dt = 0.0
    with p.open(newline="", encoding="utf-8-sig") as fh:
        text = fh.read().splitlines()
    for line in text:
        # "# dt = 0.001": the records' sampling period (a zero-order hold for tfest)
        if line.startswith("#") and "dt" in line and "=" in line:
            try:
                dt = float(line.split("=", 1)[1])
            except ValueError:
                raise ValueError(f"{p}: bad dt comment {line!r}") from None
            if not (np.isfinite(dt) and dt >= 0):
                raise ValueError(f"{p}: bad dt comment {line!r}")
    rows = [r for r in csv.reader(ln for ln in text if not ln.startswith("#"))
            if any(c.strip() for c in r)]
    if len(rows) < 2:
        raise ValueError(f"{p}: expected a header row and at least one data row")
    header = [h.strip() for h in rows[0]]
    if "f_hz" not in header:
        raise ValueError(f"{p}: no column 'f_hz'; an FRF file has f_hz and re, im (or "
                         f"mag_db, phase_deg); columns are {', '.join(header)}")
    try:
        data = np.array([[float(c) for c in r] for r in rows[1:]])
    except ValueError:
        raise ValueError(f"{p}: a cell is not a number") from None
    if data.ndim != 2 or data.shape[1] != len(header):
        raise ValueError(f"{p}: every row needs {len(header)} cells like the header")
    col = {h: data[:, i] for i, h in enumerate(header)}
    f = check_frequencies(col["f_hz"])
    if "re" in col and "im" in col:
        h = col["re"] + 1j * col["im"]
    elif "mag_db" in col and "phase_deg" in col:
        h = 10 ** (col["mag_db"] / 20) * np.exp(1j * np.radians(col["phase_deg"]))
    else:
        raise ValueError(f"{p}: need columns re, im or mag_db, phase_deg")
    coh = col.get("coherence", np.ones_like(f))
    if np.any((coh < 0) | (coh > 1)):
        raise ValueError(f"{p}: coherence must lie in [0, 1]")
    var_h = col.get("var_h")
    return FRF(f, h, coh, var_h, "file", 1, dt)
