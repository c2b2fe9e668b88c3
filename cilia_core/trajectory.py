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
from scipy.linalg import cho_factor, cho_solve
from scipy.linalg.lapack import dgesv
from scipy.optimize import least_squares

from .chain import to_relative
from .effects import Effect
from .errors import CiliaInputError, CiliaSolverError
from .forward import ChainDynamics, Control, Fallback, simulate
from .identify import identify_free, weak_interval_stats, weak_parts
from .inverse import inverse_dynamics
from .laws import SmoothControl, harmonic_basis, identify_smooth, positional_target
from .smoothing import SmoothBeat, smooth_periodic

LawName = Literal["free", "smooth"]
#: the identification's functional: "weak" or "strong" for every law, or "per-family", the
#: smooth laws pointwise and the free laws weak (docs/model.md §5, item 3)
TrajectoryFunctional = Literal["weak", "strong", "per-family"]
FUNCTIONALS: tuple[str, ...] = ("weak", "strong", "per-family")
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
    #: smooth law: c(t)'s own harmonics M_c (0: constant stiffness, docs/model.md §4)
    c_harmonics: int = 0

    @property
    def label(self) -> str:
        if self.law == "smooth":
            return f"smooth M={self.size}" + (f" c(t) M={self.c_harmonics}" if self.c_harmonics else "")
        return f"free L={self.size}" + (f" +{self.offset:.2g}" if self.offset else "")

    @property
    def shift(self) -> float:
        """Phase of the first switch: the law's own time s = phase − shift."""
        return self.offset / self.size if self.law == "free" else 0.0

    def n_params(self, n_rods: int) -> int:
        """Free: (c, ψ⁰) per rod and interval (+1 for a shifted grid). Smooth: c and 2M+1
        harmonics of cψ⁰ per rod, and 2M_c more for c(t)'s own harmonics."""
        if self.law == "free":
            return 2 * n_rods * self.size + (1 if self.offset else 0)
        return n_rods * (2 * self.size + 2 + 2 * self.c_harmonics)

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
    train_phase: np.ndarray | None = None  # the training frames: what a refinement fits
    train_phi: np.ndarray | None = None
    _grids: dict[tuple[int, float], dict[str, np.ndarray]] = field(default_factory=dict,
                                                                   repr=False)
    _feats: dict[tuple[str, int, float], np.ndarray] = field(default_factory=dict, repr=False)
    _weak: dict[tuple[int, float, int], tuple] = field(default_factory=dict, repr=False)
    #: a refinement's Jacobian per law (:class:`Chord`), made once and reused
    chords: dict[LawSpec, Chord | None] = field(default_factory=dict, repr=False)
    #: each law's own refinement (θ = 0, no effect), made once and kept
    refined: dict[LawSpec, Refined] = field(default_factory=dict, repr=False)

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
            folds.append(Fold(sb, phase[test], phi[test], damping, phase[train], phi[train]))
        return folds, f"leave-one-beat-out over {len(beats)} beats"
    idx = np.arange(phase.size)
    folds = []
    for r in (0, 1):
        test, train = idx % 2 == r, idx % 2 != r
        sb = smooth_periodic(phase[train], phi[train], lam=smoothing)
        folds.append(Fold(sb, phase[test], phi[test], damping, phase[train], phi[train]))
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


def check_functional(functional: str) -> TrajectoryFunctional:
    """``functional``, one of :data:`FUNCTIONALS`, or a message naming them."""
    if functional not in FUNCTIONALS:
        raise CiliaInputError(f"unknown functional {functional!r}; choose "
                              + ", ".join(repr(f) for f in FUNCTIONALS))
    return functional  # type: ignore[return-value]


def functional_for(spec: LawSpec, functional: TrajectoryFunctional) -> Literal["weak", "strong"]:
    """The functional ``spec`` is identified with: "per-family" fits a smooth law pointwise,
    where the weak form's windows cost it accuracy, and a free law weak, where the pointwise
    form is hurt by the switches' kinks (README, *A law with its stiffness varying*)."""
    if check_functional(functional) == "per-family":
        return "strong" if spec.law == "smooth" else "weak"
    return functional  # type: ignore[return-value]


def identify_control(
    fold: Fold,
    spec: LawSpec,
    *,
    effects: Sequence[Effect] = (),
    theta: np.ndarray | None = None,
    stiffness_max: float = np.inf,
    functional: TrajectoryFunctional = "weak",
) -> Control:
    """The control of ``spec`` identified exactly with the effects' force Fθ held fixed,
    under ``functional`` (:func:`functional_for`)."""
    functional = functional_for(spec, functional)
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
    lf = identify_smooth(s["t"], s["psi"], y, n_harmonics=spec.size, c_harmonics=spec.c_harmonics,
                         stiffness_max=stiffness_max, weak_intervals=windows, phi=s["phi"],
                         dphi=s["dphi"], damping=fold.damping, force=force,
                         weak_base=fold.weak(g, spec.shift, windows) if windows else None)
    return lf.control  # (identify_smooth raises CiliaSolverError if its solver fails)


def segment_index(phase: np.ndarray, spec: LawSpec,
                  segments: int = SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """Each frame's time in the law's own cycle, s = phase − shift, and which of the
    ``segments`` equal pieces of it the frame lies in."""
    s = np.mod(phase - spec.shift, 1.0)
    return s, np.minimum((s * segments).astype(int), segments - 1)


def _run_segment(fold: Fold, spec: LawSpec, ctl: Control, extras: Sequence,
                 span: tuple[float, float], t_eval: np.ndarray, grid: dict | None,
                 fallback: Fallback = "Radau"):
    """One quarter cycle's motion from the training spline's state at its start (and the
    memory effects' states there, from ``grid``), or why it failed (a str)."""
    a, b = span
    phi0, dphi0 = fold.state0(spec.shift + a)
    aux0 = None
    if grid is not None:
        g = spec.grid()
        k = min(int(round(a * g)), g - 1)
        aux0 = np.concatenate([x.effect.aux_initial(grid["t"], grid["phi"], grid["dphi"], k)
                               for x in extras if x.n_aux])
    try:
        fw = simulate(ctl, damping=fold.damping, phi0=phi0, dphi0=dphi0, t_span=(a, b),
                      t_eval=t_eval, extras=extras, method="BDF3", rtol=RTOL, atol=ATOL,
                      atol_rate=ATOL_RATE, aux0=aux0, max_rhs=MAX_RHS, fallback=fallback)
    except (np.linalg.LinAlgError, FloatingPointError, ValueError, RuntimeError) as exc:
        return str(exc) or type(exc).__name__
    if not fw.success or not np.all(np.isfinite(fw.phi)):
        return fw.message or "the motion is not finite"
    return fw


def run_control(
    fold: Fold,
    spec: LawSpec,
    ctl: Control,
    extras: Sequence,
    phase: np.ndarray,
    phi: np.ndarray,
    *,
    segments: int = SEGMENTS,
    only: Sequence[int] | None = None,
    fallback: Fallback = "Radau",
) -> tuple[np.ndarray, bool]:
    """Forward motion of ``ctl`` minus the angles ``phi`` at ``phase``, (F, N), and success.

    The cycle is cut into ``segments`` equal pieces, each simulated from the fold's training
    spline's state at its start (multiple shooting). Over a whole cycle the chain's slow,
    lightly damped swing lets small identification errors grow into a drift, and any
    dissipative effect would then "explain" the drift; a shorter horizon scores the
    dynamics, not the drift. ``only`` runs just those segments (the other rows are 0): a
    free law's parameter acts in the segments its interval overlaps and nowhere else.
    With ``fallback="none"`` a segment over the BDF3 kernel's step budget fails at once
    instead of being redone by SciPy's Radau (see :func:`refine_control`).
    """
    s_test, seg = segment_index(phase, spec, segments)
    out = np.zeros_like(phi)
    g = spec.grid()
    grid = fold.on_grid(g, spec.shift) if any(getattr(x, "n_aux", 0) for x in extras) else None
    for j in range(segments) if only is None else only:
        sel = seg == j
        if not sel.any():
            continue
        a, b = j / segments, (j + 1) / segments
        uniq, inv = np.unique(s_test[sel], return_inverse=True)
        fw = _run_segment(fold, spec, ctl, extras, (a, b), uniq, grid, fallback)
        if isinstance(fw, str):
            return np.full(phi.shape, FAILED_RESIDUAL), False
        out[sel] = fw.phi[inv] - phi[sel]
    return out, True


# ------------------------------------------------------------------ output-error refinement
#: training runs a refinement may take (``refine``'s usual value). Measured on smooth-law
#: N = 20 folds (smooth M = 2): 20–60 runs from the inverse method's control
REFINE_RUNS = 60
MAX_REFINE = 1000
#: how a control is refined: "lm", Levenberg–Marquardt with an adaptive damping and Broyden
#: updates until converged or out of runs; "chord", a few steps at one fixed damping on the
#: chord, each kept only while the training cost falls (docs/model.md, "Refinement")
RefineMethod = Literal["lm", "chord"]
REFINE_METHODS: tuple[str, ...] = ("lm", "chord")
#: the chord form's training runs (its start run and three steps) and its damping, relative
#: to the largest diagonal of JᵀJ
CHORD_RUNS = 4
CHORD_DAMPING = 0.1


def check_refine(refine: object) -> int:
    """``refine`` as an int, or :class:`CiliaInputError` naming it: a whole number of training
    runs in 0…:data:`MAX_REFINE` (0 = off)."""
    if not (isinstance(refine, int | np.integer) and 0 <= refine <= MAX_REFINE):
        raise CiliaInputError(f"refine (training runs of the output-error refinement) must be an "
                              f"integer in 0…{MAX_REFINE}, got {refine}")
    return int(refine)


def check_refine_method(method: object, *, control: str = "smooth", refine: int = 1) -> str:
    """``method`` if it is one of :data:`REFINE_METHODS` and, when it refines at all
    (``refine`` runs > 0), may refine the laws of ``control`` (the ladder's families); else
    :class:`CiliaInputError` naming why.

    The chord form is for the smooth ladder only: under a free law its guarded fixed steps
    made the held-out error too rough for the θ search (a paper-law drag beat at N = 20:
    fluid drag's search ended at θ = 0 and wall drag was a confident wrong pick,
    docs/model.md, "Refinement")."""
    if method not in REFINE_METHODS:
        raise CiliaInputError(f"unknown refinement method {method!r}; choose "
                              + " or ".join(repr(m) for m in REFINE_METHODS))
    if refine and method == "chord" and control != "smooth":
        raise CiliaInputError(f"the chord refinement refines smooth laws only, but the control "
                              f"ladder is {control!r}: choose the smooth ladder (--control "
                              "smooth) or the lm refinement")
    return str(method)


REFINE_TOL = 1e-6  # done once a kept step lowers the training cost by less than this fraction
REFINE_MU0 = 1e-6  # the first step's damping, relative to the largest diagonal of JᵀJ
REFINE_STEP = 1e-4  # finite-difference step of the Jacobian, in each parameter's unit
SENSITIVITY_STEPS = SAMPLES_PER_CYCLE  # the sensitivities' steps: at most 1/800 of a cycle
# below this many rods a Jacobian by differences is the faster: the compiled runs are cheap
# and the sensitivities' Python steps are not. Measured per Jacobian (free L = 10 +0.33;
# smooth M = 2): N = 10, 0.16 s / 0.24 s and 0.24 s / 0.16 s (sensitivities / differences);
# N = 14, 0.22 / 0.49 and 0.27 / 0.30; N = 20, 0.26 / 0.78 and 0.30 / 0.67. A refined
# ranking of a 4-rod trace took 229 s with sensitivities, 48 s with differences
SENSITIVITY_MIN_RODS = 12


def law_vector(ctl: Control, spec: LawSpec) -> tuple[np.ndarray, np.ndarray, int]:
    """A law's parameters as one vector p, each one's unit, and how many are stiffnesses.

    Smooth: c (N) then the harmonics d = cψ⁰ (2M+1, N), d in units of c × 1 rad, then
    c(t)'s own harmonics (2M_c, N) in units of c; free: c then ψ⁰ on every interval (L, N),
    ψ⁰ in radians. A rod at c = 0 keeps a unit of 10⁻³ of the largest c.
    """
    def c_unit(c: np.ndarray) -> np.ndarray:
        return np.maximum(c, 1e-3 * max(float(c.max(initial=0.0)), 1e-12))

    if spec.law == "smooth":
        c0, d0, k0 = ctl.stiffness, ctl.d_coef, ctl.c_coef  # type: ignore[attr-defined]
        cu = c_unit(c0)
        return (np.concatenate([c0, d0.ravel(), k0.ravel()]),
                np.concatenate([cu, np.tile(cu, d0.shape[0] + k0.shape[0])]), int(c0.size))
    c = ctl.c.ravel()
    return np.concatenate([c, ctl.psi0.ravel()]), np.concatenate([c_unit(c), np.ones(c.size)]), int(c.size)


def law_control(p: np.ndarray, spec: LawSpec, n_rods: int) -> Control:
    """The control of :func:`law_vector`'s p."""
    if spec.law == "smooth":
        nd = n_rods * (2 * spec.size + 2)
        return SmoothControl.build(p[:n_rods], p[n_rods:nd].reshape(2 * spec.size + 1, n_rods),
                                   c_coef=p[nd:].reshape(2 * spec.c_harmonics, n_rods))
    n_c = spec.size * n_rods
    return Control(p[:n_c].reshape(spec.size, n_rods), p[n_c:].reshape(spec.size, n_rods))


def _columns_segments(spec: LawSpec, n_rods: int, segments: int) -> list[list[int] | None]:
    """Per parameter, the segments it acts in (None: all, as a smooth law's do)."""
    if spec.law == "smooth":
        return [None] * spec.n_params(n_rods)
    out = []
    for j in range(2 * spec.size * n_rods):
        lo, hi = ((j % (spec.size * n_rods)) // n_rods + np.array([0, 1])) / spec.size
        out.append([k for k in range(segments) if k / segments < hi and (k + 1) / segments > lo])
    return out


@dataclass(frozen=True)
class Chord:
    """The training residual's Jacobian in a law's parameters.

    Made by forward sensitivities or, below 12 rods, differences (:func:`make_chord`), with
    its columns scaled to unit norm (``x_scale="jac"`` in SciPy's terms). The one at the
    law's own control (no effect) is made once per fold and law and serves its own
    refinement, the null beats' and a smooth law's at every θ; a free law's refinement
    with an effect in the chain makes its own at that θ's control (:func:`refine_control`).
    A refinement improves it by Broyden's rank-one updates as it goes.
    """

    jac: np.ndarray  # (training angles, parameters), columns scaled by 1/scale; float32,
    # which halves what a worker holds (free L = 20 at N = 20: 13 MB per fold)
    scale: np.ndarray  # column norms of J in p/unit
    n_c: int  # stiffness entries (kept in [0, stiffness_max])
    seconds: float
    residual: np.ndarray  # the training residual at the control it was made at, (F, N)


@dataclass(frozen=True)
class Refined:
    """Where a refinement ended."""

    p_start: np.ndarray  # the inverse method's control, as a vector (law_vector)
    p: np.ndarray  # the refined control
    cost: float  # training RSS at p
    runs: int  # training runs taken


def _fd_jacobian(fold: Fold, spec: LawSpec, p0: np.ndarray, unit: np.ndarray, r0: np.ndarray,
                 extras: Sequence, step: float = REFINE_STEP) -> np.ndarray:
    """∂r/∂(p/unit) of the training residual at p0 (r0 its residual), by forward differences.

    A free law's parameter acts only in the segments its interval overlaps, so only those
    are run; the other rows are exactly 0.
    """
    n = fold.train_phi.shape[1]  # type: ignore[union-attr]
    seg = segment_index(fold.train_phase, spec)[1][:, None]  # type: ignore[arg-type]
    cols = np.zeros((r0.size, p0.size))
    for j, only in enumerate(_columns_segments(spec, n, SEGMENTS)):
        p = p0.copy()
        p[j] += step * unit[j]
        r, ok = run_control(fold, spec, law_control(p, spec, n), extras, fold.train_phase,
                            fold.train_phi, only=only)  # type: ignore[arg-type]
        if not ok:
            raise CiliaSolverError(f"{spec.label}: a training run failed while its Jacobian was "
                                   f"made (parameter {j})")
        if only is not None:  # the segments not run are the unperturbed ones
            r = np.where(np.isin(seg, only), r, r0)
        cols[:, j] = ((r - r0) / step).ravel()
    return cols


def _sensitivity_grid(a: float, b: float, frames: np.ndarray, switches: Sequence[float],
                      steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Step ends on [a, b]: every frame time and switch, each gap cut into steps of at most
    1/``steps`` of a cycle; and each frame's index on that grid."""
    brk = np.unique(np.concatenate([[a, b], frames, [s for s in switches if a < s < b]]))
    brk = brk[np.concatenate([[True], np.diff(brk) > 1e-9])]  # a frame a rounding from a switch
    brk[-1] = b
    parts = [brk[:1]]
    for u, v in zip(brk[:-1], brk[1:], strict=True):
        m = max(1, int(np.ceil((v - u) * steps - 1e-9)))
        parts.append(u + (v - u) * np.arange(1, m + 1) / m)
    tt = np.concatenate(parts)
    return tt, np.abs(tt[None, :] - frames[:, None]).argmin(axis=1)


def sensitivity_jacobian(fold: Fold, spec: LawSpec, ctl: Control, extras: Sequence = (), *,
                         steps: int = SENSITIVITY_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """∂r/∂(p/unit) of the fold's training residual r at ``ctl`` (:func:`law_vector`'s p and
    units), and r, by forward sensitivities.

    Each quarter cycle's motion is run once, as :func:`run_control` runs it; along it the
    sensitivities S = ∂(φ, φ̇, z)/∂p obey the linearised chain, Ṡ = J(t) S + ∂f/∂p, with J
    the analytic Jacobian of ``ChainDynamics`` and S = 0 at the segment's start (its state
    is the training spline's). They are integrated by BDF2 (L-stable, restarted by a
    backward Euler step at every switch of a free law) on a grid holding every frame and
    switch, with steps of at most 1/``steps`` of a cycle. Against a tight central
    difference (rtol 1e-8) the columns agree to about 1e-3 at 800 steps, where forward
    differences of the solver's runs at its own tolerance were off by up to 85%
    (``tests/test_refine.py``), and it costs one run plus the linear steps.
    """
    if fold.train_phase is None or fold.train_phi is None:
        raise ValueError("this fold keeps no training frames: it cannot be refined")
    n = fold.train_phi.shape[1]
    p0, unit, n_c = law_vector(ctl, spec)
    s_all, seg = segment_index(fold.train_phase, spec)
    cols = np.zeros((fold.train_phi.shape[0], n, p0.size))
    r0 = np.zeros_like(fold.train_phi)
    smooth = spec.law == "smooth"
    n_int = 1 if smooth else spec.size
    dyn = ChainDynamics(n, fold.damping, extras)
    pt = dyn.p.T
    g = spec.grid()
    grid = fold.on_grid(g, spec.shift) if dyn.n_aux else None
    if smooth:
        n_h, n_ch = ctl.n_harmonics, ctl.c_harmonics  # type: ignore[attr-defined]
        c_floor = ctl._c_floor()  # type: ignore[attr-defined]
    acts_in = _columns_segments(spec, n, SEGMENTS)  # a free law's: the segments each acts in
    for j in range(SEGMENTS):
        sel = seg == j
        if not sel.any():
            continue
        a, b = j / SEGMENTS, (j + 1) / SEGMENTS
        uniq, inv = np.unique(s_all[sel], return_inverse=True)
        tt, at = _sensitivity_grid(a, b, uniq, [] if smooth else np.arange(n_int + 1) / n_int, steps)
        fw = _run_segment(fold, spec, ctl, extras, (a, b), tt, grid)
        if isinstance(fw, str):
            raise CiliaSolverError(f"{spec.label}: the training run failed ({fw})")
        ys = np.hstack([fw.phi, fw.dphi] + ([fw.aux] if dyn.n_aux else []))
        rows = np.flatnonzero(sel)
        r0[rows] = fw.phi[at][inv] - fold.train_phi[rows]
        # the parameters acting here: a free law's intervals overlapping [a, b]; smooth, all
        if smooth:
            act = np.arange(p0.size)
        else:
            act = np.array([col for col, only in enumerate(acts_in) if j in only])
            where = {int(col): q for q, col in enumerate(act)}
        dim = ys.shape[1]
        eye = np.eye(dim)
        s_now, s_prev, h_prev, k_prev = np.zeros((dim, act.size)), None, 0.0, -1
        out = np.zeros((uniq.size, n, act.size))
        frames_at = {int(m): np.flatnonzero(at == m) for m in np.unique(at)}
        for m in range(1, tt.size):
            t, h = tt[m], tt[m] - tt[m - 1]
            y = ys[m]
            force = np.zeros((dim, act.size))
            if smooth:
                dyn.set_control(*ctl.at(t))  # type: ignore[attr-defined]
                k = 0
            else:
                k = min(int(np.floor(0.5 * (tt[m] + tt[m - 1]) * n_int)), n_int - 1)
                dyn.set_control(ctl.c[k], ctl.psi0[k])
            jac = dyn.jac(t, y)
            a_in = ChainDynamics._solve_spd(dyn._ab(y[:n])[0], pt)  # ∂φ̈/∂Q^rel = A⁻¹Pᵀ
            psi = to_relative(y[:n])
            if smooth:  # Q^rel = −c(t)ψ + d(t): c's columns act where c(t) is above its floor
                basis = harmonic_basis(np.array([t]), max(n_h, n_ch))[0]
                c_raw = ctl.stiffness_at(t, floor=False)[0]  # type: ignore[attr-defined]
                c_psi = -psi * (c_raw > c_floor * (1 - 1e-12))
                force[n:2 * n, :n] = a_in * c_psi[None, :]
                force[n:2 * n, n:n * (2 * n_h + 2)] = np.concatenate(
                    [a_in * w for w in basis[:2 * n_h + 1]], axis=1)
                if n_ch:
                    force[n:2 * n, n * (2 * n_h + 2):] = np.concatenate(
                        [a_in * (c_psi * w)[None, :] for w in basis[1:2 * n_ch + 1]], axis=1)
            else:  # Q^rel_i = −c_ki (ψ_i − ψ⁰_ki) on interval k
                qc, qp = where[k * n], where[n_c + k * n]
                force[n:2 * n, qc:qc + n] = a_in * (-(psi - ctl.psi0[k]))[None, :]
                force[n:2 * n, qp:qp + n] = a_in * ctl.c[k][None, :]
            if s_prev is None or k != k_prev:  # backward Euler: a first step or a switch
                mat, rhs = eye - h * jac, s_now + h * force
            else:  # variable-step BDF2
                w = h / h_prev
                beta = (1 + w) / (1 + 2 * w)
                mat = eye - beta * h * jac
                rhs = ((1 + w) ** 2 * s_now - w * w * s_prev) / (1 + 2 * w) + beta * h * force
            # LAPACK's gesv at once: SciPy's lu_solve (a threaded getrs on 40 × 120) took
            # 1–3 ms a step with both cores busy, 20–50 times gesv's whole solve; idle, the
            # Jacobian at N = 20 still goes from 0.24–0.31 s to 0.19–0.24 s
            _, _, s_new, info = dgesv(mat, rhs)
            if info != 0:
                raise CiliaSolverError(f"{spec.label}: the sensitivity step at phase {t:.4f} "
                                       f"failed (LAPACK gesv info {info})")
            s_prev, s_now, h_prev, k_prev = s_now, s_new, h, k
            for q in frames_at.get(m, ()):
                out[q] = s_now[:n]
        cols[np.ix_(rows, np.arange(n), act)] = out[inv]
    if not np.all(np.isfinite(cols)):
        raise CiliaSolverError(f"{spec.label}: the sensitivities are not finite")
    return (cols * unit[None, None, :]).reshape(-1, p0.size), r0


def make_chord(
    fold: Fold,
    spec: LawSpec,
    *,
    ctl: Control | None = None,
    extras: Sequence = (),
    stiffness_max: float = np.inf,
    functional: TrajectoryFunctional = "weak",
    jacobian: Literal["auto", "sensitivity", "differences"] = "auto",
    step: float = REFINE_STEP,
) -> Chord:
    """J of the fold's training residual at ``ctl`` (default: the law's own control) with the
    effects ``extras`` in the chain: by forward sensitivities (:func:`sensitivity_jacobian`),
    or by forward differences of ``step`` (a run per parameter's segments). "auto" takes the
    sensitivities from :data:`SENSITIVITY_MIN_RODS` rods up, where they are also the faster."""
    if fold.train_phase is None or fold.train_phi is None:
        raise ValueError("this fold keeps no training frames: it cannot be refined")
    if jacobian not in ("auto", "sensitivity", "differences"):
        raise CiliaInputError(f"jacobian must be 'auto', 'sensitivity' or 'differences', got "
                              f"{jacobian!r}")
    if jacobian == "auto":
        n_rods = fold.train_phi.shape[1]
        jacobian = "sensitivity" if n_rods >= SENSITIVITY_MIN_RODS else "differences"
    t0 = time.perf_counter()
    if ctl is None:
        ctl = identify_control(fold, spec, stiffness_max=stiffness_max, functional=functional)
    p0, unit, n_c = law_vector(ctl, spec)
    if jacobian == "sensitivity":
        cols, r0 = sensitivity_jacobian(fold, spec, ctl, extras)
    else:
        r0, ok = run_control(fold, spec, ctl, extras, fold.train_phase, fold.train_phi)
        if not ok:
            raise CiliaSolverError(f"{spec.label}: the training run of the control to refine "
                                   "failed, so it cannot be refined")
        cols = _fd_jacobian(fold, spec, p0, unit, r0, extras, step)
    scale = np.maximum(np.linalg.norm(cols, axis=0), 1e-12)
    return Chord((cols / scale).astype(np.float32), scale, n_c, time.perf_counter() - t0, r0)


def chord_for(fold: Fold, spec: LawSpec, *, stiffness_max: float = np.inf,
              functional: TrajectoryFunctional = "weak") -> Chord:
    """The fold's :class:`Chord` of ``spec``, made on first use (a failure is kept too)."""
    if spec not in fold.chords:
        try:
            fold.chords[spec] = make_chord(fold, spec, stiffness_max=stiffness_max,
                                           functional=functional)
        except CiliaSolverError:
            fold.chords[spec] = None  # not retried at every θ
    chord = fold.chords[spec]
    if chord is None:
        raise CiliaSolverError(f"{spec.label}: no Jacobian to refine with (a training run failed)")
    return chord


def refine_control(
    fold: Fold,
    spec: LawSpec,
    ctl: Control,
    extras: Sequence,
    *,
    runs: int = REFINE_RUNS,
    method: RefineMethod = "lm",
    stiffness_max: float = np.inf,
    functional: TrajectoryFunctional = "weak",
) -> tuple[Control, Refined]:
    """``ctl`` refined by output error on the fold's training frames, and where it ended.

    The inverse method identifies the control from the training spline's second
    derivative, which the noise of a recording shakes. Moving the law's parameters
    towards the fit of the training beats' raw angles, by the same quarter-cycle runs
    that score the held-out beat, removes much of that error (docs/model.md,
    "Refinement"). Levenberg–Marquardt on a :class:`Chord`, updated by Broyden's
    formula after every kept step (kept steps shrink the damping, rejected ones grow it;
    a stiffness held at a bound by its gradient stays there), until a kept step gains
    less than :data:`REFINE_TOL` of the cost or ``runs`` training runs are spent. It
    starts from the inverse method's control at the θ in question, so the result is a
    function of θ alone (continuing from a nearby θ's result instead, a search on an N = 5
    beat with b2 = 2000 ended at 1793 with a held-out error 60% above the unrefined one:
    the start from θ = 0 lay in another basin).

    Under a free law with effects in the chain (``extras``), the Jacobian is made again at
    ``ctl``: the law's own Jacobian, reused at the true θ of an N = 20 paper-law drag beat,
    left the truth's held-out error 12% *above* θ = 0's (0.187° against 0.167°; made at
    θ, 0.120°). Under the smooth law, reusing it changed nothing measurable (a smooth-law
    damping beat: 0.106° at the true b2 reused, 0.108° made there; both measured with
    Jacobians by forward differences).

    It is a *local* refinement from the inverse method's control, not the output-error
    optimum: on a well-posed N = 5 beat it closed 75% of the training cost's gap to
    SciPy's converged least squares (33 runs against its 859: 49 evaluations, 27
    Jacobians of 30 runs); where a law misses an effect, SciPy's optimum was a far-off
    control (stiffness 10² on three rods, 10⁵ on two) that this does not go to.

    ``method="chord"`` is the cheap form: ``runs`` − 1 steps at the fixed damping
    :data:`CHORD_DAMPING` on the chord as made (no Broyden update), each run and kept only
    if it lowers the training cost, the first that does not ending it. With no rejected
    step the result is a smooth function of θ, which the θ search's differences follow.
    A chord step whose run the BDF3 kernel cannot finish within its step budget (the step
    made the chain stiff) is refused like one that raises the cost, with no Radau redo:
    on three null beats of a calibrated smooth-law drag diagnosis (N = 20, one core) such
    redos, every one of which ran out of its own budget, took 766 s of the calibration's
    777 s; refused at once, the calibration took 11 s and gave the same null statistics.
    """
    n = fold.test_phi.shape[1]
    p_start, unit, n_c = law_vector(ctl, spec)

    def run(q: np.ndarray, fallback: Fallback = "Radau") -> np.ndarray | None:
        r, ok = run_control(fold, spec, law_control(q, spec, n), extras, fold.train_phase,
                            fold.train_phi, fallback=fallback)  # type: ignore[arg-type]
        return r.ravel() if ok else None

    r = None
    if runs > 1 and extras and spec.law == "free":  # its response changes with the effects
        chord = make_chord(fold, spec, ctl=ctl, extras=extras, stiffness_max=stiffness_max,
                           functional=functional)
        r = chord.residual.ravel()  # made at ctl: its start run
    elif runs > 1:
        chord = chord_for(fold, spec, stiffness_max=stiffness_max, functional=functional)
    if r is None:
        r = run(p_start)
    if r is None:
        raise CiliaSolverError(f"{spec.label}: the training run of the control to refine failed")
    cost, used = float(r @ r), 1
    if runs <= 1:  # the start run is all it may take: no Jacobian is made
        return law_control(p_start, spec, n), Refined(p_start, p_start.copy(), cost, used)
    p, jac, scale = p_start.copy(), chord.jac.astype(float), chord.scale
    ata = jac.T @ jac
    top = float(np.max(np.diag(ata), initial=1.0))
    if method == "chord":
        p, cost, used = _chord_steps(p, r, cost, used, jac,
                                     ata + CHORD_DAMPING * top * np.eye(p.size), scale, unit, n_c,
                                     runs=runs, stiffness_max=stiffness_max,
                                     run=lambda q: run(q, "none"))
        return law_control(p, spec, n), Refined(p_start, p, cost, used)
    mu, mu_max = REFINE_MU0 * top, 1e12 * top
    eye = np.eye(p.size)
    while used < runs and mu < mu_max:
        g = jac.T @ r
        # a stiffness at a bound that the gradient pushes outwards stays there (active set)
        free = np.ones(p.size, dtype=bool)
        free[:n_c] = ~(((p[:n_c] <= 0.0) & (g[:n_c] > 0)) | ((p[:n_c] >= stiffness_max) & (g[:n_c] < 0)))
        x = np.zeros(p.size)
        try:
            x[free] = -np.linalg.solve((ata + mu * eye)[np.ix_(free, free)], g[free])
        except np.linalg.LinAlgError:
            mu *= 10.0
            continue
        q = p + x / scale * unit
        q[:n_c] = np.clip(q[:n_c], 0.0, stiffness_max)
        x = (q - p) / unit * scale  # the step taken, after the bounds
        rq = run(q)
        used += 1
        cq = float(rq @ rq) if rq is not None else np.inf
        if cq >= cost:
            mu *= 10.0
            continue
        xx = float(x @ x)
        if xx > 0:  # Broyden, on kept steps only (a rejected one is too long for the model)
            a = (rq - r - jac @ x) / xx
            ja = jac.T @ a
            jac += np.outer(a, x)
            ata += np.outer(ja, x) + np.outer(x, ja) + float(a @ a) * np.outer(x, x)
        gain = (cost - cq) / cost
        p, r, cost, mu = q, rq, cq, mu * 0.3
        if gain < REFINE_TOL:
            break
    return law_control(p, spec, n), Refined(p_start, p, cost, used)


def _chord_steps(p: np.ndarray, r: np.ndarray, cost: float, used: int, jac: np.ndarray,
                 normal: np.ndarray, scale: np.ndarray, unit: np.ndarray, n_c: int, *, runs: int,
                 stiffness_max: float, run: Callable) -> tuple[np.ndarray, float, int]:
    """:func:`refine_control`'s chord form: damped Gauss–Newton steps on one Jacobian. Where
    it ended: the law vector, its training cost and the runs used in all."""
    try:
        factor = cho_factor(normal)
    except np.linalg.LinAlgError as exc:
        raise CiliaSolverError("the chord refinement's normal matrix is not positive "
                               "definite") from exc
    while used < runs:
        q = p + cho_solve(factor, -(jac.T @ r)) / scale * unit
        q[:n_c] = np.clip(q[:n_c], 0.0, stiffness_max)
        rq = run(q)
        used += 1
        cq = float(rq @ rq) if rq is not None else np.inf
        if not cq < cost:  # a step that does not help ends it: the last kept one stands
            break
        p, r, cost = q, rq, cq
    return p, cost, used


def fold_residual(
    fold: Fold,
    spec: LawSpec,
    *,
    effects: Sequence[Effect] = (),
    theta: np.ndarray | None = None,
    stiffness_max: float = np.inf,
    functional: TrajectoryFunctional = "weak",
    segments: int = SEGMENTS,
    refine: int = 0,
    refine_method: RefineMethod = "lm",
) -> tuple[np.ndarray, bool]:
    """Forward motion minus the held-out raw angles, (F, N), and whether the run succeeded.

    The control is identified on the training beats with the effects at θ held fixed,
    then (``refine`` > 0: at most that many training runs) refined by output error
    (:func:`refine_control`), and run over the held-out beat's frames by
    :func:`run_control`.
    """
    ctl = identify_control(fold, spec, effects=effects, theta=theta, stiffness_max=stiffness_max,
                           functional=functional)
    extras = bound_effects(fold, effects, theta)
    if refine:
        try:
            if extras:
                ctl = refine_control(fold, spec, ctl, extras, runs=refine, method=refine_method,
                                     stiffness_max=stiffness_max, functional=functional)[0]
            else:  # the law's own refinement: made once per fold and kept
                if spec not in fold.refined:
                    fold.refined[spec] = refine_control(fold, spec, ctl, extras, runs=refine,
                                                        method=refine_method,
                                                        stiffness_max=stiffness_max,
                                                        functional=functional)[1]
                ctl = law_control(fold.refined[spec].p, spec, fold.test_phi.shape[1])
        except CiliaSolverError:
            return np.full(fold.test_phi.shape, FAILED_RESIDUAL), False
    return run_control(fold, spec, ctl, extras, fold.test_phase, fold.test_phi, segments=segments)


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
    at_zero: bool = False  # the search ended above θ = 0's error, so θ = 0 was kept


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
    functional: TrajectoryFunctional = "weak",
    max_nfev: int = 12,
    refine: int = 0,
    refine_method: RefineMethod = "lm",
    zero_residual: np.ndarray | None = None,
    cancel: Callable[[], None] | None = None,
) -> EffectFit:
    """Bounded trust-region least squares over θ of the held-out trajectory residual.

    The control is re-identified exactly at every θ, so this searches only the few
    physical coefficients, scaled by :func:`coefficient_scale`. Effects already in the
    model (``fixed``) keep their coefficients ``fixed_theta``. With ``refine`` (training
    runs) the control is refined by output error at every θ (:func:`refine_control`).

    θ = 0, the effect absent, is in every effect's bounds, so a search that ends with a
    higher error than θ = 0 has failed to find where the effect helps: θ = 0 is returned
    (``at_zero``, no standard error), and an effect never scores worse than its absence.
    ``zero_residual`` is that θ = 0 held-out residual where the caller has it already (the
    law's own, or the model's with the effects already in it); otherwise it is run here.
    Under refinement, whose error is a rougher function of θ, a fluid-drag search on a
    paper-law beat ended 20% above θ = 0 before this.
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
                                stiffness_max=stiffness_max, functional=functional,
                                refine=refine, refine_method=refine_method)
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
    x, r, status, message = res.x, res.fun, int(res.status), str(res.message)
    if np.any(x):  # a search that ended at θ = 0 holds that residual already
        zero = np.zeros(effect.n_coef)
        r0 = fun(zero) if zero_residual is None else np.asarray(zero_residual, dtype=float)
        if float(np.sum(r0**2)) <= float(np.sum(r**2)):
            x, r = zero, r0
    at_zero = not np.any(x)
    if at_zero:
        message = f"no θ found with a lower held-out error than θ = 0 ({message})"
        se = np.full(effect.n_coef, np.nan)
    else:
        dof = max(r.size - effect.n_coef, 1)
        sigma2 = float(np.sum(r**2)) / dof
        try:
            cov = np.linalg.pinv(res.jac.T @ res.jac) * sigma2
            se = np.sqrt(np.clip(np.diag(cov), 0.0, None)) * scale
        except np.linalg.LinAlgError:
            se = np.full(effect.n_coef, np.nan)
    parts = split_folds(folds, r)
    return EffectFit(
        effect=effect.name, theta=x * scale, residual=r,
        fold_rss=np.array([float(np.sum(p**2)) for p in parts]),
        failed_runs=int(sum(bool(np.all(p == FAILED_RESIDUAL)) for p in parts)),
        nfev=nfe[0], status=status, message=message, stderr=se,
        seconds=time.perf_counter() - t_start, at_zero=at_zero)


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
