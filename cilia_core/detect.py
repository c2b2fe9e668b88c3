"""Detectability: the smallest effect this diagnosis finds in this trace, by simulation.

"Not significant" says little on its own: there may be no drag, or this diagnosis could
never find drag of a plausible size in this trace (docs/model.md, "Detectability"). It is
the limit of the diagnosis's own test, not of the data: the Cramér–Rao bound of a fit of
the whole model can lie far below it (README, matrix section). For each candidate effect:

1. **Direction.** Its coefficients grow together along a reference mix θ_ref: fluid and
   wall drag keep ξ_n = 2ξ_t (slender-body theory); each coefficient starts at its search
   scale, the value whose force is 10% of the active force. The answer is the multiple
   s·θ_ref that the diagnosis finds with 80% power.
2. **Alternative beats.** The trace's fitted control (the null model's) driving the chain
   with the effect at s·θ_ref acting: the motor as measured, in a medium with the effect.
   Run until periodic, sampled at the trace's own frame phases, plus fresh noise of the
   trace's σ̂ (:func:`cilia_core.calibrate.alternative_scores`).
3. **A first guess without noise.** The extra held-out error m(s) the law alone leaves on
   the noise-free beat, at s = 1 and 8 (a power law between them), against what the
   screen needs given the held-out error R₀ the law with the effect leaves on the trace: a gain g needs
   m ≥ R₀ (1/(1 − g)² − 1), and the ΔIC needs n·log(1 + m/R₀) ≥ ΔIC_min + k·log n.
4. **Power by simulation.** At three multiples of the guess, the same noise draws (common
   random numbers) are scored exactly as the trace is: the screen (ΔIC, every fold, the
   gain floor) and the calibrated test (p against null beats of the model without the
   effect, times the number of effects tried, Holm's first step, below alpha). Power is the
   fraction found, made monotone in s; the 80% point is interpolated in log s. Where every
   or no multiple reaches it, the range is extended (up to two more rounds).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ._workers import map_tasks
from .calibrate import ReplicateScore, ar1_inflation, bootstrap_p_value
from .effects import Effect
from .scores import EffectScore, screen_tests
from .trajectory import Fold, LawSpec, coefficient_scale

POWER = 0.8
DEFAULT_REPLICATES = 8  # noise draws per multiple
NULL_REPLICATES = 19  # null beats per effect for the test's threshold, when the calibration has none
SPREAD = (0.6, 1.0, 1.6)  # multiples of the guess in the first round
GUESS_AT = (1.0, 8.0)  # noise-free misfits at these multiples of θ_ref
MAX_ROUNDS = 4
#: coefficient mixes that grow together; any other coefficient grows alone, at its search scale
DIRECTIONS: dict[str, dict[str, float]] = {"fluid_drag": {"xi_t": 1.0, "xi_n": 2.0},
                                           "wall_drag": {"xi_t": 1.0, "xi_n": 2.0}}
Status = Literal["estimated", "below_range", "above_range", "failed", "incomplete"]


@dataclass(frozen=True)
class Detectability:
    """The size of an effect this trace would find with ``power``, by simulation."""

    effect: str
    status: Status
    detectable_above: dict[str, float] | None  # per coefficient; None when not estimated
    reference: dict[str, float]  # θ_ref: the coefficient mix scaled
    scales: tuple[float, ...]  # multiples of θ_ref simulated
    found: tuple[int, ...]  # draws found at each multiple
    replicates: int  # draws per multiple
    null_replicates: int  # null beats behind the test's threshold
    law: str
    guess: float | None  # the noise-free first guess (multiple of θ_ref)
    alpha: float
    power: float = POWER
    message: str = ""

    def sentence(self) -> str:
        """What this diagnosis could and could not have found in this trace, in words."""
        name = self.effect.replace("_", " ")
        size = ", ".join(f"{k} ≈ {v:.3g}" for k, v in (self.detectable_above or {}).items())
        if self.status == "estimated":
            return (f"{name} below {size} is not found by this diagnosis in this trace "
                    f"({self.power:.0%} power at alpha {self.alpha:g}; the limit of its test, "
                    "the data may hold more)")
        if self.status == "below_range":
            return (f"{name} is found even at {size}, the smallest size simulated: the limit lies "
                    "lower")
        if self.status == "above_range":
            top = max(self.scales) if self.scales else 0.0
            big = ", ".join(f"{k} ≈ {top * v:.3g}" for k, v in self.reference.items())
            return (f"{name} is not found by this diagnosis in this trace even at {big}, the largest "
                    "size simulated")
        return f"{name}: detectability not estimated ({self.message})"

    def to_json(self) -> dict[str, Any]:
        return {"effect": self.effect, "status": self.status,
                "detectable_above": self.detectable_above, "reference": self.reference,
                "scales": list(self.scales), "found": list(self.found),
                "replicates": self.replicates, "null_replicates": self.null_replicates,
                "law": self.law, "guess": self.guess, "alpha": self.alpha, "power": self.power,
                "sentence": self.sentence(), "message": self.message}


def reference_theta(fold: Fold, spec: LawSpec, effect: Effect) -> np.ndarray:
    """θ_ref: the effect's mix (:data:`DIRECTIONS`), sized by its coefficients' search scales."""
    scale = coefficient_scale([fold], spec, effect)
    mix = DIRECTIONS.get(effect.name, {})
    d = np.array([mix.get(c, 1.0) for c in effect.coefficients], dtype=float)
    if d.size > 1 and mix:
        return d * float(np.exp(np.mean(np.log(scale / d))))
    return scale * np.where(d > 0, 1.0, -1.0)


def power_crossing(scales: Sequence[float], found: Sequence[int], n: int, *,
                   power: float = POWER) -> tuple[float, Status]:
    """The multiple at which the fraction found reaches ``power``, interpolated in log s.

    The fractions are made monotone (a larger effect is never harder to find; what says
    otherwise is noise). Where the smallest multiple already reaches ``power`` it is
    returned with "below_range"; where none does, the largest with "above_range".
    """
    s = np.asarray(scales, dtype=float)
    order = np.argsort(s)
    s, p = s[order], np.maximum.accumulate(np.asarray(found, dtype=float)[order] / n)
    if p[0] >= power:
        return float(s[0]), "below_range"
    if p[-1] < power:
        return float(s[-1]), "above_range"
    j = int(np.argmax(p >= power))
    frac = (power - p[j - 1]) / (p[j] - p[j - 1])
    return float(np.exp(np.log(s[j - 1]) + frac * (np.log(s[j]) - np.log(s[j - 1])))), "estimated"


def next_scales(scales: Sequence[float], found: Sequence[int], n: int, *,
                power: float = POWER, resolution: float = 1.35) -> list[float]:
    """Where to simulate next: beyond the range when it does not hold the crossing, else the
    geometric midpoint of the two multiples that bracket it while they are more than
    ``resolution`` apart; [] when the crossing is resolved."""
    s80, status = power_crossing(scales, found, n, power=power)
    s = sorted(scales)
    if status == "below_range":
        return [s[0] / 4, s[0] / 2]
    if status == "above_range":
        return [s[-1] * 2, s[-1] * 4]
    hi = min(x for x in s if x >= s80)
    lo = max((x for x in s if x < hi), default=hi)
    return [float(np.sqrt(lo * hi))] if hi / lo > resolution else []


def is_found(rep: ReplicateScore | None, null: Sequence[float], *, n_coef: int, min_gain: float,
             min_delta_ic: float, alpha: float, n_tests: int, inflation: float) -> bool:
    """Whether the diagnosis would call the effect significant on this draw."""
    if rep is None or not np.isfinite(rep.lam):
        return False
    d_ic = -rep.lam + n_coef * np.log(rep.n_obs)  # same law: ΔIC = −Λ + k·log n
    if not all(ok for ok, _ in screen_tests(
            delta_ic=d_ic, folds_improved=rep.folds_improved, n_folds=rep.n_folds,
            gain_same_law=rep.gain, failed_runs=0, min_delta_ic=min_delta_ic, min_gain=min_gain)):
        return False
    p, _ = bootstrap_p_value(rep.lam, null, df=n_coef, inflation=inflation)
    return bool(np.isfinite(p) and min(1.0, n_tests * p) < alpha)


def first_guess(m0: float | None, misfits: dict[float, float | None], *, base_rss: float,
                n_obs: int, n_coef: int, min_gain: float, min_delta_ic: float) -> float | None:
    """The multiple of θ_ref whose noise-free extra misfit reaches what the screen needs."""
    if m0 is None:
        return None
    need = base_rss * max(1.0 / (1.0 - min_gain) ** 2 - 1.0,
                          float(np.expm1((min_delta_ic + n_coef * np.log(n_obs)) / n_obs)))
    pts = sorted((s, m - m0) for s, m in misfits.items() if m is not None and m - m0 > 0)
    if not pts:
        return None
    if len(pts) == 1:
        s1, m1 = pts[0]
        return float(s1 * np.sqrt(need / m1))  # the small-effect law: misfit ∝ s²
    (s1, m1), (s2, m2) = pts[0], pts[-1]
    expo = float(np.clip(np.log(m2 / m1) / np.log(s2 / s1), 0.5, 4.0))
    ref_s, ref_m = (s1, m1) if need <= np.sqrt(m1 * m2) else (s2, m2)
    return float(ref_s * (need / ref_m) ** (1.0 / expo))


def detectability(
    ranking: list[EffectScore], cand: list[Effect], laws: dict[str, LawSpec], fold0: Fold,
    alt: dict[str, Any], *, floor_rss: dict[str, float], n_obs: int,
    null_lam: dict[str, list[float]], min_gain: float,
    min_delta_ic: float, alpha: float, rho: float, seed: int, jobs: int,
    replicates: int = DEFAULT_REPLICATES, budget: float = np.inf,
    say: Callable[[float, str], None] = lambda f, t: None, cancel=None,
) -> dict[str, Detectability]:
    """:class:`Detectability` of every candidate effect, under the law it was scored with.

    ``laws`` maps each effect to that law (the diagnosis' pair law); ``floor_rss`` holds,
    per effect, the held-out RSS that the law with the effect leaves on the trace (R₀, the
    noise and method floor: the law alone would also carry an effect that is there). ``alt`` is the payload of
    :func:`cilia_core.calibrate.alternative_scores` (the trace's phases, angles, beats,
    whole-recording spline, σ̂, scoring options, and ``clean0``: each law's null motion);
    ``null_lam`` holds the calibration's null Λ per effect, reused where there are enough.
    """
    t_start = time.perf_counter()
    n_tests = sum(1 for sc in ranking if sc.kind == "effect")
    inflation = ar1_inflation(rho)
    eff = {e.name: e for e in cand}
    names = [sc.effect for sc in ranking if sc.kind == "effect" and sc.effect in eff
             and laws.get(sc.effect) is not None and alt["clean0"].get(laws[sc.effect].label) is not None]
    ref = {nm: reference_theta(fold0, laws[nm], eff[nm]) for nm in names}
    payload = {"alt": alt, "null": {"clean": alt["clean0"], "sigma": alt["sigma"],
                                    "phase": alt["phase"], "beat": alt["beat"],
                                    "beats": alt["beats"], "options": alt["options"]}}
    nulls = {nm: list(null_lam.get(nm, [])) for nm in names}
    # round 0: noise-free misfits (θ = 0 once per law, on its null motion; then GUESS_AT per
    # effect) and null beats
    misfit: dict[tuple[str, float], float | None] = {}
    tasks: list[tuple] = []
    for lab in sorted({laws[nm].label for nm in names}):
        nm = next(x for x in names if laws[x].label == lab)
        tasks.append(("alt", ("m", lab, 0.0), dict(spec=laws[nm], effect=eff[nm],
                                                   theta=np.zeros(eff[nm].n_coef), misfit=True)))
    for i, nm in enumerate(names):
        sp = laws[nm]
        tasks += [("alt", ("m", nm, s), dict(spec=sp, effect=eff[nm], theta=s * ref[nm], misfit=True))
                  for s in GUESS_AT]
        if len(nulls[nm]) < NULL_REPLICATES:
            tasks += [("null", ("n", nm, b), dict(seed=seed * 1_000_003 + 611_953 + 7919 * i + b,
                                                  law=sp.label, spec=sp, effect=eff[nm]))
                      for b in range(NULL_REPLICATES - len(nulls[nm]))]
    n_done = [0]
    total = [max(1, len(tasks))]
    why: dict[str, str] = {}

    def done(key, res):
        n_done[0] += 1
        say(min(0.99, 0.9 + 0.09 * n_done[0] / total[0]), f"detectability: {key[1] or 'null model'}")
        if isinstance(res, str):  # the model with the effect gave no beat: say why
            why[key[1]] = res
            res = None
        if key[0] == "m":
            misfit[key[1], key[2]] = res
        elif key[0] == "n":
            nulls[key[1]].append(res[0] if np.isfinite(res[0]) else np.inf)
        else:
            draws[key[1]][key[2]] = res

    draws: dict[str, dict[float, list | None]] = {nm: {} for nm in names}
    map_tasks(tasks, None, n_jobs=jobs, on_done=done, cancel=cancel, payload=payload)
    guess = {nm: first_guess(misfit.get((laws[nm].label, 0.0)), {s: misfit.get((nm, s)) for s in GUESS_AT},
                             base_rss=floor_rss[nm],
                             n_obs=n_obs, n_coef=eff[nm].n_coef, min_gain=min_gain,
                             min_delta_ic=min_delta_ic) for nm in names}
    todo = {nm: [g * f for f in SPREAD] if g is not None else [GUESS_AT[-1] * f for f in (1, 4, 16)]
            for nm, g in guess.items()}
    seeds = {nm: [seed * 1_000_003 + 104_729 * (i + 1) + r for r in range(replicates)]
             for i, nm in enumerate(names)}
    result: dict[str, tuple[float, Status]] = {}
    counts: dict[str, tuple[list[float], list[int]]] = {}

    def tally(nm: str) -> tuple[list[float], list[int]]:
        sc = sorted(s for s, v in draws[nm].items() if v is not None)
        return sc, [sum(is_found(r, nulls[nm], n_coef=eff[nm].n_coef, min_gain=min_gain,
                                 min_delta_ic=min_delta_ic, alpha=alpha, n_tests=n_tests,
                                 inflation=inflation) for r in draws[nm][s]) for s in sc]

    for _ in range(MAX_ROUNDS):
        todo = {nm: s for nm, s in todo.items() if s}
        if not todo or time.perf_counter() - t_start > budget:
            break
        tasks = [("alt", ("d", nm, float(s)), dict(spec=laws[nm], effect=eff[nm], theta=s * ref[nm],
                                                   seeds=seeds[nm]))
                 for nm, ss in todo.items() for s in ss]
        n_done[0], total[0] = 0, len(tasks)
        map_tasks(tasks, None, n_jobs=jobs, on_done=done, cancel=cancel, payload=payload)
        nxt: dict[str, list[float]] = {}
        for nm in todo:
            counts[nm] = sc, k = tally(nm)
            if not sc:
                result[nm] = (float("nan"), "failed")
                continue
            result[nm] = power_crossing(sc, k, replicates)
            nxt[nm] = next_scales(sc, k, replicates)
        todo = nxt
    out: dict[str, Detectability] = {}
    for nm in names:
        e = eff[nm]
        sc, k = counts.get(nm, ([], []))
        s80, status = result.get(nm, (float("nan"), "incomplete"))
        msg = {"incomplete": "the time budget ran out first",
               "failed": "the fitted model with this effect gave no beat at any size tried"
                         + (f" ({why[nm]})" if nm in why else "")}.get(status, "")
        above = ({c: float(s80 * v) for c, v in zip(e.coefficients, ref[nm], strict=True)}
                 if status in ("estimated", "below_range") else None)
        out[nm] = Detectability(
            effect=nm, status=status, detectable_above=above,
            reference={c: float(v) for c, v in zip(e.coefficients, ref[nm], strict=True)},
            scales=tuple(float(s) for s in sc), found=tuple(int(x) for x in k), replicates=replicates,
            null_replicates=len(nulls[nm]), law=laws[nm].label, guess=guess[nm], alpha=alpha,
            message=msg)
    return out
