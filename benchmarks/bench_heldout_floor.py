"""Where the held-out error's floor comes from: the control identified from noisy beats.

The diagnosis scores a model by its held-out trajectory error: each quarter cycle of the
held-out beat is simulated from the training spline's state, under the control the
inverse method identifies on the training beats (``trajectory.fold_residual``). The
Cramér–Rao bound (``bench_information.py``) says the matrix's beats pin the effects far
more tightly than this test finds them, so something in the test costs power. This script
takes a matrix beat and splits its held-out error into parts, each against the held-out
beat's **noise-free** angles (so the number is the model's error, not the noise):

- the true control from the noise-free beats' spline states (what integration and the
  spline of the true motion leave);
- the true control from the *noisy* training spline's states (what the start states
  cost);
- the control identified from the noise-free training beats, at the true θ;
- the control identified from the noisy training beats, at the true θ and at θ = 0, from
  noise-free and from noisy states (the last is what ``diagnose`` scores, less the
  held-out frames' own noise).

``--refine K`` refines each identified control by output error on the training frames
(the law's parameters fitted to the training beats' raw angles by the same quarter-cycle
runs from the same states, ``least_squares`` "trf" from the inverse method's control, at
most K evaluations of the residual, each step with a finite-difference Jacobian of one
run per parameter; c ≥ 0) before it predicts the held-out beat. ``--chord K``
does it with one Jacobian per fold (at the θ = 0 control) reused at every θ: up to K
Levenberg–Marquardt steps on it, each kept only if the training error falls
(``--chord-damping D``: every step at the fixed damping D × the largest singular value²,
none rejected, so that the result is smooth in θ). ``--probe
'quadratic_damping:200;wall_drag:9.5,16.6'`` scores other models in the truth's place.

``--scales 1,3,10`` repeats the noisy identification with each rod's smoothing strength
GCV's λ times the scale: GCV chooses λ to predict φ, not its second derivative, which
the inverse method needs.

Run: ``python benchmarks/bench_heldout_floor.py --family smooth --truth quadratic_damping
--draw 2 [--law smooth:2 | free:10:0.3] [--refine 5] [--chord 8 [--chord-damping 1e-4]]
[--probe ...] [--scales 1,3,10]``
(N = 20, 3 beats × 100 frames, 0.1°). The smooth law's beat takes 20–30 s to make, the
paper law's 3–5 min; a refinement of 5 evaluations takes about 2 s per fold under smooth
M = 2 and 12 s under free L = 10 (README, matrix section).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_diagnose as bd  # noqa: E402

from cilia_core.diagnose import beat_index  # noqa: E402
from cilia_core.effects import make_effect  # noqa: E402
from cilia_core.forward import simulate  # noqa: E402
from cilia_core.smoothing import SmoothBeat, fold_phase, smooth_periodic  # noqa: E402
from cilia_core.trajectory import (  # noqa: E402
    ATOL,
    ATOL_RATE,
    FAILED_RESIDUAL,
    RTOL,
    SEGMENTS,
    Fold,
    LawSpec,
    identify_control,
    law_control,
    law_vector,
)

DAMPING = 5000.0


def law_spec(text: str) -> LawSpec:
    """``smooth:2`` or ``free:10:0.3``."""
    parts = text.split(":")
    if parts[0] == "smooth":
        return LawSpec("smooth", int(parts[1]))
    return LawSpec("free", int(parts[1]), float(parts[2]) if len(parts) > 2 else 0.0)


def scaled_smooth(phase: np.ndarray, phi: np.ndarray, scale: float) -> SmoothBeat:
    """The periodic spline with each rod's λ GCV's times ``scale``."""
    gcv = smooth_periodic(phase, phi)
    if scale == 1.0:
        return gcv
    rods = [smooth_periodic(phase, phi[:, [j]], lam=float(gcv.lam[j] * scale))
            for j in range(phi.shape[1])]
    return SmoothBeat(coef=np.hstack([r.coef for r in rods]),
                      lam=np.concatenate([r.lam for r in rods]),
                      edf=np.concatenate([r.edf for r in rods]),
                      gcv=np.concatenate([r.gcv for r in rods]),
                      residual_rms=np.concatenate([r.residual_rms for r in rods]),
                      phase=gcv.phase, auto=False)


def folds(phase, phi, test_phi, beat, beats, scale: float) -> list[tuple[Fold, Fold]]:
    """Leave-one-beat-out folds as ``trajectory.make_folds``, scored against ``test_phi``;
    each with its training frames as a fold of their own (what ``--refine`` fits)."""
    out = []
    for k in beats:
        test, train = beat == k, np.isin(beat, [b for b in beats if b != k])
        sb = scaled_smooth(phase[train], phi[train], scale)
        out.append((Fold(sb, phase[test], test_phi[test], DAMPING),
                    Fold(sb, phase[train], phi[train], DAMPING)))
    return out


def law_parameters(ctl, spec: LawSpec):
    """The law's parameters as one vector, their units, the control they build, and how
    many are stiffnesses (``trajectory.law_vector`` / ``law_control``)."""
    p, unit, n_c = law_vector(ctl, spec)
    n = ctl.stiffness.size if spec.law == "smooth" else ctl.c.shape[1]
    return p, unit, (lambda q: law_control(q, spec, n)), n_c


def training_residual(build, extras, training: Fold, spec: LawSpec):
    """The training frames' residual of the control ``build(p)``: the same quarter-cycle runs."""
    def residual(p: np.ndarray) -> np.ndarray:
        try:
            return control_error(build(p), extras, training, training, phase_shift=spec.shift,
                                 time_shift=0.0).ravel()
        except RuntimeError:
            return np.full(training.test_phi.size, FAILED_RESIDUAL)
    return residual


def refine_control(ctl, extras, training: Fold, spec: LawSpec, *, max_nfev: int):
    """Output error on the training beats: the law's parameters fitted to the training
    frames' raw angles by the same quarter-cycle runs from the training spline's states,
    from the inverse method's control. c ≥ 0, as in the identification."""
    p0, unit, build, n_c = law_parameters(ctl, spec)
    res = training_residual(build, extras, training, spec)
    lower = np.full(unit.size, -np.inf)
    lower[:n_c] = 0.0
    sol = least_squares(lambda x: res(x * unit), p0 / unit, method="trf", x_scale="jac",
                        max_nfev=max_nfev, bounds=(lower, np.inf))
    return build(sol.x * unit)


class ChordRefiner:
    """The same refinement with one Jacobian per fold: J of the training residual at the
    θ = 0 control, reused at every θ. Each step is Levenberg–Marquardt on that J (columns
    scaled by their norms, as ``x_scale="jac"``), accepted only if the training cost falls;
    c is clipped at 0."""

    def __init__(self, ctl0, training: Fold, spec: LawSpec, *, h: float = 1e-4):
        p0, self.unit, self.build, self.n_c = law_parameters(ctl0, spec)
        self.training, self.spec = training, spec
        res = training_residual(self.build, [], training, spec)
        r0 = res(p0)
        cols = []
        for j in range(p0.size):
            p = p0.copy()
            p[j] += h * self.unit[j]
            cols.append((res(p) - r0) / h)
        jac = np.array(cols).T
        self.scale = np.maximum(np.linalg.norm(jac, axis=0), 1e-12)
        self.u, self.sv, self.vt = np.linalg.svd(jac / self.scale, full_matrices=False)

    def step(self, p: np.ndarray, r: np.ndarray, mu: float) -> np.ndarray:
        """p after one Levenberg–Marquardt step of damping mu on the fixed J, c clipped at 0."""
        q = p - (self.vt.T @ (self.sv / (self.sv**2 + mu) * (self.u.T @ r))) / self.scale * self.unit
        q[:self.n_c] = np.maximum(q[:self.n_c], 0.0)
        return q

    def __call__(self, ctl, extras, *, steps: int = 3, damping: float | None = None):
        """``damping`` (relative to the largest singular value squared): every step taken
        with that fixed damping, none rejected, so that the result is smooth in θ."""
        p, _, _, _ = law_parameters(ctl, self.spec)
        res = training_residual(self.build, extras, self.training, self.spec)
        r = res(p)
        if damping is not None:
            for _ in range(steps):
                p = self.step(p, r, damping * self.sv[0] ** 2)
                r = res(p)
            return self.build(p)
        cost = float(r @ r)
        mu = 1e-4 * self.sv[0] ** 2
        for _ in range(steps):
            for _ in range(8):
                q = self.step(p, r, mu)
                rq = res(q)
                if float(rq @ rq) < cost:
                    p, r, cost, mu = q, rq, float(rq @ rq), mu / 3
                    break
                mu *= 10
            else:
                break
        return self.build(p)


def control_error(ctl, extras, states: Fold, scored: Fold, *, phase_shift: float,
                  time_shift: float) -> np.ndarray:
    """Quarter-cycle runs of ``ctl`` from ``states``' spline, minus ``scored``'s held-out angles.

    As ``trajectory.fold_residual``: the segments are quarters of s = phase − phase_shift
    (a free law's grid offset), simulated at time s + time_shift (the true control runs
    in its own cycle, where the recording starts at the family's phase offset).
    """
    s_test = np.mod(scored.test_phase - phase_shift, 1.0)
    seg = np.minimum((s_test * SEGMENTS).astype(int), SEGMENTS - 1)
    out = np.empty_like(scored.test_phi)
    for j in range(SEGMENTS):
        sel = seg == j
        a, b = j / SEGMENTS, (j + 1) / SEGMENTS
        uniq, inv = np.unique(s_test[sel], return_inverse=True)
        p0, dp0 = states.state0(phase_shift + a)
        fw = simulate(ctl, damping=DAMPING, phi0=p0, dphi0=dp0, t_span=(a + time_shift, b + time_shift),
                      t_eval=uniq + time_shift, extras=extras, method="BDF3", rtol=RTOL, atol=ATOL,
                      atol_rate=ATOL_RATE)
        if not fw.success:
            raise RuntimeError(fw.message)
        out[sel] = fw.phi[inv] - scored.test_phi[sel]
    return out


def rms_deg(r: np.ndarray) -> float:
    return float(np.rad2deg(np.sqrt(np.mean(r**2))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--family", default="smooth", choices=("smooth", "paper"))
    ap.add_argument("--truth", default="quadratic_damping", choices=("none", "fluid_drag", "quadratic_damping"))
    ap.add_argument("--draw", type=int, default=0, help="the matrix's noise draw (seed 1000 + draw)")
    ap.add_argument("--law", default=None, help="smooth:M or free:L:offset (default: the family's own)")
    ap.add_argument("--scales", default="1", type=lambda v: [float(x) for x in v.split(",")])
    ap.add_argument("--refine", type=int, default=0,
                    help="refine the identified control by output error on the training "
                         "frames, at most this many evaluations (0: off)")
    ap.add_argument("--chord", type=int, default=0,
                    help="also refine the probes by this many chord steps with one Jacobian per "
                         "fold (at θ = 0), reused at every θ")
    ap.add_argument("--chord-damping", type=float, default=None,
                    help="chord steps with this fixed damping (× the largest singular value²), "
                         "none rejected: smooth in θ")
    ap.add_argument("--probe", default=None,
                    help="also score other models in the truth's place, e.g. "
                         "'quadratic_damping:250;wall_drag:9.5,16.6' (coefficients in order)")
    ap.add_argument("--rods", type=int, default=20)
    args = ap.parse_args()
    spec = law_spec(args.law or ("smooth:2" if args.family == "smooth" else "free:10:0.3"))

    t0 = time.perf_counter()
    coef = bd.coefficients(args.family, args.truth)
    effect = make_effect(args.truth) if coef else None
    effects = [effect] if effect else []
    theta = effect.coef_vector(coef) if effect else None
    extras = [effect.bind(theta, n_rods=args.rods)] if effect else []
    clean = bd.clean_beats(args.family, args.truth, args.rods)[100]
    ctl = bd.control_for(args.family, args.rods, extras)
    trace = bd.noisy(clean, 0.1, 1000 + args.draw, "floor")
    phase = fold_phase(trace.time, trace.period)
    beat, complete = beat_index(trace.time, trace.period)
    truth = clean.phi_clean
    shift = bd.PHASE_OFFSET[args.family]  # the recording's phase 0 in the control's own cycle
    print(f"{args.family} law, truth {args.truth} {coef or ''}, draw {args.draw}, law fitted "
          f"{spec.label}; N = {args.rods}, 3 beats × 100 frames, 0.1° "
          f"({time.perf_counter() - t0:.0f} s to make the beat)", flush=True)
    print("held-out error against the noise-free angles, per fold (°):")

    def line(name: str, errs: list[float]) -> None:
        print(f"  {name:<58} " + "  ".join(f"{e:.3f}" for e in errs) + f"   mean {np.mean(errs):.3f}",
              flush=True)

    clean_folds = [f for f, _ in folds(phase, truth, truth, beat, complete, 1.0)]

    def identified(states: list[Fold], source: list[Fold], th, *, effs=effects,
                   refine=None) -> list[float]:
        """The control identified on ``source``'s training spline with ``effs`` at θ, run
        from ``states``; ``refine(k, control, extras)`` refines fold k's first, when given."""
        ex = [e.bind(th, n_rods=args.rods) for e in effs]
        out = []
        for k, (f, st, c) in enumerate(zip(source, states, clean_folds, strict=True)):
            ctl_k = identify_control(f, spec, effects=effs, theta=th)
            if refine is not None:
                ctl_k = refine(k, ctl_k, ex)
            try:
                out.append(rms_deg(control_error(ctl_k, ex, st, c, phase_shift=spec.shift,
                                                 time_shift=0.0)))
            except RuntimeError:  # the run failed: say so in the table
                out.append(np.inf)
        return out

    line("true control, noise-free states",
         [rms_deg(control_error(ctl, extras, c, c, phase_shift=0.0, time_shift=shift))
          for c in clean_folds])
    line("identified from noise-free beats, true θ", identified(clean_folds, clean_folds, theta))

    def by_output_error(k: int, ctl_k, ex):
        return refine_control(ctl_k, ex, training[k], spec, max_nfev=args.refine)

    for scale in args.scales:
        pairs = folds(phase, trace.phi, truth, beat, complete, scale)
        noisy_folds, training = [f for f, _ in pairs], [t for _, t in pairs]
        tag = "" if scale == 1.0 else f" (λ = GCV × {scale:g})"
        line("true control, noisy training spline's states" + tag,
             [rms_deg(control_error(ctl, extras, f, c, phase_shift=0.0, time_shift=shift))
              for f, c in zip(noisy_folds, clean_folds, strict=True)])
        for name, th in (("true θ", theta), ("θ = 0", None if theta is None else 0 * theta)):
            if name == "θ = 0" and th is None:
                continue
            line(f"identified from noisy beats, {name}, noise-free states" + tag,
                 identified(clean_folds, noisy_folds, th))
            line(f"identified from noisy beats, {name}, noisy states (diagnose)" + tag,
                 identified(noisy_folds, noisy_folds, th))
            if args.refine:
                t1 = time.perf_counter()
                line(f"... refined on the training frames, {name}, noisy states" + tag,
                     identified(noisy_folds, noisy_folds, th, refine=by_output_error))
                print(f"  (refinement {time.perf_counter() - t1:.0f} s)", flush=True)
    chords = []
    if args.chord:
        t1 = time.perf_counter()
        chords = [ChordRefiner(identify_control(f, spec), t, spec) for f, t in zip(noisy_folds, training,
                                                                                   strict=True)]
        print(f"  (chord Jacobians of the three folds: {time.perf_counter() - t1:.1f} s)", flush=True)
    chord_s = [0.0]  # the chord steps' seconds, per probe

    def by_chord(k: int, ctl_k, ex):
        t1 = time.perf_counter()
        out = chords[k](ctl_k, ex, steps=args.chord, damping=args.chord_damping)
        chord_s[0] += time.perf_counter() - t1
        return out

    for item in (args.probe.split(";") if args.probe else []):
        # a probe replaces the truth's effect: the model a diagnosis would score instead
        name, values = item.split(":")
        probe = make_effect(name)
        th_p = probe.coef_vector([float(v) for v in values.split(",")])
        chord_s[0] = 0.0
        for label, refine, on in (("", None, True), (", refined", by_output_error, args.refine),
                                  (", chord", by_chord, args.chord)):
            if on:
                line(f"{item} instead{label}, noisy states",
                     identified(noisy_folds, noisy_folds, th_p, effs=[probe], refine=refine))
        if args.chord:
            print(f"  (chord steps of the three folds: {chord_s[0]:.2f} s)")
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
