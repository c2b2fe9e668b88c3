"""The stages composed: trace → smoothing → inverse dynamics → identification → verification.

Each stage is an object of :mod:`cilia_core.stages` (swap any of them through ``fit``'s
keywords); ``fit`` only wires them together, times them and checks the outcome, and
returns their typed results in one :class:`FitResult`. Smoothing and inverse forces are
cached per trace and N, so a refit with other b, C, L, law or effects does not redo them.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any

import numpy as np

from .chain import MAX_RODS
from .effects import Effect
from .errors import CiliaInputError
from .forward import ForwardResult
from .identify import ControlLaw, Identification
from .inverse import InverseForces
from .laws import check_c_harmonics_count
from .problems import (
    K_REL_MAX,
    OVERSMOOTH_DEG,
    OVERSMOOTH_SHARE,
    PERIOD_MIN_CONFIDENCE,
    RESIDUAL_MAX,
    Problem,
    problems_json,
)
from .smoothing import _LAM_GRID, SmoothBeat
from .stages import (
    DEFAULT_CACHE,
    WEAK_SAMPLES_PER_INTERVAL,
    Differentiation,
    FitStages,
    ForwardVerifier,
    Functional,
    FunctionalName,
    Law,
    PeriodInfo,
    PreparedTrace,
    SmoothLaw,
    SplineSmoother,
    StageCache,
    beat_error,
    forces_prepared,
    make_functional,
    make_law,
    phase_grid,
    prepare_trace,
    resolve_period_info,
    smooth_prepared,
)
from .trace import Trace

__all__ = [
    "DEFAULT_INTERVALS", "MAX_INTERVALS", "MAX_RODS", "WEAK_SAMPLES_PER_INTERVAL", "ControlLaw",
    "FitResult", "check_params", "default_intervals", "fit", "fit_problems", "input_problems",
    "phase_grid", "resolve_period",
]

MAX_INTERVALS = 2000
MAX_HARMONICS = 50  # a smooth law's M: 2M + 1 harmonics stay far below the grid's 400 samples
#: L when none is given, unless the beat has fewer frames (then one interval per frame).
DEFAULT_INTERVALS = 50
_DEFAULT: Any = object()  # "build the verifier from verify, rtol and atol"


@dataclass(frozen=True)
class FitResult:
    """Everything one fit produced: each stage's typed result, the K it computed, the checks.

    The attributes of earlier versions (``c``, ``psi0``, ``phi_smooth``, ``q_rel``,
    ``residual``…) are read-only views of the stage results. Arrays on the phase grid
    ``t`` have shape (G, N).
    """

    prepared: PreparedTrace
    smooth: SmoothBeat
    forces: InverseForces
    identification: Identification
    forward: ForwardResult | None  # None: not verified
    K: np.ndarray  # (N,) ∫(φ − φ̃)² dt per rod
    damping: float
    stages: FitStages
    params: dict[str, Any]
    timings: dict[str, float] = field(default_factory=dict)
    problems: list[Problem] = field(default_factory=list)
    time_unit: str = "s"  # unit of ``period``: "s", or "frames" when no fps was known
    notes: list[str] = field(default_factory=list)  # choices made for the user (e.g. L capped)

    @property
    def ok(self) -> bool:
        """True when no problem was found (see :mod:`cilia_core.problems`)."""
        return not self.problems

    # the stage results under their earlier names
    @property
    def period_info(self) -> PeriodInfo:
        return self.prepared.period_info

    @property
    def period(self) -> float:  # seconds (or frames, see time_unit)
        return self.prepared.period

    @property
    def t(self) -> np.ndarray:  # (G,) phase grid (interval midpoints), in [0, 1)
        return self.forces.t

    @property
    def phi_smooth(self) -> np.ndarray:
        return self.forces.phi

    @property
    def dphi_smooth(self) -> np.ndarray:
        return self.forces.dphi

    @property
    def ddphi_smooth(self) -> np.ndarray:
        return self.forces.ddphi

    @property
    def psi_smooth(self) -> np.ndarray:
        return self.forces.psi

    @property
    def q_rel(self) -> np.ndarray:  # inverse dynamics
        return self.forces.q_rel

    @property
    def q_model(self) -> np.ndarray:  # identified force model
        return self.identification.q_model

    @cached_property
    def residual(self) -> np.ndarray:  # q_model − q_rel
        return self.q_model - self.q_rel

    @property
    def c(self) -> np.ndarray:  # (L, N)
        return self.identification.c

    @property
    def psi0(self) -> np.ndarray:  # (L, N)
        return self.identification.psi0

    @property
    def reset_interval(self) -> np.ndarray:  # (N,)
        return self.identification.reset_interval

    @property
    def bound_active(self) -> np.ndarray:  # (L, N)
        return self.identification.bound_active

    @property
    def effects(self) -> dict[str, dict[str, float]]:
        return self.identification.effects

    @cached_property
    def phi_sim(self) -> np.ndarray:  # forward motion (NaN when not verified)
        return self.forward.phi if self.forward is not None else np.full_like(self.phi_smooth, np.nan)

    @property
    def K_mean(self) -> float:
        return float(np.mean(self.K))

    @cached_property
    def residual_rms_rel(self) -> float:
        return float(np.sqrt(np.sum(self.residual**2) / max(np.sum(self.q_rel**2), 1e-300)))

    @cached_property
    def residual_rms_control(self) -> float:
        """RMS residual / RMS of Q^rel + bψ̇, the force the control (c, ψ⁰) must supply: the
        share of it the model misses (Q^rel alone can be tiny next to the damping)."""
        y = self.forces.positional_target(self.damping)
        return float(np.sqrt(np.sum(self.residual**2) / max(np.sum(y**2), 1e-300)))

    @property
    def frames_phase(self) -> np.ndarray:  # (frames,) phase of each input frame
        return self.prepared.phase

    @property
    def phi_frames(self) -> np.ndarray:  # (frames, N) input angles at this N
        return self.prepared.phi_frames

    @property
    def verified(self) -> bool:
        fw = self.forward
        return bool(fw is not None and fw.success and np.all(np.isfinite(self.K)))

    @property
    def solver_stats(self) -> dict[str, Any]:
        fw, v = self.forward, self.stages.verifier
        if fw is None or v is None:
            return {}
        return {"method": fw.method, "rtol": v.rtol, "atol": v.atol, "n_steps": fw.n_steps,
                "nfev": fw.nfev, "njev": fw.njev, "success": fw.success, "message": fw.message}

    @property
    def n_rods(self) -> int:
        return int(self.c.shape[1])

    @property
    def n_intervals(self) -> int:
        return int(self.c.shape[0])

    def interval_of(self, t: np.ndarray) -> np.ndarray:
        """Index of the control interval holding each phase."""
        s = np.mod(np.asarray(t, dtype=float), 1.0)
        return np.minimum((s * self.n_intervals).astype(int), self.n_intervals - 1)

    def residual_map(self) -> np.ndarray:
        """RMS force residual per (interval, rod), (L, N): where the model fails, by phase."""
        g = self.t.size // self.n_intervals
        r = self.residual.reshape(self.n_intervals, g, self.n_rods)
        return np.sqrt(np.mean(r**2, axis=1))

    def to_json(self) -> dict[str, Any]:
        """A JSON-safe summary (lists and floats)."""

        def arr(x: np.ndarray) -> list:
            return np.where(np.isfinite(x), x, None).tolist()

        out = {
            "ok": self.ok,
            "problems": problems_json(self.problems),
            "notes": list(self.notes),
            "K": arr(self.K),
            "K_mean": float(self.K_mean) if np.isfinite(self.K_mean) else None,
            "c": arr(self.c),
            "psi0": arr(self.psi0),
            "reset_interval": self.reset_interval.tolist(),
            "residual_rms_rel": float(self.residual_rms_rel),
            "residual_rms_control": float(self.residual_rms_control),
            "period": float(self.period),
            "time_unit": self.time_unit,
            "params": {k: (v if not isinstance(v, float) or np.isfinite(v) else str(v))
                       for k, v in self.params.items()},
            "timings_s": {k: float(v) for k, v in self.timings.items()},
            "smoothing_lambda": self.smooth.lam.tolist(),
            "verified": self.verified,
            "solver": self.solver_stats,
            "effects": self.effects,
        }
        if self.time_unit == "s":  # only when seconds are known, never for assumed units
            out["period_s"] = float(self.period)
        return out


def check_params(
    *, n_rods: int, n_intervals: int, damping: float, stiffness_max: float,
    smoothing: float | None,
) -> None:
    """Reject out-of-range inputs with a message that names the parameter."""
    for name, v in (("damping b", damping), ("stiffness bound C", stiffness_max),
                    ("smoothing strength", 0.0 if smoothing is None else smoothing)):
        if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
            raise CiliaInputError(f"{name} must be a number, got {str(v)[:40]!r}")
    if not isinstance(n_rods, int | np.integer) or not 1 <= n_rods <= MAX_RODS:
        raise CiliaInputError(f"number of rods N must be an integer in 2…{MAX_RODS}, got {n_rods}")
    if not isinstance(n_intervals, int | np.integer) or not 1 <= n_intervals <= MAX_INTERVALS:
        raise CiliaInputError(
            f"number of intervals L must be an integer in 1…{MAX_INTERVALS}, got {n_intervals}"
        )
    if not (np.isfinite(damping) and damping > 0):
        raise CiliaInputError(f"damping b must be a finite number > 0, got {damping}")
    if not (stiffness_max > 0) or np.isnan(stiffness_max):
        raise CiliaInputError(f"stiffness bound C must be > 0, got {stiffness_max}")
    if smoothing is not None and not (np.isfinite(smoothing) and smoothing >= 0):
        raise CiliaInputError(f"smoothing strength must be ≥ 0 (or automatic), got {smoothing}")
    if n_rods < 2:  # one rod cannot bend: its fits had relative residuals of 88-94 (issue 12)
        raise CiliaInputError(
            "number of rods N = 1 is a rigid stick, not a beating cilium; use N ≥ 2 "
            "(an angle table with one phi column needs n_rods=2 or more)"
        )


def check_harmonics(law: Law, effects: Sequence[str | Effect] = ()) -> None:
    """A smooth law's M (1…50) and M_c (0…8, without effects), checked by name."""
    if not isinstance(law, SmoothLaw):
        return
    m, mc = law.n_harmonics, law.c_harmonics
    if isinstance(m, bool) or not isinstance(m, int | np.integer) or not 1 <= m <= MAX_HARMONICS:
        raise CiliaInputError(f"harmonics M of the smooth law must be an integer in 1…{MAX_HARMONICS}, "
                              f"got {m!r}")
    check_c_harmonics_count(mc, "M_c")
    if mc and effects:
        raise CiliaInputError("the smooth law with c(t) varying (c_harmonics > 0) is fitted without "
                              "effects; fit the effects with a constant c (c_harmonics=0), or rank "
                              "them with cilia diagnose --c-harmonics")


def resolve_period(trace: Trace, period: float | None, *,
                   cache: StageCache | None = DEFAULT_CACHE) -> tuple[float, dict[str, Any]]:
    """The period to use: given, stated by the trace, or estimated from the data (cached)."""
    info = resolve_period_info(trace, period, cache=cache)
    return info.period, info.as_dict()


def default_intervals(trace: Trace, period: float | None = None, *,
                      cache: StageCache | None = DEFAULT_CACHE) -> tuple[int, str]:
    """L when none is given: :data:`DEFAULT_INTERVALS`, capped at the frames per beat.

    Returns L and a note for the user when it was capped ("" otherwise).
    """
    per_guess, _ = resolve_period(trace, period, cache=cache)
    fpb = per_guess / float(np.median(np.diff(trace.time)))
    n = int(max(1, min(DEFAULT_INTERVALS, _whole_frames(fpb))))
    if n >= DEFAULT_INTERVALS:
        return n, ""
    return n, (f"L = {n}: capped at the {fpb:.1f} frames per beat (default {DEFAULT_INTERVALS}); "
               "more intervals than frames are not determined by the data")


def fit(
    trace: Trace,
    *,
    n_rods: int | None = None,
    n_intervals: int | None = None,
    damping: float = 5000.0,
    stiffness_max: float = np.inf,
    smoothing: float | None = None,
    period: float | None = None,
    control: ControlLaw = "free",
    verify: bool = True,
    rtol: float = 1e-4,
    atol: float = 1e-6,
    effects: Sequence[str | Effect] = (),
    n_harmonics: int = 2,
    c_harmonics: int = 0,
    functional: FunctionalName | Functional = "weak",
    differentiation: Differentiation | None = None,
    law: Law | None = None,
    verifier: ForwardVerifier | None = _DEFAULT,
    cache: StageCache | None = DEFAULT_CACHE,
) -> FitResult:
    """Fit the paper's model to a trace and verify it by forward simulation.

    ``smoothing=None`` chooses the spline's strength by GCV. ``stiffness_max`` is C (no
    bound by default). The identification is exact for constraints (7) and (8).
    ``functional`` is the least-squares criterion: "strong" matches the forces at every
    sample (needs φ̈), "weak" matches them tested against smooth windows in each interval
    (needs only φ and φ̇; see :func:`cilia_core.identify.weak_interval_stats`).
    ``n_intervals=None`` takes :data:`DEFAULT_INTERVALS`, capped at the frames per beat
    (more intervals than frames leave intervals no frame determines); the result's
    ``notes`` say so. ``problems`` lists every reason not to trust the result.
    ``n_harmonics`` (M, 1…50) and ``c_harmonics`` (M_c, 0…8: each c_i(t) varying with M_c
    harmonics of its own, without effects) shape the smooth law (docs/model.md §4).

    The stages can be swapped: ``differentiation`` (default ``SplineSmoother(smoothing)``),
    ``functional`` (a name or ``WeakForm()``/``StrongForm()``), ``law`` (default
    ``FreeLaw(n_intervals, stiffness_max)`` or ``SmoothLaw(…, n_harmonics)`` from
    ``control``; a law given wins over those keywords) and ``verifier`` (default
    ``ForwardVerifier(rtol, atol)`` when ``verify``; None skips the verification).
    ``cache`` (None: off) keeps the period, resampling, smoothing and inverse forces.
    """
    n_rods = trace.n_rods if n_rods is None else n_rods
    notes: list[str] = []
    if law is None:
        if control not in ("free", "smooth"):
            raise CiliaInputError(f"unknown control law {control!r}; choose 'free' or 'smooth'")
        law = make_law(control, n_intervals=n_intervals, stiffness_max=stiffness_max,
                       n_harmonics=n_harmonics, c_harmonics=c_harmonics)
    if law.n_intervals is None:
        n_int, note = default_intervals(trace, period, cache=cache)
        notes += [note] if note else []
        law = replace(law, n_intervals=n_int)
    if differentiation is None:
        differentiation = SplineSmoother(lam=smoothing)
    lam = getattr(differentiation, "lam", smoothing)
    check_params(
        n_rods=n_rods, n_intervals=law.n_intervals, damping=damping,
        stiffness_max=law.stiffness_max, smoothing=lam,
    )
    effects = tuple(effects)
    check_harmonics(law, effects)
    func = make_functional(functional)
    if verifier is _DEFAULT:
        verifier = ForwardVerifier(rtol=rtol, atol=atol) if verify else None
    stages = FitStages(differentiation=differentiation, functional=func, law=law,
                       verifier=verifier, effects=effects)
    n_int = int(law.n_intervals)
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    prep = prepare_trace(trace, n_rods, period=period, cache=cache)
    timings["prepare"] = time.perf_counter() - t_start

    t0 = time.perf_counter()
    sb = smooth_prepared(prep, differentiation, cache=cache)
    timings["smoothing"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    forces = forces_prepared(prep, differentiation, sb, func, n_int, cache=cache)
    timings["inverse_dynamics"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    ident = law.identify(forces, damping=damping, effects=effects, functional=func)
    timings["identification"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    fw = None if verifier is None else verifier.verify(ident, sb, forces.t, damping=damping)
    k = beat_error(fw, forces.phi)
    timings["verification"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start

    per = prep.period
    time_unit = "frames" if trace.meta.get("fps_source") == "default" else "s"
    params = {
        "n_rods": int(n_rods), "n_intervals": n_int, "damping": float(damping),
        "stiffness_max": float(law.stiffness_max), "smoothing": lam, "control": law.name,
        "functional": func.name,
        "period_method": prep.period_info.method, "period_confidence": prep.period_info.confidence,
        "frames_per_beat": float(per / np.median(np.diff(trace.time))),
        "source": trace.source,
        "n_params": int(ident.n_params),
        "effects": list(ident.effects), "n_harmonics": int(getattr(law, "n_harmonics", n_harmonics)),
        "c_harmonics": int(getattr(law, "c_harmonics", 0)),
    }
    res = FitResult(
        prepared=prep, smooth=sb, forces=forces, identification=ident, forward=fw, K=k,
        damping=float(damping), stages=stages, params=params, timings=timings,
        time_unit=time_unit, notes=notes,
    )
    # the identification's own solver status (bounded least squares of the smooth law,
    # L-BFGS-B of θ); L-BFGS-B's "ABNORMAL" line-search stop is at the precision limit of
    # the cost, not a failure, and other L-BFGS-B failures already raised CiliaSolverError
    info = dict(ident.info)
    law_info = {} if "ABNORMAL" in str(info.get("message", "")) else info
    problems = fit_problems(res, trace, per_info=prep.period_info.as_dict(),
                            verify=verifier is not None, law_info=law_info)
    return replace(res, problems=problems)


def input_problems(
    trace: Trace, period: float, per_info: dict[str, Any], *, time_unit: str
) -> list[Problem]:
    """Problems of the input itself, shared by fits and diagnoses: period and units."""
    out: list[Problem] = []
    unit = "frames" if time_unit == "frames" else "s"
    meth, conf = per_info.get("method"), per_info.get("confidence")
    if meth == "span":
        out.append(Problem("period_fallback", (
            f"the period ({period:.4g} {unit}) is the whole record: the trace is too short "
            "for an autocorrelation peak, so it is taken as one beat; give --period if known")))
    elif conf is not None and conf < PERIOD_MIN_CONFIDENCE:
        out.append(Problem("period_low_confidence", (
            f"period {period:.4g} {unit} has confidence {conf:.2f} (< "
            f"{PERIOD_MIN_CONFIDENCE}); the beats do not repeat clearly")))
    if trace.meta.get("fps_source") == "default":
        out.append(Problem("units_assumed", (
            "frame numbers without fps: times and the period are in frames, not seconds "
            "(give --fps, or --time-unit ms|s if the time column is already in real units)")))
    return out


def fit_problems(
    res: FitResult, trace: Trace, *, per_info: dict[str, Any], verify: bool, law_info: dict,
) -> list[Problem]:
    """Every reason not to trust ``res``; thresholds in :mod:`cilia_core.problems`."""
    out = input_problems(trace, res.period, per_info, time_unit=res.time_unit)
    if not verify:
        out.append(Problem("verification_not_run", "no forward simulation; K is unknown"))
    else:
        k_mean = float(res.K_mean)
        if not res.solver_stats.get("success") or not np.isfinite(k_mean):
            out.append(Problem("verification_failed", (
                "the forward simulation did not finish: "
                f"{res.solver_stats.get('message') or 'K is not finite'}")))
        else:
            var = float(np.mean(np.var(res.phi_smooth, axis=0)))
            k_rel = k_mean / var if var > 0 else np.inf
            if k_rel > K_REL_MAX:
                out.append(Problem("verification_diverged", (
                    f"K_mean = {k_mean:.3g} rad² is {k_rel:.2g}× the beat's angle variance "
                    f"(threshold {K_REL_MAX}): the simulated motion does not follow the beat")))
    rc = res.residual_rms_control
    if not np.isfinite(rc) or rc >= RESIDUAL_MAX:
        out.append(Problem("residual_high", (
            f"force residual {rc:.3g} of the control force Q^rel + bψ' (≥ {RESIDUAL_MAX}): "
            "the model explains almost none of the forces the motion needs")))
    status = law_info.get("status")
    if law_info.get("success") is False or (status is not None and status <= 0):
        out.append(Problem("optimiser_failed", (
            f"the identification's optimiser did not converge ({law_info})")))
    segments = trace.meta.get("segments")
    if segments is not None and res.n_rods > segments:
        out.append(Problem("rods_above_segments", (
            f"N = {res.n_rods} rods but only {segments} traced segments per frame; hinges "
            "inside a traced segment are not determined by the data")))
    dt = float(np.median(np.diff(trace.time)))
    fpb = res.period / dt
    if res.params.get("control") == "free" and res.n_intervals > _whole_frames(fpb):
        out.append(Problem("intervals_above_frames", (
            f"L = {res.n_intervals} intervals but only {fpb:.1f} frames per beat: intervals "
            f"without a frame are not determined by the data (use L ≤ {_whole_frames(fpb)})")))
    sb = res.smooth
    if sb.auto:
        at = np.flatnonzero((sb.lam <= _LAM_GRID[0] * 1.0001) | (sb.lam >= _LAM_GRID[-1] / 1.0001))
        if at.size:
            out.append(Problem("smoothing_at_bound", (
                f"GCV chose the end of its λ range for rod(s) {_rods(at)}: the data look like "
                "noise (or like no noise at all) to it; set --smoothing")))
    spread = np.std(res.phi_frames, axis=0)
    heavy = np.flatnonzero((sb.residual_rms > np.radians(OVERSMOOTH_DEG))
                           & (sb.residual_rms > OVERSMOOTH_SHARE * spread))
    if heavy.size:
        worst = int(heavy[np.argmax(sb.residual_rms[heavy])])
        out.append(Problem("oversmoothed", (
            f"the spline misses the data by up to {np.degrees(sb.residual_rms[worst]):.1f}° RMS "
            f"(rod {worst + 1}, {sb.residual_rms[worst] / max(spread[worst], 1e-12):.0%} of its "
            f"motion) in rod(s) {_rods(heavy)}, more than tracing errs "
            f"(> {OVERSMOOTH_DEG:g}°): smoothing hides the beat")))
    return out


def _whole_frames(fpb: float) -> int:
    """Frames per beat as a whole number (12.996 estimated frames count as 13)."""
    return int(np.floor(fpb * 1.01))


def _rods(idx: np.ndarray) -> str:
    items = [str(int(i) + 1) for i in idx[:6]]
    return ", ".join(items) + (f" … ({idx.size} in all)" if idx.size > 6 else "")
