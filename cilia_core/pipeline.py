"""The five stages composed: trace → smoothing → inverse dynamics → identification → verification.

Each stage is a function of its own module; ``fit`` only wires them together and times
them, and returns everything the app and the reports need in one :class:`FitResult`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from .chain import resample_chain, to_relative
from .errors import CiliaInputError
from .forward import Control, ForwardResult, simulate
from .identify import identify_free, weak_interval_stats
from .inverse import inverse_dynamics
from .problems import (
    K_REL_MAX,
    OVERSMOOTH_DEG,
    OVERSMOOTH_SHARE,
    PERIOD_MIN_CONFIDENCE,
    RESIDUAL_MAX,
    Problem,
    problems_json,
)
from .smoothing import _LAM_GRID, SmoothBeat, fold_phase, smooth_periodic
from .trace import Trace

ControlLaw = Literal["free", "smooth"]
Functional = Literal["weak", "strong"]
WEAK_SAMPLES_PER_INTERVAL = 16
MAX_RODS = 200
MAX_INTERVALS = 2000
#: L when none is given, unless the beat has fewer frames (then one interval per frame).
DEFAULT_INTERVALS = 50


@dataclass
class FitResult:
    """Everything one fit produced. Arrays on the phase grid ``t`` have shape (G, N)."""

    params: dict[str, Any]
    period: float  # seconds
    t: np.ndarray  # (G,) phase grid (interval midpoints), in [0, 1)
    phi_smooth: np.ndarray
    dphi_smooth: np.ndarray
    ddphi_smooth: np.ndarray
    psi_smooth: np.ndarray
    q_rel: np.ndarray  # inverse dynamics
    q_model: np.ndarray  # identified force model
    residual: np.ndarray  # q_model − q_rel
    c: np.ndarray  # (L, N)
    psi0: np.ndarray  # (L, N)
    reset_interval: np.ndarray  # (N,)
    bound_active: np.ndarray  # (L, N)
    phi_sim: np.ndarray  # forward motion (NaN when not verified)
    K: np.ndarray  # (N,) ∫(φ − φ̃)² dt per rod
    K_mean: float
    residual_rms_rel: float
    frames_phase: np.ndarray  # (frames,) phase of each input frame
    phi_frames: np.ndarray  # (frames, N) input angles at this N
    smooth: SmoothBeat
    timings: dict[str, float] = field(default_factory=dict)
    verified: bool = True
    solver_stats: dict[str, Any] = field(default_factory=dict)
    effects: dict[str, dict[str, float]] = field(default_factory=dict)
    problems: list[Problem] = field(default_factory=list)
    #: RMS residual / RMS of Q^rel + bψ̇, the force the control (c, ψ⁰) must supply: the
    #: share of it the model misses (Q^rel alone can be tiny next to the damping)
    residual_rms_control: float = float("nan")
    time_unit: str = "s"  # unit of ``period``: "s", or "frames" when no fps was known
    notes: list[str] = field(default_factory=list)  # choices made for the user (e.g. L capped)

    @property
    def ok(self) -> bool:
        """True when no problem was found (see :mod:`cilia_core.problems`)."""
        return not self.problems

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


def resolve_period(trace: Trace, period: float | None) -> tuple[float, dict[str, Any]]:
    """The period to use: given, stated by the trace, or estimated from the data."""
    if period is not None:
        if not (np.isfinite(period) and period > 0):
            raise CiliaInputError(f"period must be a positive number of seconds, got {period}")
        return float(period), {"method": "given"}
    if trace.period is not None:
        return float(trace.period), {"method": "trace"}
    from .period import estimate_period

    est = estimate_period(trace.time, trace.phi)
    return float(est.period), {"method": est.method, "confidence": float(est.confidence)}


def default_intervals(trace: Trace, period: float | None = None) -> tuple[int, str]:
    """L when none is given: :data:`DEFAULT_INTERVALS`, capped at the frames per beat.

    Returns L and a note for the user when it was capped ("" otherwise).
    """
    per_guess, _ = resolve_period(trace, period)
    fpb = per_guess / float(np.median(np.diff(trace.time)))
    n = int(max(1, min(DEFAULT_INTERVALS, _whole_frames(fpb))))
    if n >= DEFAULT_INTERVALS:
        return n, ""
    return n, (f"L = {n}: capped at the {fpb:.1f} frames per beat (default {DEFAULT_INTERVALS}); "
               "more intervals than frames are not determined by the data")


def phase_grid(n_intervals: int, *, min_samples: int = 400, per_interval: int | None = None):
    """Midpoint grid with the same number of samples in each interval (quadrature for ∫dt)."""
    m = per_interval or max(4, int(np.ceil(min_samples / n_intervals)))
    g = m * n_intervals
    return (np.arange(g) + 0.5) / g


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
    effects: Sequence[str] = (),
    n_harmonics: int = 2,
    functional: Functional = "weak",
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
    """
    n_rods = trace.n_rods if n_rods is None else n_rods
    notes: list[str] = []
    if n_intervals is None:
        n_intervals, note = default_intervals(trace, period)
        notes += [note] if note else []
    check_params(
        n_rods=n_rods, n_intervals=n_intervals, damping=damping, stiffness_max=stiffness_max,
        smoothing=smoothing,
    )
    if control not in ("free", "smooth"):
        raise CiliaInputError(f"unknown control law {control!r}; choose 'free' or 'smooth'")
    if functional not in ("weak", "strong"):
        raise CiliaInputError(f"unknown functional {functional!r}; choose 'weak' or 'strong'")
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    phi_frames = resample_chain(trace.phi, n_rods)
    per, per_info = resolve_period(trace, period)
    span = trace.time[-1] - trace.time[0]
    n_beats = max(span / per, 1e-12) + (np.median(np.diff(trace.time)) / per)
    if trace.n_frames / n_beats < 3:
        raise CiliaInputError(
            f"{trace.source or 'trace'}: {trace.n_frames / n_beats:.1f} frames per beat "
            f"(period {per:g} s); at least 3 are needed"
        )
    phase = fold_phase(trace.time, per)
    timings["prepare"] = time.perf_counter() - t_start

    t0 = time.perf_counter()
    sb = smooth_periodic(phase, phi_frames, lam=smoothing)
    t = phase_grid(
        n_intervals, per_interval=None if functional == "strong" else max(
            WEAK_SAMPLES_PER_INTERVAL, int(np.ceil(400 / n_intervals)))
    )
    phi, dphi, ddphi = sb(t, 0), sb(t, 1), sb(t, 2)
    timings["smoothing"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    _, q_rel = inverse_dynamics(phi, dphi, ddphi)
    psi, dpsi = to_relative(phi), to_relative(dphi)
    timings["inverse_dynamics"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    stats = weak_interval_stats(phi, dphi, n_intervals, damping) if functional == "weak" else None
    ident = identify_free(
        psi, q_rel + damping * dpsi, n_intervals, stiffness_max=stiffness_max, stats=stats
    )
    law = None  # the smooth law and effects: joint identification in laws.py
    if control != "free" or effects:
        from .laws import identify_for_fit

        ident = law = identify_for_fit(
            control, t, phi, dphi, q_rel, damping=damping, effects=effects,
            n_intervals=n_intervals, n_harmonics=n_harmonics, stiffness_max=stiffness_max,
            functional=functional)
    timings["identification"] = time.perf_counter() - t0

    m = t.size // n_intervals
    c_t = np.repeat(ident.c, m, axis=0)
    p0_t = np.repeat(ident.psi0, m, axis=0)
    q_model = -c_t * (psi - p0_t) - damping * dpsi if law is None else law.q_model
    residual = q_model - q_rel
    rms_rel = float(np.sqrt(np.sum(residual**2) / max(np.sum(q_rel**2), 1e-300)))
    rms_ctrl = float(np.sqrt(
        np.sum(residual**2) / max(np.sum((q_rel + damping * dpsi) ** 2), 1e-300)))

    t0 = time.perf_counter()
    solver_stats: dict[str, Any] = {}
    if verify:
        phi0, dphi0 = sb(np.array([0.0]), 0)[0], sb(np.array([0.0]), 1)[0]
        try:
            fw = simulate(
                Control(ident.c, ident.psi0) if law is None else law.control, damping=damping,
                phi0=phi0, dphi0=dphi0, t_eval=t, rtol=rtol, atol=atol,
                extras=() if law is None else law.extras, method="BDF3",
            )
        except (np.linalg.LinAlgError, FloatingPointError, RuntimeError, ValueError) as exc:
            # an identified model can be unphysical (e.g. infinite stiffness): report, go on
            fw = ForwardResult(t=t, phi=np.full_like(phi, np.nan), dphi=np.full_like(phi, np.nan),
                               nfev=0, njev=0, nlu=0, n_steps=0, success=False, message=str(exc))
        phi_sim = fw.phi
        k = np.mean((phi_sim - phi) ** 2, axis=0) if fw.success else np.full(n_rods, np.inf)
        solver_stats = {
            "method": fw.method,
            "rtol": rtol, "atol": atol, "n_steps": fw.n_steps,
            "nfev": fw.nfev, "njev": fw.njev, "success": fw.success, "message": fw.message,
        }
    else:
        phi_sim = np.full_like(phi, np.nan)
        k = np.full(n_rods, np.nan)
    timings["verification"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start

    time_unit = "frames" if trace.meta.get("fps_source") == "default" else "s"
    params = {
        "n_rods": int(n_rods), "n_intervals": int(n_intervals), "damping": float(damping),
        "stiffness_max": float(stiffness_max), "smoothing": smoothing, "control": control,
        "functional": functional,
        "period_method": per_info.get("method"), "period_confidence": per_info.get("confidence"),
        "frames_per_beat": float(per / np.median(np.diff(trace.time))),
        "source": trace.source,
        "n_params": int(2 * n_rods * n_intervals if law is None else law.n_params),
        "effects": list(law.effects) if law else [], "n_harmonics": int(n_harmonics),
    }
    res = FitResult(
        params=params, period=per, t=t, phi_smooth=phi, dphi_smooth=dphi, ddphi_smooth=ddphi,
        psi_smooth=psi, q_rel=q_rel, q_model=q_model, residual=residual, c=ident.c,
        psi0=ident.psi0, reset_interval=ident.reset_interval, bound_active=ident.bound_active,
        phi_sim=phi_sim, K=k, K_mean=float(np.mean(k)), residual_rms_rel=rms_rel,
        frames_phase=phase, phi_frames=phi_frames, smooth=sb, timings=timings,
        verified=bool(verify and solver_stats.get("success") and np.all(np.isfinite(k))),
        solver_stats=solver_stats, effects=law.effects if law else {}, time_unit=time_unit,
        notes=notes, residual_rms_control=rms_ctrl,
    )
    res.problems = fit_problems(
        res, trace, per_info=per_info, verify=verify, law_info=getattr(law, "info", {}) or {},
    )
    return res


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
