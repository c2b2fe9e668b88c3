"""Beat period from the trace itself, and how well several beats fold onto one.

Folding three beats with a 1% period error already smears the mean beat, and real
traces can have as few as 13 frames per beat, so the autocorrelation peak (resolution:
one frame) is only the starting point. It is refined by parabolic interpolation and
then by a bounded 1-D minimisation of a folded-roughness criterion: the residual of a
least-squares periodic (Fourier) fit with that period, which is smooth in the period
and least when all beats line up.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .errors import CiliaInputError
from .trace import make_trace

PeriodMethod = Literal["autocorrelation", "tip-autocorrelation", "span", "given"]

#: Confidence reported when the trace is shorter than ~1.5 beats and the period is a guess.
SPAN_CONFIDENCE = 0.1
#: Minimum number of beats the autocorrelation must see to locate a peak.
MIN_BEATS = 1.25
#: Minimum number of beats the tip-position autocorrelation may use (hand traces of
#: 17 frames at 13 per beat are 1.3 beats; the tip moves most, so its peak is clearest).
TIP_MIN_BEATS = 1.2
#: Relative difference above which the period and the tip estimate disagree.
TIP_AGREEMENT = 0.1


@dataclass(frozen=True)
class PeriodEstimate:
    """A beat period (seconds) and how far to trust it.

    ``confidence`` in [0, 1] is the autocorrelation peak height times the fraction of
    variance a periodic fit with this period explains, times a penalty below two
    beats; it is 1 for a given period and low (0.1) for the one-beat "span" guess.
    """

    period: float
    confidence: float
    method: PeriodMethod
    n_beats: float
    frames_per_beat: float
    explained: float = float("nan")  # R² of the periodic fit at this period
    autocorrelation_peak: float = float("nan")


@dataclass(frozen=True)
class FoldReport:
    """Several beats folded onto one phase axis, and each beat's deviation from the mean.

    ``beat_rms[b]`` (rad) is the RMS over beat b's frames and all rods of φ minus the mean
    beat (a periodic least-squares fit). ``relative_rms`` divides the total by the
    standard deviation of φ over the trace, so 0.05 means the beats agree to 5% of the
    motion.
    """

    period: float
    phase: np.ndarray  # (frames,) in [0, 1)
    beat: np.ndarray  # (frames,) beat index, 0 = first
    n_beats: int
    beat_rms: np.ndarray  # (n_beats,) rad
    beat_frames: np.ndarray  # (n_beats,) frames in each beat
    beat_complete: np.ndarray  # (n_beats,) bool: the beat is covered from start to end
    rms: float
    relative_rms: float
    worst_beat: int
    phase_grid: np.ndarray  # (G,)
    mean_phi: np.ndarray  # (G, N) mean beat on the grid
    n_harmonics: int


def _as_arrays(time, phi) -> tuple[np.ndarray, np.ndarray]:
    """The trace checks of :func:`make_trace`, plus the 3 frames a period needs."""
    trace = make_trace(time, phi)
    if trace.n_frames < 3:
        raise CiliaInputError(f"only {trace.n_frames} frame(s); a period needs at least 3 frames")
    return trace.time, trace.phi


def _n_harmonics(frames_per_beat: float, n_frames: int) -> int:
    """Harmonics a periodic fit can carry without aliasing or overfitting."""
    return int(max(1, min(10, (int(frames_per_beat) - 1) // 2, (n_frames - 1) // 4)))


def _design(t: np.ndarray, period: float, m: int) -> np.ndarray:
    w = 2 * np.pi * np.outer(t, np.arange(1, m + 1)) / period
    return np.concatenate([np.ones((len(t), 1)), np.cos(w), np.sin(w)], axis=1)


def _fold_residual(t: np.ndarray, x: np.ndarray, period: float, m: int) -> float:
    """Sum of squared residuals of the best ``period``-periodic fit (folded roughness)."""
    d = _design(t, period, m)
    coef, *_ = np.linalg.lstsq(d, x, rcond=None)
    return float(np.sum((x - d @ coef) ** 2))


def bounded_minimum(func: Callable[[float], float], lo: float, hi: float, *,
                    xatol: float = 1e-5, maxiter: int = 500) -> tuple[float, float]:
    """(x, f(x)) at a minimum of ``func`` on [lo, hi]: Brent's bounded method.

    ``scipy.optimize.minimize_scalar(method="bounded")`` (its ``_minimize_scalar_bounded``),
    step by step: importing scipy.optimize is half of a cold ``cilia fit``'s import time
    (issue 15), and the period's refinement is its only use there.
    tests/test_cold_start.py compares the two.
    """
    sqrt_eps = math.sqrt(2.2e-16)
    golden_mean = 0.5 * (3.0 - math.sqrt(5.0))
    a, b = lo, hi
    fulc = a + golden_mean * (b - a)
    nfc = xf = fulc
    rat = e = 0.0
    fx = func(xf)
    num = 1
    ffulc = fnfc = fx
    xm = 0.5 * (a + b)
    tol1 = sqrt_eps * abs(xf) + xatol / 3.0
    tol2 = 2.0 * tol1
    while abs(xf - xm) > tol2 - 0.5 * (b - a):
        golden = True
        if abs(e) > tol1:  # try a parabola through the three best points
            golden = False
            r = (xf - nfc) * (fx - ffulc)
            q = (xf - fulc) * (fx - fnfc)
            p = (xf - fulc) * q - (xf - nfc) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = abs(q)
            r, e = e, rat
            if abs(p) < abs(0.5 * q * r) and q * (a - xf) < p < q * (b - xf):
                rat = (p + 0.0) / q
                x = xf + rat
                if x - a < tol2 or b - x < tol2:
                    rat = tol1 * (np.sign(xm - xf) + (xm - xf == 0))
            else:
                golden = True
        if golden:
            e = a - xf if xf >= xm else b - xf
            rat = golden_mean * e
        x = xf + (np.sign(rat) + (rat == 0)) * max(abs(rat), tol1)
        fu = func(x)
        num += 1
        if fu <= fx:
            if x >= xf:
                a = xf
            else:
                b = xf
            fulc, ffulc = nfc, fnfc
            nfc, fnfc = xf, fx
            xf, fx = x, fu
        else:
            if x < xf:
                a = x
            else:
                b = x
            if fu <= fnfc or nfc == xf:
                fulc, ffulc = nfc, fnfc
                nfc, fnfc = x, fu
            elif fu <= ffulc or fulc == xf or fulc == nfc:
                fulc, ffulc = x, fu
        xm = 0.5 * (a + b)
        tol1 = sqrt_eps * abs(xf) + xatol / 3.0
        tol2 = 2.0 * tol1
        if num >= maxiter:
            break
    return float(xf), float(fx)


def _autocorrelation(x: np.ndarray) -> np.ndarray:
    """Unbiased autocorrelation summed over rods, normalised to 1 at lag 0."""
    n = x.shape[0]
    f = np.fft.rfft(x, n=2 * n, axis=0)
    r = np.fft.irfft(np.abs(f) ** 2, axis=0)[:n].sum(axis=1)
    r = r / (n - np.arange(n))
    return r / r[0]


def peak_right_edges(x: np.ndarray) -> np.ndarray:
    """Last sample of each local maximum of ``x`` (a flat top counts once, at its right end).

    The ``right_edges`` of ``scipy.signal.find_peaks(x, plateau_size=1)``, by the same scan
    (its ``_local_maxima_1d``): importing scipy.signal also imports scipy.stats, most of the
    import time of a cold ``cilia fit`` (issue 15). tests/test_cold_start.py compares the two.
    """
    x = np.asarray(x, dtype=np.float64)
    vals = x.tolist()  # Python floats: the scan compares them exactly as the float64 values
    out: list[int] = []
    i, i_max = 1, len(vals) - 1
    while i < i_max:
        if vals[i - 1] < vals[i]:
            ahead = i + 1
            while ahead < i_max and vals[ahead] == vals[i]:
                ahead += 1
            if vals[ahead] < vals[i]:
                out.append(ahead - 1)
                i = ahead
        i += 1
    return np.array(out, dtype=np.intp)


def _first_peak(r: np.ndarray, max_lag: int) -> int | None:
    """Lag of the first strong local maximum after the first dip (None if there is none)."""
    head = r[: max(min(max_lag, len(r) - 1), 1) + 1]  # lags 1 .. max_lag - 1 and a right neighbour
    # a flat top or bottom counts at its last sample (right_edges), as the lag scan did
    dips = peak_right_edges(-head)
    if not dips.size:
        return None
    peaks = peak_right_edges(head)
    cand = peaks[(peaks > dips[0]) & (head[peaks] > 0)]
    if not cand.size:
        return None
    return int(cand[np.argmax(head[cand] >= 0.7 * head[cand].max())])  # the first strong peak, not 2P


def _parabolic(r: np.ndarray, k0: int) -> float:
    a, b, c = r[k0 - 1], r[k0], r[k0 + 1]
    denom = a - 2 * b + c
    shift = 0.5 * (a - c) / denom if denom < 0 else 0.0
    return k0 + float(np.clip(shift, -0.5, 0.5))


def _uniform(t: np.ndarray, x: np.ndarray, dt: float) -> np.ndarray:
    """x on a uniform grid (hand-picked frame times may jitter)."""
    if np.ptp(np.diff(t)) <= 1e-3 * dt:
        return x
    tu = t[0] + dt * np.arange(int(round((t[-1] - t[0]) / dt)) + 1)
    return np.stack([np.interp(tu, t, col) for col in x.T], axis=1)


def tip_period(time: np.ndarray, phi: np.ndarray) -> float | None:
    """Period (time units) from the autocorrelation of the tip position, or None.

    This is what the authors of hand-traced data use (the tip moves furthest). It looks
    for a peak from :data:`TIP_MIN_BEATS` beats on, so it works on 1.2-beat traces where
    the angle autocorrelation (which needs :data:`MIN_BEATS`) has no peak yet.
    """
    from .chain import joint_positions

    t, x = _as_arrays(time, phi)
    dt = float(np.median(np.diff(t)))
    tip = joint_positions(x)[:, -1, :]
    tip = _uniform(t, tip - tip.mean(axis=0), dt)
    if not np.any(np.abs(tip) > 1e-12):
        return None
    r = _autocorrelation(tip)
    k0 = _first_peak(r, int(np.floor(len(r) / TIP_MIN_BEATS)) + 1)
    if k0 is None or k0 < 3:
        return None
    return _parabolic(r, k0) * dt


def _span_estimate(t: np.ndarray, dt: float) -> PeriodEstimate:
    n = len(t)
    if n < 3:
        raise CiliaInputError(f"only {n} frames in the beat; a beat needs at least 3 frames")
    return PeriodEstimate(
        period=float(t[-1] - t[0] + dt),
        confidence=SPAN_CONFIDENCE,
        method="span",
        n_beats=1.0,
        frames_per_beat=float(n),
    )


def estimate_period(
    time: np.ndarray, phi: np.ndarray, *, period: float | None = None
) -> PeriodEstimate:
    """Beat period from the autocorrelation of φ, refined on the folded beats.

    ``period`` overrides the estimate (still checked for ≥ 3 frames per beat). The tip
    position's autocorrelation (:func:`tip_period`) decides where the angle
    autocorrelation has no peak yet (1.2–1.25 beats) or disagrees by more than
    :data:`TIP_AGREEMENT` (method "tip-autocorrelation"). A trace too short for either
    is taken to cover exactly one beat (period = span + one frame interval, method
    "span", low confidence). Fewer than 3 frames per beat is a
    :class:`CiliaInputError`: such a beat cannot be folded or smoothed.
    """
    t, x = _as_arrays(time, phi)
    n = len(t)
    dt = float(np.median(np.diff(t)))
    total = float(t[-1] - t[0] + dt)
    if period is not None:
        if not (np.isfinite(period) and period > 0):
            raise CiliaInputError(f"period must be a positive number of seconds, got {period}")
        fpb = period / dt
        if fpb < 3:
            raise CiliaInputError(
                f"period {period:g} s is only {fpb:.1f} frames (frame interval {dt:g} s); "
                "a beat needs at least 3 frames"
            )
        return PeriodEstimate(float(period), 1.0, "given", total / period, fpb)

    x = x - x.mean(axis=0)
    if not np.any(np.abs(x) > 1e-12):
        raise CiliaInputError("the angles do not change over time; there is no beat to time")
    xu = _uniform(t, x, dt)
    r = _autocorrelation(xu)
    k0 = _first_peak(r, int(np.floor((len(r) - 1) / MIN_BEATS)))
    p_tip = tip_period(t, phi)
    method: PeriodMethod = "autocorrelation"
    if k0 is not None and k0 < 3:
        raise CiliaInputError(
            f"the beat repeats every {k0} frame(s); a beat needs at least 3 frames "
            "(record at a higher frame rate)"
        )
    p0 = None if k0 is None else _parabolic(r, k0) * dt
    if p_tip is not None and (p0 is None or abs(p0 - p_tip) > TIP_AGREEMENT * p_tip):
        # A short trace (no angle peak yet) or a disagreement: the tip, which moves most,
        # decides (its lag, in whole frames, is where the angle autocorrelation is read).
        k0 = int(round(p_tip / dt))
        p0, method = p_tip, "tip-autocorrelation"
    if p0 is None or k0 is None or k0 + 1 >= len(r):
        return _span_estimate(t, dt)
    peak = float(np.clip(r[k0], 0.0, 1.0))

    # Refine on the folded beats: coarse grid (within the main lobe), then Brent.
    nb = total / p0
    m = _n_harmonics(p0 / dt, n)
    half = min(0.2 * p0, max(dt, 0.5 * p0 / nb))
    if nb < 2:  # one repeat only: the folded roughness cannot move the peak by more
        half = min(half, 0.5 * dt)
    grid = np.linspace(p0 - half, p0 + half, int(min(401, max(41, 40 * nb))))
    res = np.array([_fold_residual(t, x, p, m) for p in grid])
    i = int(np.argmin(res))
    step = grid[1] - grid[0]
    lo, hi = max(grid[0], grid[i] - step), min(grid[-1], grid[i] + step)
    p_opt, f_opt = bounded_minimum(lambda p: _fold_residual(t, x, p, m), lo, hi, xatol=1e-9 * p0)
    p = p_opt if f_opt <= res[i] else float(grid[i])
    if p / dt < 3:
        raise CiliaInputError(
            f"the beat lasts only {p / dt:.1f} frames; a beat needs at least 3 frames"
        )
    explained = float(np.clip(1.0 - min(f_opt, res[i]) / np.sum(x**2), 0.0, 1.0))
    nb = total / p
    confidence = peak * explained * min(1.0, nb - 1.0)
    return PeriodEstimate(
        period=p,
        confidence=float(np.clip(confidence, 0.0, 1.0)),
        method=method,
        n_beats=float(nb),
        frames_per_beat=float(p / dt),
        explained=explained,
        autocorrelation_peak=peak,
    )


def fold_beats(
    time: np.ndarray,
    phi: np.ndarray,
    period: float,
    *,
    n_harmonics: int | None = None,
    grid: int = 100,
) -> FoldReport:
    """Fold the trace onto one beat and report each beat's RMS deviation from the mean.

    The mean beat is a least-squares Fourier series in phase (``n_harmonics`` defaults
    to what the frames per beat support), so sparse beats that sample different
    phases still average into one smooth cycle. A beat that stands out (a skipped
    frame, a different beat mode, a wrong period) has a large ``beat_rms``.
    """
    t, x = _as_arrays(time, phi)
    if not (np.isfinite(period) and period > 0):
        raise CiliaInputError(f"period must be a positive number of seconds, got {period}")
    dt = float(np.median(np.diff(t)))
    if period / dt < 3:
        raise CiliaInputError(
            f"period {period:g} s is only {period / dt:.1f} frames; a beat needs at least 3"
        )
    m = n_harmonics or _n_harmonics(period / dt, len(t))
    cycles = (t - t[0]) / period
    beat = np.floor(cycles + 1e-9).astype(int)
    phase = cycles - beat
    phase = np.where(phase < 0, 0.0, phase)
    d = _design(t - t[0], period, m)
    coef, *_ = np.linalg.lstsq(d, x, rcond=None)
    dev = x - d @ coef
    n_beats = int(beat.max()) + 1
    beat_rms = np.full(n_beats, np.nan)
    beat_frames = np.zeros(n_beats, dtype=int)
    complete = np.zeros(n_beats, dtype=bool)
    for b in range(n_beats):
        sel = beat == b
        beat_frames[b] = int(sel.sum())
        if sel.any():
            beat_rms[b] = float(np.sqrt(np.mean(dev[sel] ** 2)))
        start, end = t[0] + b * period, t[0] + (b + 1) * period
        complete[b] = t[0] <= start + 0.5 * dt and t[-1] >= end - 1.5 * dt
    rms = float(np.sqrt(np.mean(dev**2)))
    spread = float(np.sqrt(np.mean((x - x.mean(axis=0)) ** 2)))
    g = np.arange(grid) / grid
    mean_phi = _design(g * period, period, m) @ coef
    return FoldReport(
        period=float(period),
        phase=phase,
        beat=beat,
        n_beats=n_beats,
        beat_rms=beat_rms,
        beat_frames=beat_frames,
        beat_complete=complete,
        rms=rms,
        relative_rms=rms / spread if spread > 0 else 0.0,
        worst_beat=int(np.nanargmax(beat_rms)),
        phase_grid=g,
        mean_phi=mean_phi,
        n_harmonics=int(m),
    )
