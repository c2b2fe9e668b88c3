"""Is paper-law quadratic damping's b2 bias the refinement's, or the data's?

Under the paper's law the refined diagnosis ranks quadratic damping first on every draw
but gains only 10–12% and puts b2 36–89% high (README, *Refinement by output error*).
One suspect is the refinement itself: 60 training runs of Levenberg–Marquardt on one
Jacobian, improved by Broyden updates, is a local step, not the output-error optimum.

This script takes the matrix's N = 20 paper-law beat with b2 = 2000 (3 × 100 frames,
0.1°, the noise draw seeded 1000 + draw), fixes the law at free L = 10 on the diagnosis's
grid (⅓ of an interval), and at each b2 profiles the held-out error of three controls over
the leave-one-beat-out folds:

- ``inverse``: the inverse method's control, identified with the effect at b2;
- ``refined 60``: that control refined as ``cilia diagnose --refine 60`` does (a Jacobian
  made at the control, with the effect in the chain);
- ``restarted``: the refinement run again from where the last one ended, at most 30
  runs each, so that every restart makes a fresh Jacobian (Gauss–Newton with restarts),
  until a restart gains less than 0.1% of the training cost or ``--restarts`` are spent.

b2 = 0 is scored with the effect in the chain at zero, which is the law alone but makes
its Jacobian the same way. Reported: the held-out RMS (°) over all folds, the training
cost per fold in units of n σ² (1 is the noise floor), and the gain of each b2 over b2 = 0.

Run: ``python benchmarks/bench_refine_depth.py [--draw 0] [--b2 0,1000,2000,3000]
[--restarts 6] [--cache DIR]`` (the noise-free beats, made as ``bench_diagnose.py`` makes
them and kept in the same cache, take a few minutes).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from bench_diagnose import cached_clean_beats, noisy
from bench_paper_law_bias import folds_for

from cilia_core.effects import make_effect
from cilia_core.trajectory import LawSpec, identify_control, refine_control, run_control

N_RODS = 20
NOISE_DEG = 0.1
KINDS = ("inverse", "refined 60", "restarted")


def profile(folds, b2: float, restarts: int) -> dict[str, tuple[np.ndarray, list[float]]]:
    """Per kind of control: the held-out residuals of every fold and the training costs."""
    spec = LawSpec("free", 10, 1 / 3)
    qd = make_effect("quadratic_damping")
    theta = np.array([b2])
    sig2 = np.deg2rad(NOISE_DEG) ** 2
    extras = [qd.bind(theta, n_rods=N_RODS)]  # at b2 = 0 too: the Jacobian made the same way
    out: dict[str, tuple[list, list[float]]] = {k: ([], []) for k in KINDS}
    for f in folds:
        n = f.train_phi.size
        start = identify_control(f, spec, effects=[qd], theta=theta)
        r, _ = run_control(f, spec, start, extras, f.train_phase, f.train_phi)
        controls = {"inverse": (start, float(np.sum(r**2)))}
        ctl, done = refine_control(f, spec, start, extras, runs=60)
        controls["refined 60"] = (ctl, done.cost)
        ctl, cost = start, np.inf
        for _ in range(restarts):
            ctl, done = refine_control(f, spec, ctl, extras, runs=30)
            gained = (cost - done.cost) / done.cost
            cost = done.cost
            if gained < 1e-3:
                break
        controls["restarted"] = (ctl, cost)
        for kind, (c, train) in controls.items():
            r, ok = run_control(f, spec, c, extras, f.test_phase, f.test_phi)
            if not ok:
                raise RuntimeError(f"b2 = {b2}: the held-out run of the {kind} control failed")
            out[kind][0].append(r.ravel())
            out[kind][1].append(train / (n * sig2))
    return {k: (np.concatenate(v[0]), v[1]) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draw", type=int, default=0, help="noise draw (seed 1000 + draw)")
    ap.add_argument("--b2", default="0,1000,2000,3000", help="the b2 values to profile")
    ap.add_argument("--restarts", type=int, default=6, help="at most this many restarts")
    ap.add_argument("--cache", type=Path, default=None,
                    help="a folder for the noise-free beats, shared with bench_diagnose.py --cache")
    args = ap.parse_args()
    t0 = time.perf_counter()
    beat = cached_clean_beats("paper", "quadratic_damping", N_RODS, args.cache)[100]
    phi = noisy(beat, NOISE_DEG, 1000 + args.draw, "refine-depth").phi
    folds = folds_for(beat.trace, beat.damping, phi, phi)
    print(f"# paper law + quadratic damping b2 2000, N = {N_RODS}, 3 × 100 frames, "
          f"{NOISE_DEG}°, draw {args.draw}; free L = 10 +0.33 (beat ready in "
          f"{time.perf_counter() - t0:.0f} s)")
    print(f"{'b2':>6s}  " + "  ".join(f"{k + ': RMS°, gain, train/nσ²':>40s}" for k in KINDS))
    base: dict[str, float] = {}
    for b2 in [float(x) for x in args.b2.split(",")]:
        t1 = time.perf_counter()
        got = profile(folds, b2, args.restarts)
        cells = []
        for kind in KINDS:
            rms = float(np.rad2deg(np.sqrt(np.mean(got[kind][0] ** 2))))
            if b2 == 0:
                base[kind] = rms
            gain = f"{100 * (1 - rms / base[kind]):+5.1f}%" if kind in base else "  –   "
            train = "/".join(f"{c:.2f}" for c in got[kind][1])
            cells.append(f"{rms:.4f} {gain} {train:>16s}")
        print(f"{b2:6.0f}  " + "  ".join(f"{c:>40s}" for c in cells)
              + f"  ({time.perf_counter() - t1:.0f} s)", flush=True)
    print(f"# {time.perf_counter() - t0:.0f} s in all")


if __name__ == "__main__":
    main()
