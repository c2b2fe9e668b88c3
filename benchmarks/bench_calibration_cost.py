"""Seconds of a calibrated diagnosis at N = 20 (issue 13's budget: 3 minutes on 2 cores).

The beats are ``bench_diagnose.py``'s (3 beats × 100 frames at 0.1°, the matrix's first
noise draw, seed 1000), here at N = 20 with six candidate effects, diagnosed as
``cilia diagnose`` does by default: calibrated, 100 null beats per effect that passes the
screen, on 2 worker processes. ``--stress`` lowers the screen (no ΔIC or gain floor, only
a lower held-out error in every fold), so that more effects reach the calibration than on
any beat of the matrix: the cost of the calibration grows with the number it tests.

Run: ``python benchmarks/bench_calibration_cost.py [--cells paper/fluid_drag,smooth/fluid_drag]
[--stress] [--jobs 2] [--null-beats 100]``; one line per cell.
"""

from __future__ import annotations

import argparse
import time

from bench_diagnose import clean_beats, noisy

from cilia_core.diagnose import diagnose


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default="paper/fluid_drag,smooth/fluid_drag",
                    help="family/truth pairs, as in bench_diagnose.py")
    ap.add_argument("--rods", type=int, default=20)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--null-beats", type=int, default=100)
    ap.add_argument("--stress", action="store_true", help="no ΔIC or gain floor in the screen")
    args = ap.parse_args()
    screen = dict(min_gain=0.0, min_delta_ic=0.0) if args.stress else {}
    print("cell | screened | null beats run | seconds (total / calibration) | significant")
    for cell in args.cells.split(","):
        family, truth = cell.split("/")
        tr = noisy(clean_beats(family, truth, args.rods)[100], 0.1, 1000, f"{family}-{truth}-100-0")
        t0 = time.perf_counter()
        d = diagnose(tr, n_jobs=args.jobs, calibrate=True, n_null=args.null_beats, **screen)
        secs = time.perf_counter() - t0
        effs = [s for s in d.ranking if s.kind == "effect"]
        cal = d.calibration
        print(f"{cell}{' (stress)' if args.stress else ''} | {sum(s.screened for s in effs)} of {len(effs)} | "
              f"{cal.get('replicates_run')} | {secs:.1f} / {cal.get('seconds', float('nan')):.1f} | "
              f"{', '.join(s.effect for s in effs if s.significant) or 'none'}", flush=True)


if __name__ == "__main__":
    main()
