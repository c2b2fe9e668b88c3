"""The trajectory-space diagnosis over a matrix of control laws, truths and qualities.

Cells: control-law family × hidden truth × quality.

- families: ``smooth`` (``laws.travelling_wave_control``: constant c_i, ψ⁰_i(t) with 2
  harmonics) and ``paper`` (``synthetic.paper_law_beat``: c and ψ⁰ piecewise constant on
  10 intervals, each rod's stiffness chain resetting at its own ψ maximum, recorded from
  0.37 of the control's cycle);
- truths: none, fluid_drag (ξ_t 10, ξ_n 20), quadratic_damping (b2 250 under the smooth
  law, 2000 under the paper's), cubic_stiffness (k3 1.5e4);
- qualities: 100 frames per beat at 0.1°, and 13 frames per beat at 1° (hand traces).

Each (family, truth, quality) is simulated once until periodic; every draw adds fresh
Gaussian angle noise; ``diagnose`` runs with its defaults (control law chosen by the
criterion). Reported per cell: *found* (the true effect is the top effect and
significant), *false* (a significant effect other than the truth, or any on a null),
*wrong pick* (the top effect is significant, unconfounded and not the truth), the median
coefficient error of the true effect's own row, and the median runtime.

Run: ``python benchmarks/bench_diagnose.py [--rods 20] [--draws 5] [--jobs 2]``; results
also go to ``benchmarks/out/diagnose_matrix.csv``.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np

from cilia_core.chain import to_relative
from cilia_core.diagnose import diagnose
from cilia_core.effects import make_effect
from cilia_core.laws import travelling_wave_control
from cilia_core.synthetic import _with_reset, generate_beat, travelling_bend_control
from cilia_core.trace import make_trace

OUT = Path(__file__).resolve().parent / "out"
TRUTHS = {
    "none": None,
    "fluid_drag": {"xi_t": 10.0, "xi_n": 20.0},
    "quadratic_damping": None,  # per family below
    "cubic_stiffness": {"k3": 1.5e4},
}
QD = {"smooth": {"b2": 250.0}, "paper": {"b2": 2000.0}}
QUALITIES = ((100, 0.1), (13, 1.0))
# the coefficient each effect is mainly judged by (ξ_t of drag: the chain hardly slides
# along itself, so the tangential coefficient is weakly determined)
MAIN = {"fluid_drag": "xi_n", "quadratic_damping": "b2", "cubic_stiffness": "k3"}
PHASE_OFFSET = {"smooth": 0.21, "paper": 0.37}


def coefficients(family: str, truth: str) -> dict[str, float] | None:
    if truth == "quadratic_damping":
        return QD[family]
    return TRUTHS[truth]


def control_for(family: str, n_rods: int, extras):
    if family == "smooth":
        return travelling_wave_control(n_rods)
    ctl = travelling_bend_control(n_rods, 10)
    beat = generate_beat(ctl, extras=extras, frames_per_beat=200)
    psi = to_relative(beat.phi_clean)
    return _with_reset(ctl, (np.argmax(psi, axis=0) * 10) // psi.shape[0])


def clean_beats(family: str, truth: str, n_rods: int):
    coef = coefficients(family, truth)
    extras = [make_effect(truth).bind(coef, n_rods=n_rods)] if coef else []
    ctl = control_for(family, n_rods, extras)
    return {fpb: generate_beat(ctl, extras=extras, frames_per_beat=fpb, n_beats=3,
                               noise_deg=0.0, phase_offset=PHASE_OFFSET[family])
            for fpb, _ in QUALITIES}


def run(n_rods: int, draws: int, jobs: int, families, truths, path: Path) -> list[dict]:
    """Every cell in turn; each row is appended to ``path`` as soon as it is measured."""
    rows = []
    for truth in truths:
        for family in families:
            t0 = time.perf_counter()
            beats = clean_beats(family, truth, n_rods)
            print(f"# {family}/{truth}: beats made in {time.perf_counter() - t0:.0f} s", flush=True)
            coef = coefficients(family, truth)
            for fpb, noise in QUALITIES:
                clean = beats[fpb]
                for draw in range(draws):
                    rng = np.random.default_rng(1000 + draw)
                    phi = clean.phi_clean + np.deg2rad(noise) * rng.standard_normal(
                        clean.phi_clean.shape)
                    tr = make_trace(clean.trace.time, phi, period=clean.trace.period,
                                    source=f"{family}-{truth}-{fpb}-{draw}")
                    t1 = time.perf_counter()
                    d = diagnose(tr, n_jobs=jobs, simulate_angles=False)
                    secs = time.perf_counter() - t1
                    effs = [s for s in d.ranking if s.kind == "effect"]
                    sig = [s.effect for s in effs if s.significant]
                    top = effs[0]
                    target = truth if coef else None
                    found = bool(target and top.effect == target and top.significant)
                    false = [e for e in sig if e != target]
                    wrong = bool(top.significant and not top.confounded_with
                                 and top.effect != target)
                    err = err_main = np.nan
                    if coef:
                        own = next(s for s in effs if s.effect == target)
                        errs = {k: abs(own.coefficients[k] / v - 1) for k, v in coef.items()}
                        err = float(max(errs.values()))
                        err_main = float(errs[MAIN[truth]])
                    rows.append(dict(family=family, truth=truth, fpb=fpb, noise_deg=noise,
                                     draw=draw, law=d.control["label"], top=top.effect,
                                     found=found, false=";".join(false), wrong_pick=wrong,
                                     coef_err=err, coef_err_main=err_main, seconds=secs,
                                     base_error=d.base_error))
                    with path.open("a", newline="") as fh:
                        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
                        if fh.tell() == 0:
                            w.writeheader()
                        w.writerow(rows[-1])
                    print(f"{family:6s} {truth:18s} {fpb:3d} {noise:3.1f}° #{draw} law {d.control['label']:16s} "
                          f"top {top.effect:18s} sig {','.join(sig) or '-':30s} found {found!s:5s} "
                          f"coef err {err:6.2f}  {secs:5.1f} s", flush=True)
    return rows


def table(rows: list[dict]) -> str:
    out = ["| family | truth | frames/beat, noise | found | false discoveries | wrong picks "
           "| main coef. error (median) | all coef. (median max) | seconds (median) |",
           "|---|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r["family"], r["truth"], r["fpb"], r["noise_deg"]) for r in rows},
                  key=lambda k: (k[0], list(TRUTHS).index(k[1]), -k[2]))
    for fam, tru, fpb, noise in keys:
        rs = [r for r in rows if (r["family"], r["truth"], r["fpb"], r["noise_deg"]) == (fam, tru, fpb, noise)]
        n = len(rs)
        found = "–" if tru == "none" else f"{sum(r['found'] for r in rs)}/{n}"
        false = sum(bool(r["false"]) for r in rs)
        wrong = sum(r["wrong_pick"] for r in rs)
        errs = [r["coef_err"] for r in rs if np.isfinite(r["coef_err"])]
        mains = [r["coef_err_main"] for r in rs if np.isfinite(r["coef_err_main"])]
        err = f"{100 * np.median(errs):.0f}%" if errs else "–"
        main = f"{100 * np.median(mains):.0f}%" if mains else "–"
        out.append(f"| {fam} | {tru} | {fpb}, {noise:g}° | {found} | {false}/{n} | {wrong}/{n} | {main} "
                   f"| {err} | {np.median([r['seconds'] for r in rs]):.1f} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rods", type=int, default=20)
    ap.add_argument("--draws", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--families", default="smooth,paper")
    ap.add_argument("--truths", default=",".join(TRUTHS))
    ap.add_argument("--table", type=Path, default=None,
                    help="only print the table of a CSV written before (e.g. a partial run)")
    args = ap.parse_args()
    if args.table:
        with args.table.open() as fh:
            rows = [dict(r, fpb=int(r["fpb"]), noise_deg=float(r["noise_deg"]),
                         found=r["found"] == "True", wrong_pick=r["wrong_pick"] == "True",
                         coef_err=float(r["coef_err"]), coef_err_main=float(r["coef_err_main"]),
                         seconds=float(r["seconds"])) for r in csv.DictReader(fh)]
        print(table(rows))
        return
    OUT.mkdir(exist_ok=True)
    path = OUT / "diagnose_matrix.csv"
    path.unlink(missing_ok=True)
    rows = run(args.rods, args.draws, args.jobs, args.families.split(","), args.truths.split(","),
               path)
    print(table(rows))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
