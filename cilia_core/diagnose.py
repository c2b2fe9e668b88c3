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
4. **Confounding.** Significant candidates are ranked by the IC of their (law, effect)
   pair, the criterion that chose the pair: it counts the law's parameters as well as the
   effect's, so an effect that needs a richer law to leave the same error ranks below one
   that does it with the simpler law. Two candidates (a significant effect and another
   significant one, a richer law, or an effect with ΔIC ≤ −``min_delta_ic`` whose pair is
   no richer) are told apart when one leaves a 10% lower held-out error *and* a lower one
   in every fold; otherwise each is listed in the other's ``confounded_with``.
   ``best`` is None when the top effect is confounded with another effect.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import replace
from typing import Any, Literal

import numpy as np

from ._workers import map_tasks
from .calibrate import null_motion
from .chain import resample_chain
from .detect import DEFAULT_REPLICATES as DEFAULT_DETECT_REPLICATES
from .detect import Detectability, detectability
from .effects import EFFECTS, Effect, make_effect, make_effects
from .errors import CiliaCancelled, CiliaInputError, CiliaSolverError
from .failures import where_it_fails
from .laws import check_c_harmonics_count
from .null_test import calibrate_ranking, was_judged
from .pipeline import check_params, input_problems, resolve_period
from .problems import HELD_OUT_MAX, NULL_DISTANCE_MAX, Problem, problems_json
from .scores import (
    Diagnosis,
    EffectScore,
    ErrorHistory,
    HistoryEntry,
    ImplausibleFlag,
    LawScore,
    screen_tests,
    signed,
)
from .smoothing import fold_phase
from .synthetic import HIDDEN_EFFECTS, hidden_effect_beat
from .trace import Trace
from .trajectory import (
    EffectFit,
    LawSpec,
    RefineMethod,
    TrajectoryFunctional,
    check_functional,
    check_refine,
    check_refine_method,
    effective_count,
    fit_effect,
    force_space_start,
    functional_for,
    information_criterion,
    make_folds,
    split_folds,
)
from .uncertainty import DEFAULT_REPLICATES as DEFAULT_BOOT
from .uncertainty import bootstrap_coefficients

__all__ = [
    "CONFOUND_RATIO", "CONTROL_CHOICES", "DEFAULT_LADDER", "ERROR_METRIC", "HIDDEN_EFFECTS", "Diagnosis", "EffectScore",
    "ErrorHistory", "HistoryEntry", "ImplausibleFlag", "LawScore", "beat_index", "diagnose",
    "effect_table", "hidden_effect_beat", "verdict_text", "write_json",
]

ERROR_METRIC = (
    "held-out trajectory error: RMS of forward-simulated (from the training spline's state "
    "at each quarter cycle) minus measured angles over the held-out frames, relative to the "
    "RMS of the measured angles about their mean (1 = explains none of the motion); {cv}; "
    "laws and (law, effect) pairs chosen by IC = n·log(RSS/n) + p·log(n); an effect is "
    "significant at ΔIC ≤ −min_delta_ic against the chosen law, with a gain ≥ min_gain and a "
    "lower error in every fold against its own law without it"
)
REFINE_METRIC = ("; each control refined by output error on the training beats' raw angles "
                 "({how}, at most {k} training runs)")
REFINE_HOW = {"lm": "Levenberg–Marquardt", "chord": "chord steps at a fixed damping"}
GRID_OFFSETS = (0.0, 1 / 3, 2 / 3)  # a free law's switch grid need not start at frame 0
DEFAULT_LADDER: tuple[LawSpec, ...] = (
    LawSpec("smooth", 1), LawSpec("smooth", 2), LawSpec("smooth", 3), LawSpec("smooth", 4),
    *(LawSpec("free", size, off) for size in (5, 10, 20) for off in GRID_OFFSETS),
)
ControlChoice = Literal["auto", "free", "smooth"]
#: ``control``'s choices, in the order the CLI and the app offer them (auto: both families)
CONTROL_CHOICES: tuple[ControlChoice, ...] = ("auto", "smooth", "free")
#: said of a significant effect fitted with a free law (docs/model.md, "Limits under a
#: piecewise-constant law": on the paper's law the benchmarks' drag and quadratic-damping
#: coefficients came out up to 170% off, far beyond their standard errors, the bootstrap's
#: included: bench_coefficient_se.py)
FREE_LAW_NOTE = (
    "{effect}: fitted with a free law ({law}); on beats of the paper's piecewise-constant law "
    "at 3 beats, such coefficients came out up to 170% off in the benchmarks, far beyond their "
    "± (a bootstrap ± resamples only the noise, not the free law's own error): read them as an "
    "order of magnitude (docs/model.md, 'Limits under a piecewise-constant law')")
#: a stepwise rerun with one of these problems judges nothing (docs/model.md §5 item 10)
RERUN_FAILS = ("forward_failed", "heldout_error_high")
CONFOUND_RATIO = 1.10  # a candidate is told apart only if its error is 10% lower, in every fold
DEFAULT_NULL_REPLICATES = 100
DEFAULT_ALPHA = 0.01
DEFAULT_CALIBRATION_BUDGET = 1800.0  # s of null replicates per diagnosis
EFFECT_LAW_WINDOW = 10.0  # effects are also tried on simpler laws whose error is within this factor
#: the progress bar's share of the ranking in a calibrated run: null beats of an effect that
#: passes the screen take 10–30× the ranking's seconds (bench_calibration_cost.py)
RANKING_SHARE = 0.05
BOOT_SHARE = 0.05  # and the significant effects' coefficient bootstrap (n_boot of them each)


# ------------------------------------------------------------------ diagnosis
def beat_index(time: np.ndarray, period: float) -> tuple[np.ndarray, list[int]]:
    """Beat number of each frame and the beats that are complete (enough frames)."""
    idx = np.floor((time - time[0]) / period + 1e-9).astype(int)
    counts = np.bincount(idx)
    need = max(4, int(0.9 * np.median(counts[counts > 0])))
    return idx, [int(k) for k in np.flatnonzero(counts >= need)]


#: the smooth size of the rung ``law_c_harmonics`` adds to the ladder: the richest smooth law,
#: so under a smooth base it is never one of the simpler laws an effect is also tried on
WAVE_SIZE = 4


def check_c_harmonics(c_harmonics: Any, *, control: str = "auto") -> int:
    """``diagnose``'s ``law_c_harmonics``, checked (0…8, a smooth or auto ladder), as an int."""
    c_harmonics = check_c_harmonics_count(c_harmonics, "(law_c_harmonics)")
    if c_harmonics and control == "free":
        raise CiliaInputError("c(t)'s harmonics (law_c_harmonics) belong to the smooth law, but the "
                              "control ladder is 'free': choose auto or smooth")
    return c_harmonics


def _ladder(control: str, law_size: int | None, c_harmonics: int = 0) -> list[LawSpec]:
    """The laws the base is chosen from; ``c_harmonics`` > 0 adds smooth M = 4 with c(t)
    varying (docs/model.md §4), or with ``law_size`` under the smooth law makes it the law."""
    if law_size is not None and control == "smooth":
        return [LawSpec("smooth", int(law_size), c_harmonics=int(c_harmonics))]
    if law_size is not None and control == "free":
        return [LawSpec("free", int(law_size), off) for off in GRID_OFFSETS]
    ladder = list(DEFAULT_LADDER) if control == "auto" else [s for s in DEFAULT_LADDER if s.law == control]
    if c_harmonics:
        k = max(i for i, s in enumerate(ladder) if s.law == "smooth")
        ladder.insert(k + 1, LawSpec("smooth", WAVE_SIZE, c_harmonics=int(c_harmonics)))
    return ladder


def diagnose(
    trace: Trace,
    *,
    n_rods: int | None = None,
    damping: float = 5000.0,
    control: ControlChoice = "auto",
    law_size: int | None = None,
    law_offset: float | None = None,
    law_c_harmonics: int = 0,
    effects: Iterable[str | Effect] = (),
    candidates: Iterable[str | Effect] | None = None,
    stiffness_max: float = np.inf,
    smoothing: float | None = None,
    period: float | None = None,
    functional: TrajectoryFunctional = "weak",
    min_delta_ic: float = 10.0,
    min_gain: float = 0.25,
    n_bins: int = 20,
    simulate_angles: bool = True,
    history: ErrorHistory | None = None,
    n_jobs: int | None = None,
    max_nfev: int = 12,
    refine: int = 0,
    refine_method: RefineMethod = "lm",
    calibrate: bool = False,
    n_null: int = DEFAULT_NULL_REPLICATES,
    stop_early: bool = True,
    alpha: float = DEFAULT_ALPHA,
    seed: int = 0,
    calibration_budget: float = DEFAULT_CALIBRATION_BUDGET,
    detect: bool = False,
    detect_replicates: int = DEFAULT_DETECT_REPLICATES,
    n_boot: int = DEFAULT_BOOT,
    stepwise: bool = True,
    progress: Callable[[float, str], None] | None = None,
    cancel: threading.Event | None = None,
) -> Diagnosis:
    """Rank every effect not yet in the model, and richer control laws, in trajectory space.

    ``control`` "auto" chooses the law from :data:`DEFAULT_LADDER` by the information
    criterion; "free" or "smooth" restricts the ladder to that family, and ``law_size``
    (L or M) fixes it. ``law_c_harmonics`` = M_c > 0 adds smooth M = 4 with each c_i(t)
    varying by M_c harmonics of its own to the ladder (off by default: under the weak
    functional it found nothing more in the benchmark, README), or, with "smooth" and
    ``law_size``, makes that law with c(t) varying the law. ``functional`` is what every
    control is identified with: "weak" (the default), "strong" (pointwise), or
    "per-family", the smooth laws pointwise and the free laws weak, which in the benchmark
    found smooth- and varying-law damping the default misses and lost paper-law damping
    (README). ``effects`` are already in
    the model (their θ is fitted the same way); ``candidates`` defaults to every
    registered effect. ``n_jobs`` worker processes (default: every core) score the
    candidates; ``progress(fraction, text)`` is called as
    work ends, and setting ``cancel`` stops the work with :class:`CiliaCancelled`.

    ``refine`` (0 = off; else at most that many training runs each, usually
    :data:`~cilia_core.trajectory.REFINE_RUNS`) refines every control by output error on
    the training beats' raw angles before it predicts the held-out beat
    (:func:`cilia_core.trajectory.refine_control`): the control the inverse method
    identifies from a noisy spline costs the test most of its power (docs/model.md,
    "Refinement"). The null beats are refined the same way, starting from the trace's
    Jacobians of the laws' own controls (a free law makes its own at every θ).
    ``refine_method`` "lm" refines until converged; "chord" (with ``control="smooth"``
    only) takes a few steps at a fixed damping (:data:`~cilia_core.trajectory.CHORD_RUNS`
    runs), several times faster.

    ``calibrate`` tests every effect that passes the screen (ΔIC, every fold, ``min_gain``)
    by a parametric bootstrap of ``n_null`` null beats (:mod:`cilia_core.calibrate`): it is
    significant when its Holm-adjusted p-value over the candidates tried is below
    ``alpha``. Without it (the default here, ``--fast`` in the CLI) the screen alone
    decides, and the diagnosis says its verdicts are uncalibrated. An effect whose
    replicates do not all finish within ``calibration_budget`` seconds is not judged
    significant, and says so. Each effect stops drawing null beats once more could not
    change its verdict (docs/model.md §5, item 7); ``stop_early=False`` draws all
    ``n_null``, for the full run's p. With ``detect`` (calibrated runs only; minutes more) every
    candidate also gets the size this trace would find it at with 80% power
    (:mod:`cilia_core.detect`), from ``detect_replicates`` noise draws per size simulated.
    In a calibrated run each significant effect's ± comes from ``n_boot`` replicates of a
    parametric bootstrap of its θ search (:mod:`cilia_core.uncertainty`; 0: the search's
    Gauss–Newton ±, which understates θ's spread), within ``calibration_budget`` again.

    ``stepwise`` (the default) judges every other significant effect that the best one is
    told apart from (or that needs a richer law for about its error) *beyond* it: the
    diagnosis is rerun with the best effect in the model and those effects as the only
    candidates, and an effect that is not significant there is not significant here either
    (``explained_by``). Two effects that explain parts of the same missing force (quadratic
    damping beside a drag) are then one discovery, not two; a second effect that is really
    there stays significant. ``stepwise=False`` judges each effect alone against the law.
    """
    t_start = time.perf_counter()
    n_rods = trace.n_rods if n_rods is None else n_rods
    check_params(n_rods=n_rods, n_intervals=10, damping=damping,
                 stiffness_max=stiffness_max, smoothing=smoothing)
    if control not in CONTROL_CHOICES:
        raise CiliaInputError(f"unknown control law {control!r}; choose auto, free or smooth")
    if law_size is not None and not (isinstance(law_size, int | np.integer) and 1 <= law_size <= 200):
        raise CiliaInputError(f"law size (L or M) must be an integer in 1…200, got {law_size}")
    law_c_harmonics = check_c_harmonics(law_c_harmonics, control=control)
    refine = check_refine(refine)
    refine_method = check_refine_method(refine_method, control=control, refine=refine)
    check_functional(functional)
    if not 0 <= min_gain < 1:
        raise CiliaInputError(f"min_gain must be in [0, 1), got {min_gain}")
    if not (np.isfinite(min_delta_ic) and min_delta_ic >= 0):
        raise CiliaInputError(f"min_delta_ic must be a number ≥ 0, got {min_delta_ic}")
    max_jobs = 4 * (os.cpu_count() or 1)  # more worker processes than that only load the machine
    if n_jobs is not None and (isinstance(n_jobs, bool) or not isinstance(n_jobs, int | np.integer)
                               or not 1 <= n_jobs <= max_jobs):
        raise CiliaInputError(f"n_jobs (worker processes) must be an integer in 1…{max_jobs} (4 × "
                              f"this machine's cores), got {n_jobs!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise CiliaInputError(f"seed must be an integer ≥ 0, got {seed!r}")
    if not (isinstance(alpha, float | int) and 0 < alpha < 1):
        raise CiliaInputError(f"alpha must be in (0, 1), got {alpha}")
    if not (isinstance(calibration_budget, float | int) and calibration_budget > 0):
        raise CiliaInputError(f"calibration budget must be a number of seconds > 0, got {calibration_budget}")
    if calibrate and not (isinstance(n_null, int | np.integer) and 2 <= n_null <= 10_000):
        raise CiliaInputError(f"n_null (null replicates) must be an integer in 2…10000, got {n_null}")
    if calibrate and detect and not (isinstance(detect_replicates, int | np.integer)
                                     and 4 <= detect_replicates <= 1000):
        raise CiliaInputError(f"detect_replicates must be an integer in 4…1000, got {detect_replicates}")
    if calibrate and not (isinstance(n_boot, int | np.integer) and (n_boot == 0 or 5 <= n_boot <= 1000)):
        raise CiliaInputError(f"n_boot (coefficient replicates) must be 0 or an integer in 5…1000, got {n_boot}")
    effects_in = tuple(effects)
    included = make_effects(effects_in)
    names_in = {e.name for e in included}
    cand = [e for e in make_effects(EFFECTS if candidates is None else candidates)
            if e.name not in names_in]
    options = dict(n_rods=n_rods, damping=damping, control=control, law_size=law_size,
                   law_offset=law_offset, law_c_harmonics=law_c_harmonics,
                   effects=effects_in, candidates=candidates, stiffness_max=stiffness_max,
                   smoothing=smoothing, period=period, functional=functional,
                   min_delta_ic=min_delta_ic, min_gain=min_gain, n_bins=n_bins, simulate_angles=simulate_angles,
                   n_jobs=n_jobs, max_nfev=max_nfev, refine=refine, refine_method=refine_method,
                   calibrate=calibrate, n_null=n_null, stop_early=stop_early,
                   alpha=alpha, seed=seed, calibration_budget=calibration_budget,
                   detect=detect, detect_replicates=detect_replicates, n_boot=n_boot,
                   stepwise=stepwise)
    jobs = os.cpu_count() or 1 if n_jobs is None else int(n_jobs)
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

    common = dict(stiffness_max=stiffness_max, functional=functional, refine=refine,
                  refine_method=refine_method)
    ladder = _ladder(control, law_size, law_c_harmonics)
    if law_offset is not None and law_size is not None:
        ladder = [LawSpec(control, int(law_size), float(law_offset), law_c_harmonics)]
    n_units = len(ladder) + len(included) + len(cand)  # the effects' part is replanned below
    done = [0]

    # the bar, and the time left that the CLI and the app read from it, leaves a calibration
    # the share its null beats take (RANKING_SHARE)
    top = RANKING_SHARE if calibrate else 0.98
    shown = [0.0]

    def step(text: str) -> None:
        done[0] += 1
        # never backwards: once the effects' (law, effect) pairs are known the plan grows
        shown[0] = max(shown[0], min(top, 0.02 + (top - 0.02) * done[0] / max(n_units, 1)))
        say(shown[0], text)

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
    map_tasks([("law", k, dict(spec=sp, effects=included, theta=starts_in[k], **common))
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
                               ic(rss, sp.n_params(n_rods) + len(inc_theta)), failed,
                               c_harmonics=sp.c_harmonics,
                               functional=functional_for(sp, functional)))
    ok_laws = [k for k, sc in enumerate(scores) if sc.failed_runs == 0] or list(range(len(scores)))
    kbest = min(ok_laws, key=lambda k: scores[k].ic)
    spec = law_specs[kbest]
    family = "" if control == "auto" else f"the {control} "  # the ladder was one family only
    reason = (f"lowest IC of {family}{len(scores)} laws scored" if len(scores) > 1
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
    if refine:  # each rung's Jacobian once per fold, carried to the workers with the folds
        def chord_done(key, res):
            chord, refined = res
            folds[key[1]].chords[rungs[key[0]]] = chord
            if refined is not None:
                folds[key[1]].refined[rungs[key[0]]] = refined

        map_tasks([("chord", (r, i), dict(spec=sp, fold=i, **common))
                   for r, sp in enumerate(rungs) for i in range(len(folds))], folds, n_jobs=jobs,
                  on_done=chord_done, cancel=cancel)
        timings["jacobians"] = time.perf_counter() - t0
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
        # θ = 0 of every pair is a law's residual already run: the base's (with the
        # effects already in), or a simpler rung's (rungs other than the base exist only
        # while no effect is included)
        zero = base_r if sp == spec else law_res[law_specs.index(sp)][0]
        tasks.append(("effect", (k, r), dict(spec=sp, effect=e, fixed=included,
                                             fixed_theta=inc_theta, start=start,
                                             max_nfev=max_nfev, zero_residual=zero, **common)))
    map_tasks(tasks, folds, n_jobs=jobs, on_done=eff_done, cancel=cancel)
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
        sig = all(ok for ok, _ in screen_tests(
            delta_ic=float(ic_e - base_ic), folds_improved=improved, n_folds=len(folds),
            gain_same_law=gain_own, failed_runs=ef.failed_runs, min_delta_ic=min_delta_ic,
            min_gain=min_gain))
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
    fold_rss: dict[str, np.ndarray | None] = {k.effect: None for k in ranking}
    for k, e in enumerate(cand):
        fold_rss[e.name] = chosen[k][1].fold_rss
    for k, sp in enumerate(law_specs):
        if sp.label in fold_rss:
            fold_rss[sp.label] = np.array([float(np.sum(x**2))
                                           for x in split_folds(folds, law_res[k][0])])
    at_zero = {e.name: chosen[k][1].at_zero for k, e in enumerate(cand)}

    def told_apart(a: EffectScore, b: EffectScore) -> bool:
        """a beats b decisively: by more than the ratio, and in every held-out fold."""
        fa, fb = fold_rss[a.effect], fold_rss[b.effect]
        return bool(a.error_after * CONFOUND_RATIO < b.error_after
                    and fa is not None and fb is not None and np.all(fa < fb))

    # calibration: the screened effects' gains against null beats of the model without them
    calib: dict[str, Any] = {"calibrated": False, "alpha": float(alpha)}
    if calibrate:
        t0 = time.perf_counter()
        cal_end = 0.9 if detect else 0.98  # the bar after the null beats and the ± bootstrap
        cycles = (trace.time - trace.time[0]) / per  # each frame's time in cycles
        fold_chords = [f.chords for f in folds]  # the null beats' refinement Jacobians
        record, made = calibrate_ranking(
            ranking, cand, law_specs, law_res, phase, phi_frames, bidx, complete, included,
            inc_theta, n_obs=n_obs, n_null=int(n_null), alpha=float(alpha), seed=int(seed),
            jobs=jobs, damping=damping, smoothing=smoothing, max_nfev=max_nfev,
            common={**common, "chords": fold_chords} if refine else common,
            base_rss=base_rss, rho=rho, budget=float(calibration_budget), say=say, cancel=cancel,
            cycles=cycles, span=(RANKING_SHARE, cal_end - (BOOT_SHARE if n_boot else 0.0)),
            stop_early=bool(stop_early))
        calib.update(record)
        calib["seconds"] = time.perf_counter() - t0
        timings["calibration"] = calib["seconds"]
        whole, clean_of, null_lam = made["whole"], made["clean"], made["null_lam"]
    # the stepwise test: each other significant effect, beyond the best one
    beyond: dict[str, Any] = {}
    if stepwise:
        t0 = time.perf_counter()
        left = float(calibration_budget) - float(calib.get("seconds", 0.0))
        ranking, beyond = _beyond_best(ranking, cand, told_apart, trace, options, say=say,
                                       at=shown[0] if not calibrate else cal_end - BOOT_SHARE,
                                       cancel=cancel, budget=left)
        if beyond:
            beyond["seconds"] = time.perf_counter() - t0
            timings["beyond_best"] = beyond["seconds"]
    if calibrate:
        if n_boot:
            t0 = time.perf_counter()
            ranking, calib["coefficients"] = _bootstrap_ranking(
                ranking, cand, {e.name: chosen[k][0] for k, e in enumerate(cand)}, phase,
                phi_frames, bidx, complete, included, inc_theta, damping=damping,
                sigma=float(calib["noise_rad"]), whole=whole, cycles=cycles,
                options=dict(smoothing=smoothing, max_nfev=max_nfev,
                             **({**common, "chords": fold_chords} if refine else common)),
                n_boot=int(n_boot), seed=int(seed), jobs=jobs, budget=float(calibration_budget),
                span=(cal_end - BOOT_SHARE, cal_end), say=say, cancel=cancel)
            timings["coefficient_bootstrap"] = time.perf_counter() - t0
        if detect:
            t0 = time.perf_counter()
            opts = dict(damping=damping, included=tuple(included), inc_theta=inc_theta,
                        smoothing=smoothing, max_nfev=max_nfev, **common)
            if refine:
                opts["chords"] = fold_chords
            laws_of = {e.name: chosen[k][0] for k, e in enumerate(cand)}
            floor = {e.name: float(np.sum(chosen[k][1].residual ** 2)) for k, e in enumerate(cand)}
            det, det_dist = _detectability(ranking, cand, laws_of, floor, folds[0], phase, phi_frames, bidx,
                                 complete, whole, clean_of, opts, calib, cycles, n_obs=n_obs,
                                 null_lam=null_lam, min_gain=min_gain,
                                 min_delta_ic=min_delta_ic, alpha=float(alpha), rho=rho,
                                 seed=int(seed), jobs=jobs, replicates=int(detect_replicates),
                                 budget=max(0.0, float(calibration_budget) - calib["seconds"]),
                                 say=say, cancel=cancel)
            # the null motions its simulated beats start from, and how far they are from the trace
            calib["detectability_null_law"] = {nm: laws_of[nm].label for nm in det}
            calib["detectability_null_distance_rad"] = det_dist
            ranking = [replace(sc, detectable_above=det[sc.effect].detectable_above,
                               detectability=det[sc.effect].sentence()) if sc.effect in det else sc
                       for sc in ranking]
            calib["detectability"] = {k: v.to_json() for k, v in det.items()}
            timings["detectability"] = time.perf_counter() - t0
    # confounding: what explains the held-out motion about as well as a significant
    # candidate (another significant effect, or more control) is listed beside it
    # every candidate a significant one is not told apart from is listed beside it, if it
    # is an explanation by the IC itself (ΔIC ≤ −min_delta_ic), whether or not it passed
    # the rest of the screen: an effect that misses the gain floor by a hair explains the
    # motion as well (a paper-law drag beat, refined: wall drag +26.4% significant, fluid
    # drag +24.3% not), and leaving it out made a confident wrong pick. An effect that
    # leaves the base law's error (no ΔIC gain), or needs a richer law for the same error
    # (on hidden_3, cubic stiffness with smooth M = 4 against the damping with M = 2), is
    # no rival. Between effects the listing goes both ways.
    confs: dict[str, list[str]] = {sc.effect: [] for sc in ranking}
    for sc in ranking:
        if not sc.significant:
            continue
        for o in ranking:
            rival = (o.significant or o.kind == "control"
                     or (o.delta_ic <= -min_delta_ic and o.n_params <= sc.n_params))
            if o.effect != sc.effect and rival and not told_apart(sc, o) and not told_apart(o, sc):
                if o.effect not in confs[sc.effect]:
                    confs[sc.effect].append(o.effect)
                if o.kind == "effect" and sc.kind == "effect" and sc.effect not in confs[o.effect]:
                    confs[o.effect].append(sc.effect)
    failed = {e.name: chosen[k][1].failed_runs for k, e in enumerate(cand)}
    out = []
    for sc in ranking:
        conf = tuple(confs[sc.effect])
        note = (FREE_LAW_NOTE.format(effect=sc.effect, law=sc.law)
                if sc.significant and sc.kind == "effect" and sc.law.startswith("free") else "")
        if at_zero.get(sc.effect):
            note = (f"{sc.effect}: no coefficients found that lower the held-out error, so they are "
                    "0 (the effect absent)")
        boot_msg = calib.get("coefficients", {}).get(sc.effect, {}).get("message")
        if boot_msg:  # why the ± is not, or not wholly, the bootstrap's
            note = "; ".join(x for x in (note, f"{sc.effect}: coefficient bootstrap: {boot_msg}") if x)
        sc = replace(sc, confounded_with=conf, coefficient_note=note)
        out.append(replace(sc, verdict=verdict_text(
            sc, min_delta_ic=min_delta_ic, min_gain=min_gain, alpha=float(alpha),
            calibrated=bool(calib["calibrated"]), failed_runs=failed.get(sc.effect, 0),
            at_zero=bool(at_zero.get(sc.effect)))))
    # best first: significant effects by their pair's IC (the criterion that chose each
    # pair, so a richer law counts against its effect), then the rest by the same
    ranking = sorted(out, key=lambda x: (not x.significant, x.kind == "control", x.delta_ic))

    # where it fails: the whole recording, the chosen law, by rod × phase bin
    t0 = time.perf_counter()
    force_map, angle_map, flags = where_it_fails(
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
    if beyond.get("problems"):
        problems.append(Problem("stepwise_failed", (
            f"{', '.join(beyond['not_judged'])} (significant alone) could not be judged beyond "
            f"{beyond['given'][-1]}, so not significant: the diagnosis with it in the model "
            "had " + "; ".join(f"{p['kind']}: {p['message']}" for p in beyond["problems"]))))
    far = {lab: d for lab, d in {**calib.get("detectability_null_distance_rad", {}),
                                 **calib.get("null_distance_rad", {})}.items()
           if d > NULL_DISTANCE_MAX * scale}
    for lab, dist in far.items():
        nulls = sorted(e for e, g in calib.get("null_law", {}).items() if g == lab)
        sims = sorted(e for e, g in calib.get("detectability_null_law", {}).items() if g == lab)
        uses = ([f"the null beats of {', '.join(nulls)}"] if nulls else []) + (
            [f"the beats detectability simulated for {', '.join(sims)}"] if sims else [])
        problems.append(Problem("null_model_unlike_data", (
            f"{lab} without the effect, run until periodic, lies {dist:.3g} rad RMS from the "
            f"trace, {dist / scale:.2f} × the beat's RMS motion (above {NULL_DISTANCE_MAX:g}): "
            f"{' and '.join(uses)} start from it, so their p-values and sizes rest on beats "
            "unlike the measured one")))
    if len(complete) < 2:
        problems.append(Problem("single_beat", (
            "one complete beat only: the folds are even and odd frames of the same beat, "
            "which cannot show beat-to-beat differences")))
    hist = ErrorHistory() if history is None else history
    diag = Diagnosis(
        ranking=ranking, law=spec.law,
        error_metric=ERROR_METRIC.format(cv=cv_text) + (
            REFINE_METRIC.format(k=refine, how=REFINE_HOW[refine_method]) if refine else ""),
        control={"label": spec.label, "law": spec.law, "size": spec.size,
                 "offset": spec.offset, "c_harmonics": spec.c_harmonics,
                 "functional": functional_for(spec, functional),
                 "n_params": spec.n_params(n_rods), "reason": reason},
        laws=scores, effects=tuple(e.name for e in included), coefficients=coefs_in,
        base_error=base_err, base_error_deg=float(np.rad2deg(np.sqrt(base_rss / n_obs))),
        n_params=int(p_base), phase_bins=np.linspace(0.0, 1.0, n_bins + 1),
        force_residual=force_map, angle_error=angle_map, flags=flags, history=hist,
        params={"n_rods": int(n_rods), "damping": float(damping), "control": control,
                "law_size": law_size, "law_c_harmonics": law_c_harmonics,
                "functional": functional, "refine": int(refine),
                "refine_method": refine_method,
                "min_delta_ic": float(min_delta_ic), "period": float(per), "time_unit": time_unit,
                "period_method": per_info.get("method"), "cv": cv_text,
                "n_observations": n_obs, "n_effective": float(n_eff), "residual_lag1": rho,
                "n_jobs": jobs, "source": trace.source},
        calibration=calib, beyond_best=beyond,
        problems=problems, timings=timings, _trace=trace, _options=options, _rerun=diagnose,
        _pair_laws={e.name: chosen[k][0] for k, e in enumerate(cand)},
    )
    hist.add(diag)
    say(1.0, "done")
    return diag


def _beyond_best(ranking: list[EffectScore], cand: list[Effect], told_apart, trace: Trace,
                 options: dict[str, Any], *, say, at: float, cancel,
                 budget: float | None = None) -> tuple[list[EffectScore], dict]:
    """The stepwise test: the other significant effects, judged with the best one in the model.

    The best is the significant effect with the lowest pair IC (the ranking's order). Those
    it is not told apart from, with a pair no richer than its own, are its rivals
    (``confounded_with``) and keep their verdict; the rest are candidates of a diagnosis
    with the best in the model, under the same options (the law chosen again, calibrated if
    this one is), and keep significance only if they earn it there. That diagnosis does the
    same with its own best, so the test is a forward selection. Only effects already
    significant alone are tested: a discovery must pass both tests, so the stepwise step
    adds no false discovery to the first.
    """
    sig = sorted((sc for sc in ranking if sc.kind == "effect" and sc.significant),
                 key=lambda s: s.delta_ic)
    if len(sig) < 2:
        return ranking, {}
    best = sig[0]
    # a rival that needs a richer law for about the same error is no alternative (item 6)
    rest = [sc for sc in sig[1:] if told_apart(best, sc) or sc.n_params > best.n_params]
    if not rest:
        return ranking, {}
    cand_of = {e.name: e for e in cand}
    names = [sc.effect for sc in rest]
    say(at, f"beyond {best.effect}: {', '.join(names)} with {best.effect} in the model")
    opts = {**options, "effects": (*options.get("effects", ()), cand_of[best.effect]),
            "candidates": [cand_of[n] for n in names], "detect": False, "n_boot": 0,
            "simulate_angles": False}
    if budget is not None:  # what the first calibration left of the budget (an effect whose
        opts["calibration_budget"] = max(budget, 1.0)  # null beats run out is not judged)
    cond = diagnose(trace, history=ErrorHistory(), cancel=cancel,
                    progress=lambda frac, text: say(at, f"beyond {best.effect}: {text}"), **opts)
    got = {sc.effect: sc for sc in cond.ranking if sc.kind == "effect"}
    # a rerun that failed (no law it could simulate, or one worse than the mean shape)
    # judges nothing: its "not significant" would say nothing about the effect
    fails = [p for p in cond.problems if p.kind in RERUN_FAILS]
    explained, not_judged = [], []
    out = []
    for sc in ranking:
        if sc.effect not in names:
            out.append(sc)
            continue
        c = got.get(sc.effect)
        rec = {"given": list(cond.effects), "judged": True}
        if c is not None:
            rec.update(law=c.law, coefficients=c.coefficients, gain=c.gain,
                       gain_same_law=c.gain_same_law, delta_ic=c.delta_ic,
                       p_adjusted=c.p_adjusted, significant=bool(c.significant), verdict=c.verdict)
        why = _why_not_judged(c, fails, best.effect)
        if why:  # a discovery must pass both tests: one not judged by the second is none
            not_judged.append(sc.effect)
            out.append(replace(sc, significant=False,
                               beyond={**rec, "judged": False, "why_not_judged": why}))
        elif c.significant:
            out.append(replace(sc, beyond=rec))
        else:
            explained.append(sc.effect)
            out.append(replace(sc, significant=False, beyond=rec,
                               explained_by=(best.effect, *c.explained_by)))
    nested = [p for p in cond.problems if p.kind == "stepwise_failed"]  # its own step's
    return out, {"given": list(cond.effects), "tested": names, "explained": explained,
                 "not_judged": not_judged, "problems": problems_json([*fails, *nested]),
                 "law": cond.control["label"]}


def _why_not_judged(c: EffectScore | None, fails: list[Problem], best: str) -> str:
    """Why the stepwise rerun could not judge an effect (its entry there ``c``); "" if it did."""
    if fails:
        return (f"the diagnosis with {best} in the model failed ("
                + "; ".join(p.message for p in fails) + ")")
    if c is None:
        return "the diagnosis with it in the model did not rank it"
    if not was_judged(c.p_method):  # its null beats ran out, or its null model failed
        return c.p_method
    if c.beyond and c.beyond.get("judged") is False:  # that diagnosis's own stepwise step
        return c.beyond["why_not_judged"]
    return ""


def verdict_text(sc: EffectScore, *, min_delta_ic: float, min_gain: float, alpha: float,
                 calibrated: bool, failed_runs: int = 0, at_zero: bool = False) -> str:
    """Why ``sc`` is significant or not, in one line: each test of the screen (and the
    calibration's p) against its threshold, so that a near miss (a strong ΔIC under the
    gain floor, say) reads as one and not as "no"."""
    if sc.kind == "control":
        said = ("the law used, which the criterion preferred" if sc.delta_ic >= 0 else
                "the law used (given, not chosen: this one has the lower IC)")
        return (f"more control, not an effect: ΔIC {signed(sc.delta_ic, '.1f')} against {said}; "
                "listed so that the effects can be compared with it")
    if at_zero:
        return ("not significant: no coefficients lower the held-out error, so they are 0 "
                "(the effect absent)")
    tests = screen_tests(delta_ic=sc.delta_ic, folds_improved=sc.folds_improved,
                         n_folds=sc.n_folds, gain_same_law=sc.gain_same_law,
                         failed_runs=failed_runs, min_delta_ic=min_delta_ic, min_gain=min_gain)
    passed = [text for ok, text in tests if ok and text]
    failed = [text for ok, text in tests if not ok]
    p_text = ""
    if sc.p_adjusted is not None:
        if not was_judged(sc.p_method):
            p_text = sc.p_method
        else:
            p_text = (f"Holm-adjusted p {sc.p_adjusted:.2g} "
                      f"{'<' if sc.p_adjusted < alpha else '≥'} alpha {alpha:g}")
    screen = "; ".join([*passed, p_text] if p_text else passed)  # what it passed alone
    alone = f"alone it {'was significant' if calibrated else 'passed the screen'} ({screen})"
    if sc.beyond and sc.beyond.get("judged") is False:  # the stepwise test could not judge it
        text = (f"not significant: not judged beyond {' and '.join(sc.beyond['given'])}: "
                f"{sc.beyond['why_not_judged']}; {alone}")
    elif sc.explained_by:  # significant alone, not beyond the better effects
        given = " and ".join(sc.explained_by)
        why = (sc.beyond or {}).get("verdict", "") or "not significant"
        text = (f"not significant beyond {given}: with {sc.explained_by[0]} in the model, "
                f"{why.removeprefix('not significant: ')}; {alone}")
    elif sc.significant:
        head = "significant: " if calibrated else "passes the screen (uncalibrated: no p-value): "
        text = head + screen
        if sc.beyond:
            co = ", ".join(f"{k}={v:.4g}" for k, v in sc.beyond.get("coefficients", {}).items())
            text += (f"; and beyond {' and '.join(sc.beyond['given'])}"
                     + (f" (then {co})" if co else "") + f": {sc.beyond['verdict']}")
    elif not failed and p_text:
        text = f"not significant: {p_text} (passed the screen: {'; '.join(passed)})"
    else:
        text = "not significant: " + "; ".join(failed)
        if passed:
            text += f" (passed: {'; '.join(passed)})"
    if sc.confounded_with:
        text += f"; not told apart from {', '.join(sc.confounded_with)}"
    return text


def _bootstrap_ranking(ranking: list[EffectScore], cand: list[Effect], law_of: dict[str, LawSpec],
                       phase, phi, bidx, complete, included, inc_theta, *, damping: float,
                       sigma: float, whole, cycles, options: dict[str, Any], n_boot: int, seed: int,
                       jobs: int, budget: float, span: tuple[float, float], say, cancel,
                       ) -> tuple[list[EffectScore], dict[str, Any]]:
    """Each significant effect's ± from a bootstrap of its θ search, and the JSON record."""
    cand_of = {e.name: e for e in cand}
    todo = [i for i, sc in enumerate(ranking) if sc.kind == "effect" and sc.significant
            and any(sc.coefficients.values())]
    record: dict[str, Any] = {}
    out = list(ranking)
    for j, i in enumerate(todo):
        sc, e = ranking[i], cand_of[ranking[i].effect]

        def tell(done: int, total: int, j=j, name=sc.effect) -> None:
            frac = span[0] + (span[1] - span[0]) * (j + done / max(total, 1)) / len(todo)
            say(frac, f"coefficient ± of {name}: replicate {done}/{total}")

        bt = bootstrap_coefficients(
            phase, phi, bidx, complete, law_of[sc.effect], e,
            np.array([sc.coefficients[c] for c in e.coefficients]), damping=damping, sigma=sigma,
            whole=whole, included=included, inc_theta=inc_theta, cycles=cycles, options=options,
            n_boot=n_boot, seed=seed + 17 * i, jobs=jobs, budget=budget, say=tell, cancel=cancel)
        record[sc.effect] = bt.to_json()
        if bt.ok:
            out[i] = replace(sc, uncertainty=dict(bt.se), uncertainty_method="bootstrap")
    return out, record


def _detectability(ranking, cand, laws, floor_rss, fold0, phase, phi, bidx, complete, whole, clean_of,
                   opts, calib, cycles, **kw) -> tuple[dict[str, Detectability], dict[str, float]]:
    """The detectability step, with each pair law's null motion (simulated here where the
    calibration did not need it); also each null motion's RMS distance from the trace."""
    clean0: dict[str, np.ndarray | None] = {}
    dist: dict[str, float] = {}
    failed: dict[str, str] = {}
    for sp in {sp.label: sp for sp in laws.values()}.values():
        if clean_of.get(sp.label) is not None:
            clean0[sp.label] = clean_of[sp.label]
            if sp.label in calib.get("null_distance_rad", {}):
                dist[sp.label] = float(calib["null_distance_rad"][sp.label])
            continue
        try:
            clean0[sp.label], dist[sp.label] = null_motion(
                phase, phi, sp, damping=opts["damping"], effects=opts["included"],
                theta=opts["inc_theta"] if len(opts["inc_theta"]) else None, smooth=whole,
                smoothing=opts["smoothing"], sigma=calib["noise_rad"], cycles=cycles,
                stiffness_max=opts["stiffness_max"], functional=opts["functional"])
        except (RuntimeError, CiliaSolverError, np.linalg.LinAlgError, ValueError) as exc:
            clean0[sp.label], failed[sp.label] = None, f"the null model failed: {exc}"[:200]
    alt = dict(phase=phase, phi=phi, beat=bidx, beats=complete, whole=whole, clean0=clean0,
               sigma=calib["noise_rad"], options=opts, cycles=cycles)
    out = detectability(ranking, cand, laws, fold0, alt, floor_rss=floor_rss, **kw)
    for e in cand:
        if e.name not in out:
            out[e.name] = Detectability(e.name, "failed", None, {}, (), (), 0, 0, laws[e.name].label,
                                        None, kw["alpha"], message=failed.get(laws[e.name].label, "not run"))
    return out, dist


def write_json(diag: Diagnosis, path: str) -> None:
    """Write ``diag.to_json()`` (for scripts; the CLI has its own writer)."""
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(diag.to_json(), fh, indent=2)


def effect_table() -> list[dict[str, Any]]:
    """Every registered effect with its explanation and coefficient bounds."""
    return [make_effect(name).describe() for name in sorted(EFFECTS)]


