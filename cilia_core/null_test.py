"""The calibration step of a diagnosis: p-values of the screened effects (docs/model.md §5.7)."""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any, Literal

import numpy as np

from ._workers import stream_tasks
from .calibrate import (
    ar1_inflation,
    beyond_reach,
    bootstrap_p_value,
    estimate_noise,
    holm_adjust,
    null_motion,
)
from .effects import Effect
from .errors import CiliaSolverError
from .scores import EffectScore, _f
from .smoothing import smooth_periodic
from .trajectory import LawSpec

#: how ``p_method`` ends when an effect was not really tested (its p is then set to 1), so
#: that a verdict can give that reason instead of the p
NOT_TESTABLE = "not testable"
NOT_JUDGED = "not judged significant"

#: the significant side of the sequential stop: at least this many null beats, none at or
#: above the observed Λ, a conservative tail p below alpha over the effects tried (Holm's
#: strictest bar), and at most this chance that any of the null beats not drawn would
#: reach Λ (docs/model.md §5, item 7, *Decision*)
STOP_MIN_REPLICATES = 50
STOP_RISK = 1e-3


def was_judged(p_method: str) -> bool:
    """Whether the calibration really tested the effect (its p is not the placeholder 1)."""
    return NOT_JUDGED not in p_method and NOT_TESTABLE not in p_method


def stop_rule(observed: float, null: list[float], *, n_null: int, alpha: float, n_tests: int,
              df: int, inflation: float) -> Literal["open", "done", "reached", "beyond"]:
    """Whether an effect needs more null beats, given its first ones in seed order.

    ``"done"``: all ``n_null`` are in. ``"reached"``: one did as well as ``observed`` (a
    failed one, nan or inf, counts so) and the empirical p, which more can only raise, is
    at ``alpha``. ``"beyond"``: at least ``STOP_MIN_REPLICATES``, none reached it, the
    conservative tail p times ``n_tests`` (Holm's strictest bar) is below ``alpha``, and
    the chance that any of the rest would reach it is at most ``STOP_RISK``
    (:func:`~cilia_core.calibrate.beyond_reach`). Otherwise ``"open"``.
    """
    x = np.asarray(null, dtype=float)
    n_ge = int(np.sum(~(x < observed)))
    if x.size >= n_null:
        return "done"
    if n_ge >= 1:
        return "reached" if (1 + n_ge) / (n_null + 1) >= alpha else "open"
    if x.size >= STOP_MIN_REPLICATES:
        p_c, risk = beyond_reach(observed, x, n_total=n_null, df=df, inflation=inflation)
        if p_c * n_tests < alpha and risk <= STOP_RISK:
            return "beyond"
    return "open"


def calibrate_ranking(ranking: list[EffectScore], cand: list[Effect], law_specs: list[LawSpec], law_res,
               phase, phi_frames, bidx, complete, included, inc_theta, *, n_obs: int, n_null: int,
               alpha: float, seed: int, jobs: int, damping: float, smoothing, max_nfev: int,
               common: dict, base_rss: float, rho: float, budget: float, say,
               cancel, cycles: np.ndarray | None = None,
               span: tuple[float, float] = (0.05, 0.98),
               stop_early: bool = True) -> tuple[dict[str, Any], dict[str, Any]]:
    """p-values of the screened effects by a parametric bootstrap; updates ``ranking`` in place.

    Returns the calibration's JSON-safe record and, for the detectability, what it made:
    the whole recording's spline (``whole``), each generator law's null motion (``clean``)
    and each screened effect's null Λ (``null_lam``). Progress is reported over ``span`` of
    the bar, by null beats settled (an effect settled early counts as all of its share).

    The null beats of an effect come from the closest law (lowest held-out error) among
    those that explain the motion at least as well as the (law, effect) pair, when there
    is one: then "more control, no effect" is an account of the data as good as the
    effect, and its null beats carry what the effect's simpler law misses, as the data
    do (measured on a 13-frame paper-law null: null beats of the effect's own smooth M=3
    lay 1.5° from the trace and gave gains of 0–1% where the trace showed 26%; those of
    free L=20, within the noise, gave 16–23%). When no law does as well as the pair, the
    null beats are the effect's own law without it. A candidate stops drawing replicates
    once its raw p can no longer fall below alpha (the Holm-adjusted p is never smaller),
    or once its Λ lies so far beyond its first null beats that the rest could not change
    the verdict (:func:`~cilia_core.calibrate.beyond_reach`; at least
    ``STOP_MIN_REPLICATES``, a risk of ``STOP_RISK``). ``stop_early=False`` draws all
    ``n_null`` for every screened effect (within the budget): the full run's p, slower.
    """
    lo_bar, hi_bar = span
    say(lo_bar, "the null model: simulating the fitted motion without each screened effect")
    # one spline of the whole recording serves the noise estimate and every null motion
    whole = smooth_periodic(phase, phi_frames, lam=smoothing)
    noise = estimate_noise(phase, phi_frames, smooth=whole)
    out: dict[str, Any] = {**noise.to_json(), "calibrated": True, "alpha": alpha, "n_null": n_null,
                           "stop_early": bool(stop_early)}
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
            clean[lab], dist = null_motion(phase, phi_frames, spec_of[lab], damping=damping, smooth=whole,
                                           effects=included, sigma=noise.noise_rad, cycles=cycles,
                                           theta=inc_theta if len(inc_theta) else None,
                                           smoothing=smoothing,
                                           stiffness_max=common["stiffness_max"],
                                           functional=common["functional"])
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

    # Null beats are drawn one at a time over all open effects, on one pool. An effect is
    # settled at the first replicate count k (counted in seed order, so the verdict does
    # not depend on which worker finished first) where all n_null are in, where a null
    # beat did as well and the empirical p, which more replicates can only raise, has
    # reached alpha (with none at or above, the tail beyond the replicates decides), or
    # where none did and even a conservative tail leaves the rest no real chance to.
    eff_idx = [i for i, sc in enumerate(ranking) if sc.kind == "effect"]  # Holm counts these
    inflation = ar1_inflation(rho)
    got: dict[int, dict[int, float]] = {i: {} for i in active}  # replicate b's Λ, as they end
    sent = dict.fromkeys(active, 0)
    seen = dict.fromkeys(active, 0)  # replicates 0…seen−1 are in and counted
    settled: dict[int, str] = {}  # how each settled effect stopped (stop_rule's state)
    turn = [0]
    t_start = time.perf_counter()

    def next_task():
        if time.perf_counter() - t_start >= budget:
            return None
        for _ in range(len(active)):
            i = active[turn[0] % len(active)]
            turn[0] += 1
            if i not in settled and sent[i] < n_null:
                b = sent[i]
                sent[i] += 1
                return ("null", (i, b), dict(
                    seed=seed * 1_000_003 + 7919 * i + b, law=gen_of[i],
                    spec=spec_of[ranking[i].law], effect=cand_of[ranking[i].effect]))
        return None

    def null_done(key, res):
        i, b = key
        if i in settled:
            return
        got[i][b] = res[0]
        while i not in settled and seen[i] in got[i]:
            seen[i] += 1
            state = stop_rule(lam_obs[i], [got[i][b] for b in range(seen[i])], n_null=n_null,
                              alpha=alpha, n_tests=len(eff_idx),
                              df=cand_of[ranking[i].effect].n_coef, inflation=inflation)
            if state == "done" or (stop_early and state != "open"):
                settled[i] = state
        frac = sum(n_null if j in settled else len(got[j]) for j in got) / max(1, n_null * len(got))
        say(lo_bar + (hi_bar - lo_bar) * frac, f"null beat {len(got[i])}/{n_null} for {ranking[i].effect}")

    stream_tasks(next_task, None, n_jobs=jobs, on_done=null_done, cancel=cancel, payload=payload)
    for i in got:
        null_lam[i] = [got[i][b] for b in range(seen[i])]
    active = [i for i in active if i not in settled]
    pvals: list[float | None] = []
    how: dict[int, str] = {}
    for i in eff_idx:
        if i not in screened:
            pvals.append(None)
        elif clean[gen_of[i]] is None:
            pvals.append(1.0)
            how[i] = f"the null model could not be simulated: {NOT_TESTABLE}"
        else:
            x = null_lam[i]
            pv, how[i] = bootstrap_p_value(
                lam_obs[i], [v if np.isfinite(v) else np.inf for v in x],
                df=cand_of[ranking[i].effect].n_coef, inflation=inflation)
            if i in active:  # the budget ran out before its replicates were all drawn
                pv = 1.0
                how[i] = (f"calibration incomplete: {len(x)} of {n_null} null beats within the "
                          f"{budget:g} s budget, so {NOT_JUDGED}")
            elif settled[i] == "beyond":
                how[i] += (f" (stopped after {len(x)} of {n_null}: the rest could not reach Λ, "
                           f"risk ≤ {STOP_RISK:g})")
            elif settled[i] == "reached":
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
    made = {"whole": whole, "clean": clean,
            "null_lam": {ranking[i].effect: list(null_lam[i]) for i in screened}}
    return out, made
