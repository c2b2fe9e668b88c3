"""Regenerate ``sample_data/hidden_*.csv``: beats that hide one physical effect (or none).

Beats 1-4 are the smooth control law (``laws.travelling_wave_control``, N = 8 rods,
b = 5000) run forward with one hidden effect from the library until two successive
cycles differ by less than 1e-5 rad (``synthetic.generate_beat``), then sampled at
100 frames per beat for 3 beats, with 0.15° Gaussian angle noise. Beats 5-7 are the
paper's own law instead (``synthetic.paper_law_beat``: c and ψ⁰ piecewise constant on 10
intervals, each rod's stiffness resetting at its own ψ maximum, recorded from 0.37 of
the control's cycle so that its switch grid is not the analysis grid), 0.1° noise. Beats
8 and 9 are the paper's law at hand-trace quality: 13 frames per beat and 1° noise, with no
effect (8) and with quadratic damping (9). The file names do not
say which effect is hidden; the truth is in the sidecar ``hidden_*.json`` (not shown to
users by default) so that ``cilia diagnose`` can be tried blind and checked afterwards.

Run: ``python scripts/make_hidden_beats.py [--check]`` (``--check`` writes nothing).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from cilia_core.diagnose import HIDDEN_EFFECTS, hidden_effect_beat

OUT = Path(__file__).resolve().parent.parent / "sample_data"
# file number → hidden effect (None: the base model only)
BEATS: dict[int, str | None] = {
    1: "fluid_drag", 2: None, 3: "quadratic_damping", 4: "cubic_stiffness",
    5: None, 6: "fluid_drag", 7: "quadratic_damping", 8: None, 9: "quadratic_damping",
}
PAPER_LAW = (5, 6, 7, 8, 9)
HAND_QUALITY = (8, 9)
PAPER_EFFECTS = {"fluid_drag": {"xi_t": 10.0, "xi_n": 20.0}, "quadratic_damping": {"b2": 2000.0}}
SETTINGS = dict(n_rods=8, frames_per_beat=100, n_beats=3, noise_deg=0.15, damping=5000.0,
                period_s=0.04)
PAPER_SETTINGS = dict(SETTINGS, noise_deg=0.1, n_intervals=10, phase_offset=0.37)
HAND_SETTINGS = dict(PAPER_SETTINGS, frames_per_beat=13, noise_deg=1.0)


def make(number: int, effect: str | None):
    if number in PAPER_LAW:
        from cilia_core.effects import make_effect
        from cilia_core.synthetic import paper_law_beat

        settings = HAND_SETTINGS if number in HAND_QUALITY else PAPER_SETTINGS
        coefs = PAPER_EFFECTS.get(effect, {}) if effect else {}
        extras = [make_effect(effect).bind(coefs)] if effect else []
        beat = paper_law_beat(extras=extras, seed=number, **settings)
        control = "cilia_core.synthetic.paper_law_beat(8, 10, phase_offset=0.37)"
    else:
        settings = SETTINGS
        coefs = HIDDEN_EFFECTS.get(effect, {}) if effect else {}
        beat = hidden_effect_beat(effect, seed=number, **settings)
        control = "cilia_core.laws.travelling_wave_control(8)"
    fpb = settings["frames_per_beat"]
    cycles = beat.phi_clean.reshape(settings["n_beats"], fpb, -1)
    diff = float(np.max(np.abs(np.diff(cycles, axis=0)))) if len(cycles) > 1 else 0.0
    truth = {
        "effect": effect,
        "coefficients": coefs,
        "control": control,
        "cycles_until_periodic": int(beat.cycles),
        "max_difference_between_recorded_cycles_rad": diff,
        "seed": number,
        **settings,
    }
    return beat, truth


def write(number: int, beat, truth: dict) -> None:
    n = beat.trace.phi.shape[1]
    head = "time," + ",".join(f"phi_{k}" for k in range(1, n + 1))
    rows = [head] + [f"{t:.7f}," + ",".join(f"{v:.8f}" for v in row)
                     for t, row in zip(beat.trace.time, beat.trace.phi, strict=True)]
    (OUT / f"hidden_{number}.csv").write_text("\n".join(rows) + "\n")
    (OUT / f"hidden_{number}.json").write_text(json.dumps(truth, indent=2) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="generate and print, write nothing")
    ap.add_argument("numbers", nargs="*", type=int, help="only these beats (default: all)")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    for number, effect in BEATS.items():
        if args.numbers and number not in args.numbers:
            continue
        beat, truth = make(number, effect)
        print(f"hidden_{number}: {effect or 'none':18s} cycles {truth['cycles_until_periodic']:3d}"
              f"  recorded cycles differ by {truth['max_difference_between_recorded_cycles_rad']:.1e}"
              " rad")
        if not args.check:
            write(number, beat, truth)
    if not args.check:
        print(f"wrote {OUT}/hidden_*.csv and hidden_*.json")


if __name__ == "__main__":
    main()
