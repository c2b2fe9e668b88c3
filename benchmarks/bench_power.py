"""Power curves of the calibrated diagnosis, with the detectability estimate drawn on them.

For each effect and quality (100 frames per beat at 0.1°, 13 at 1°; 3 beats):

1. The *estimate*: one null beat of the family (no effect, one noise draw) is diagnosed
   with ``detect=True`` (candidates: the effect alone); its ``detectable_above`` is the size
   the method says this trace would find with 80% power.
2. The *truth*: beats with the effect at multiples of that size, each with fresh noise,
   are diagnosed the same way (calibrated, the same candidates, null beats and alpha); the
   found fraction at each size is the empirical power, and its 80% point is read off as
   the estimate's is. Two kinds of truth beat (``--truth``):

   - ``control``: the family's own control, unchanged, with the effect added. The beat's
     shape changes with the effect: at 13 frames the sizes in question shrink the swing of
     the middle hinges from about 190° to 7°.
   - ``projected``: the question the estimate answers ("if this very beat carried the
     effect"). The family's control is re-tuned, within its own class (M = 2 harmonics,
     constant stiffness), so that with the effect acting the chain beats as near the
     effect-free beat as that class allows (``synthetic.shape_kept_control``: inverse
     dynamics on the known motion, truncated to the class; not the diagnosis's
     identification from noisy data).
   - ``exact``: the same in 24 harmonics, so that the beat is unchanged. No test can see
     such an effect below the size where the motion loses that orbit: the data are the
     null beat's.

The ratio estimate / empirical 80% point should lie within 1/1.5 … 1.5 (issue 13).

Run: ``python benchmarks/bench_power.py [--rods 8] [--family smooth] [--draws 5]
[--effects fluid_drag,quadratic_damping] [--truth control|projected|exact]
[--estimate-from CSV] [--plot]``. Rows go to ``benchmarks/out/power.csv``
(``power_<truth>.csv`` for the other truths) as they are measured; ``--estimate-from`` takes the estimate row from
an earlier CSV instead of measuring it again (the same null beat and seed); ``--plot``
draws ``benchmarks/out/power_curves.png`` from the CSVs (matplotlib:
``pip install -e '.[bench]'``).
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

from bench_diagnose import PHASE_OFFSET, QUALITIES, control_for, noisy

from cilia_core.detect import power_crossing
from cilia_core.diagnose import diagnose
from cilia_core.effects import make_effect
from cilia_core.synthetic import generate_beat, shape_kept_control

OUT = Path(__file__).resolve().parent / "out"
MULTIPLES = (0.5, 0.8, 1.25, 2.0)
FIELDS = ["effect", "family", "fpb", "noise_deg", "kind", "multiple", "coefficients", "draw",
          "found", "p_adjusted", "seconds"]


def beat(family: str, effect: str | None, coef: dict[str, float] | None, n_rods: int, fpb: int,
         truth: str = "control"):
    extras = [make_effect(effect).bind(coef, n_rods=n_rods)] if effect and coef else []
    if truth in ("projected", "exact"):
        if family != "smooth":
            raise SystemExit(f"--truth {truth} needs the smooth family (constant stiffness)")
        ctl = control_for(family, n_rods, [])
        if extras:
            ctl = shape_kept_control(ctl, extras, n_harmonics=24 if truth == "exact" else None)
    else:
        ctl = control_for(family, n_rods, extras)
    return generate_beat(ctl, extras=extras, frames_per_beat=fpb, n_beats=3, noise_deg=0.0,
                         phase_offset=PHASE_OFFSET[family])


def run(args: argparse.Namespace, path: Path) -> None:
    new = not path.exists()
    with path.open("a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS)
        if new:
            w.writeheader()
        for effect in args.effects.split(","):
            for fpb, noise in QUALITIES:
                if args.fpb and fpb != args.fpb:
                    continue
                opts = dict(candidates=(effect,), control=args.control, simulate_angles=False,
                            calibrate=True, n_null=args.null_beats, n_jobs=args.jobs)
                t0 = time.perf_counter()
                old = earlier_estimate(args.estimate_from, effect, args.family, fpb)
                if old is not None:
                    above = json.loads(old["coefficients"])
                    w.writerow(old)
                    print(f"{effect} {fpb} fpb: estimate {above} ({old['found']}, from "
                          f"{args.estimate_from})", flush=True)
                else:
                    tr = noisy(beat(args.family, None, None, args.rods, fpb), noise, 9000, "null")
                    d = diagnose(tr, detect=True, detect_replicates=args.detect_draws, **opts)
                    det = d.calibration["detectability"][effect]
                    above = det["detectable_above"]
                    if det["status"] == "above_range":  # not seen even at the largest size: check there
                        above = {k: max(det["scales"]) * v for k, v in det["reference"].items()}
                    w.writerow(dict(effect=effect, family=args.family, fpb=fpb, noise_deg=noise,
                                    kind="estimate", multiple=1.0, coefficients=json.dumps(above),
                                    draw=-1, found=det["status"], p_adjusted="",
                                    seconds=f"{time.perf_counter() - t0:.1f}"))
                    print(f"{effect} {fpb} fpb: estimate {above} ({det['status']}, "
                          f"{time.perf_counter() - t0:.0f} s; sizes {det['scales']} × "
                          f"{det['reference']}, found {det['found']} of {det['replicates']})",
                          flush=True)
                fh.flush()
                if not above:
                    continue
                for m in MULTIPLES:
                    coef = {k: m * v for k, v in above.items()}
                    clean = beat(args.family, effect, coef, args.rods, fpb, args.truth)
                    for draw in range(args.draws):
                        t1 = time.perf_counter()
                        tr = noisy(clean, noise, 100 * draw + int(10 * m), f"{effect}-{m}-{draw}")
                        dd = diagnose(tr, seed=draw + 1, **opts)
                        sc = next(s for s in dd.ranking if s.effect == effect)
                        w.writerow(dict(effect=effect, family=args.family, fpb=fpb, noise_deg=noise,
                                        kind="draw", multiple=m, coefficients=json.dumps(coef),
                                        draw=draw, found=int(sc.significant),
                                        p_adjusted="" if sc.p_adjusted is None else f"{sc.p_adjusted:.3g}",
                                        seconds=f"{time.perf_counter() - t1:.1f}"))
                        fh.flush()
                    print(f"  ×{m}: done", flush=True)


def earlier_estimate(path: Path | None, effect: str, family: str, fpb: int) -> dict | None:
    if path is None:
        return None
    rows = [r for r in csv.DictReader(path.open()) if r["kind"] == "estimate"
            and (r["effect"], r["family"], int(r["fpb"])) == (effect, family, fpb)]
    return rows[-1] if rows else None


def curves(path: Path) -> list[dict]:
    """Per (effect, quality): the estimate, the empirical power at each multiple, the ratio."""
    rows = list(csv.DictReader(path.open()))
    out = []
    for key in sorted({(r["effect"], r["fpb"], r["noise_deg"]) for r in rows}):
        rs = [r for r in rows if (r["effect"], r["fpb"], r["noise_deg"]) == key]
        est = [r for r in rs if r["kind"] == "estimate"][-1]
        draws = [r for r in rs if r["kind"] == "draw"]
        ms = sorted({float(r["multiple"]) for r in draws})
        n = [sum(1 for r in draws if float(r["multiple"]) == m) for m in ms]
        k = [sum(int(r["found"]) for r in draws if float(r["multiple"]) == m) for m in ms]
        emp, status = (power_crossing(ms, [ki / ni * min(n) for ki, ni in zip(k, n, strict=True)],
                                      min(n)) if ms else (float("nan"), "none"))
        out.append(dict(effect=key[0], fpb=int(key[1]), noise_deg=float(key[2]),
                        estimate=json.loads(est["coefficients"]), estimate_status=est["found"],
                        multiples=ms, found=k, n=n,
                        empirical_multiple=emp, empirical_status=status,
                        ratio=1.0 / emp if ms and status == "estimated" else float("nan")))
    return out


def table(cs: list[dict]) -> str:
    lines = ["| effect | frames/beat, noise | estimate (80% power) | found at ×0.5, ×0.8, ×1.25, ×2 "
             "| empirical 80% point | estimate / empirical |", "|---|---|---|---|---|---|"]
    for c in cs:
        est = ", ".join(f"{k} {v:.3g}" for k, v in (c["estimate"] or {}).items())
        found = ", ".join(f"{k}/{n}" for k, n in zip(c["found"], c["n"], strict=True))
        emp = (f"×{c['empirical_multiple']:.2f}" if c["empirical_status"] == "estimated"
               else c["empirical_status"])
        if c["estimate_status"] == "above_range":
            est = f"not seen at {est} (the largest size simulated)"
        lines.append(f"| {c['effect']} | {c['fpb']}, {c['noise_deg']:g}° | {est} | {found} | {emp} | "
                     f"{c['ratio']:.2f} |")
    return "\n".join(lines)


def plot(cs: list[dict], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullLocator

    fig, axes = plt.subplots(1, len(cs), figsize=(3.2 * len(cs), 3.0), squeeze=False, sharey=True)
    for ax, c in zip(axes[0], cs, strict=True):
        main = "xi_n" if "xi_n" in (c["estimate"] or {}) else next(iter(c["estimate"] or {"s": 1}))
        ref = (c["estimate"] or {}).get(main, 1.0)
        x = [m * ref for m in c["multiples"]]
        ax.plot(x, [100 * k / n for k, n in zip(c["found"], c["n"], strict=True)], "o-", color="C0",
                label="found (simulated beats)")
        seen = c["estimate_status"] != "above_range"
        ax.axvline(ref, color="C3", ls="-" if seen else "--",
                   label="detectability estimate" if seen else "not seen up to (estimate)")
        ax.axvspan(ref / 1.5, ref * 1.5, color="C3", alpha=0.12, label="×1.5 band")
        ax.axhline(80, color="0.5", lw=0.8, ls="--")
        ax.set_xscale("log")
        ax.xaxis.set_minor_locator(NullLocator())
        ax.set_xticks(x, [f"{v:.3g}" for v in x], fontsize=7)
        ax.set_xlabel(main)
        ax.set_title(f"{c['effect'].replace('_', ' ')}\n{c['fpb']} frames/beat, {c['noise_deg']:g}°", fontsize=9)
        if not seen:
            ax.legend(fontsize=7, loc="center left")
    axes[0][0].set_ylabel("found (%)")
    axes[0][0].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(png, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rods", type=int, default=8)
    ap.add_argument("--family", default="smooth", choices=["smooth", "paper"])
    ap.add_argument("--control", default="smooth", choices=["auto", "smooth", "free"])
    ap.add_argument("--effects", default="fluid_drag,quadratic_damping")
    ap.add_argument("--draws", type=int, default=5)
    ap.add_argument("--detect-draws", type=int, default=8)
    ap.add_argument("--null-beats", type=int, default=30)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--fpb", type=int, default=0, help="only this quality (100 or 13 frames per beat)")
    ap.add_argument("--truth", default="control", choices=["control", "projected", "exact"],
                    help="the truth beats: the family's control plus the effect, or that control "
                         "re-tuned (in its class, or exactly) to keep the beat with the effect")
    ap.add_argument("--estimate-from", type=Path, default=None,
                    help="take the estimate row from this CSV instead of measuring it")
    ap.add_argument("--csv", type=Path, default=None,
                    help="default: out/power.csv (out/power_<truth>.csv for the other truths)")
    ap.add_argument("--plot", action="store_true", help="only draw the plot and print the table")
    args = ap.parse_args()
    OUT.mkdir(exist_ok=True)
    if args.csv is None:
        args.csv = OUT / ("power.csv" if args.truth == "control" else f"power_{args.truth}.csv")
    if not args.plot:
        run(args, args.csv)
    cs = curves(args.csv)
    print(table(cs))
    if args.plot:
        plot(cs, OUT / "power_curves.png")
        print(f"wrote {OUT / 'power_curves.png'}")


if __name__ == "__main__":
    main()
