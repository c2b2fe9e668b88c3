"""Missing physics: where the model fails, which effect is missing, and the error as effects are added.

Free equilibria absorb almost any missing force (docs/model.md, "Missing physics"), and a
force residual depends on the control law assumed. So every candidate is scored in
**trajectory space** (:mod:`cilia_core.trajectory`): the forward motion of the model,
identified on the other beats, against the held-out beat's measured angles, each
quarter cycle simulated from the training spline's state at its start (multiple
shooting: the slow drift of the whole chain over a cycle is not a dynamical error that a
dissipative effect could "explain").

1. **The control law is part of the model.** A ladder of laws (smooth with M harmonics,
   free with L intervals on three grid phases) is scored by the held-out error, and the
   one with the lowest information criterion IC = n·log(RSS/n) + p·log(n) is the base.
   Laws richer than the base stay in the ranking as candidate explanations.
2. **Each effect** gets the coefficients θ that minimise the held-out trajectory error,
   with the control re-identified exactly at every θ. It is paired with the base law,
   the simpler laws of its family (the base may have grown to absorb the very effect)
   and the other family's best law where it comes close; the pair with the lowest IC
   stands for it.
3. **Significant** means ΔIC ≤ −``min_delta_ic`` against the base (10: "very strong"
   evidence on the usual scale), and, against the effect's own law without it, a lower
   error in every held-out fold and a gain of at least ``min_gain`` (25%) in held-out RMS
   error. The floor is there because the inverse method's own bias (smoothing across
   switches, the identification) leaves errors of a few per cent that any flexible force
   absorbs; such a residual is smooth in phase, not noise, and the IC alone would count a
   small gain many times over.
4. **Confounding.** Significant candidates are ranked by the error they leave. Two
   candidates (significant effects, or a richer law) are told apart when one leaves a
   10% lower held-out error *and* a lower one in every fold; otherwise each is listed in
   the other's ``confounded_with``. ``best`` is None when the top effect is confounded
   with another effect.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from threadpoolctl import threadpool_limits

from .calibrate import bootstrap_p_value, estimate_noise, holm_adjust, null_motion, score_replicate
from .chain import resample_chain, to_relative
from .effects import EFFECTS, Effect, make_effect, make_effects
from .errors import CiliaCancelled, CiliaInputError, CiliaSolverError
from .forward import Control, simulate
from .identify import identify_free, psi0_bounds
from .laws import LAWS, LawFit, identify_smooth
from .pipeline import check_params, input_problems, resolve_period
from .problems import HELD_OUT_MAX, Problem
from .smoothing import fold_phase, smooth_periodic
from .trace import Trace
from .trajectory import (
    EffectFit,
    Fold,
    LawSpec,
    bound_effects,
    effect_force,
    effective_count,
    fit_effect,
    force_space_start,
    heldout_residual,
    information_criterion,
    make_folds,
    split_folds,
)

ERROR_METRIC = (
    "held-out trajectory error: RMS of forward-simulated (from the training spline's state "
    "at each quarter cycle) minus measured angles over the held-out frames, relative to the "
    "RMS of the measured angles about their mean (1 = explains none of the motion); {cv}; "
    "laws and (law, effect) pairs chosen by IC = n·log(RSS/n) + p·log(n); an effect is "
    "significant at ΔIC ≤ −min_delta_ic against the chosen law, with a gain ≥ min_gain and a "
    "lower error in every fold against its own law without it"
)
GRID_OFFSETS = (0.0, 1 / 3, 2 / 3)  # a free law's switch grid need not start at frame 0
DEFAULT_LADDER: tuple[LawSpec, ...] = (
    LawSpec("smooth", 1), LawSpec("smooth", 2), LawSpec("smooth", 3), LawSpec("smooth", 4),
    *(LawSpec("free", size, off) for size in (5, 10, 20) for off in GRID_OFFSETS),
)
ControlChoice = Literal["auto", "free", "smooth"]
CONFOUND_RATIO = 1.10  # a candidate is told apart only if its error is 10% lower, in every fold
DEFAULT_NULL_REPLICATES = 100
DEFAULT_ALPHA = 0.01
DEFAULT_CALIBRATION_BUDGET = 1800.0  # s of null replicates per diagnosis
EFFECT_LAW_WINDOW = 10.0  # effects are also tried on simpler laws whose error is within this factor


# ------------------------------------------------------------------ results
@dataclass(frozen=True)
class EffectScore:
    """One candidate explanation (an effect, or a richer control law) scored against the base."""

    effect: str
    error_before: float
    error_after: float
    coefficients: dict[str, float]
    uncertainty: dict[str, float]  # Gauss-Newton standard error (white-noise assumption)
    significant: bool
    kind: Literal["effect", "control"] = "effect"
    confounded_with: tuple[str, ...] = ()
    delta_ic: float = 0.0  # IC(candidate) − IC(base); negative favours the candidate
    n_params: int = 0  # parameters the candidate adds to the base
    gain: float = 0.0  # 1 − after/before
    gain_same_law: float = 0.0  # 1 − after / (the same law without this effect)
    law: str = ""  # the control law this candidate was scored under
    folds_improved: int = 0
    n_folds: int = 0
    explanation: str = ""
    screened: bool = False  # passed the screen (ΔIC, every fold, min_gain): all --fast asks
    p_value: float | None = None  # bootstrap p (calibrated runs; None: not tested)
    p_adjusted: float | None = None  # Holm-adjusted over the effects tried
    p_method: str = ""

    def to_json(self) -> dict[str, Any]:
        return {
            "effect": self.effect, "kind": self.kind, "error_before": _f(self.error_before),
            "error_after": _f(self.error_after), "gain": _f(self.gain),
            "coefficients": {k: _f(v) for k, v in self.coefficients.items()},
            "uncertainty": {k: _f(v) for k, v in self.uncertainty.items()},
            "significant": bool(self.significant), "confounded_with": list(self.confounded_with),
            "delta_ic": _f(self.delta_ic), "n_params": int(self.n_params), "law": self.law,
            "gain_same_law": _f(self.gain_same_law),
            "folds_improved": int(self.folds_improved), "n_folds": int(self.n_folds),
            "screened": bool(self.screened), "p_value": self.p_value, "p_adjusted": self.p_adjusted,
            "p_method": self.p_method,
            "explanation": self.explanation,
        }


@dataclass(frozen=True)
class LawScore:
    """One rung of the control-law ladder, scored with the effects already in the model."""

    label: str
    law: str
    size: int
    n_params: int
    error: float
    ic: float
    failed_runs: int

    def to_json(self) -> dict[str, Any]:
        return {"label": self.label, "law": self.law, "size": self.size,
                "n_params": self.n_params, "error": _f(self.error), "ic": _f(self.ic),
                "failed_runs": self.failed_runs}


@dataclass(frozen=True)
class ImplausibleFlag:
    """A parameter the control law should not need: a sign that physics is missing."""

    kind: str  # "c_at_zero", "c_at_max", "psi0_at_bound", "psi0_jump"
    rod: int  # 1-based
    interval: int | None  # 1-based; None for a per-rod constant
    value: float
    law: str

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, "rod": self.rod, "interval": self.interval,
                "value": _f(self.value), "law": self.law}


@dataclass(frozen=True)
class HistoryEntry:
    model: str
    error: float
    n_params: int


@dataclass
class ErrorHistory:
    """Error against model as effects are added, for the app's plot."""

    entries: list[HistoryEntry] = field(default_factory=list)

    def add(self, model: Any, error: float | None = None, n_params: int | None = None) -> None:
        """Append (model, error, n_params); ``model`` may be a FitResult or a Diagnosis."""
        if error is None:
            if hasattr(model, "ranking"):  # a Diagnosis
                label, error, n_params = model.model_label, model.base_error, model.n_params
            elif hasattr(model, "residual_rms_rel"):  # a FitResult
                p = model.params
                eff = ",".join(model.effects) or "none"
                label = f"{p.get('control', 'free')} + {eff}"
                error = float(model.K_mean) if np.isfinite(model.K_mean) else float(
                    model.residual_rms_rel)
                n_params = int(p.get("n_params", 2 * model.n_rods * model.n_intervals))
            else:
                raise TypeError("give a FitResult, a Diagnosis, or (model, error, n_params)")
            model = label
        self.entries.append(HistoryEntry(str(model), float(error), int(n_params or 0)))

    def __len__(self) -> int:
        return len(self.entries)

    def to_json(self) -> list[dict[str, Any]]:
        return [{"model": e.model, "error": _f(e.error), "n_params": e.n_params}
                for e in self.entries]




@dataclass
class Diagnosis:
    """The base model's failure and the candidate explanations ranked best first."""

    ranking: list[EffectScore]
    error_metric: str
    law: str
    control: dict[str, Any]  # the law chosen: label, law, size, n_params, reason
    laws: list[LawScore]
    effects: tuple[str, ...]  # already in the model
    coefficients: dict[str, dict[str, float]]  # of the included effects
    base_error: float  # held-out error of the model as it stands
    base_error_deg: float
    n_params: int
    phase_bins: np.ndarray  # (B+1,) bin edges in phase
    force_residual: np.ndarray  # (B, N) RMS force residual / RMS active force, by phase bin
    angle_error: np.ndarray | None  # (B, N) RMS forward-simulation angle error (deg)
    flags: list[ImplausibleFlag]
    history: ErrorHistory
    params: dict[str, Any]
    calibration: dict[str, Any] = field(default_factory=dict)
    problems: list[Problem] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    _trace: Trace | None = field(default=None, repr=False)
    _options: dict[str, Any] = field(default_factory=dict, repr=False)
    _pair_laws: dict[str, LawSpec] = field(default_factory=dict, repr=False)

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def model_label(self) -> str:
        return f"{self.control['label']} + {','.join(self.effects) or 'none'}"

    @property
    def best(self) -> EffectScore | None:
        """The top-ranked effect if it is significant and no other effect explains as much."""
        kinds = {s.effect: s.kind for s in self.ranking}
        for s in self.ranking:
            if s.kind == "effect":
                rivals = [c for c in s.confounded_with if kinds.get(c) == "effect"]
                return s if s.significant and not rivals else None
        return None

    def add(
        self,
        effect: str | Effect,
        *,
        progress: Callable[[float, str], None] | None = None,
        cancel: threading.Event | None = None,
    ) -> Diagnosis:
        """Add an effect to the model, refit, re-rank the rest; the history grows by one.

        The new model keeps the law the effect was scored with in this ranking.
        ``progress`` and ``cancel`` are passed to :func:`diagnose`.
        """
        if self._trace is None:
            raise ValueError("this diagnosis has no trace attached")
        opts = dict(self._options)
        opts["effects"] = tuple(self._options.get("effects", ())) + (effect,)
        name = effect if isinstance(effect, str) else effect.name
        spec = self._pair_laws.get(name)
        if spec is not None:  # the law this effect was scored with
            opts["control"], opts["law_size"], opts["law_offset"] = spec.law, spec.size, spec.offset
        return diagnose(self._trace, history=self.history, progress=progress, cancel=cancel, **opts)

    def flags_by_kind(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for f in self.flags:
            out[f.kind] = out.get(f.kind, 0) + 1
        return out

    def to_json(self) -> dict[str, Any]:
        def arr(x):
            return None if x is None else np.where(np.isfinite(x), x, None).tolist()

        return {
            "ok": self.ok,
            "problems": [p.to_json() for p in self.problems],
            "ranking": [s.to_json() for s in self.ranking],
            "error_metric": self.error_metric,
            "control": self.control,
            "laws": [x.to_json() for x in self.laws],
            "law": self.law,
            "effects": list(self.effects),
            "coefficients": self.coefficients,
            "base_error": _f(self.base_error),
            "base_error_deg": _f(self.base_error_deg),
            "n_params": self.n_params,
            "best": self.best.effect if self.best else None,
            "phase_bins": self.phase_bins.tolist(),
            "force_residual": arr(self.force_residual),
            "angle_error_deg": arr(self.angle_error),
            "implausible": [f.to_json() for f in self.flags],
            "implausible_counts": self.flags_by_kind(),
            "history": self.history.to_json(),
            "params": self.params,
            "timings_s": {k: float(v) for k, v in self.timings.items()},
            "calibration": self.calibration,
            "noise_rad": self.calibration.get("noise_rad"),
        }

    def calibration_text(self) -> str:
        """One line: how the verdicts were reached."""
        c = self.calibration
        if not c.get("calibrated"):
            return ("verdicts: UNCALIBRATED (screen only: ΔIC, every fold, gain floor; run without "
                    "--fast for p-values)")
        return (f"verdicts: calibrated, {c['n_null']} null beats per screened effect, "
                f"{c['correction']}, alpha {c['alpha']:g}; noise σ̂ = {c['noise_deg']:.3g}°")

    def summary(self) -> str:
        """Plain-text table of the ranking, as the CLI prints it."""
        lines = [f"control law: {self.control['label']} ({self.control['reason']})",
                 f"model: {self.model_label}   held-out error {self.base_error:.4g} "
                 f"({self.base_error_deg:.3g}°)",
                 self.calibration_text(),
                 f"{'candidate':26s} {'before':>8s} {'after':>8s} {'gain':>7s} {'ΔIC':>8s} "
                 f"{'p':>8s}  sig  {'with law':16s} coefficients"]
        for s in self.ranking:
            co = ", ".join(f"{k}={v:.4g}±{s.uncertainty.get(k, np.nan):.2g}"
                           for k, v in s.coefficients.items())
            name = s.effect if s.kind == "effect" else f"[control] {s.effect}"
            sig = "yes" if s.significant else " no"
            extra = f"  (confounded with {', '.join(s.confounded_with)})" if s.confounded_with else ""
            pv = "–" if s.p_value is None else f"{s.p_value:.2g}"
            lines.append(f"{name:26s} {s.error_before:8.4g} {s.error_after:8.4g} {s.gain:+7.1%} "
                         f"{s.delta_ic:8.1f} {pv:>8s}  {sig}  {s.law:16s} {co}{extra}")
        if self.problems:
            lines.append("problems:")
            lines += [f"  - {p.kind}: {p.message}" for p in self.problems]
        return "\n".join(lines)


def _f(x: float | None) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if np.isfinite(x) else None


# ------------------------------------------------------------------ parallel map
_WORKER: dict[str, Any] = {}


def _init_worker(payload: dict[str, Any]) -> None:
    # one BLAS thread per worker: the identification's small dense products are 10-90×
    # slower when OpenBLAS threads compete with the other workers for the cores (measured
    # on the 2-core machine: 0.44 s against 0.005 s for one 6400 × 48 normal matrix)
    threadpool_limits(limits=1)
    _WORKER.clear()
    _WORKER.update(payload)


def _run_task(task: tuple) -> tuple:
    kind, key, kw = task
    if kind == "null":  # one bootstrap replicate: fresh noise on the null motion, scored anew
        nul = _WORKER["null"]
        rng = np.random.default_rng(kw["seed"])
        clean = nul["clean"][kw["law"]]
        phi = clean + nul["sigma"] * rng.standard_normal(clean.shape)
        try:
            lam, gain = score_replicate(nul["phase"], phi, nul["beat"], nul["beats"], kw["spec"],
                                        kw["effect"], **nul["options"])
        except (CiliaSolverError, CiliaInputError, np.linalg.LinAlgError, ValueError):
            lam, gain = np.nan, np.nan
        return key, (lam, gain)
    folds = _WORKER["folds"]
    if kind == "law":
        r, failed = heldout_residual(folds, kw.pop("spec"), **kw)
        return key, (r, failed)
    return key, fit_effect(folds, kw.pop("spec"), kw.pop("effect"), **kw)


def _map_tasks(tasks: list[tuple], folds: list[Fold] | None, *, n_jobs: int,
               on_done: Callable[[Any, Any], None], cancel: threading.Event | None,
               payload: dict[str, Any] | None = None) -> None:
    """Run tasks (in worker processes when n_jobs > 1); call on_done(key, result) as each ends."""
    def check() -> None:
        if cancel is not None and cancel.is_set():
            raise CiliaCancelled("diagnosis cancelled")

    data = {"folds": folds, **(payload or {})}
    if n_jobs <= 1 or len(tasks) <= 1:
        _WORKER.clear()
        _WORKER.update(data)
        with threadpool_limits(limits=1):
            for t in tasks:
                check()
                key, res = _run_task(t)
                on_done(key, res)
        return
    # fork is cheapest and works from unguarded scripts; with other threads alive (the
    # app) a fork could copy a held lock, so a fork server (preloaded with us) is used
    if threading.active_count() == 1 and "fork" in mp.get_all_start_methods():
        ctx = mp.get_context("fork")
    else:
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["cilia_core.diagnose"])
    pool = ctx.Pool(min(n_jobs, len(tasks)), initializer=_init_worker,
                    initargs=(data,))
    try:
        pending = pool.imap_unordered(_run_task, tasks)
        for _ in range(len(tasks)):
            while True:
                check()
                try:
                    key, res = pending.next(timeout=0.2)
                    break
                except mp.TimeoutError:
                    continue
            on_done(key, res)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()


# ------------------------------------------------------------------ diagnosis
def beat_index(time: np.ndarray, period: float) -> tuple[np.ndarray, list[int]]:
    """Beat number of each frame and the beats that are complete (enough frames)."""
    idx = np.floor((time - time[0]) / period + 1e-9).astype(int)
    counts = np.bincount(idx)
    need = max(4, int(0.9 * np.median(counts[counts > 0])))
    return idx, [int(k) for k in np.flatnonzero(counts >= need)]


def _ladder(control: str, law_size: int | None) -> list[LawSpec]:
    if law_size is not None and control == "smooth":
        return [LawSpec("smooth", int(law_size))]
    if law_size is not None and control == "free":
        return [LawSpec("free", int(law_size), off) for off in GRID_OFFSETS]
    if control == "auto":
        return list(DEFAULT_LADDER)
    return [s for s in DEFAULT_LADDER if s.law == control]


def diagnose(
    trace: Trace,
    *,
    n_rods: int | None = None,
    damping: float = 5000.0,
    control: ControlChoice = "auto",
    law_size: int | None = None,
    law_offset: float | None = None,
    effects: Iterable[str | Effect] = (),
    candidates: Iterable[str | Effect] | None = None,
    stiffness_max: float = np.inf,
    smoothing: float | None = None,
    period: float | None = None,
    functional: Literal["weak", "strong"] = "weak",
    min_delta_ic: float = 10.0,
    min_gain: float = 0.25,
    n_bins: int = 20,
    simulate_angles: bool = True,
    history: ErrorHistory | None = None,
    n_jobs: int | None = None,
    max_nfev: int = 12,
    calibrate: bool = False,
    n_null: int = DEFAULT_NULL_REPLICATES,
    alpha: float = DEFAULT_ALPHA,
    seed: int = 0,
    calibration_budget: float = DEFAULT_CALIBRATION_BUDGET,
    progress: Callable[[float, str], None] | None = None,
    cancel: threading.Event | None = None,
) -> Diagnosis:
    """Rank every effect not yet in the model, and richer control laws, in trajectory space.

    ``control`` "auto" chooses the law from :data:`DEFAULT_LADDER` by the information
    criterion; "free" or "smooth" restricts the ladder to that family, and ``law_size``
    (L or M) fixes it. ``effects`` are already in the model (their θ is fitted the same
    way); ``candidates`` defaults to every registered effect. ``n_jobs`` worker processes
    (default: every core) score the candidates; ``progress(fraction, text)`` is called as
    work ends, and setting ``cancel`` stops the work with :class:`CiliaCancelled`.

    ``calibrate`` tests every effect that passes the screen (ΔIC, every fold, ``min_gain``)
    by a parametric bootstrap of ``n_null`` null beats (:mod:`cilia_core.calibrate`): it is
    significant when its Holm-adjusted p-value over the candidates tried is below
    ``alpha``. Without it (the default here, ``--fast`` in the CLI) the screen alone
    decides, and the diagnosis says its verdicts are uncalibrated. An effect whose
    replicates do not all finish within ``calibration_budget`` seconds is not judged
    significant, and says so.
    """
    t_start = time.perf_counter()
    n_rods = trace.n_rods if n_rods is None else n_rods
    check_params(n_rods=n_rods, n_intervals=10, damping=damping,
                 stiffness_max=stiffness_max, smoothing=smoothing)
    if control not in ("auto", *LAWS):
        raise CiliaInputError(f"unknown control law {control!r}; choose auto, free or smooth")
    if law_size is not None and not (isinstance(law_size, int | np.integer) and 1 <= law_size <= 200):
        raise CiliaInputError(f"law size (L or M) must be an integer in 1…200, got {law_size}")
    if functional not in ("weak", "strong"):
        raise CiliaInputError(f"unknown functional {functional!r}; choose 'weak' or 'strong'")
    if not 0 <= min_gain < 1:
        raise CiliaInputError(f"min_gain must be in [0, 1), got {min_gain}")
    if not (np.isfinite(min_delta_ic) and min_delta_ic >= 0):
        raise CiliaInputError(f"min_delta_ic must be a number ≥ 0, got {min_delta_ic}")
    if not (isinstance(alpha, float | int) and 0 < alpha < 1):
        raise CiliaInputError(f"alpha must be in (0, 1), got {alpha}")
    if not (isinstance(calibration_budget, float | int) and calibration_budget > 0):
        raise CiliaInputError(f"calibration budget must be a number of seconds > 0, got {calibration_budget}")
    if calibrate and not (isinstance(n_null, int | np.integer) and 2 <= n_null <= 10_000):
        raise CiliaInputError(f"n_null (null replicates) must be an integer in 2…10000, got {n_null}")
    effects_in = tuple(effects)
    included = make_effects(effects_in)
    names_in = {e.name for e in included}
    cand = [e for e in make_effects(EFFECTS if candidates is None else candidates)
            if e.name not in names_in]
    options = dict(n_rods=n_rods, damping=damping, control=control, law_size=law_size,
                   law_offset=law_offset,
                   effects=effects_in, candidates=candidates, stiffness_max=stiffness_max,
                   smoothing=smoothing, period=period, functional=functional,
                   min_delta_ic=min_delta_ic, min_gain=min_gain, n_bins=n_bins, simulate_angles=simulate_angles,
                   n_jobs=n_jobs, max_nfev=max_nfev, calibrate=calibrate, n_null=n_null,
                   alpha=alpha, seed=seed, calibration_budget=calibration_budget)
    jobs = os.cpu_count() or 1 if n_jobs is None else max(1, int(n_jobs))
    timings: dict[str, float] = {}
    say = progress or (lambda frac, text: None)

    phi_frames = resample_chain(trace.phi, n_rods)
    per, per_info = resolve_period(trace, period)
    phase = fold_phase(trace.time, per)
    bidx, complete = beat_index(trace.time, per)
    folds, cv_text = make_folds(phase, phi_frames, bidx, complete, damping=damping,
                                smoothing=smoothing)
    n_obs = int(sum(f.test_phi.size for f in folds))
    scale = float(np.sqrt(np.mean(np.concatenate(
        [(f.test_phi - f.test_phi.mean(axis=0)).ravel() for f in folds]) ** 2))) or 1.0
    timings["prepare"] = time.perf_counter() - t_start
    say(0.02, f"smoothed {len(folds)} folds ({cv_text})")

    common = dict(stiffness_max=stiffness_max, functional=functional)
    ladder = _ladder(control, law_size)
    if law_offset is not None and law_size is not None:
        ladder = [LawSpec(control, int(law_size), float(law_offset))]
    n_units = len(ladder) + len(included) + len(cand)
    done = [0]

    def step(text: str) -> None:
        done[0] += 1
        top = 0.88 if calibrate else 0.98
        say(min(top, 0.02 + (top - 0.02) * done[0] / max(n_units, 1)), text)

    def rel(rss: float) -> float:
        return float(np.sqrt(rss / n_obs)) / scale

    # 1. the base law (with included effects at θ = 0 while the law is chosen)
    t0 = time.perf_counter()
    law_res: dict[Any, Any] = {}

    def law_done(key, res):
        law_res[key] = res
        step(f"control law {ladder[key].label}")

    inc_theta = np.zeros(sum(e.n_coef for e in included))
    law_specs = ladder

    def start_theta(sp: LawSpec) -> np.ndarray:
        """The included effects' force-space θ under law sp, one after another."""
        th = np.zeros(0)
        for j, e in enumerate(included):
            th = np.concatenate([th, force_space_start(folds[0], sp, e, fixed=included[:j],
                                                        fixed_theta=th,
                                                        stiffness_max=stiffness_max)])
        return th

    # with effects already in the model, each law is scored with them (at their
    # force-space θ for that law): the law that absorbed them before need not be the best
    starts_in = [start_theta(sp) for sp in law_specs] if included else [None] * len(law_specs)
    _map_tasks([("law", k, dict(spec=sp, effects=included, theta=starts_in[k], **common))
                for k, sp in enumerate(law_specs)], folds, n_jobs=jobs, on_done=law_done,
               cancel=cancel)
    # independent residuals: from the best-fitting law's held-out residual
    k_fit = min(range(len(law_specs)), key=lambda k: float(np.sum(law_res[k][0] ** 2))
                + 1e12 * law_res[k][1])
    n_eff, rho = effective_count(folds, law_res[k_fit][0])

    def ic(rss: float, p: int) -> float:
        return information_criterion(rss, n_obs, p)

    scores = []
    for k, sp in enumerate(law_specs):
        r, failed = law_res[k]
        rss = float(np.sum(r**2))
        scores.append(LawScore(sp.label, sp.law, sp.size, sp.n_params(n_rods), rel(rss),
                               ic(rss, sp.n_params(n_rods) + len(inc_theta)), failed))
    ok_laws = [k for k, sc in enumerate(scores) if sc.failed_runs == 0] or list(range(len(scores)))
    kbest = min(ok_laws, key=lambda k: scores[k].ic)
    spec = law_specs[kbest]
    reason = (f"lowest IC of {len(scores)} laws scored" if len(scores) > 1
              else "given")
    timings["laws"] = time.perf_counter() - t0

    # 2. the included effects' θ, one at a time in the order added
    t0 = time.perf_counter()
    base_r = law_res[kbest][0]
    coefs_in: dict[str, dict[str, float]] = {}
    k0 = 0
    for j, e in enumerate(included):
        if cancel is not None and cancel.is_set():
            raise CiliaCancelled("diagnosis cancelled")
        ef = fit_effect(folds, spec, e, fixed=included[:j], fixed_theta=inc_theta[:k0],
                        start=starts_in[kbest][k0 : k0 + e.n_coef], max_nfev=max_nfev, **common)
        inc_theta[k0 : k0 + e.n_coef] = ef.theta
        k0 += e.n_coef
        coefs_in[e.name] = {c: float(v) for c, v in zip(e.coefficients, ef.theta, strict=True)}
        base_r = ef.residual
        step(f"effect already in the model: {e.name}")
    base_rss = float(np.sum(base_r**2))
    p_base = spec.n_params(n_rods) + len(inc_theta)
    base_ic = ic(base_rss, p_base)
    base_fold_rss = np.array([float(np.sum(x**2)) for x in split_folds(folds, base_r)])
    timings["included"] = time.perf_counter() - t0

    # 3. every candidate effect on top of the base, and on top of the simpler laws of the
    # base's family (the base law may have grown to absorb the very effect): the model is
    # the pair (law, effect), and the pair with the lowest IC stands for the effect
    t0 = time.perf_counter()
    base_err_k = scores[kbest].error
    near = [k2 for k2, sc in enumerate(scores) if not included and sc.failed_runs == 0
            and sc.error <= EFFECT_LAW_WINDOW * base_err_k and law_specs[k2] != spec]
    rungs = [spec] + [law_specs[k2] for k2 in near if law_specs[k2].law == spec.law
                      and law_specs[k2].offset == spec.offset
                      and law_specs[k2].n_params(n_rods) < spec.n_params(n_rods)]
    other = [k2 for k2 in near if law_specs[k2].law != spec.law]
    if other:  # and the other family's best law, where it comes close
        rungs.append(law_specs[min(other, key=lambda k2: scores[k2].ic)])
    pairs = [(k, r) for k in range(len(cand)) for r in range(len(rungs))]
    eff_res: dict[tuple[int, int], EffectFit] = {}
    n_units += len(pairs) - len(cand)

    def eff_done(key, res):
        eff_res[key] = res
        step(f"effect {cand[key[0]].name} with {rungs[key[1]].label}")
        timings[f"effect:{cand[key[0]].name}:{rungs[key[1]].label}"] = res.seconds

    tasks = []
    for k, r in pairs:
        e, sp = cand[k], rungs[r]
        start = force_space_start(folds[0], sp, e, fixed=included, fixed_theta=inc_theta,
                                  stiffness_max=stiffness_max)
        tasks.append(("effect", (k, r), dict(spec=sp, effect=e, fixed=included,
                                             fixed_theta=inc_theta, start=start,
                                             max_nfev=max_nfev, **common)))
    _map_tasks(tasks, folds, n_jobs=jobs, on_done=eff_done, cancel=cancel)
    chosen: dict[int, tuple[LawSpec, EffectFit]] = {}
    for k, e in enumerate(cand):
        def ic_of(r: int, e=e, k=k) -> float:
            ef = eff_res[k, r]
            return ic(float(np.sum(ef.residual**2)),
                          rungs[r].n_params(n_rods) + len(inc_theta) + e.n_coef
                          ) + 1e12 * ef.failed_runs
        r_best = min(range(len(rungs)), key=ic_of)
        chosen[k] = (rungs[r_best], eff_res[k, r_best])
    timings["effects"] = time.perf_counter() - t0

    ranking: list[EffectScore] = []
    ics: dict[str, float] = {}
    for k, e in enumerate(cand):
        sp_e, ef = chosen[k]
        rss = float(np.sum(ef.residual**2))
        ic_e = ic(rss, sp_e.n_params(n_rods) + len(inc_theta) + e.n_coef)
        ics[e.name] = ic_e
        gain = float(1.0 - np.sqrt(rss / base_rss)) if base_rss > 0 else 0.0
        # what the effect does to its own law: it must help that law in every held-out
        # beat and by at least min_gain; parsimony against the base is the ΔIC
        if sp_e == spec:
            own_rss, own_folds = base_rss, base_fold_rss
        else:
            r_own = law_res[law_specs.index(sp_e)][0]
            own_rss = float(np.sum(r_own**2))
            own_folds = np.array([float(np.sum(x**2)) for x in split_folds(folds, r_own)])
        gain_own = float(1.0 - np.sqrt(rss / own_rss)) if own_rss > 0 else 0.0
        improved = int(np.sum(ef.fold_rss < own_folds * (1 - 1e-9)))
        sig = bool(ic_e - base_ic <= -min_delta_ic and improved == len(folds)
                   and ef.failed_runs == 0 and gain_own >= min_gain)
        ranking.append(EffectScore(
            effect=e.name, kind="effect", error_before=rel(base_rss), error_after=rel(rss),
            coefficients={c: float(v) for c, v in zip(e.coefficients, ef.theta, strict=True)},
            uncertainty={c: float(v) for c, v in zip(e.coefficients, ef.stderr, strict=True)},
            significant=sig, screened=sig, delta_ic=float(ic_e - base_ic),
            n_params=sp_e.n_params(n_rods) + len(inc_theta) + e.n_coef - p_base,
            gain=gain, gain_same_law=gain_own, law=sp_e.label, folds_improved=improved,
            n_folds=len(folds), explanation=e.explanation))
    # richer control laws (only while no effect is included: their θ would need refitting)
    if not included:
        for k, sc in enumerate(scores):
            sp = law_specs[k]
            if sp.n_params(n_rods) <= spec.n_params(n_rods) or sc.failed_runs:
                continue
            r = law_res[k][0]
            rss = float(np.sum(r**2))
            ics[sp.label] = ic(rss, sp.n_params(n_rods))
            improved = int(np.sum(np.array([float(np.sum(x**2)) for x in split_folds(folds, r)])
                                  < base_fold_rss * (1 - 1e-9)))
            ranking.append(EffectScore(
                effect=sp.label, kind="control", error_before=rel(base_rss), error_after=sc.error,
                coefficients={}, uncertainty={}, significant=False,
                delta_ic=float(ics[sp.label] - base_ic), n_params=sp.n_params(n_rods) - p_base,
                gain=float(1.0 - np.sqrt(rss / base_rss)) if base_rss > 0 else 0.0,
                law=sp.label, folds_improved=improved, n_folds=len(folds),
                explanation=f"More control instead of a new effect: the {sp.label} law."))
    # calibration: the screened effects' gains against null beats of the model without them
    calib: dict[str, Any] = {"calibrated": False, "alpha": float(alpha)}
    if calibrate:
        t0 = time.perf_counter()
        calib.update(_calibrate(
            ranking, cand, law_specs, law_res, phase, phi_frames, bidx, complete, included,
            inc_theta, n_obs=n_obs, n_null=int(n_null), alpha=float(alpha), seed=int(seed),
            jobs=jobs, damping=damping, smoothing=smoothing, max_nfev=max_nfev, common=common,
            base_rss=base_rss, rho=rho, budget=float(calibration_budget), say=say, cancel=cancel))
        calib["seconds"] = time.perf_counter() - t0
        timings["calibration"] = calib["seconds"]
    # confounding: what explains the held-out motion about as well as a significant
    # candidate (another significant effect, or more control) is listed beside it
    fold_rss = {k.effect: None for k in ranking}
    for k, e in enumerate(cand):
        fold_rss[e.name] = chosen[k][1].fold_rss
    for k, sp in enumerate(law_specs):
        if sp.label in fold_rss:
            fold_rss[sp.label] = np.array([float(np.sum(x**2))
                                           for x in split_folds(folds, law_res[k][0])])

    def told_apart(a: EffectScore, b: EffectScore) -> bool:
        """a beats b decisively: by more than the ratio, and in every held-out fold."""
        fa, fb = fold_rss[a.effect], fold_rss[b.effect]
        return bool(a.error_after * CONFOUND_RATIO < b.error_after
                    and fa is not None and fb is not None and np.all(fa < fb))

    out = []
    for sc in ranking:
        conf = ()
        if sc.significant:
            conf = tuple(o.effect for o in ranking if o.effect != sc.effect
                         and (o.significant or o.kind == "control")
                         and not told_apart(sc, o) and not told_apart(o, sc))
        out.append(replace(sc, confounded_with=conf))
    # best first: significant effects by the error they leave, then the rest
    ranking = sorted(out, key=lambda x: (not x.significant, x.kind == "control", x.error_after))

    # where it fails: the whole recording, the chosen law, by rod × phase bin
    t0 = time.perf_counter()
    force_map, angle_map, flags = _where_it_fails(
        phase, phi_frames, spec, included, inc_theta, damping=damping,
        stiffness_max=stiffness_max, n_bins=n_bins, simulate_angles=simulate_angles,
        smoothing=smoothing)
    timings["maps"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start

    base_err = rel(base_rss)
    time_unit = "frames" if trace.meta.get("fps_source") == "default" else "s"
    problems = input_problems(trace, per, per_info, time_unit=time_unit)
    if base_err > HELD_OUT_MAX:
        problems.append(Problem("heldout_error_high", (
            f"held-out trajectory error {base_err:.3g} > {HELD_OUT_MAX:g}: the model predicts "
            "the motion worse than the mean shape does; its ranking is not evidence")))
    if scores[kbest].failed_runs:
        problems.append(Problem("forward_failed", (
            f"the forward simulation failed in {scores[kbest].failed_runs} held-out fold(s) "
            f"under every law tried")))
    if len(complete) < 2:
        problems.append(Problem("single_beat", (
            "one complete beat only: the folds are even and odd frames of the same beat, "
            "which cannot show beat-to-beat differences")))
    hist = ErrorHistory() if history is None else history
    diag = Diagnosis(
        ranking=ranking, error_metric=ERROR_METRIC.format(cv=cv_text), law=spec.law,
        control={"label": spec.label, "law": spec.law, "size": spec.size,
                 "offset": spec.offset, "n_params": spec.n_params(n_rods), "reason": reason},
        laws=scores, effects=tuple(e.name for e in included), coefficients=coefs_in,
        base_error=base_err, base_error_deg=float(np.rad2deg(np.sqrt(base_rss / n_obs))),
        n_params=int(p_base), phase_bins=np.linspace(0.0, 1.0, n_bins + 1),
        force_residual=force_map, angle_error=angle_map, flags=flags, history=hist,
        params={"n_rods": int(n_rods), "damping": float(damping), "control": control,
                "law_size": law_size, "functional": functional,
                "min_delta_ic": float(min_delta_ic), "period": float(per), "time_unit": time_unit,
                "period_method": per_info.get("method"), "cv": cv_text,
                "n_observations": n_obs, "n_effective": float(n_eff), "residual_lag1": rho,
                "n_jobs": jobs, "source": trace.source},
        calibration=calib,
        problems=problems, timings=timings, _trace=trace, _options=options,
        _pair_laws={e.name: chosen[k][0] for k, e in enumerate(cand)},
    )
    hist.add(diag)
    say(1.0, "done")
    return diag


def _calibrate(ranking: list[EffectScore], cand: list[Effect], law_specs: list[LawSpec], law_res,
               phase, phi_frames, bidx, complete, included, inc_theta, *, n_obs: int, n_null: int,
               alpha: float, seed: int, jobs: int, damping: float, smoothing, max_nfev: int,
               common: dict, base_rss: float, rho: float, budget: float, say,
               cancel) -> dict[str, Any]:
    """p-values of the screened effects by a parametric bootstrap; updates ``ranking`` in place.

    The null beats of an effect come from the closest law (lowest held-out error) among
    those that explain the motion at least as well as the (law, effect) pair, when there
    is one: then "more control, no effect" is an account of the data as good as the
    effect, and its null beats carry what the effect's simpler law misses, as the data
    do (measured on a 13-frame paper-law null: null beats of the effect's own smooth M=3
    lay 1.5° from the trace and gave gains of 0–1% where the trace showed 26%; those of
    free L=20, within the noise, gave 16–23%). When no law does as well as the pair, the
    null beats are the effect's own law without it. A candidate stops drawing replicates
    once its raw p can no longer fall below alpha (the Holm-adjusted p is never smaller).
    """
    noise = estimate_noise(phase, phi_frames, smoothing=smoothing)
    out: dict[str, Any] = {**noise.to_json(), "calibrated": True, "alpha": alpha, "n_null": n_null}
    screened = [i for i, sc in enumerate(ranking) if sc.kind == "effect" and sc.significant]
    ok = [k for k in range(len(law_specs)) if law_res[k][1] == 0] or list(range(len(law_specs)))
    law_rss = {law_specs[k].label: float(np.sum(law_res[k][0] ** 2)) for k in ok}
    spec_of = {sp.label: sp for sp in law_specs}
    gen_of: dict[int, str] = {}
    for i in screened:  # the generator of each screened effect's null beats
        rss_pair = (1.0 - ranking[i].gain) ** 2 * base_rss
        rivals = [lab for lab, r in law_rss.items() if r <= rss_pair]
        gen_of[i] = min(rivals, key=law_rss.get) if rivals else ranking[i].law
    clean: dict[str, np.ndarray | None] = {}
    out["null_law"], out["null_distance_rad"] = {}, {}
    for lab in sorted(set(gen_of.values())):
        try:
            clean[lab], dist = null_motion(phase, phi_frames, spec_of[lab], damping=damping,
                                           effects=included,
                                           theta=inc_theta if len(inc_theta) else None,
                                           smoothing=smoothing, **common)
            out["null_distance_rad"][lab] = dist
        except (RuntimeError, CiliaSolverError, np.linalg.LinAlgError, ValueError) as exc:
            clean[lab] = None
            out.setdefault("null_failed", {})[lab] = str(exc)[:200]
    for i in screened:
        out["null_law"][ranking[i].effect] = gen_of[i]
    cand_of = {e.name: e for e in cand}
    lam_obs = {i: float(-n_obs * np.log(max((1.0 - ranking[i].gain_same_law) ** 2, 1e-300)))
               for i in screened}
    null_lam: dict[int, list[float]] = {i: [] for i in screened}
    active = [i for i in screened if clean[gen_of[i]] is not None]
    payload = {"null": dict(
        clean=clean, sigma=noise.noise_rad, phase=phase, beat=bidx, beats=complete,
        options=dict(damping=damping, included=tuple(included), inc_theta=inc_theta,
                     smoothing=smoothing, max_nfev=max_nfev, **common))}

    def null_done(key, res):
        null_lam[key[0]].append(res[0])
        frac = sum(len(v) for v in null_lam.values()) / max(1, n_null * len(screened))
        say(0.88 + 0.1 * frac, f"null beat {len(null_lam[key[0]])}/{n_null} for {ranking[key[0]].effect}")

    batch = max(2 * jobs, 4)
    t_start = time.perf_counter()
    while active and time.perf_counter() - t_start < budget:
        tasks = []
        for i in active:
            start = len(null_lam[i])
            for b in range(start, min(n_null, start + batch)):
                tasks.append(("null", (i, b), dict(
                    seed=seed * 1_000_003 + 7919 * i + b, law=gen_of[i],
                    spec=spec_of[ranking[i].law], effect=cand_of[ranking[i].effect])))
        _map_tasks(tasks, None, n_jobs=jobs, on_done=null_done, cancel=cancel, payload=payload)
        still = []
        for i in active:
            x = np.asarray(null_lam[i], dtype=float)
            n_ge = int(np.sum(~(x < lam_obs[i])))  # a failed replicate counts against
            if (1 + n_ge) / (n_null + 1) >= alpha or len(x) >= n_null:
                continue  # settled: cannot be significant any more, or all replicates drawn
            still.append(i)
        active = still
    pvals: list[float | None] = []
    how: dict[int, str] = {}
    eff_idx = [i for i, sc in enumerate(ranking) if sc.kind == "effect"]
    for i in eff_idx:
        if i not in screened:
            pvals.append(None)
        elif clean[gen_of[i]] is None:
            pvals.append(1.0)
            how[i] = "the null model could not be simulated: not testable"
        else:
            x = null_lam[i]
            pv, how[i] = bootstrap_p_value(
                lam_obs[i], [v if np.isfinite(v) else np.inf for v in x],
                df=cand_of[ranking[i].effect].n_coef, inflation=(1 + rho) / (1 - rho))
            if i in active:  # the budget ran out before its replicates were all drawn
                pv = 1.0
                how[i] = (f"calibration incomplete: {len(x)} of {n_null} null beats within the "
                          f"{budget:g} s budget, so not judged significant")
            elif len(x) < n_null:
                how[i] += f" (stopped after {len(x)} of {n_null}: cannot reach alpha)"
            pvals.append(pv)
    adj = holm_adjust(pvals)
    for j, i in enumerate(eff_idx):
        if pvals[j] is not None:
            ranking[i] = replace(ranking[i], p_value=float(pvals[j]), p_adjusted=adj[j],
                                 p_method=how.get(i, ""), significant=bool(adj[j] < alpha))
    out["correction"] = f"Holm over the {len(eff_idx)} effects tried"
    out["incomplete"] = [ranking[i].effect for i in active]
    out["tests"] = {ranking[i].effect: {
        "lambda": lam_obs[i], "null_law": gen_of[i], "replicates": len(null_lam[i]),
        "null_mean": _f(np.mean(null_lam[i])) if null_lam[i] else None,
        "null_max": _f(np.max(null_lam[i])) if null_lam[i] else None} for i in screened}
    out["replicates_run"] = int(sum(len(v) for v in null_lam.values()))
    return out


def _where_it_fails(phase, phi_frames, spec: LawSpec, included, theta, *, damping,
                    stiffness_max, n_bins, simulate_angles, smoothing):
    """Force residual and forward angle error by rod × phase bin, and implausible parameters.

    Uses one smoothing of the whole recording under the chosen law.
    """
    sb = smooth_periodic(phase, phi_frames, lam=smoothing)
    fold = Fold(sb, phase, phi_frames, damping)
    g = spec.grid()
    s = fold.on_grid(g, spec.shift)
    force = effect_force(fold, g, included, theta if len(theta) else None, spec.shift)
    y = s["y"] if force is None else s["y"] - force
    if spec.law == "free":
        ident = identify_free(s["psi"], y, spec.size, stiffness_max=stiffness_max)
        m = g // spec.size
        model = -np.repeat(ident.c, m, 0) * s["psi"] + np.repeat(ident.d, m, 0)
        ctl = Control(ident.c, ident.psi0)
        lawfit = None
    else:
        lawfit = identify_smooth(s["t"], s["psi"], y, n_harmonics=spec.size,
                                 stiffness_max=stiffness_max)
        model = lawfit.model
        ctl = lawfit.control
    resid = model - y
    scale = float(np.sqrt(np.mean(s["y"] ** 2))) or 1.0
    bins = np.minimum((np.mod(s["t"] + spec.shift, 1.0) * n_bins).astype(int), n_bins - 1)
    force_map = np.array([np.sqrt(np.mean(resid[bins == b] ** 2, axis=0))
                          for b in range(n_bins)]) / scale
    angle_map = None
    if simulate_angles:
        fw = simulate(ctl, damping=damping, phi0=s["phi"][0], dphi0=s["dphi"][0],
                      t_span=(float(s["t"][0]), float(s["t"][0]) + 1.0), t_eval=s["t"],
                      extras=bound_effects(fold, included, theta if len(theta) else None),
                      method="BDF3", rtol=1e-5, atol=1e-7)
        if fw.success:
            err = np.rad2deg(fw.phi - s["phi"])
            angle_map = np.array([np.sqrt(np.mean(err[bins == b] ** 2, axis=0))
                                  for b in range(n_bins)])
    samples = _Samples(t=s["t"], phi=s["phi"], dphi=s["dphi"], psi=to_relative(s["phi"]), y=y)
    flags = _flags(lawfit, samples, spec, stiffness_max)
    return force_map, angle_map, flags


@dataclass
class _Samples:
    t: np.ndarray
    phi: np.ndarray
    dphi: np.ndarray
    psi: np.ndarray
    y: np.ndarray  # positional target with the included effects' force removed


def _flags(fit: LawFit | None, s: _Samples, spec: LawSpec, c_max: float, *,
           jump_factor: float = 0.5) -> list[ImplausibleFlag]:
    """Implausible parameters of the free law (the chosen L, or 20) and of the smooth law used."""
    out: list[ImplausibleFlag] = []
    n = s.psi.shape[1]
    lo, hi = psi0_bounds(n)
    n_intervals = spec.size if spec.law == "free" else 20
    law = spec.law
    # the paper's free law, with the included effects' force already removed from s.y
    ident = identify_free(s.psi, s.y, n_intervals, stiffness_max=c_max)
    c, p0 = ident.c, ident.psi0
    top = float(np.max(c)) or 1.0
    amp = np.ptp(s.psi, axis=0)
    for i in range(n):
        for l_ in range(n_intervals):
            if c[l_, i] <= 1e-9 * top:
                out.append(ImplausibleFlag("c_at_zero", i + 1, l_ + 1, float(c[l_, i]), "free"))
            elif np.isfinite(c_max) and c[l_, i] >= c_max * (1 - 1e-9):
                out.append(ImplausibleFlag("c_at_max", i + 1, l_ + 1, float(c[l_, i]), "free"))
            if ident.bound_active[l_, i]:
                out.append(ImplausibleFlag("psi0_at_bound", i + 1, l_ + 1, float(p0[l_, i]),
                                           "free"))
            nxt = (l_ + 1) % n_intervals
            if (c[l_, i] > 1e-9 * top and c[nxt, i] > 1e-9 * top
                    and abs(p0[nxt, i] - p0[l_, i]) > jump_factor * amp[i]):
                out.append(ImplausibleFlag("psi0_jump", i + 1, l_ + 1,
                                           float(p0[nxt, i] - p0[l_, i]), "free"))
    if law == "smooth" and fit is not None:
        st = fit.control.stiffness
        top = float(np.max(st)) or 1.0
        for i in range(n):
            if st[i] <= 1e-9 * top:
                out.append(ImplausibleFlag("c_at_zero", i + 1, None, float(st[i]), "smooth"))
            elif np.isfinite(c_max) and st[i] >= c_max * (1 - 1e-9):
                out.append(ImplausibleFlag("c_at_max", i + 1, None, float(st[i]), "smooth"))
        ps = fit.control.psi0
        for l_, i in zip(*np.nonzero((ps <= lo) | (ps >= hi)), strict=True):
            out.append(ImplausibleFlag("psi0_at_bound", int(i) + 1, int(l_) + 1,
                                       float(ps[l_, i]), "smooth"))
    return out


def write_json(diag: Diagnosis, path: str) -> None:
    """Write ``diag.to_json()`` (for scripts; the CLI has its own writer)."""
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(diag.to_json(), fh, indent=2)


def effect_table() -> list[dict[str, Any]]:
    """Every registered effect with its explanation and coefficient bounds."""
    return [make_effect(name).describe() for name in sorted(EFFECTS)]


# ------------------------------------------------------------------ beats with a hidden effect
HIDDEN_EFFECTS: dict[str, dict[str, float]] = {
    "fluid_drag": {"xi_t": 10.0, "xi_n": 20.0},
    "quadratic_damping": {"b2": 250.0},
    "cubic_stiffness": {"k3": 1.5e4},
}


def hidden_effect_beat(
    effect: str | None,
    coefficients: dict[str, float] | None = None,
    *,
    n_rods: int = 8,
    frames_per_beat: int = 100,
    n_beats: int = 3,
    noise_deg: float = 0.15,
    seed: int = 1,
    damping: float = 5000.0,
    period_s: float = 0.04,
):
    """A periodic beat of the smooth law plus one hidden effect (``None``: no effect).

    Uses :func:`synthetic.generate_beat`, which runs cycles until two successive ones
    differ by less than 1e-5 rad. Returns the ``SyntheticBeat``.
    """
    from .laws import travelling_wave_control
    from .synthetic import generate_beat

    extras = []
    if effect is not None:
        e = make_effect(effect)
        coef = HIDDEN_EFFECTS.get(e.name) if coefficients is None else coefficients
        if coef is None:
            raise CiliaInputError(f"give coefficients for the hidden effect {e.name!r}")
        extras = [e.bind(coef, n_rods=n_rods)]
    return generate_beat(
        travelling_wave_control(n_rods), damping=damping, extras=extras,
        frames_per_beat=frames_per_beat, n_beats=n_beats, period_s=period_s,
        noise_deg=noise_deg, seed=seed,
    )
