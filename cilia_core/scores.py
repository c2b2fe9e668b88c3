"""The diagnosis' result types: scored candidates and laws, flags, and the error history."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from .effects import Effect
from .problems import Problem
from .trace import Trace
from .trajectory import LawSpec


@dataclass(frozen=True)
class EffectScore:
    """One candidate explanation (an effect, or a richer control law) scored against the base."""

    effect: str
    error_before: float
    error_after: float
    coefficients: dict[str, float]
    uncertainty: dict[str, float]  # standard error of each coefficient, by uncertainty_method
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
    detectable_above: dict[str, float] | None = None  # 80%-power size (calibrated runs)
    detectability: str = ""  # the same, in words
    coefficient_note: str = ""  # why the coefficients may be off by more than their ±
    #: why it is significant or not, naming each test it passed or failed against its threshold
    verdict: str = ""
    #: "gauss-newton": the θ search's, white noise at a fixed control (understates θ's
    #: spread); "bootstrap": refitted on noise draws of the fitted model (calibrated runs)
    uncertainty_method: Literal["gauss-newton", "bootstrap"] = "gauss-newton"
    #: significant alone but not once these better-ranked effects are in the model (the
    #: stepwise test, docs/model.md §5 item 10); empty otherwise
    explained_by: tuple[str, ...] = ()
    #: that test's record, for an effect tested beyond the best: ``given`` (the effects put
    #: in the model first), ``law``, ``coefficients``, ``gain``, ``gain_same_law``, ``delta_ic``,
    #: ``p_adjusted``, ``significant`` and ``verdict``, as the diagnosis with them in said;
    #: ``judged`` false (and ``why_not_judged``) when that diagnosis could not judge it
    beyond: dict[str, Any] | None = None

    def step_note(self) -> str:
        """What the stepwise test made of it, in a few words ("" when it did not judge it)."""
        if self.explained_by:
            return f"explained by {', '.join(self.explained_by)}"
        if self.beyond and self.beyond.get("judged") is False:
            return f"not judged beyond {' and '.join(self.beyond['given'])}"
        return ""

    def coefficient_text(self) -> str:
        """``name=value±error, …``, without the ± where there is none (θ = 0 kept)."""
        return ", ".join(_with_error(k, v, self.uncertainty.get(k, np.nan))
                         for k, v in self.coefficients.items())

    def to_json(self) -> dict[str, Any]:
        return {
            "effect": self.effect, "kind": self.kind, "error_before": _f(self.error_before),
            "error_after": _f(self.error_after), "gain": _f(self.gain),
            "coefficients": {k: _f(v) for k, v in self.coefficients.items()},
            "uncertainty": {k: _f(v) for k, v in self.uncertainty.items()},
            "uncertainty_method": self.uncertainty_method,
            "significant": bool(self.significant), "confounded_with": list(self.confounded_with),
            "delta_ic": _f(self.delta_ic), "n_params": int(self.n_params), "law": self.law,
            "gain_same_law": _f(self.gain_same_law),
            "folds_improved": int(self.folds_improved), "n_folds": int(self.n_folds),
            "screened": bool(self.screened), "p_value": self.p_value, "p_adjusted": self.p_adjusted,
            "p_method": self.p_method,
            "detectable_above": self.detectable_above, "detectability": self.detectability,
            "coefficient_note": self.coefficient_note, "verdict": self.verdict,
            "explained_by": list(self.explained_by), "beyond": self.beyond,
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
    c_harmonics: int = 0  # a smooth law's c(t) harmonics (0: constant stiffness)
    functional: str = "weak"  # what it was identified with ("weak" or "strong")

    def to_json(self) -> dict[str, Any]:
        return {"label": self.label, "law": self.law, "size": self.size,
                "c_harmonics": self.c_harmonics, "functional": self.functional,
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
    #: the stepwise test (docs/model.md §5 item 10): ``given``, ``tested``, ``law``,
    #: ``explained``, ``not_judged``, ``problems`` (the rerun's failures) and ``seconds``;
    #: empty when no second effect needed it
    beyond_best: dict[str, Any] = field(default_factory=dict)
    problems: list[Problem] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    _trace: Trace | None = field(default=None, repr=False)
    _options: dict[str, Any] = field(default_factory=dict, repr=False)
    _pair_laws: dict[str, LawSpec] = field(default_factory=dict, repr=False)
    _rerun: Callable[..., Diagnosis] | None = field(default=None, repr=False)  # diagnose itself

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
        if self._trace is None or self._rerun is None:
            raise ValueError("this diagnosis has no trace attached")
        opts = dict(self._options)
        opts["effects"] = tuple(self._options.get("effects", ())) + (effect,)
        name = effect if isinstance(effect, str) else effect.name
        spec = self._pair_laws.get(name)
        if spec is not None:  # the law this effect was scored with
            opts["control"], opts["law_size"], opts["law_offset"] = spec.law, spec.size, spec.offset
            opts["law_c_harmonics"] = spec.c_harmonics
        return self._rerun(self._trace, history=self.history, progress=progress, cancel=cancel, **opts)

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
            "beyond_best": self.beyond_best,
            "noise_rad": self.calibration.get("noise_rad"),
        }

    def calibration_text(self) -> str:
        """One line: how the verdicts were reached."""
        c = self.calibration
        if not c.get("calibrated"):
            return ("verdicts: UNCALIBRATED (screen only: ΔIC, every fold, gain floor; run without "
                    "--fast for p-values)")
        up_to = "up to " if c.get("stop_early", True) else ""
        return (f"verdicts: calibrated, {up_to}{c['n_null']} null beats per screened effect "
                f"({c.get('replicates_run', 0)} run), "
                f"{c['correction']}, alpha {c['alpha']:g}; noise σ̂ = {c['noise_deg']:.3g}°")

    def uncertainty_text(self) -> str:
        """One line: what the coefficients' ± is (docs/model.md, "Coefficient uncertainty");
        empty when no candidate has coefficients."""
        if not any(s.coefficients for s in self.ranking):
            return ""
        if any(s.uncertainty_method == "bootstrap" for s in self.ranking):
            return ("coefficient ±: parametric bootstrap of the θ search for the significant effects "
                    "(the fitted model's beat, fresh noise, θ refitted); the other ± are the search's "
                    "Gauss–Newton errors, which understate θ's spread")
        return ("coefficient ±: the θ search's Gauss–Newton error (white noise, control held fixed), "
                "which understated θ's spread over noise draws 3–18× in the benchmarks at 100 frames per "
                "beat; a calibrated run "
                "bootstraps the significant effects' ±")

    def summary(self) -> str:
        """Plain-text table of the ranking, as the CLI prints it."""
        lines = [f"control law: {self.control['label']} ({self.control['reason']})",
                 f"model: {self.model_label}   held-out error {self.base_error:.4g} "
                 f"({self.base_error_deg:.3g}°)",
                 self.calibration_text(),
                 f"{'candidate':26s} {'before':>8s} {'after':>8s} {'gain':>7s} {'ΔIC':>8s} "
                 f"{'p':>8s}  sig  {'with law':16s} coefficients"]
        for s in self.ranking:
            co = s.coefficient_text()
            name = s.effect if s.kind == "effect" else f"[control] {s.effect}"
            sig = "yes" if s.significant else " no"
            extra = f"  (confounded with {', '.join(s.confounded_with)})" if s.confounded_with else ""
            if note := s.step_note():
                extra += f"  ({note})"
            pv = "–" if s.p_value is None else f"{s.p_value:.2g}"
            lines.append(f"{name:26s} {s.error_before:8.4g} {s.error_after:8.4g} {s.gain:+7.1%} "
                         f"{s.delta_ic:8.1f} {pv:>8s}  {sig}  {s.law:16s} {co}{extra}")
        words = [s.detectability for s in self.ranking if s.kind == "effect" and s.detectability]
        sig = any(s.significant for s in self.ranking if s.kind == "effect")
        if words:
            lines.append("what this diagnosis can find in this trace"
                         + ("" if sig else " (nothing is significant)") + ":")
            lines += [f"  - {w}" for w in words]
        elif not sig and self.calibration.get("calibrated"):
            lines.append("nothing is significant; run with --detectability to learn how large each effect "
                         "would have to be for this diagnosis to find it in this trace")
        why = [f"  - {s.effect}: {s.verdict}" for s in self.ranking if s.kind == "effect" and s.verdict]
        if why:
            lines += ["why:", *why]
        notes = [s.coefficient_note for s in self.ranking if s.coefficient_note]
        if said := self.uncertainty_text():
            lines.append(said)
        if notes:
            lines.append("coefficients:")
            lines += [f"  - {n}" for n in notes]
        if self.problems:
            lines.append("problems:")
            lines += [f"  - {p.kind}: {p.message}" for p in self.problems]
        return "\n".join(lines)


def screen_tests(*, delta_ic: float, folds_improved: int, n_folds: int, gain_same_law: float,
                 failed_runs: int, min_delta_ic: float, min_gain: float) -> list[tuple[bool, str]]:
    """The screen (docs/model.md §5 item 5) as (passed, words) per test: an effect passes it
    when every test does. Both the significance flag and its verdict read this one list.
    The words of a passed "no run failed" are empty: a verdict does not list it."""
    low = delta_ic <= -min_delta_ic
    every = folds_improved == n_folds
    high = gain_same_law >= min_gain
    return [
        (low, f"ΔIC {signed(delta_ic, '.1f')} {'≤' if low else '>'} −{min_delta_ic:g}"),
        (every, f"lower error in {folds_improved} of {n_folds} held-out folds"
                + ("" if every else " (all are needed)")),
        (high, f"gain {signed(gain_same_law, '.1%')} over its law without it, "
               + (f"≥ the {min_gain:.0%} floor" if high else f"under the {min_gain:.0%} floor")),
        (failed_runs == 0, f"{failed_runs} forward run(s) failed" if failed_runs else ""),
    ]


def signed(x: float, fmt: str) -> str:
    """``x`` with its sign, the minus typeset as in the docs (−10, not -10)."""
    return format(x, "+" + fmt).replace("-", "−")


def _with_error(name: str, value: float, error: float) -> str:
    """``name=value±error``; without the ± where there is no error (θ = 0 kept)."""
    return f"{name}={value:.4g}" + (f"±{error:.2g}" if np.isfinite(error) else "")


def _f(x: float | None) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if np.isfinite(x) else None
