"""Missing physics: where the model fails, which effect is missing, and the error as effects are added.

MODEL.md §6: free equilibria absorb almost any missing force, so the ranking here rests
on evidence the control cannot absorb:

- a **parsimonious law** (``smooth``: constant c_i, ψ⁰_i(t) with M harmonics), so a missing
  effect is left in the residual instead of being hidden in c(t) and ψ⁰(t);
- a **held-out** error: each recorded beat is smoothed on its own, the model is fitted to
  the other beats and predicts the force of the one left out (leave-one-beat-out; with a
  single beat, contiguous phase blocks are held out). Extra parameters that fit noise
  make the prediction worse, so the criterion does not reward them;
- the residual is compared in harmonics ≤ K of the beat (K = 2M by default). The smooth
  law absorbs every effect's harmonics ≤ M, so the evidence is in harmonics M+1…K, where
  the derivative noise of the spline is still small.

An effect is *significant* when adding it lowers the held-out error by at least
``min_gain`` and in every held-out beat.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .chain import resample_chain, to_relative
from .effects import EFFECTS, Effect, extras_for, feature_stack, make_effect, make_effects
from .errors import CiliaInputError
from .forward import simulate
from .identify import identify_free, psi0_bounds
from .inverse import inverse_dynamics
from .laws import (
    LAWS,
    ControlLaw,
    LawFit,
    band_limit,
    default_band,
    harmonic_basis,
    identify_law,
    positional_target,
)
from .pipeline import check_params, phase_grid, resolve_period
from .smoothing import fold_phase, smooth_periodic
from .trace import Trace

ERROR_METRIC = (
    "held-out RMS force residual (harmonics ≤ {band} of the beat), relative to the RMS "
    "active force Q^rel + bψ̇; {cv}"
)


# ------------------------------------------------------------------ results
@dataclass(frozen=True)
class EffectScore:
    """One candidate effect added alone to the model and refitted."""

    effect: str
    error_before: float
    error_after: float
    coefficients: dict[str, float]
    uncertainty: dict[str, float]  # jackknife standard error over the held-out folds
    significant: bool
    gain: float = 0.0  # 1 − after/before
    folds_improved: int = 0
    n_folds: int = 0
    explanation: str = ""

    def to_json(self) -> dict[str, Any]:
        return {
            "effect": self.effect, "error_before": _f(self.error_before),
            "error_after": _f(self.error_after), "gain": _f(self.gain),
            "coefficients": {k: _f(v) for k, v in self.coefficients.items()},
            "uncertainty": {k: _f(v) for k, v in self.uncertainty.items()},
            "significant": bool(self.significant), "folds_improved": int(self.folds_improved),
            "n_folds": int(self.n_folds), "explanation": self.explanation,
        }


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
    """The base model's failure and the candidate effects ranked best first."""

    ranking: list[EffectScore]
    error_metric: str
    law: str
    effects: tuple[str, ...]  # already in the model
    coefficients: dict[str, dict[str, float]]  # of the included effects (all beats)
    base_error: float  # held-out error of the model as it stands
    n_params: int
    phase_bins: np.ndarray  # (B+1,) bin edges in phase
    force_residual: np.ndarray  # (B, N) RMS force residual / RMS active force, by phase bin
    angle_error: np.ndarray | None  # (B, N) RMS forward-simulation angle error (deg)
    flags: list[ImplausibleFlag]
    history: ErrorHistory
    params: dict[str, Any]
    _trace: Trace | None = field(default=None, repr=False)
    _options: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def model_label(self) -> str:
        return f"{self.law} + {','.join(self.effects) or 'none'}"

    @property
    def best(self) -> EffectScore | None:
        """The top-ranked effect if it is significant."""
        return self.ranking[0] if self.ranking and self.ranking[0].significant else None

    def add(self, effect: str | Effect) -> Diagnosis:
        """Add an effect to the model, refit, re-rank the rest; the history grows by one."""
        if self._trace is None:
            raise ValueError("this diagnosis has no trace attached")
        opts = dict(self._options)
        opts["effects"] = tuple(self._options.get("effects", ())) + (effect,)
        return diagnose(self._trace, history=self.history, **opts)

    def flags_by_kind(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for f in self.flags:
            out[f.kind] = out.get(f.kind, 0) + 1
        return out

    def to_json(self) -> dict[str, Any]:
        def arr(x):
            return None if x is None else np.where(np.isfinite(x), x, None).tolist()

        return {
            "ranking": [s.to_json() for s in self.ranking],
            "error_metric": self.error_metric,
            "law": self.law,
            "effects": list(self.effects),
            "coefficients": self.coefficients,
            "base_error": _f(self.base_error),
            "n_params": self.n_params,
            "best": self.best.effect if self.best else None,
            "phase_bins": self.phase_bins.tolist(),
            "force_residual": arr(self.force_residual),
            "angle_error_deg": arr(self.angle_error),
            "implausible": [f.to_json() for f in self.flags],
            "implausible_counts": self.flags_by_kind(),
            "history": self.history.to_json(),
            "params": self.params,
        }

    def summary(self) -> str:
        """Plain-text table of the ranking, as the CLI prints it."""
        lines = [f"model: {self.model_label}   held-out error {self.base_error:.4g}",
                 f"{'effect':22s} {'before':>9s} {'after':>9s} {'gain':>7s}  sig  coefficients"]
        for s in self.ranking:
            co = ", ".join(f"{k}={v:.4g}±{s.uncertainty.get(k, np.nan):.2g}"
                           for k, v in s.coefficients.items())
            lines.append(f"{s.effect:22s} {s.error_before:9.4g} {s.error_after:9.4g} "
                         f"{s.gain:+7.1%}  {'yes' if s.significant else ' no'}  {co}")
        return "\n".join(lines)


def _f(x: float) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


# ------------------------------------------------------------------ data
@dataclass
class _Samples:
    """Smoothed motion and inverse-dynamics target on the phase grid."""

    t: np.ndarray
    phi: np.ndarray
    dphi: np.ndarray
    psi: np.ndarray
    y: np.ndarray  # Q^rel + bψ̇
    feats: dict[tuple[str, int | None], np.ndarray] = field(default_factory=dict)


_band = band_limit


def _samples(phase, phi, t, damping, smoothing) -> _Samples:
    sb = smooth_periodic(phase, phi, lam=smoothing)
    p, dp, ddp = sb(t, 0), sb(t, 1), sb(t, 2)
    _, q_rel = inverse_dynamics(p, dp, ddp)
    return _Samples(t=t, phi=p, dphi=dp, psi=to_relative(p), y=positional_target(q_rel, dp, damping))


def beat_index(time: np.ndarray, period: float) -> tuple[np.ndarray, list[int]]:
    """Beat number of each frame and the beats that are complete (enough frames)."""
    idx = np.floor((time - time[0]) / period + 1e-9).astype(int)
    counts = np.bincount(idx)
    need = max(8, int(0.9 * np.median(counts[counts > 0])))
    return idx, [int(k) for k in np.flatnonzero(counts >= need)]


class _Fitter:
    """Fits one law + effects to stacks of samples, band-limited, and predicts held-out ones."""

    def __init__(self, law, n_harmonics, n_intervals, stiffness_max, band):
        self.law, self.m, self.l, self.cmax, self.band = (
            law, n_harmonics, n_intervals, stiffness_max, band)

    def _feats(self, s: _Samples, effects: Sequence[Effect]) -> np.ndarray:
        for e in effects:
            if (e.name, self.band) not in s.feats:
                s.feats[e.name, self.band] = _band(
                    feature_stack([e], s.t, s.phi, s.dphi)[0], self.band)
        if not effects:
            return np.zeros(s.psi.shape + (0,))
        return np.concatenate([s.feats[e.name, self.band] for e in effects], axis=-1)

    def fit(self, data: Sequence[_Samples], effects: Sequence[Effect]) -> LawFit:
        lo = np.concatenate([e.coef_bounds()[0] for e in effects]) if effects else np.zeros(0)
        hi = np.concatenate([e.coef_bounds()[1] for e in effects]) if effects else np.zeros(0)
        labels = [(e.name, c) for e in effects for c in e.coefficients]
        psi = [_band(s.psi, self.band) for s in data]
        y = [_band(s.y, self.band) for s in data]
        f = [self._feats(s, effects) for s in data]
        if self.law == "free":  # the grid layout is per interval: fit the mean beat
            t, psi, y, f = data[0].t, np.mean(psi, 0), np.mean(y, 0), np.mean(f, 0)
        else:
            t = np.concatenate([s.t for s in data])
            psi, y, f = np.concatenate(psi), np.concatenate(y), np.concatenate(f)
        return identify_law(self.law, t, psi, y, features=f, theta_bounds=(lo, hi),
                            labels=labels, n_intervals=self.l, n_harmonics=self.m,
                            stiffness_max=self.cmax)

    def predict_residual(self, fit: LawFit, s: _Samples, effects: Sequence[Effect],
                         rows: np.ndarray | None = None) -> np.ndarray:
        psi, y = _band(s.psi, self.band), _band(s.y, self.band)
        if fit.law == "smooth":
            ctl = fit.control
            model = -ctl.stiffness * psi + harmonic_basis(s.t, ctl.n_harmonics) @ ctl.d_coef
        else:
            m = s.t.size // self.l
            model = (-np.repeat(fit.control.c, m, 0) * psi
                     + np.repeat(fit.control.c * fit.control.psi0, m, 0))
        if effects:
            model = model + self._feats(s, effects) @ fit.theta
        r = model - y
        return r if rows is None else r[rows]


# ------------------------------------------------------------------ diagnosis
def diagnose(
    trace: Trace,
    *,
    n_rods: int | None = None,
    damping: float = 5000.0,
    control: ControlLaw = "smooth",
    effects: Iterable[str | Effect] = (),
    n_harmonics: int = 2,
    candidates: Iterable[str | Effect] | None = None,
    n_intervals: int = 50,
    stiffness_max: float = np.inf,
    smoothing: float | None = None,
    period: float | None = None,
    band: int | None = None,
    min_gain: float = 0.05,
    n_bins: int = 20,
    simulate_angles: bool = True,
    history: ErrorHistory | None = None,
) -> Diagnosis:
    """Rank every effect not yet in the model by how much of its held-out error it explains.

    ``effects`` are already in the model; ``candidates`` defaults to every registered
    effect. ``band`` is K (harmonics compared; default 2·M for the smooth law, all for the
    free law). ``history`` receives the model as it stands.
    """
    n_rods = trace.n_rods if n_rods is None else n_rods
    check_params(n_rods=n_rods, n_intervals=n_intervals, damping=damping,
                 stiffness_max=stiffness_max, smoothing=smoothing)
    if control not in LAWS:
        raise CiliaInputError(f"unknown control law {control!r}; choose from {', '.join(LAWS)}")
    if not (isinstance(n_harmonics, int | np.integer) and 0 <= n_harmonics <= 50):
        raise CiliaInputError(f"number of harmonics M must be an integer in 0…50, got {n_harmonics}")
    if not 0 <= min_gain < 1:
        raise CiliaInputError(f"min_gain must be in [0, 1), got {min_gain}")
    effects_in = tuple(effects)
    included = make_effects(effects_in)
    names_in = {e.name for e in included}
    cand = make_effects(EFFECTS if candidates is None else candidates)
    cand = [e for e in cand if e.name not in names_in]
    options = dict(n_rods=n_rods, damping=damping, control=control, effects=effects_in,
                   n_harmonics=n_harmonics, candidates=candidates, n_intervals=n_intervals,
                   stiffness_max=stiffness_max, smoothing=smoothing, period=period, band=band,
                   min_gain=min_gain, n_bins=n_bins, simulate_angles=simulate_angles)

    phi_frames = resample_chain(trace.phi, n_rods)
    per, _ = resolve_period(trace, period)
    phase = fold_phase(trace.time, per)
    t = phase_grid(n_intervals)
    if control == "smooth":
        k_band = band if band is not None else default_band(n_harmonics, t.size)
    else:
        k_band = None
    fitter = _Fitter(control, n_harmonics, n_intervals, stiffness_max, k_band)
    full = _samples(phase, phi_frames, t, damping, smoothing)
    bidx, complete = beat_index(trace.time, per)
    if len(complete) >= 2:
        beats = [_samples(phase[bidx == k], phi_frames[bidx == k], t, damping, smoothing)
                 for k in complete]
        folds = [([b for j, b in enumerate(beats) if j != k], beats[k], None)
                 for k in range(len(beats))]
        cv_text = f"leave-one-beat-out over {len(beats)} beats"
    else:  # one beat: hold out contiguous phase blocks
        n_f = 5
        block = np.minimum((t * n_f).astype(int), n_f - 1)
        folds = [(None, full, block == k) for k in range(n_f)]
        cv_text = f"{n_f} held-out phase blocks (one beat)"
    metric = ERROR_METRIC.format(band=k_band if k_band is not None else "all", cv=cv_text)

    def held_out(effs: Sequence[Effect]) -> tuple[float, np.ndarray, np.ndarray]:
        num, per_fold, thetas, den = 0.0, [], [], 0.0
        for train, test, rows in folds:
            if train is None:
                f = _fit_rows(fitter, full, effs, ~rows)
            else:
                f = fitter.fit(train, effs)
            r = fitter.predict_residual(f, test, effs, rows)
            yb = _band(test.y, k_band)
            yb = yb if rows is None else yb[rows]
            num += float(np.sum(r**2))
            den += float(np.sum(yb**2))
            per_fold.append(float(np.sum(r**2)))
            thetas.append(f.theta)
        return float(np.sqrt(num / max(den, 1e-300))), np.array(per_fold), np.array(thetas)

    base_err, base_folds, _ = held_out(included)
    base_fit = fitter.fit([full], included)
    ranking = []
    for e in cand:
        err, folds_e, thetas = held_out(included + [e])
        fit_e = fitter.fit([full], included + [e])
        sl = slice(len(base_fit.theta), None)
        th = fit_e.theta[sl]
        jk = _jackknife(thetas[:, sl])
        gain = 1.0 - err / base_err if base_err > 0 else 0.0
        improved = int(np.sum(folds_e < base_folds * (1 - 1e-9)))
        ranking.append(EffectScore(
            effect=e.name, error_before=base_err, error_after=err,
            coefficients={c: float(v) for c, v in zip(e.coefficients, th, strict=True)},
            uncertainty={c: float(v) for c, v in zip(e.coefficients, jk, strict=True)},
            significant=bool(gain >= min_gain and improved == len(folds)),
            gain=float(gain), folds_improved=improved, n_folds=len(folds),
            explanation=e.explanation,
        ))
    ranking.sort(key=lambda s: s.error_after)

    # where it fails: the full-data fit, unfiltered, by rod × phase bin
    fit_raw = _Fitter(control, n_harmonics, n_intervals, stiffness_max, None).fit(
        [full], included)
    resid = fit_raw.residual
    scale = float(np.sqrt(np.mean(full.y**2))) or 1.0
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    bins = np.minimum((t * n_bins).astype(int), n_bins - 1)
    force_map = np.array([np.sqrt(np.mean(resid[bins == b] ** 2, axis=0)) for b in range(n_bins)])
    angle_map = None
    if simulate_angles:
        angle_map = _angle_map(fit_raw, full, included, damping, bins, n_bins, n_rods)
    flags = _flags(fit_raw, full, included, n_intervals, stiffness_max, control)
    hist = ErrorHistory() if history is None else history
    diag = Diagnosis(
        ranking=ranking, error_metric=metric, law=control,
        effects=tuple(e.name for e in included), coefficients=base_fit.coefficients(),
        base_error=base_err, n_params=int(base_fit.n_params), phase_bins=edges,
        force_residual=force_map / scale, angle_error=angle_map, flags=flags, history=hist,
        params={"n_rods": int(n_rods), "damping": float(damping), "control": control,
                "n_harmonics": int(n_harmonics), "band": k_band, "n_intervals": int(n_intervals),
                "min_gain": float(min_gain), "period_s": float(per), "cv": cv_text,
                "source": trace.source},
        _trace=trace, _options=options,
    )
    hist.add(diag)
    return diag


def _fit_rows(fitter: _Fitter, s: _Samples, effects, rows: np.ndarray) -> LawFit:
    """Fit on a subset of grid rows (phase-block hold-out, smooth law only)."""
    if fitter.law != "smooth":
        raise CiliaInputError("holding out phases needs the smooth law; record two beats or more")
    sub = _Samples(t=s.t[rows], phi=s.phi[rows], dphi=s.dphi[rows], psi=s.psi[rows], y=s.y[rows])
    feats = fitter._feats(s, effects)
    lo = np.concatenate([e.coef_bounds()[0] for e in effects]) if effects else np.zeros(0)
    hi = np.concatenate([e.coef_bounds()[1] for e in effects]) if effects else np.zeros(0)
    return identify_law("smooth", sub.t, _band(s.psi, fitter.band)[rows],
                        _band(s.y, fitter.band)[rows], features=feats[rows],
                        theta_bounds=(lo, hi), n_intervals=fitter.l, n_harmonics=fitter.m,
                        stiffness_max=fitter.cmax)


def _jackknife(thetas: np.ndarray) -> np.ndarray:
    k = thetas.shape[0]
    if k < 2:
        return np.full(thetas.shape[1], np.nan)
    return np.sqrt((k - 1) / k * np.sum((thetas - thetas.mean(axis=0)) ** 2, axis=0))


def _angle_map(fit: LawFit, s: _Samples, effects, damping, bins, n_bins, n_rods):
    """RMS angle error (deg) of the forward simulation against the smoothed motion."""
    extras = extras_for(effects, fit.coefficients(), n_rods)
    fw = simulate(fit.control, damping=damping, phi0=s.phi[0], dphi0=s.dphi[0],
                  t_span=(float(s.t[0]), float(s.t[0]) + 1.0), t_eval=s.t, extras=extras,
                  method="Radau", rtol=1e-5, atol=1e-7)
    if not fw.success:
        return None
    err = np.rad2deg(fw.phi - s.phi)
    return np.array([np.sqrt(np.mean(err[bins == b] ** 2, axis=0)) for b in range(n_bins)])


def _flags(fit: LawFit, s: _Samples, effects, n_intervals, c_max, law, *, jump_factor=0.5):
    """Implausible parameters of the free law (L intervals) and of the law used."""
    out: list[ImplausibleFlag] = []
    n = s.psi.shape[1]
    lo, hi = psi0_bounds(n)
    # the paper's free law, with the included effects at their fitted values
    y = s.y - feature_stack(effects, s.t, s.phi, s.dphi)[0] @ fit.theta if effects else s.y
    ident = identify_free(s.psi, y, n_intervals, stiffness_max=c_max)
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
    if law == "smooth":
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
