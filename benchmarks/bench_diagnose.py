"""The trajectory-space diagnosis over a matrix of control laws, truths and qualities.

Cells: control-law family × hidden truth × quality.

- families: ``smooth`` (``laws.travelling_wave_control``: constant c_i, ψ⁰_i(t) with 2
  harmonics) and ``paper`` (``synthetic.paper_law_beat``: c and ψ⁰ piecewise constant on
  10 intervals, each rod's stiffness chain resetting at its own ψ maximum, recorded from
  0.37 of the control's cycle); and ``varying`` (``synthetic.varying_stiffness_control``:
  c_i(t) smooth, swinging ±40% in a wave that travels tipward, and ψ⁰_i(t) with 3 harmonics,
  recorded from 0.29 of its cycle), a class that only the smooth law with c(t) varying
  (``--c-harmonics 1``) holds;
- truths: none, fluid_drag (ξ_t 10, ξ_n 20), quadratic_damping (b2 250 under the smooth
  and varying laws, 2000 under the paper's), cubic_stiffness (k3 1.5e4);
- qualities: 100 frames per beat at 0.1°, and 13 frames per beat at 1° (hand traces).

Each (family, truth, quality) is simulated once until periodic; every draw adds fresh
Gaussian angle noise; ``diagnose`` runs as ``cilia diagnose`` does by default: the control
law chosen by the criterion, calibrated (up to ``--null-beats`` null beats per screened effect,
Holm over the effects tried, alpha 0.01), with the stepwise test (an effect the best one
explains is not significant; ``--marginal`` turns it off). What the screen alone would have
said is read from the same run (each entry's ``screened``, each effect judged alone); its
time is the total minus the calibration's. With ``--fast`` the run is ``cilia diagnose
--fast`` itself, and its verdict (the screen, then the stepwise test) is the fast column.
Reported per cell: *found* (the true effect is the top effect and
significant), *false* (a significant effect other than the truth, or any on a null),
*wrong pick* (the top effect is significant, unconfounded and not the truth), the median
coefficient error of the true effect's own row, and the median runtime.

Run: ``python benchmarks/bench_diagnose.py [--rods 20] [--draws 5] [--first-draw 0]
[--jobs 2] [--null-beats 100] [--fast] [--csv out/diagnose_matrix.csv]``; rows are
appended to the CSV as they are measured, the draw outermost; ``--table CSV`` prints a
CSV's table. ``--families``, ``--truths``, ``--frames`` (100, 13) and ``--candidates``
narrow the run; ``--detect`` adds the truth's 80%-power size (``detect.py``) to each row,
to tell a miss below the trace's power from one above it; ``--qd-b2 500`` sets the smooth
law's quadratic-damping truth (default 250), to try the effect at a size the traces can show.
``--refine 60`` refines every control by output error (``cilia diagnose --refine``;
``--refine 4 --refine-method chord --control smooth`` by the chord form), and
``--control smooth|free`` keeps the ladder to one family, ``--c-harmonics 1`` adds the
smooth law with c(t) varying to it, ``--functional strong`` fits in the paper's pointwise
form and ``--functional per-family`` the smooth laws only; ``--scores FILE`` appends each
diagnosis's candidates (gain against their own law, ΔIC, folds improved) and its timings
as a JSON line;
``--cache DIR`` keeps the noise-free beats (minutes each under the paper's law) for the
next run; its names hold no trace of the generator's code, so delete it after a change there.
"""

from __future__ import annotations

import argparse
import csv
import json
import pickle
import time
from pathlib import Path

import numpy as np

from cilia_core.diagnose import diagnose
from cilia_core.effects import make_effect
from cilia_core.laws import travelling_wave_control
from cilia_core.synthetic import generate_beat, paper_law_control, varying_stiffness_control
from cilia_core.trace import make_trace
from cilia_core.trajectory import REFINE_METHODS

OUT = Path(__file__).resolve().parent / "out"
TRUTHS = {
    "none": None,
    "fluid_drag": {"xi_t": 10.0, "xi_n": 20.0},
    "quadratic_damping": None,  # per family below
    "cubic_stiffness": {"k3": 1.5e4},
}
QD = {"smooth": {"b2": 250.0}, "paper": {"b2": 2000.0}, "varying": {"b2": 250.0}}
QUALITIES = ((100, 0.1), (13, 1.0))
# the coefficient each effect is mainly judged by (ξ_t of drag: the chain hardly slides
# along itself, so the tangential coefficient is weakly determined)
MAIN = {"fluid_drag": "xi_n", "quadratic_damping": "b2", "cubic_stiffness": "k3"}
PHASE_OFFSET = {"smooth": 0.21, "paper": 0.37, "varying": 0.29}


def coefficients(family: str, truth: str) -> dict[str, float] | None:
    if truth == "quadratic_damping":
        return QD[family]
    return TRUTHS[truth]


def control_for(family: str, n_rods: int, extras):
    if family == "smooth":
        return travelling_wave_control(n_rods)
    if family == "varying":
        return varying_stiffness_control(n_rods)
    return paper_law_control(n_rods, 10, extras=extras)[0]


def clean_beats(family: str, truth: str, n_rods: int):
    coef = coefficients(family, truth)
    extras = [make_effect(truth).bind(coef, n_rods=n_rods)] if coef else []
    ctl = control_for(family, n_rods, extras)
    return {fpb: generate_beat(ctl, extras=extras, frames_per_beat=fpb, n_beats=3,
                               noise_deg=0.0, phase_offset=PHASE_OFFSET[family])
            for fpb, _ in QUALITIES}


def cached_clean_beats(family: str, truth: str, n_rods: int, cache: Path | None):
    """:func:`clean_beats`, kept as a pickle in ``cache`` (a paper-law beat takes minutes)."""
    if cache is None:
        return clean_beats(family, truth, n_rods)
    coef = coefficients(family, truth) or {}
    tag = "_".join(f"{k}{v:g}" for k, v in coef.items())
    path = cache / f"clean_{family}_{truth}_{tag}_N{n_rods}.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    beats = clean_beats(family, truth, n_rods)
    cache.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(beats))
    return beats


def noisy(clean, noise_deg: float, seed: int, source: str):
    """A synthetic beat's clean angles plus Gaussian noise of ``noise_deg``, as a trace."""
    rng = np.random.default_rng(seed)
    phi = clean.phi_clean + np.deg2rad(noise_deg) * rng.standard_normal(clean.phi_clean.shape)
    return make_trace(clean.trace.time, phi, period=clean.trace.period, source=source)


def p_values(effs) -> str:
    """"effect=p/p_adjusted;…" of the effects tested."""
    return ";".join(f"{s.effect}={s.p_value:.3g}/{s.p_adjusted:.3g}" for s in effs
                    if s.p_value is not None)


def append_row(path: Path, row: dict) -> None:
    """One CSV row, with the header when the file is new: a stopped run keeps what it measured."""
    with path.open("a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(row))
        if fh.tell() == 0:
            w.writeheader()
        w.writerow(row)


def verdicts(effs, target: str | None, flag: str) -> tuple[bool, list[str], bool]:
    """found, false discoveries, wrong pick, reading significance from ``flag``.

    ``screened`` is what ``--fast`` (the screen alone) decides: its ranking puts the
    screened effects first, by their pair's IC (ΔIC), as the diagnosis ranks significant
    ones; ``significant`` is the calibrated verdict, and the ranking as it stands.
    """
    sig = [s for s in effs if getattr(s, flag)]
    if flag == "screened":
        top = min(sig, key=lambda s: s.delta_ic, default=effs[0])
    else:
        top = effs[0]
    found = bool(target and top.effect == target and getattr(top, flag))
    false = [s.effect for s in sig if s.effect != target]
    wrong = bool(getattr(top, flag) and not top.confounded_with and top.effect != target)
    return found, false, wrong


def run(args: argparse.Namespace, path: Path) -> list[dict]:
    """Every cell, the noise draw outermost (a run stopped early has every cell about
    equally filled); each row is appended to ``path`` as soon as it is measured."""
    rows = []
    made = {}
    for truth in args.truths.split(","):
        for family in args.families.split(","):
            t0 = time.perf_counter()
            made[truth, family] = cached_clean_beats(family, truth, args.rods, args.cache)
            print(f"# {family}/{truth}: beats made in {time.perf_counter() - t0:.0f} s", flush=True)
    for draw in range(args.first_draw, args.first_draw + args.draws):
        for (truth, family), beats in made.items():
            coef = coefficients(family, truth)
            target = truth if coef else None
            for fpb, noise in QUALITIES:
                if fpb not in args.frames:
                    continue
                tr = noisy(beats[fpb], noise, 1000 + draw, f"{family}-{truth}-{fpb}-{draw}")
                t1 = time.perf_counter()
                d = diagnose(tr, n_jobs=args.jobs, simulate_angles=False,
                             calibrate=not args.fast, n_null=args.null_beats, seed=draw,
                             candidates=args.candidates, detect=args.detect and not args.fast,
                             control=args.control, refine=args.refine,
                             refine_method=args.refine_method,
                             stepwise=not args.marginal, functional=args.functional,
                             law_c_harmonics=args.c_harmonics)
                secs = time.perf_counter() - t1
                effs = [s for s in d.ranking if s.kind == "effect"]
                row = dict(family=family, truth=truth, fpb=fpb, noise_deg=noise, draw=draw,
                           law=d.control["label"], top=effs[0].effect)
                for mode, flag in (("fast", "significant" if args.fast else "screened"),
                                   ("calibrated", "significant")):
                    if mode == "calibrated" and args.fast:
                        found, false, wrong = False, [], False
                    else:
                        found, false, wrong = verdicts(effs, target, flag)
                    row |= {f"{mode}_found": found, f"{mode}_false": ";".join(false),
                            f"{mode}_wrong_pick": wrong}
                err = err_main = detectable = np.nan
                if coef:
                    own = next(s for s in effs if s.effect == target)
                    errs = {k: abs(own.coefficients[k] / v - 1) for k, v in coef.items()}
                    err = float(max(errs.values()))
                    err_main = float(errs[MAIN[truth]])
                    detectable = (own.detectable_above or {}).get(MAIN[truth], np.nan)
                cal = d.calibration.get("seconds", 0.0) if d.calibration else 0.0
                row["explained"] = ";".join(s.effect for s in effs if s.explained_by)
                row["not_judged"] = ";".join(d.beyond_best.get("not_judged", []))
                row |= dict(coef_err=err, coef_err_main=err_main, fast_seconds=round(secs - cal, 1),
                            seconds=round(secs, 1), base_error=d.base_error, p_values=p_values(effs))
                if args.detect:  # the truth's main coefficient at 80% power, beside its value
                    row |= dict(detectable_main=detectable,
                                truth_main=coef[MAIN[truth]] if coef else np.nan)
                rows.append(row)
                append_row(path, row)
                if args.scores:  # every candidate's screen numbers, to set floors from
                    with args.scores.open("a") as fh:
                        fh.write(json.dumps(dict(row, refine=args.refine, method=args.refine_method,
                                             timings=d.timings, scores=[
                            dict(effect=s.effect, kind=s.kind, law=s.law, gain=s.gain,
                                 gain_same_law=s.gain_same_law, delta_ic=s.delta_ic,
                                 folds_improved=s.folds_improved, n_folds=s.n_folds,
                                 screened=s.screened, coefficients=s.coefficients)
                            for s in d.ranking]), default=float) + "\n")
                print(f"{family:6s} {truth:18s} {fpb:3d} {noise:3.1f}° #{draw} law {row['law']:16s} "
                      f"top {row['top']:18s} found {row['calibrated_found']!s:5s} "
                      f"false {row['calibrated_false'] or '-':20s} (fast: {row['fast_false'] or '-'}) "
                      f"coef err {err:6.2f}  {secs:5.1f} s", flush=True)
    return rows


def table(rows: list[dict]) -> str:
    out = ["| family | truth | frames/beat, noise | beats | found | false discoveries | wrong picks "
           "| explained | fast: found / false | main coef. error (median) | all coef. (median max) "
           "| seconds fast / calibrated (median) |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r["family"], r["truth"], r["fpb"], r["noise_deg"]) for r in rows},
                  key=lambda k: (k[0], list(TRUTHS).index(k[1]), -k[2]))
    for fam, tru, fpb, noise in keys:
        rs = [r for r in rows if (r["family"], r["truth"], r["fpb"], r["noise_deg"]) == (fam, tru, fpb, noise)]
        n = len(rs)

        def cnt(k: str, rs=rs) -> int:
            return sum(bool(r.get(k)) for r in rs)

        found = "–" if tru == "none" else f"{cnt('calibrated_found')}/{n}"
        found_f = "–" if tru == "none" else f"{cnt('fast_found')}/{n}"
        errs = [r["coef_err"] for r in rs if np.isfinite(r["coef_err"])]
        mains = [r["coef_err_main"] for r in rs if np.isfinite(r["coef_err_main"])]
        err = f"{100 * np.median(errs):.0f}%" if errs else "–"
        main = f"{100 * np.median(mains):.0f}%" if mains else "–"
        out.append(f"| {fam} | {tru} | {fpb}, {noise:g}° | {n} | {found} | {cnt('calibrated_false')}/{n} "
                   f"| {cnt('calibrated_wrong_pick')}/{n} | {cnt('explained')}/{n} "
                   f"| {found_f} / {cnt('fast_false')}/{n} | {main} "
                   f"| {err} | {np.median([r['fast_seconds'] for r in rs]):.0f} / "
                   f"{np.median([r['seconds'] for r in rs]):.0f} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rods", type=int, default=20)
    ap.add_argument("--draws", type=int, default=5)
    ap.add_argument("--first-draw", type=int, default=0, help="noise draws start here (seed 1000 + draw)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--null-beats", type=int, default=100)
    ap.add_argument("--fast", action="store_true", help="the screen alone, as `cilia diagnose --fast`")
    ap.add_argument("--marginal", action="store_true",
                    help="no stepwise test: each effect judged alone, as `cilia diagnose --marginal`")
    ap.add_argument("--families", default="smooth,paper,varying")
    ap.add_argument("--frames", default="100,13", type=lambda v: {int(x) for x in v.split(",")},
                    help="the qualities to run, by frames per beat")
    ap.add_argument("--candidates", default=None, type=lambda v: v.split(","),
                    help="effects tried (default all; fewer means a smaller Holm correction)")
    ap.add_argument("--detect", action="store_true",
                    help="also the truth's size at 80%% power (detectable_main in the CSV)")
    ap.add_argument("--refine", type=int, default=0, metavar="RUNS",
                    help="refine every control by output error, at most RUNS training runs "
                         "(`cilia diagnose --refine`; 0: off)")
    ap.add_argument("--refine-method", default="lm", choices=REFINE_METHODS,
                    help="how (`cilia diagnose --refine-method`)")
    ap.add_argument("--c-harmonics", type=int, default=0, metavar="M_C",
                    help="add smooth M=4 with c(t) varying by M_C harmonics to the ladder, as "
                    "`cilia diagnose --c-harmonics`")
    ap.add_argument("--functional", default="weak", choices=("weak", "strong", "per-family"),
                    help="the identification's functional, as `cilia diagnose --functional`")
    ap.add_argument("--control", default="auto", choices=("auto", "free", "smooth"),
                    help="the control-law family of the ladder")
    ap.add_argument("--truths", default=",".join(TRUTHS))
    ap.add_argument("--qd-b2", type=float, default=QD["smooth"]["b2"],
                    help="the smooth law's quadratic-damping truth b2")
    ap.add_argument("--csv", type=Path, default=OUT / "diagnose_matrix.csv",
                    help="rows are appended here")
    ap.add_argument("--scores", type=Path, default=None,
                    help="also append every candidate's screen numbers (gain, ΔIC, folds) here, "
                         "one JSON line per diagnosis")
    ap.add_argument("--cache", type=Path, default=None,
                    help="keep the noise-free beats here as pickles and reuse them (your own "
                         "files only: a pickle runs code when it is read). A pickle is named by "
                         "family, truth, coefficients and N only: after a change to the beat "
                         "generator, delete the folder")
    ap.add_argument("--table", type=Path, default=None,
                    help="only print the table of a CSV written before (e.g. a partial run)")
    args = ap.parse_args()
    if args.table:
        with args.table.open() as fh:
            rows = [dict(r, fpb=int(r["fpb"]), noise_deg=float(r["noise_deg"]),
                         coef_err=float(r["coef_err"]), coef_err_main=float(r["coef_err_main"]),
                         fast_seconds=float(r["fast_seconds"]), seconds=float(r["seconds"]),
                         **{k: r[k] == "True" for k in r if k.endswith(("_found", "_wrong_pick"))})
                    for r in csv.DictReader(fh)]
        print(table(rows))
        return
    QD["smooth"] = {"b2": args.qd_b2}
    OUT.mkdir(exist_ok=True)
    rows = run(args, args.csv)
    print(table(rows))
    print(f"wrote {args.csv}")


if __name__ == "__main__":
    main()
