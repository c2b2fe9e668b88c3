"""Scoring a model in trajectory space: forward motion against the measured angles.

The diagnosis (``diagnose.py``) asks one question of every candidate model, a control law
of some size with or without an effect at coefficients θ: how well does its *forward
motion* predict angles it was not fitted to? The inverse method identifies the many
control parameters exactly at any fixed θ (``docs/model.md``, "Diagnosis"); only the few
physical θ are searched directly.

- **Held out across beats.** Each fold smooths the training beats only, identifies the
  control there, simulates one cycle from the training spline's state at phase 0, and
  compares the motion with the held-out beat's raw angles at its own frame times (no
  spline of the held-out frames, so sparse frames never pass through a second
  derivative). With one beat, the even and odd frames are the two folds.
- **Parameters counted.** Near-identical beats barely penalise a large law, so models are
  compared by an information criterion on the Gaussian angle likelihood, with the noise
  variance profiled from the held-out residuals: IC = n·log(RSS/n) + p·log(n).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.optimize import least_squares

from .chain import to_relative
from .effects import Effect
from .errors import CiliaSolverError
from .forward import Control, simulate
from .identify import identify_free, weak_interval_stats, weak_parts
from .inverse import inverse_dynamics
from .laws import identify_smooth, positional_target
from .smoothing import SmoothBeat, smooth_periodic

LawName = Literal["free", "smooth"]
SAMPLES_PER_CYCLE = 800  # phase grid of the identification: divisible by every ladder L
RTOL, ATOL = 1e-4, 1e-6  # forward tolerances (as fit's verification)
# the rates' absolute tolerance: only φ is scored, and resolving the thin layer where φ̇
# relaxes after each switch to 1e-6 took a third of the steps. Measured on a paper-law
# N = 20 beat's folds against rtol 1e-8: φ off by 2e-5 to 8e-5 rad RMS (free L=10, smooth
# M=3, with and without drag; 4e-6 to 1.4e-5 at 1e-6), at most 4.5% of a 0.1° noise; the
# forward runs 1.2-1.4× faster
ATOL_RATE = 1e-3
FAILED_RESIDUAL = 1.0  # rad: a forward run that fails scores as if every angle were 1 rad off
SEGMENTS = 4  # multiple shooting: each quarter cycle starts from the training spline's state
MAX_RHS = 20_000  # per segment on the Python paths: a θ that stiffens the chain that much fails
SCAN_SIZES = (0.1, 0.5, 2.0, 8.0)  # θ scan, in units of coefficient_scale (10% of the force)
SCAN_FOLDS = 1  # the scan only picks the search's start: the first fold suffices


@dataclass(frozen=True)
class LawSpec:
    """A control law and its size: free with L intervals, or smooth with M harmonics."""

    law: LawName
    size: int
    offset: float = 0.0  # free law: the switch grid starts this fraction of an interval late

    @property
    def label(self) -> str:
        if self.law == "smooth":
            return f"smooth M={self.size}"
        return f"free L={self.size}" + (f" +{self.offset:.2g}" if self.offset else "")

    @property
    def shift(self) -> float:
        """Phase of the first switch: the law's own time s = phase − shift."""
        return self.offset / self.size if self.law == "free" else 0.0

    def n_params(self, n_rods: int) -> int:
        """Free: (c, ψ⁰) per rod and interval (+1 for a shifted grid). Smooth: c and 2M+1
        harmonics of cψ⁰ per rod."""
        if self.law == "free":
            return 2 * n_rods * self.size + (1 if self.offset else 0)
        return n_rods * (2 * self.size + 2)

    def grid(self) -> int:
        """Samples per cycle: a multiple of L with at least 16 samples per interval."""
        if self.law == "smooth":
            return SAMPLES_PER_CYCLE
        m = max(16, -(-SAMPLES_PER_CYCLE // self.size))
        return m * self.size


@dataclass
class Fold:
    """Training motion (smoothed, with inverse dynamics) and held-out raw frames."""

    smooth: SmoothBeat
    test_phase: np.ndarray  # (F,) in [0, 1)
    test_phi: np.ndarray  # (F, N) raw angles
    damping: float
    _grids: dict[tuple[int, float], dict[str, np.ndarray]] = field(default_factory=dict,
                                                                   repr=False)
    _feats: dict[tuple[str, int, float], np.ndarray] = field(default_factory=dict, repr=False)
    _weak: dict[tuple[int, float, int], tuple] = field(default_factory=dict, repr=False)

    def on_grid(self, g: int, shift: float = 0.0) -> dict[str, np.ndarray]:
        """φ, φ̇, ψ, the positional target y = Q^rel + bψ̇ on a midpoint grid of g samples.

        ``t`` is the law's own time s ∈ [0, 1); the samples are taken at phase s + shift.
        """
        key = (g, shift)
        if key not in self._grids:
            t = (np.arange(g) + 0.5) / g
            ph = np.mod(t + shift, 1.0)
            p, dp, ddp = self.smooth(ph, 0), self.smooth(ph, 1), self.smooth(ph, 2)
            _, q_rel = inverse_dynamics(p, dp, ddp)
            self._grids[key] = {"t": t, "phi": p, "dphi": dp, "psi": to_relative(p),
                                "y": positional_target(q_rel, dp, self.damping)}
        return self._grids[key]

    def features(self, effect: Effect, g: int, shift: float = 0.0) -> np.ndarray:
        key = (effect.name, g, shift)
        if key not in self._feats:
            s = self.on_grid(g, shift)
            self._feats[key] = effect.features(s["t"], s["phi"], s["dphi"])
        return self._feats[key]

    def weak(self, g: int, shift: float, n_intervals: int) -> tuple:
        """``identify.weak_parts`` of the grid without any force: what a θ search reuses."""
        key = (g, shift, n_intervals)
        if key not in self._weak:
            s = self.on_grid(g, shift)
            self._weak[key] = weak_parts(s["phi"], s["dphi"], n_intervals, self.damping)
        return self._weak[key]

    def state0(self, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        z = np.array([np.mod(shift, 1.0)])
        return self.smooth(z, 0)[0], self.smooth(z, 1)[0]


def make_folds(
    phase: np.ndarray,
    phi: np.ndarray,
    beat: np.ndarray,
    beats: Sequence[int],
    *,
    damping: float,
    smoothing: float | None = None,
) -> tuple[list[Fold], str]:
    """Leave-one-beat-out folds over the complete beats; one beat: even/odd frames."""
    if len(beats) >= 2:
        folds = []
        for k in beats:
            test = beat == k
            train = np.isin(beat, [b for b in beats if b != k])
            sb = smooth_periodic(phase[train], phi[train], lam=smoothing)
            folds.append(Fold(sb, phase[test], phi[test], damping))
        return folds, f"leave-one-beat-out over {len(beats)} beats"
    idx = np.arange(phase.size)
    folds = []
    for r in (0, 1):
        test, train = idx % 2 == r, idx % 2 != r
        sb = smooth_periodic(phase[train], phi[train], lam=smoothing)
        folds.append(Fold(sb, phase[test], phi[test], damping))
    return folds, "one beat: even frames predict odd ones and the reverse"


def effect_force(fold: Fold, g: int, effects: Sequence[Effect],
                 theta: np.ndarray | None, shift: float = 0.0) -> np.ndarray | None:
    """Σ F_e θ_e on the fold's grid of g samples (None when there is no effect force)."""
    if not effects or theta is None or not np.any(theta != 0):
        return None
    f = np.concatenate([fold.features(e, g, shift) for e in effects], axis=-1)
    return f @ np.asarray(theta, dtype=float)


def bound_effects(fold: Fold, effects: Sequence[Effect], theta: np.ndarray | None) -> list:
    """The effects with their slices of θ, for the forward problem (zero θ: left out)."""
    out, k = [], 0
    n = fold.test_phi.shape[1]
    for e in effects:
        th = np.zeros(e.n_coef) if theta is None else np.asarray(theta[k : k + e.n_coef])
        k += e.n_coef
        if np.any(th != 0):
            out.append(e.bind(th, n_rods=n))
    return out


def identify_control(
    fold: Fold,
    spec: LawSpec,
    *,
    effects: Sequence[Effect] = (),
    theta: np.ndarray | None = None,
    stiffness_max: float = np.inf,
    functional: Literal["weak", "strong"] = "weak",
) -> Control:
    """The control of ``spec`` identified exactly with the effects' force Fθ held fixed."""
    g = spec.grid()
    s = fold.on_grid(g, spec.shift)
    force = effect_force(fold, g, effects, theta, spec.shift)
    y = s["y"] if force is None else s["y"] - force
    if spec.law == "free":
        stats = None
        if functional == "weak":
            stats = weak_interval_stats(s["phi"], s["dphi"], spec.size, fold.damping,
                                        force=force, base=fold.weak(g, spec.shift, spec.size))
        ident = identify_free(s["psi"], y, spec.size, stiffness_max=stiffness_max, stats=stats)
        return Control(ident.c, ident.psi0)
    windows = 20 if functional == "weak" else None  # the smooth law's weak-form intervals
    lf = identify_smooth(s["t"], s["psi"], y, n_harmonics=spec.size, stiffness_max=stiffness_max,
                         weak_intervals=windows, phi=s["phi"], dphi=s["dphi"], damping=fold.damping,
                         force=force, weak_base=fold.weak(g, spec.shift, windows) if windows else None)
    return lf.control  # (identify_smooth raises CiliaSolverError if its solver fails)


def fold_residual(
    fold: Fold,
    spec: LawSpec,
    *,
    effects: Sequence[Effect] = (),
    theta: np.ndarray | None = None,
    stiffness_max: float = np.inf,
    functional: Literal["weak", "strong"] = "weak",
    segments: int = SEGMENTS,
) -> tuple[np.ndarray, bool]:
    """Forward motion minus the held-out raw angles, (F, N), and whether the run succeeded.

    The cycle is cut into ``segments`` equal pieces, each simulated from the training
    spline's state at its start (multiple shooting). Over a whole cycle the chain's slow,
    lightly damped swing lets small identification errors grow into a drift, and any
    dissipative effect would then "explain" the drift; a shorter horizon scores the
    dynamics, not the drift.
    """
    ctl = identify_control(fold, spec, effects=effects, theta=theta, stiffness_max=stiffness_max,
                           functional=functional)
    extras = bound_effects(fold, effects, theta)
    # in the law's own time s = phase − shift
    s_test = np.mod(fold.test_phase - spec.shift, 1.0)
    seg = np.minimum((s_test * segments).astype(int), segments - 1)
    out = np.empty_like(fold.test_phi)
    g = spec.grid()
    grid = fold.on_grid(g, spec.shift) if any(getattr(x, "n_aux", 0) for x in extras) else None
    for j in range(segments):
        sel = seg == j
        if not sel.any():
            continue
        a, b = j / segments, (j + 1) / segments
        uniq, inv = np.unique(s_test[sel], return_inverse=True)
        phi0, dphi0 = fold.state0(spec.shift + a)
        aux0 = None
        if grid is not None:
            k = min(int(round(a * g)), g - 1)
            aux0 = np.concatenate([x.effect.aux_initial(grid["t"], grid["phi"], grid["dphi"], k)
                                   for x in extras if x.n_aux])
        try:
            fw = simulate(ctl, damping=fold.damping, phi0=phi0, dphi0=dphi0, t_span=(a, b),
                          t_eval=uniq, extras=extras, method="BDF3", rtol=RTOL, atol=ATOL, atol_rate=ATOL_RATE,
                          aux0=aux0, max_rhs=MAX_RHS)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError, RuntimeError):
            return np.full(fold.test_phi.shape, FAILED_RESIDUAL), False
        if not fw.success or not np.all(np.isfinite(fw.phi)):
            return np.full(fold.test_phi.shape, FAILED_RESIDUAL), False
        out[sel] = fw.phi[inv] - fold.test_phi[sel]
    return out, True


def heldout_residual(folds: Sequence[Fold], spec: LawSpec, **kw) -> tuple[np.ndarray, int]:
    """All folds' residuals, flattened, and how many forward runs failed."""
    parts, failed = [], 0
    for f in folds:
        r, ok = fold_residual(f, spec, **kw)
        parts.append(r.ravel())
        failed += not ok
    return np.concatenate(parts), failed


def information_criterion(rss: float, n: int, n_params: int, n_eff: float | None = None) -> float:
    """n_eff·log(RSS/n) + p·log n_eff: Gaussian angle likelihood, variance profiled.

    ``n_eff`` (default n) is the number of independent residuals: where the residual is
    smooth in phase (model error, not noise), neighbouring frames say the same thing
    twice, and counting them as independent would make any small gain look decisive.
    """
    ne = float(n if n_eff is None else n_eff)
    return float(ne * np.log(max(rss, 1e-300) / n) + n_params * np.log(ne))


def effective_count(folds: Sequence[Fold], residual: np.ndarray) -> tuple[float, float]:
    """(n_eff, ρ): residuals counted as independent, from their lag-1 correlation in phase.

    Per fold and rod the held-out residual is ordered by phase; ρ pools Σ r_k r_{k+1} over
    Σ r_k², and an AR(1) residual has n_eff = n (1 − ρ) / (1 + ρ).
    """
    num = den = 0.0
    for f, r in zip(folds, split_folds(folds, residual), strict=True):
        r = r.reshape(f.test_phi.shape)[np.argsort(f.test_phase, kind="stable")]
        num += float(np.sum(r[1:] * r[:-1]))
        den += float(np.sum(r**2))
    rho = float(np.clip(num / den, 0.0, 0.99)) if den > 0 else 0.0
    return residual.size * (1.0 - rho) / (1.0 + rho), rho


def coefficient_scale(folds: Sequence[Fold], spec: LawSpec, effect: Effect) -> np.ndarray:
    """Per coefficient, the value whose force is 10% of the RMS active force: a search scale."""
    s = folds[0].on_grid(spec.grid(), spec.shift)
    f = folds[0].features(effect, spec.grid(), spec.shift)
    rms_y = float(np.sqrt(np.mean(s["y"] ** 2))) or 1.0
    rms_f = np.sqrt(np.mean(f**2, axis=(0, 1)))
    return np.where(rms_f > 0, 0.1 * rms_y / np.where(rms_f > 0, rms_f, 1.0), 1.0)


@dataclass(frozen=True)
class EffectFit:
    """θ that minimises the held-out trajectory error of one law + effect."""

    effect: str
    theta: np.ndarray  # the candidate's coefficients
    residual: np.ndarray  # flattened held-out residuals at θ
    fold_rss: np.ndarray  # (folds,)
    failed_runs: int
    nfev: int
    status: int
    message: str
    stderr: np.ndarray  # Gauss-Newton standard error of θ (white-noise assumption)
    seconds: float = 0.0


def split_folds(folds: Sequence[Fold], r: np.ndarray) -> list[np.ndarray]:
    """A flattened held-out residual cut back into its folds."""
    return np.split(r, np.cumsum([f.test_phi.size for f in folds])[:-1])


def fit_effect(
    folds: Sequence[Fold],
    spec: LawSpec,
    effect: Effect,
    *,
    fixed: Sequence[Effect] = (),
    fixed_theta: np.ndarray | None = None,
    start: np.ndarray | None = None,
    stiffness_max: float = np.inf,
    functional: Literal["weak", "strong"] = "weak",
    max_nfev: int = 12,
    cancel: Callable[[], None] | None = None,
) -> EffectFit:
    """Bounded trust-region least squares over θ of the held-out trajectory residual.

    The control is re-identified exactly at every θ, so this searches only the few
    physical coefficients, scaled by :func:`coefficient_scale`. Effects already in the
    model (``fixed``) keep their coefficients ``fixed_theta``.
    """
    t_start = time.perf_counter()
    lo, hi = effect.coef_bounds()
    scale = coefficient_scale(folds, spec, effect)
    effs = list(fixed) + [effect]
    th_fixed = np.zeros(0) if fixed_theta is None else np.asarray(fixed_theta, dtype=float)
    nfe = [0]

    def fun(u: np.ndarray, on: Sequence[Fold] = folds) -> np.ndarray:
        if cancel is not None:
            cancel()
        nfe[0] += 1
        r, _ = heldout_residual(on, spec, effects=effs,
                                theta=np.concatenate([th_fixed, u * scale]),
                                stiffness_max=stiffness_max, functional=functional)
        return r

    u_lo, u_hi = lo / scale, hi / scale
    inner_lo = np.where(np.isfinite(u_lo), u_lo + 0.02, -np.inf)
    inner_hi = np.where(np.isfinite(u_hi), u_hi - 0.02, np.inf)
    # a coarse scan along one direction (the force-space estimate's, else all coefficients
    # alike) over decades of size: the objective is far from quadratic over the range a
    # hidden effect can have, and a local search from near zero stalls
    d = np.ones(effect.n_coef) if start is None else np.asarray(start, dtype=float) / scale
    d = np.where(np.isfinite(d), d, 0.0)
    d = d / np.linalg.norm(d) if np.linalg.norm(d) > 1e-9 else np.ones(effect.n_coef) / np.sqrt(
        effect.n_coef)
    points = [sign * mag * d for sign in ((1.0, -1.0) if np.any(u_lo < 0) else (1.0,))
              for mag in SCAN_SIZES]
    if start is not None and np.all(np.isfinite(start)) and np.any(start != 0):
        points.append(np.asarray(start, dtype=float) / scale)
    best_u, best_cost = None, np.inf
    for p in points:
        u = np.clip(p, inner_lo, inner_hi)
        cost = float(np.sum(fun(u, folds[:SCAN_FOLDS]) ** 2))
        if cost < best_cost:
            best_u, best_cost = u, cost
    res = least_squares(fun, best_u, bounds=(u_lo, u_hi), method="trf", x_scale=1.0,
                        diff_step=0.05, max_nfev=max_nfev, ftol=1e-3, xtol=1e-3, gtol=1e-8)
    if res.status < 0:
        raise CiliaSolverError(f"θ search for {effect.name} failed: {res.message}")
    parts = split_folds(folds, res.fun)
    dof = max(res.fun.size - effect.n_coef, 1)
    sigma2 = float(np.sum(res.fun**2)) / dof
    try:
        cov = np.linalg.pinv(res.jac.T @ res.jac) * sigma2
        se = np.sqrt(np.clip(np.diag(cov), 0.0, None)) * scale
    except np.linalg.LinAlgError:
        se = np.full(effect.n_coef, np.nan)
    return EffectFit(
        effect=effect.name, theta=res.x * scale, residual=res.fun,
        fold_rss=np.array([float(np.sum(p**2)) for p in parts]),
        failed_runs=int(sum(bool(np.all(p == FAILED_RESIDUAL)) for p in parts)),
        nfev=nfe[0], status=int(res.status), message=str(res.message), stderr=se,
        seconds=time.perf_counter() - t_start)


def force_space_start(
    fold: Fold,
    spec: LawSpec,
    effect: Effect,
    *,
    fixed: Sequence[Effect] = (),
    fixed_theta: np.ndarray | None = None,
    stiffness_max: float = np.inf,
) -> np.ndarray:
    """θ of the joint force-space least squares (law + effect): a cheap starting point."""
    from .laws import identify_law

    g = spec.grid()
    s = fold.on_grid(g, spec.shift)
    force = effect_force(fold, g, fixed, fixed_theta, spec.shift)
    y = s["y"] if force is None else s["y"] - force
    lo, hi = effect.coef_bounds()
    lf = identify_law(spec.law, s["t"], s["psi"], y, features=fold.features(effect, g, spec.shift),
                      theta_bounds=(lo, hi), n_intervals=spec.size if spec.law == "free" else 20,
                      n_harmonics=spec.size if spec.law == "smooth" else 2,
                      stiffness_max=stiffness_max)
    return np.asarray(lf.theta, dtype=float)
