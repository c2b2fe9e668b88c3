"""Robustness of the missing-physics diagnosis against angle noise and frame rate.

For each hidden effect of ``diagnose.HIDDEN_EFFECTS`` (and a beat with none), a clean
periodic beat (N = 8, 3 beats) is generated once per frame rate; seeded Gaussian angle
noise is then added and ``diagnose`` runs with its defaults (smooth law, M = 2,
leave-one-beat-out). Printed as a markdown table:

- *found*: the true effect ranks first and is significant (share of beats);
- *coef. error*: median relative error of the true effect's coefficients (its own row,
  whatever its rank);
- *gain*: median drop of the held-out error when the true effect is added;
- *false discovery*: share of no-effect beats where any effect is significant.

Run: ``python benchmarks/bench_diagnose.py [--seeds 3]`` (about 3–5 minutes on 1 core).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from cilia_core.diagnose import HIDDEN_EFFECTS, diagnose, hidden_effect_beat
from cilia_core.trace import make_trace

NOISES = (0.1, 0.3, 1.0, 2.0)
FRAME_RATES = (100, 13)


def run(seeds: int) -> list[dict]:
    rows = []
    effects = (*HIDDEN_EFFECTS, None)
    for fpb in FRAME_RATES:
        clean = {e: hidden_effect_beat(e, frames_per_beat=fpb, noise_deg=0.0) for e in effects}
        for noise in NOISES:
            for e in effects:
                found, errs, gains, false = [], [], [], []
                for seed in range(seeds):
                    tr0 = clean[e].trace
                    rng = np.random.default_rng(1000 * seed + int(10 * noise) + fpb)
                    phi = tr0.phi + np.deg2rad(noise) * rng.standard_normal(tr0.phi.shape)
                    tr = make_trace(tr0.time, phi, period=tr0.period, source="bench")
                    d = diagnose(tr, simulate_angles=False)
                    if e is None:
                        false.append(any(s.significant for s in d.ranking))
                        continue
                    top = d.ranking[0]
                    found.append(top.effect == e and top.significant)
                    mine = next(s for s in d.ranking if s.effect == e)
                    truth = HIDDEN_EFFECTS[e]
                    errs.append(np.median([abs(mine.coefficients[k] / v - 1)
                                           for k, v in truth.items()]))
                    gains.append(mine.gain)
                rows.append({"frames": fpb, "noise": noise, "effect": e or "none",
                             "found": np.mean(found) if found else np.nan,
                             "coef_err": np.median(errs) if errs else np.nan,
                             "gain": np.median(gains) if gains else np.nan,
                             "false": np.mean(false) if false else np.nan})
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| frames/beat | noise | hidden effect | found | coef. error | gain | false discovery |",
             "|---|---|---|---|---|---|---|"]

    def pct(x):
        return "–" if not np.isfinite(x) else f"{100 * x:.0f}%"

    for r in rows:
        lines.append(f"| {r['frames']} | {r['noise']:g}° | {r['effect']} | {pct(r['found'])} | "
                     f"{pct(r['coef_err'])} | {pct(r['gain'])} | {pct(r['false'])} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="noise draws per cell")
    args = ap.parse_args()
    t0 = time.perf_counter()
    rows = run(args.seeds)
    print(table(rows))
    print(f"\n{args.seeds} noise draws per cell; {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
