"""Seconds of a calibrated diagnosis at N = 20 (issue 13's budget: 3 minutes on 2 cores).

The beats are ``bench_diagnose.py``'s (3 beats × 100 frames at 0.1°, the matrix's first
noise draw or those given with ``--draws``), here at N = 20 with six candidate effects, diagnosed as
``cilia diagnose`` does by default: calibrated, 100 null beats per effect that passes the
screen, on 2 worker processes. ``--stress`` lowers the screen (no ΔIC or gain floor, only
a lower held-out error in every fold), so that more effects reach the calibration than on
any beat of the matrix: the cost of the calibration grows with the number it tests.
``--cli`` times the command itself on the beat written as a CSV (import, progress bar and
JSON included), as a user runs it.

Run: ``python benchmarks/bench_calibration_cost.py [--cells paper/fluid_drag,smooth/fluid_drag]
[--stress] [--draws 0,3] [--cli] [--jobs 2] [--null-beats 100]``; one line per cell and draw.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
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
    ap.add_argument("--cli", action="store_true",
                    help="time `cilia diagnose` on the beat written as a CSV (its progress bar on), "
                         "import and all, as a user runs it")
    ap.add_argument("--draws", default="0",
                    help="bench_diagnose.py's noise draws, comma-separated (noise seed 1000 + draw, "
                         "diagnosis seed = draw as in its matrix)")
    args = ap.parse_args()
    screen = dict(min_gain=0.0, min_delta_ic=0.0) if args.stress else {}
    made = {}
    print("cell | screened | null beats run | seconds (total / calibration) | significant")
    for cell, draw in ((c, int(k)) for c in args.cells.split(",") for k in args.draws.split(",")):
        family, truth = cell.split("/")
        if cell not in made:  # the clean beats (minutes for the paper's law), once per cell
            made[cell] = clean_beats(family, truth, args.rods)[100]
        tr = noisy(made[cell], 0.1, 1000 + draw,
                   f"{family}-{truth}-100-{draw}")
        if args.cli:
            secs, effs, cal = run_cli(tr, args, draw)
        else:
            t0 = time.perf_counter()
            d = diagnose(tr, n_jobs=args.jobs, calibrate=True, n_null=args.null_beats, seed=draw, **screen)
            secs = time.perf_counter() - t0
            effs = [s for s in d.ranking if s.kind == "effect"]
            cal = d.calibration
        tag = f"{cell} draw {draw}{' (stress)' if args.stress else ''}{' (cli)' if args.cli else ''}"
        print(f"{tag} | {sum(s.screened for s in effs)} of {len(effs)} | "
              f"{cal.get('replicates_run')} | {secs:.1f} / {cal.get('seconds', float('nan')):.1f} | "
              f"{', '.join(s.effect for s in effs if s.significant) or 'none'}", flush=True)


def run_cli(tr, args, draw: int):
    """Wall seconds of ``cilia diagnose`` on ``tr`` (the period given, as the library run has it)."""
    with tempfile.TemporaryDirectory() as tmp:
        path, out = Path(tmp) / "beat.csv", Path(tmp) / "out.json"
        cols = ",".join(f"phi_{i + 1}" for i in range(tr.phi.shape[1]))
        np.savetxt(path, np.column_stack([tr.time, tr.phi]), delimiter=",", fmt="%.17g",
                   header=f"time,{cols}", comments="")
        exe = Path(sys.executable).with_name("cilia")  # this environment's, not the first on PATH
        cmd = [str(exe) if exe.exists() else "cilia", "diagnose", str(path), "--period", repr(tr.period),
               "--seed", str(draw), "--jobs", str(args.jobs), "--null-beats", str(args.null_beats), "--json", str(out)]
        if args.stress:
            cmd += ["--min-gain", "0", "--min-delta-ic", "0"]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        secs = time.perf_counter() - t0
        d = json.loads(out.read_text())
    effs = [SimpleNamespace(**e) for e in d["ranking"] if e["kind"] == "effect"]
    return secs, effs, d.get("calibration", {})


if __name__ == "__main__":
    main()
