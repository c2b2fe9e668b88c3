"""False discoveries of the calibrated diagnosis on null beats, and its power on effect beats.

Beats as in ``bench_diagnose.py`` (the smooth law and the paper's piecewise-constant law;
100 frames per beat at 0.1° and 13 at 1°; 3 beats), each draw with fresh noise. Every
beat is diagnosed once, calibrated (up to ``n_null`` null beats per screened effect, Holm over
the effects tried, alpha 0.01); what ``--fast`` would have said is each entry's
``screened`` flag (the screen alone), and its time is the total minus the calibration's.

Reported per cell: beats with any significant effect on nulls (the family-wise false
discovery rate the calibration promises to hold at alpha), the true effect found first
and significant on effect beats, and the median seconds.

Run: ``python benchmarks/bench_calibration.py [--rods 8] [--draws 2] [--null-beats 100]
[--truths none,quadratic_damping] [--first-draw 0] [--csv out/calibration.csv]``; rows are
appended to ``benchmarks/out/calibration.csv`` (or ``--csv``) as they are measured (``--table`` prints a CSV's table).
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np
from bench_diagnose import (
    PHASE_OFFSET,
    QUALITIES,
    append_row,
    clean_beats,
    coefficients,
    noisy,
    p_values,
    verdicts,
)

from cilia_core.diagnose import diagnose

OUT = Path(__file__).resolve().parent / "out"


def run(args: argparse.Namespace, path: Path) -> list[dict]:
    rows: list[dict] = []
    made = {(t, f): clean_beats(f, t, args.rods) for t in args.truths.split(",")
            for f in args.families.split(",")}
    # the draw is the outer loop: a run stopped early has every cell about equally filled
    for draw in range(args.first_draw, args.first_draw + args.draws):
        for (truth, family), beats in made.items():
            target = truth if coefficients(family, truth) else None
            for fpb, noise in QUALITIES:
                tr = noisy(beats[fpb], noise, 5000 + draw, f"{family}-{truth}-{fpb}-{draw}")
                row = dict(family=family, truth=truth, fpb=fpb, noise_deg=noise, draw=draw,
                           phase_offset=PHASE_OFFSET[family])
                t0 = time.perf_counter()
                d = diagnose(tr, n_jobs=args.jobs, simulate_angles=False, calibrate=True,
                             n_null=args.null_beats, seed=draw)
                secs = time.perf_counter() - t0
                effs = [s for s in d.ranking if s.kind == "effect"]
                # the screen alone (what --fast decides) is each entry's `screened`
                for mode, flag in (("fast", "screened"), ("calibrated", "significant")):
                    found, false, _ = verdicts(effs, target, flag)
                    row[f"{mode}_significant"] = ";".join(s.effect for s in effs if getattr(s, flag))
                    row[f"{mode}_false"] = bool(false)
                    row[f"{mode}_found"] = found
                row["fast_seconds"] = round(secs - d.calibration.get("seconds", 0.0), 1)
                row["calibrated_seconds"] = round(secs, 1)
                row["noise_deg_est"] = round(float(d.calibration["noise_deg"]), 4)
                row["p_values"] = p_values(effs)
                row["law"] = d.control["label"]
                rows.append(row)
                append_row(path, row)
                print(row, flush=True)
    return rows


def table(rows: list[dict]) -> str:
    out = ["| family | truth | frames/beat, noise | beats | fast: false / found | calibrated: false / found "
           "| noise estimate (median) | seconds fast / calibrated (median) |",
           "|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r["family"], r["truth"], int(r["fpb"]), float(r["noise_deg"])) for r in rows})
    for fam, tru, fpb, noise in keys:
        rs = [r for r in rows if (r["family"], r["truth"], int(r["fpb"]), float(r["noise_deg"]))
              == (fam, tru, fpb, noise)]
        n = len(rs)

        def cnt(k: str, rs=rs) -> int:
            return sum(str(r[k]) == "True" for r in rs)

        found_f = "–" if tru == "none" else f"{cnt('fast_found')}/{n}"
        found_c = "–" if tru == "none" else f"{cnt('calibrated_found')}/{n}"
        est = np.median([float(r["noise_deg_est"]) for r in rs])
        out.append(f"| {fam} | {tru} | {fpb}, {noise:g}° | {n} | {cnt('fast_false')}/{n} / {found_f} "
                   f"| {cnt('calibrated_false')}/{n} / {found_c} | {est:.3g}° "
                   f"| {np.median([float(r['fast_seconds']) for r in rs]):.0f} / "
                   f"{np.median([float(r['calibrated_seconds']) for r in rs]):.0f} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rods", type=int, default=8)
    ap.add_argument("--draws", type=int, default=2)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--null-beats", type=int, default=100)
    ap.add_argument("--families", default="paper,smooth")
    ap.add_argument("--truths", default="none,quadratic_damping")
    ap.add_argument("--first-draw", type=int, default=0, help="noise draws start here (seed 5000 + draw)")
    ap.add_argument("--csv", type=Path, default=OUT / "calibration.csv", help="rows are appended here")
    ap.add_argument("--table", type=Path, default=None)
    args = ap.parse_args()
    if args.table:
        with args.table.open() as fh:
            print(table(list(csv.DictReader(fh))))
        return
    OUT.mkdir(exist_ok=True)
    rows = run(args, args.csv)
    print(table(rows))


if __name__ == "__main__":
    main()
