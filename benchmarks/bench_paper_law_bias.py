"""Why the drag coefficients come out far off under the paper's law: noise, or the method?

The matrix (``bench_diagnose.py``) finds ξ 5–82% off on paper-law fluid-drag beats, where the
smooth law's are within 3%. This script takes one such beat (N = 20, 3 × 100 frames, the
matrix's generator and noise draw) and fits fluid and wall drag exactly as the diagnosis
does (``trajectory.fit_effect`` over leave-one-beat-out folds), with the law fixed at free
L = 10, under four conditions:

- ``noisy``: the trace as the user has it (0.1° noise in training and held-out frames);
- ``clean training``: the training beats' noise removed, held-out frames still noisy;
- ``clean held-out``: the reverse;
- ``clean``: no noise at all.

Each at the diagnosis's grid offset (1/3 of an interval) and at the beat's true one (0.3).
It also reports how well the control identified at the *true* θ matches the true
stiffness: c/c_true over every rod and interval of the first fold.

``--beats 3,5,8`` asks instead how the error falls with the length of the recording: one
recording of the largest number of beats (the matrix's control and drag), its first k
beats with each draw's noise, fluid and wall drag fitted at both offsets.

``--offsets 0.27,0.3,…`` fits both drags on the recorded beat at each offset instead.

Run: ``python benchmarks/bench_paper_law_bias.py [--draw 0] [--truth fluid_drag]``,
``… --beats 3,5,8 [--draws 5]`` or ``… --offsets 0.27,0.3,0.3333,0.36``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
from bench_diagnose import PHASE_OFFSET, clean_beats, coefficients, control_for, noisy

from cilia_core.diagnose import beat_index
from cilia_core.effects import make_effect
from cilia_core.smoothing import fold_phase
from cilia_core.synthetic import generate_beat
from cilia_core.trace import Trace, make_trace
from cilia_core.trajectory import (
    Fold,
    LawSpec,
    fit_effect,
    force_space_start,
    identify_control,
    make_folds,
)

CONDITIONS = ("noisy", "clean training", "clean held-out", "clean")
#: the matrix records the paper-law beats from 0.37 of the control's cycle: the switches
#: fall at trace phase 0.03 + k/10, 0.3 of an interval into the analysis grid, and the
#: control's interval k + 4 is the law's interval k
TRUE_OFFSET, ROLL = 0.3, 4
DRAGS = ("fluid_drag", "wall_drag")


def folds_for(tr: Trace, damping: float, train_phi: np.ndarray,
              test_phi: np.ndarray) -> list[Fold]:
    """``trajectory.make_folds`` (one held-out beat each) of ``train_phi``, scored against
    ``test_phi`` instead."""
    phase = fold_phase(tr.time, tr.period)
    idx, beats = beat_index(tr.time, tr.period)
    folds, _ = make_folds(phase, train_phi, idx, beats, damping=damping)
    return [replace(f, test_phi=test_phi[idx == k]) for f, k in zip(folds, beats, strict=True)]


def fit_at(folds: list[Fold], offset: float, names: tuple[str, ...] = DRAGS,
           ) -> dict[str, tuple[np.ndarray, float]]:
    """Each effect's θ and held-out RMS (°) under free L = 10 at ``offset``."""
    spec = LawSpec("free", 10, offset)
    out = {}
    for name in names:
        e = make_effect(name)
        fit = fit_effect(folds, spec, e, start=force_space_start(folds[0], spec, e))
        out[name] = (fit.theta, float(np.rad2deg(np.sqrt(np.mean(fit.residual**2)))))
    return out


def sweep_beats(counts: list[int], draws: int) -> None:
    """ξ_n of fluid drag, and which drag leaves the lower error, against the beats recorded."""
    t0 = time.perf_counter()
    coef = coefficients("paper", "fluid_drag")
    extras = [make_effect("fluid_drag").bind(coef, n_rods=20)]
    made = generate_beat(control_for("paper", 20, extras), extras=extras, frames_per_beat=100,
                         n_beats=max(counts), noise_deg=0.0, phase_offset=PHASE_OFFSET["paper"])
    print(f"# paper law + fluid drag {coef}, N = 20, 100 frames per beat, 0.1°; "
          f"{max(counts)} beats made in {time.perf_counter() - t0:.0f} s")
    print(f"{'beats':>5s} {'offset':>6s}  ξ_n of fluid drag per draw (truth 20)   "
          "median error  fluid drag's error lower")
    for k in counts:
        n = 100 * k
        first = replace(made, phi_clean=made.phi_clean[:n], trace=make_trace(
            made.trace.time[:n], made.phi_clean[:n], period=made.trace.period, source="bias"))
        per_draw = []
        for draw in range(draws):
            phi = noisy(first, 0.1, 1000 + draw, "bias").phi
            folds = folds_for(first.trace, made.damping, phi, phi)
            per_draw.append({off: fit_at(folds, off) for off in (1 / 3, TRUE_OFFSET)})
        for off in (1 / 3, TRUE_OFFSET):
            xi_n = [d[off]["fluid_drag"][0][1] for d in per_draw]
            lower = sum(d[off]["fluid_drag"][1] < d[off]["wall_drag"][1] for d in per_draw)
            err = np.median(np.abs(np.array(xi_n) / coef["xi_n"] - 1))
            print(f"{k:5d} {off:6.3f}  " + " ".join(f"{v:5.1f}" for v in xi_n)
                  + f"   {100 * err:10.0f}%  {lower} of {draws}", flush=True)
    print(f"# {time.perf_counter() - t0:.0f} s in all")


def scan_offsets(offsets: list[float], draw: int) -> None:
    """Both drags on the noisy 3-beat trace at each switch-grid offset (in intervals)."""
    beat = clean_beats("paper", "fluid_drag", 20)[100]
    phi = noisy(beat, 0.1, 1000 + draw, "bias").phi
    folds = folds_for(beat.trace, beat.damping, phi, phi)
    print(f"{'offset':>6s}  {'fluid drag ξ_t, ξ_n, RMS':>26s}  {'wall drag ξ_t, ξ_n, RMS':>26s}"
          "  lower")
    for off in offsets:
        fits = fit_at(folds, off)
        cells = [f"{th[0]:6.1f} {th[1]:6.1f} {rms:.4f}°" for th, rms in fits.values()]
        lower = min(fits, key=lambda k: fits[k][1])
        print(f"{off:6.3f}  {cells[0]:>26s}  {cells[1]:>26s}  {lower}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draw", type=int, default=0, help="noise draw (seed 1000 + draw, as the matrix)")
    ap.add_argument("--truth", default="fluid_drag", choices=("fluid_drag", "quadratic_damping"))
    ap.add_argument("--beats", default=None, help="e.g. 3,5,8: the sweep over recording length")
    ap.add_argument("--draws", type=int, default=5, help="noise draws of the sweep")
    ap.add_argument("--offsets", default=None,
                    help="e.g. 0.27,0.3,0.33: both drags on the recorded beat at these offsets")
    args = ap.parse_args()
    if args.beats:
        sweep_beats([int(k) for k in args.beats.split(",")], args.draws)
        return
    if args.offsets:
        scan_offsets([float(x) for x in args.offsets.split(",")], args.draw)
        return
    t0 = time.perf_counter()
    beat = clean_beats("paper", args.truth, 20)[100]
    print(f"# paper law, N = 20, 3 × 100 frames, hidden {args.truth} "
          f"{coefficients('paper', args.truth)}; beats made in {time.perf_counter() - t0:.0f} s")
    noisy_phi = noisy(beat, 0.1, 1000 + args.draw, "bias").phi
    clean_phi = beat.phi_clean
    sources = {"noisy": (noisy_phi, noisy_phi), "clean training": (clean_phi, noisy_phi),
               "clean held-out": (noisy_phi, clean_phi), "clean": (clean_phi, clean_phi)}
    names = DRAGS if args.truth == "fluid_drag" else (args.truth,)
    print(f"{'condition':15s} {'offset':>6s}  " + "  ".join(f"{n:>34s}" for n in names))
    for cond in CONDITIONS:
        folds = folds_for(beat.trace, beat.damping, *sources[cond])
        for off in (1 / 3, TRUE_OFFSET):
            cells = []
            for name, (theta, rms) in fit_at(folds, off, names).items():
                coef = ", ".join(f"{c} {v:6.1f}" for c, v in zip(make_effect(name).coefficients,
                                                                  theta, strict=True))
                cells.append(f"{coef}  RMS {rms:.3f}°")
            print(f"{cond:15s} {off:6.3f}  " + "  ".join(f"{c:>34s}" for c in cells), flush=True)
    # the control identified at the true θ against the true stiffness
    e = make_effect(args.truth)
    theta = np.array([coefficients("paper", args.truth)[c] for c in e.coefficients])
    c_true = np.roll(beat.control.c, -ROLL, axis=0)
    spec = LawSpec("free", 10, TRUE_OFFSET)
    grids = {}
    for cond in ("noisy", "clean"):
        fold = folds_for(beat.trace, beat.damping, *sources[cond])[0]
        ctl = identify_control(fold, spec, effects=[e], theta=theta)
        ratio = ctl.c / c_true
        p10, p50, p90 = np.percentile(ratio, [10, 50, 90])
        print(f"# {cond}: identified c / true c at the true θ, over 20 rods × 10 intervals: "
              f"median {p50:.2f}, 10–90% {p10:.2f}–{p90:.2f}")
        grids[cond] = fold.on_grid(spec.grid(), spec.shift)["psi"].reshape(10, -1, 20)
    # what the data say about c in each interval: how far ψ moves there, against how far
    # the noisy training spline is off
    spread = np.rad2deg(np.median(grids["clean"].std(axis=1), axis=1))
    err = np.rad2deg(np.sqrt(np.mean((grids["noisy"] - grids["clean"]) ** 2, axis=(1, 2))))
    print("# ψ's standard deviation within each interval (°, median rod): "
          + " ".join(f"{v:.2f}" for v in spread))
    print("# the noisy training spline's ψ error in each interval (° RMS): "
          + " ".join(f"{v:.3f}" for v in err))
    print(f"# {time.perf_counter() - t0:.0f} s in all")


if __name__ == "__main__":
    main()
