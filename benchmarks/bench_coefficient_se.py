"""Does a found effect's ± say how far its coefficient is from the truth?

For one cell of the diagnosis matrix (``bench_diagnose.py``: N = 20, 3 beats × 100 frames
at 0.1°, or × 13 frames at 1° with ``--frames 13``, the noise draw seeded 1000 + draw),
each draw's θ is fitted as ``cilia diagnose --fast`` fits it, with the law fixed (smooth
M = 2 on the smooth law's beats, free L = 10 on the diagnosis's ⅓ grid on the paper's) and
the true effect the only candidate. Then:

- ``gauss-newton``: the θ search's own ± (white noise, control held fixed);
- ``bootstrap``: the ± a calibrated diagnosis reports (``cilia_core.uncertainty``),
  ``--boot`` noise draws of the fitted model's beat, θ refitted on each.

Reported per draw: θ̂, both ±, the bootstrap's bias estimate and seconds, and whether the
fitted model settled into a periodic beat (when it did not, a diagnosis reports no
bootstrap ±, and neither does the summary here); over the draws: θ̂'s spread, its RMS error
against the truth, the median of each ±, and how often θ̂ ± 2·(±) holds the truth.

Run: ``python benchmarks/bench_coefficient_se.py [--family smooth|paper]
[--truth quadratic_damping|fluid_drag] [--frames 100|13] [--draws 5] [--boot 20] [--refine 0] [--cache DIR]``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from bench_diagnose import MAIN, QUALITIES, cached_clean_beats, coefficients, noisy

from cilia_core.calibrate import estimate_noise
from cilia_core.diagnose import beat_index, diagnose
from cilia_core.effects import make_effect
from cilia_core.smoothing import fold_phase, smooth_periodic
from cilia_core.trajectory import LawSpec
from cilia_core.uncertainty import bootstrap_coefficients

N_RODS = 20
NOISE_DEG = dict(QUALITIES)  # frames per beat -> noise (°)
LAW = {"smooth": LawSpec("smooth", 2), "paper": LawSpec("free", 10, 1 / 3)}


def one_draw(clean, family: str, truth: str, draw: int, *, noise_deg: float, boot: int, refine: int,
             jobs: int):
    tr = noisy(clean, noise_deg, 1000 + draw, f"{family}-{truth}-{draw}")
    spec = LAW[family]
    t0 = time.perf_counter()
    d = diagnose(tr, control=spec.law, law_size=spec.size, law_offset=spec.offset,
                 candidates=[truth], simulate_angles=False, n_jobs=jobs, refine=refine)
    fit_s = time.perf_counter() - t0
    sc = d.ranking[0]
    e = make_effect(truth)
    phase = fold_phase(tr.time, d.params["period"])
    bidx, complete = beat_index(tr.time, d.params["period"])
    whole = smooth_periodic(phase, tr.phi)
    sigma = estimate_noise(phase, tr.phi, smooth=whole).noise_rad
    opts = dict(refine=refine, max_nfev=12)
    bt = bootstrap_coefficients(phase, tr.phi, bidx, complete, spec, e,
                                np.array([sc.coefficients[c] for c in e.coefficients]),
                                damping=5000.0, sigma=sigma, whole=whole, options=opts,
                                cycles=(tr.time - tr.time[0]) / d.params["period"],
                                n_boot=boot, seed=draw, jobs=jobs)
    return sc, bt, fit_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", default="smooth", choices=tuple(LAW))
    ap.add_argument("--truth", default="quadratic_damping", choices=("quadratic_damping", "fluid_drag"))
    ap.add_argument("--frames", type=int, default=100, choices=tuple(NOISE_DEG),
                    help="frames per beat (the noise is the matrix's for that quality)")
    ap.add_argument("--draws", type=int, default=5)
    ap.add_argument("--first-draw", type=int, default=0)
    ap.add_argument("--boot", type=int, default=20)
    ap.add_argument("--refine", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=None)
    args = ap.parse_args()
    clean = cached_clean_beats(args.family, args.truth, N_RODS, args.cache)[args.frames]
    truth = coefficients(args.family, args.truth)
    main_c = MAIN[args.truth]
    print(f"{args.family} law, {args.truth} {truth}, {args.frames} frames/beat at "
          f"{NOISE_DEG[args.frames]:g}°, law {LAW[args.family].label}, "
          f"refine {args.refine}, {args.boot} bootstrap draws")
    print(f"{'draw':>4s} {'θ̂':>10s} {'err':>7s} {'± GN':>9s} {'± boot':>9s} {'bias':>9s} "
          f"{'fit s':>6s} {'boot s':>7s} settled")
    est, gn, bs = [], [], []
    for k in range(args.first_draw, args.first_draw + args.draws):
        sc, bt, fit_s = one_draw(clean, args.family, args.truth, k, noise_deg=NOISE_DEG[args.frames],
                                 boot=args.boot, refine=args.refine, jobs=args.jobs)
        v = sc.coefficients[main_c]
        est.append(v)
        gn.append(sc.uncertainty[main_c])
        bs.append(bt.se[main_c] if bt.ok else np.nan)  # what a diagnosis would report
        print(f"{k:4d} {v:10.4g} {v / truth[main_c] - 1:+7.1%} {gn[-1]:9.3g} {bs[-1]:9.3g} "
              f"{bt.bias[main_c]:+9.3g} {fit_s:6.1f} {bt.seconds:7.1f} {'yes' if bt.settled else ' no':>7s}  "
              + ", ".join(f"{c}={x:.4g}±{bt.se[c]:.3g}" for c, x in sc.coefficients.items()),
              flush=True)
    est_a, gn_a, bs_a = np.array(est), np.array(gn), np.array(bs)
    t = truth[main_c]
    print(f"{main_c}: truth {t:g}; θ̂ mean {est_a.mean():.4g}, SD over draws "
          f"{est_a.std(ddof=1) if len(est) > 1 else float('nan'):.3g}, RMS error "
          f"{np.sqrt(np.mean((est_a - t) ** 2)):.3g}")
    for name, s in (("gauss-newton", gn_a), ("bootstrap", bs_a)):
        has = np.isfinite(s)  # a bootstrap of a fitted model that never settled gives no ±
        cover = int(np.sum(np.abs(est_a[has] - t) <= 2 * s[has]))
        med = float(np.median(s[has])) if has.any() else float("nan")
        why = "the model never settled" if name == "bootstrap" else "no θ beat θ = 0"
        print(f"  {name:12s}: median ± {med:.3g}; truth within θ̂ ± 2·(±) in {cover}/{int(has.sum())}"
              + ("" if has.all() else f" (no ± on {int((~has).sum())} draw(s): {why})"))


if __name__ == "__main__":
    main()
