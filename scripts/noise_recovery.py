"""Recovery of the base-model truth under angle noise, over many noise draws (issue 2).

The base-model truth (N = 5, L = 10, 100 frames per beat, periodic to 1e-5 rad) is
fitted with 0.3° Gaussian noise on every angle, for several beat counts and noise draws.
Reported: the error of c and ψ⁰ in the intervals away from switches (the interval and
both neighbours hold the same control), the share of draws in which every such interval
is within 15%, and the worst K_mean.

    python scripts/noise_recovery.py [--beats 3 10] [--draws 10] [--noise 0.3]
"""

from __future__ import annotations

import argparse

import numpy as np

from cilia_core import fit
from cilia_core.forward import Control
from cilia_core.synthetic import base_model_beat, generate_beat


def away_from_switches(ctl: Control) -> np.ndarray:
    same_prev = (ctl.c == np.roll(ctl.c, 1, 0)) & (ctl.psi0 == np.roll(ctl.psi0, 1, 0))
    return same_prev & np.roll(same_prev, -1, 0)


def errors(res, ctl: Control, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (np.abs(res.c / ctl.c - 1)[ok],
            (np.abs(res.psi0 - ctl.psi0) / np.abs(ctl.psi0))[ok])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--beats", type=int, nargs="+", default=[3, 10])
    ap.add_argument("--draws", type=int, default=10)
    ap.add_argument("--noise", type=float, default=0.3, help="degrees per angle")
    args = ap.parse_args()
    truth = base_model_beat(5, 10)
    ctl = truth.control
    ok = away_from_switches(ctl)
    r0 = fit(truth.trace, n_intervals=10)
    c0, p0 = errors(r0, ctl, ok)
    print(f"N = 5, L = 10, 100 frames per beat; {ok.sum()} intervals away from switches")
    print(f"no noise: K_mean {r0.K_mean:.2g}, c error max {c0.max():.1%}, "
          f"ψ⁰ error max {p0.max():.1%}\n")
    print("| beats | noise | draws | c error: median / worst | ψ⁰ error: median / worst "
          "| draws with every c and ψ⁰ within 15% | K_mean, worst draw |")
    print("|---|---|---|---|---|---|---|")
    for nb in args.beats:
        ce, pe, ks = [], [], []
        for seed in range(args.draws):
            beat = generate_beat(ctl, frames_per_beat=100, n_beats=nb, noise_deg=args.noise,
                                 seed=seed, phi_start=truth.phi_clean[0])
            r = fit(beat.trace, n_intervals=10)
            c, p = errors(r, ctl, ok)
            ce.append(c)
            pe.append(p)
            ks.append(r.K_mean)
        ce, pe = np.array(ce), np.array(pe)
        good = np.mean((ce.max(axis=1) < 0.15) & (pe.max(axis=1) < 0.15))
        print(f"| {nb} | {args.noise}° | {args.draws} | {np.median(ce):.1%} / {ce.max():.0%} "
              f"| {np.median(pe):.1%} / {pe.max():.0%} | {good:.0%} | {max(ks):.1e} |",
              flush=True)


if __name__ == "__main__":
    main()
