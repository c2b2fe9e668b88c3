"""Calibrated discovery: the noise level, and a parametric bootstrap of an effect's gain.

A fixed rule ("the error falls by 25% in every fold") fires at a rate nobody knows: it
depends on the noise, the frames per beat, the number of beats and the control law. The
bootstrap measures that rate for the trace at hand (``docs/model.md``, "Calibrated
discovery"):

1. **Noise.** The periodic spline of the whole recording leaves residuals r; with its
   effective degrees of freedom edf (the trace of its hat matrix) the noise variance is
   σ̂² = Σr² / Σ(n − edf), pooled over rods (:func:`estimate_noise`).
2. **Null beats.** The model *without* the effect (the law the effect was scored with,
   and the effects already included) is identified on the whole recording, run until
   periodic, and sampled at the trace's own frame times; every replicate adds fresh
   Gaussian noise of σ̂ (:func:`null_motion`).
3. **The same scoring.** Each replicate goes through exactly what the observation went
   through: smoothing per fold, the law's held-out error, and the effect's θ search. The
   statistic is Λ = n·log(RSS_law / RSS_law+effect), n the number of held-out angles.
4. **p-value.** (1 + #{Λ_null ≥ Λ_obs}) / (B + 1). Beyond the largest replicate, where
   B replicates cannot resolve the tail, a scaled χ² a·χ²_ν matched to the replicates'
   mean and variance gives it (:func:`bootstrap_p_value`).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

from .effects import Effect
from .errors import CiliaInputError, CiliaSolverError
from .forward import simulate, simulate_periodic
from .smoothing import SmoothBeat, smooth_periodic
from .trajectory import (
    Fold,
    LawSpec,
    RefineMethod,
    TrajectoryFunctional,
    bound_effects,
    fit_effect,
    force_space_start,
    heldout_residual,
    identify_control,
    make_folds,
    split_folds,
)


@dataclass(frozen=True)
class NoiseEstimate:
    """Measurement noise of the angles, from the whole recording's smoothing residuals."""

    noise_rad: float  # pooled over rods
    per_rod: np.ndarray  # (N,) rad
    method: str

    def to_json(self) -> dict:
        return {"noise_rad": float(self.noise_rad), "noise_deg": float(np.rad2deg(self.noise_rad)),
                "per_rod_rad": self.per_rod.tolist(), "method": self.method}


def estimate_noise(
    phase: np.ndarray, phi: np.ndarray, *, smoothing: float | None = None,
    smooth: SmoothBeat | None = None,
) -> NoiseEstimate:
    """σ̂ from the periodic spline's residuals over its residual degrees of freedom.

    Where the spline cannot follow the beat (few frames, sharp switches) its bias counts
    as noise, so σ̂ errs high there; a larger σ̂ makes the test more cautious, never less.
    """
    sb = smooth_periodic(phase, phi, lam=smoothing) if smooth is None else smooth
    n = float(np.asarray(phase).size)
    rss = sb.residual_rms**2 * n
    dof = np.clip(n - sb.edf, 1.0, None)
    per_rod = np.sqrt(rss / dof)
    pooled = float(np.sqrt(np.sum(rss) / np.sum(dof)))
    return NoiseEstimate(pooled, per_rod, "periodic-spline residuals / (n − edf), pooled over rods")


def null_motion(
    phase: np.ndarray,
    phi: np.ndarray,
    spec: LawSpec,
    *,
    damping: float,
    effects: Sequence[Effect] = (),
    theta: np.ndarray | None = None,
    stiffness_max: float = np.inf,
    functional: TrajectoryFunctional = "weak",
    smoothing: float | None = None,
    smooth: SmoothBeat | None = None,
    sigma: float = 0.0,
    cycles: np.ndarray | None = None,
    added: Sequence[Effect] = (),
    added_theta: np.ndarray | None = None,
    info: dict[str, Any] | None = None,
) -> tuple[np.ndarray, float]:
    """The noise-free angles (frames, N) of the model without the tested effect, at ``phase``.

    The control of ``spec`` (with ``effects`` at ``theta``) is identified on the whole
    recording; ``added`` effects (at ``added_theta``) act in the forward run only, on that
    same control (detectability's alternative beats). The motion is run until two
    cycles differ by < 1e-5 rad (or, for a motion that drifts by a constant step instead
    of settling, until that step is below 5% of the noise ``sigma``), and sampled at the
    frames' phases. A model that never settles (a poor
    model of a large effect's beat can do that) is, when the frames' times in cycles
    ``cycles`` are given, run instead over the recording itself from the data's state at
    the first frame and sampled at each frame's time. Also returns the RMS distance (rad)
    of this motion from the data: the null is a beat like the measured one only when that
    is small. ``info``, when given, gets ``settled``: False when the recording was run instead.
    """
    sb = smooth_periodic(phase, phi, lam=smoothing) if smooth is None else smooth
    fold = Fold(sb, phase, phi, damping)
    ctl = identify_control(fold, spec, effects=effects, theta=theta, stiffness_max=stiffness_max,
                           functional=functional)
    extras = bound_effects(fold, effects, theta)
    if added:
        extras = [*extras, *bound_effects(fold, added, added_theta)]
    phi0, dphi0 = fold.state0(spec.shift)
    common = dict(damping=damping, extras=extras, method="BDF3")
    try:
        per, _ = simulate_periodic(ctl, phi0=phi0, dphi0=dphi0, rtol=1e-6, atol=1e-8, tol=1e-5,
                                   accept_drift=0.05 * sigma,
                                   max_cycles=400 if cycles is None else 200, **common)
    except RuntimeError:
        if cycles is None:
            raise
        if info is not None:
            info["settled"] = False
        c = np.asarray(cycles, dtype=float)
        uniq, inv = np.unique(c - spec.shift, return_inverse=True)  # the law's own time
        p0 = np.asarray(phase)[int(np.argmin(c))]
        fw = simulate(ctl, phi0=sb(np.array([p0]), 0)[0], dphi0=sb(np.array([p0]), 1)[0],
                      t_span=(float(uniq[0]), float(uniq[-1]) + 1e-9), t_eval=uniq, rtol=1e-7,
                      atol=1e-9, **common)
    else:
        if info is not None:
            info["settled"] = True
        s = np.mod(np.asarray(phase) - spec.shift, 1.0)  # the law's own time
        uniq, inv = np.unique(s, return_inverse=True)
        aux0 = per.aux[0] if getattr(per, "aux", None) is not None and per.aux.size else None
        fw = simulate(ctl, phi0=per.phi[0], dphi0=per.dphi[0], t_span=(0.0, 1.0), t_eval=uniq,
                      rtol=1e-7, atol=1e-9, aux0=aux0, **common)
    if not fw.success:
        raise RuntimeError(f"the null model's forward run failed: {fw.message}")
    clean = fw.phi[inv]
    return clean, float(np.sqrt(np.mean((clean - phi) ** 2)))


def lr_statistic(rss_law: float, rss_effect: float, n: int) -> float:
    """Λ = n·log(RSS_law / RSS_law+effect): the Gaussian likelihood ratio, variance profiled."""
    return float(n * np.log(max(rss_law, 1e-300) / max(rss_effect, 1e-300)))


@dataclass(frozen=True)
class ReplicateScore:
    """What the screen and the test read from one scored set of angles."""

    lam: float  # Λ = n·log(RSS_law / RSS_law+effect)
    gain: float  # 1 − RMS_law+effect / RMS_law
    folds_improved: int  # held-out folds where the effect lowered the error
    n_folds: int
    n_obs: int  # held-out angles
    theta: tuple[float, ...] = ()  # the effect's coefficients refitted on this replicate


def replicate_folds(phase: np.ndarray, phi: np.ndarray, beat: np.ndarray, beats: Sequence[int], *,
                    damping: float, smoothing: float | None,
                    chords: Sequence[dict] | None = None) -> list:
    """The folds of a simulated beat, carrying the trace's refinement Jacobians."""
    folds, _ = make_folds(phase, phi, beat, beats, damping=damping, smoothing=smoothing)
    for f, ch in zip(folds, chords or (), strict=False):
        f.chords.update(ch)
    return folds


def score_replicate(
    phase: np.ndarray,
    phi: np.ndarray,
    beat: np.ndarray,
    beats: Sequence[int],
    spec: LawSpec,
    effect: Effect,
    *,
    damping: float,
    included: Sequence[Effect] = (),
    inc_theta: np.ndarray | None = None,
    stiffness_max: float = np.inf,
    functional: TrajectoryFunctional = "weak",
    smoothing: float | None = None,
    max_nfev: int = 12,
    refine: int = 0,
    refine_method: RefineMethod = "lm",
    chords: Sequence[dict] | None = None,
) -> ReplicateScore:
    """Λ, the gain and the folds improved by ``effect`` over ``spec``, scored as diagnose does.

    With ``refine``, each fold's control is refined with the trace's own Jacobians
    (``chords``, per fold): the same statistic as the trace's, on the null beat.
    """
    folds = replicate_folds(phase, phi, beat, beats, damping=damping, smoothing=smoothing,
                            chords=chords)
    th = np.zeros(0) if inc_theta is None else np.asarray(inc_theta, dtype=float)
    common = dict(stiffness_max=stiffness_max, functional=functional, refine=refine,
                  refine_method=refine_method)
    r0, _ = heldout_residual(folds, spec, effects=list(included), theta=th if th.size else None,
                             **common)
    start = force_space_start(folds[0], spec, effect, fixed=included, fixed_theta=th,
                              stiffness_max=stiffness_max)
    ef = fit_effect(folds, spec, effect, fixed=included, fixed_theta=th, start=start,
                    max_nfev=max_nfev, zero_residual=r0, **common)
    rss0, rss1 = float(np.sum(r0**2)), float(np.sum(ef.residual**2))
    gain = float(1.0 - np.sqrt(rss1 / rss0)) if rss0 > 0 else 0.0
    own = np.array([float(np.sum(x**2)) for x in split_folds(folds, r0)])
    improved = int(np.sum(ef.fold_rss < own * (1 - 1e-9)))
    return ReplicateScore(lr_statistic(rss0, rss1, r0.size), gain, improved, len(folds), int(r0.size),
                          tuple(float(v) for v in ef.theta))


def score_draw(clean: np.ndarray, sigma: float, seed: int, phase: np.ndarray, beat: np.ndarray,
               beats: Sequence[int], spec: LawSpec, effect: Effect, **options: Any,
               ) -> ReplicateScore | None:
    """:func:`score_replicate` of ``clean`` plus fresh noise of ``sigma`` (seeded); None when
    the scoring fails (a replicate that fails counts as such, it does not stop the run)."""
    phi = clean + sigma * np.random.default_rng(seed).standard_normal(clean.shape)
    try:
        return score_replicate(phase, phi, beat, beats, spec, effect, **options)
    except (CiliaSolverError, CiliaInputError, np.linalg.LinAlgError, ValueError):
        return None


#: the smallest p reported: a tail beyond double precision is "below this", never exactly 0
P_FLOOR = 1e-300


def bootstrap_p_value(
    observed: float, null: Sequence[float], *, df: int = 1, inflation: float = 1.0
) -> tuple[float, str]:
    """p of ``observed`` against the null replicates, and how it was obtained.

    Inside the replicates' range: the empirical (1 + #≥) / (B + 1). Beyond the largest,
    the tail of a scaled χ² (a·χ²_ν, with aν and 2a²ν the replicates' mean and variance;
    Satterthwaite's approximation), capped at 1/(B + 1). Where the replicates carry no
    spread (every one at Λ ≤ 0: the coefficient stays on its bound), the tail is the
    likelihood-ratio test's own, χ² with ``df`` (the effect's coefficients) degrees of
    freedom, scaled by ``inflation`` ((1 + ρ)/(1 − ρ) for residuals correlated at lag ρ).
    """
    allx = np.asarray([v for v in null if not np.isnan(v)], dtype=float)  # inf: a failed replicate
    b = allx.size
    if b == 0:
        return float("nan"), "no replicate finished"
    n_ge = int(np.sum(allx >= observed))
    emp = (1 + n_ge) / (b + 1)
    if n_ge > 0:
        return float(emp), f"empirical over {b} null replicates"
    tail, how = _scaled_chi2_tail(observed, allx[np.isfinite(allx)], df=df, inflation=inflation)
    return float(min(tail, emp)), f"beyond all {b} null replicates{how}"


def ar1_inflation(rho: float) -> float:
    """(1 + ρ)/(1 − ρ): how much a sum of squares of residuals correlated at lag ρ (AR(1))
    spreads beyond independent ones' (the χ² fallback's scale, docs/model.md §5 item 7)."""
    return (1.0 + rho) / (1.0 - rho)


def _scaled_chi2_tail(observed: float, x: np.ndarray, *, df: int, inflation: float,
                      level: float | None = None) -> tuple[float, str]:
    """P(a·χ²_ν ≥ observed) matched to the replicates ``x``, and how it was matched.

    With ``level`` the mean and variance are also taken at their one-sided ``level``
    upper confidence bounds (Student's t, χ²), and the largest of the four tails is
    returned: a tail that a few replicates cannot have underestimated.
    """
    y = np.clip(x, 0.0, None)
    k = y.size
    mean, var = float(np.mean(y)) if k else 0.0, float(np.var(y, ddof=1)) if k > 1 else 0.0
    if mean <= 0 or var <= 0:
        a, nu = max(float(inflation), 1.0), float(df)
        tail = max(float(stats.chi2.sf(max(observed, 0.0) / a, nu)), P_FLOOR)
        return tail, f", which show no spread: χ²({df}) tail scaled by {a:.2g}"
    m, v = np.array([mean]), np.array([var])
    if level is not None:
        t_q, chi_q = _bound_quantiles(level, k)
        mean_hi, var_hi = mean + t_q * np.sqrt(var / k), var * (k - 1) / chi_q
        m, v = np.array([mean, mean, mean_hi, mean_hi]), np.array([var, var_hi, var, var_hi])
    tails = stats.chi2.sf(max(observed, 0.0) / (v / (2 * m)), 2 * m**2 / v)
    return max(float(np.max(tails)), P_FLOOR), f": scaled χ² tail (ν = {2 * mean**2 / var:.2g})"


@functools.lru_cache(maxsize=256)
def _bound_quantiles(level: float, k: int) -> tuple[float, float]:
    """Student's t and χ² quantiles of the one-sided ``level`` bounds from ``k`` values."""
    return float(stats.t.ppf(level, k - 1)), float(stats.chi2.ppf(1.0 - level, k - 1))


def beyond_reach(observed: float, null: Sequence[float], *, n_total: int, df: int = 1,
                 inflation: float = 1.0, level: float = 0.95) -> tuple[float, float]:
    """How safely ``observed`` lies beyond the null replicates drawn so far.

    Returns the conservative tail p (:func:`_scaled_chi2_tail` at ``level``) and the
    chance, under that tail, that any of the ``n_total − len(null)`` replicates not yet
    drawn would reach ``observed``; the calibration stops an effect's replicates early
    once both are small (its sequential rule on the significant side).
    """
    x = np.asarray(null, dtype=float)
    if x.size == 0 or not np.all(np.isfinite(x)) or np.any(x >= observed):
        return 1.0, 1.0
    p_c, _ = _scaled_chi2_tail(observed, x, df=df, inflation=inflation, level=level)
    rest = max(int(n_total) - x.size, 0)
    return p_c, float(-np.expm1(rest * np.log1p(-min(p_c, 1.0 - 1e-16))))


def holm_adjust(p: Sequence[float | None]) -> list[float | None]:
    """Holm's step-down adjustment over the candidates tried (None: not tested, counted as 1)."""
    vals = np.array([1.0 if v is None or not np.isfinite(v) else float(v) for v in p])
    m = vals.size
    order = np.argsort(vals)
    adj = np.empty(m)
    running = 0.0
    for k, i in enumerate(order):
        running = max(running, min(1.0, (m - k) * vals[i]))
        adj[i] = running
    return [None if v is None else float(a) for v, a in zip(p, adj, strict=True)]


def alternative_scores(
    alt: dict[str, Any], spec: LawSpec, effect: Effect, theta: np.ndarray, *,
    seeds: Sequence[int] = (), misfit_only: bool = False,
) -> float | list[ReplicateScore | None] | str:
    """Scores of the fitted model *with* ``effect`` at ``theta``: the beat a trace would show.

    The trace's fitted control (the null model's, identified without the effect) drives
    the chain with the effect acting, run until periodic and sampled at the frames'
    phases: the cilium's motor as measured, in a medium with the effect. With
    ``misfit_only`` the noise-free beat's held-out RSS under ``spec`` without the effect
    is returned; otherwise each seed adds fresh noise of ``alt["sigma"]`` and is scored as
    :func:`score_replicate` scores a trace (None for a replicate whose scoring failed).
    A string says why the model with the effect gave no beat to score.
    """
    opt = alt["options"]
    inc, inc_th = tuple(opt["included"]), np.asarray(opt["inc_theta"], dtype=float)
    common = dict(stiffness_max=opt["stiffness_max"], functional=opt["functional"],
                  refine=opt.get("refine", 0), refine_method=opt.get("refine_method", "lm"))
    known = alt.get("clean0", {}).get(spec.label)
    try:
        if not np.any(theta) and known is not None:  # no effect: the law's null motion, already run
            clean = known
        else:
            clean, _ = null_motion(alt["phase"], alt["phi"], spec, damping=opt["damping"],
                                   effects=inc, theta=inc_th if inc_th.size else None,
                                   added=(effect,), added_theta=np.asarray(theta, dtype=float),
                                   smoothing=opt["smoothing"], smooth=alt["whole"],
                                   sigma=alt["sigma"], cycles=alt.get("cycles"),
                                   stiffness_max=opt["stiffness_max"],
                                   functional=opt["functional"])
    except (RuntimeError, CiliaSolverError, np.linalg.LinAlgError, ValueError) as exc:
        return str(exc)[:200] or type(exc).__name__
    if misfit_only:
        folds = replicate_folds(alt["phase"], clean, alt["beat"], alt["beats"],
                                damping=opt["damping"], smoothing=opt["smoothing"],
                                chords=opt.get("chords"))
        r, failed = heldout_residual(folds, spec, effects=list(inc),
                                     theta=inc_th if inc_th.size else None, **common)
        return float(np.sum(r**2)) if not failed else "a held-out forward run failed"
    return [score_draw(clean, alt["sigma"], sd, alt["phase"], alt["beat"], alt["beats"], spec,
                       effect, **opt) for sd in seeds]
