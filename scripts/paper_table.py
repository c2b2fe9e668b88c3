"""K_i on the shipped sample beat at N = 20, b = 5000, beside the paper's table (docs/model.md §3).

Run: .venv/bin/python scripts/paper_table.py
"""

from __future__ import annotations

from cilia_core import fit, load_trace

PAPER = {
    50: [8.49e-5, 1.22e-3, 3.76e-3, 4.12e-3, 4.31e-3, 4.40e-3],
    250: [6.69e-5, 1.13e-3, 3.08e-3, 3.69e-3, 3.98e-3, 3.97e-3],
}
RODS = [1, 5, 10, 13, 17, 19]


def main() -> None:
    trace = load_trace("sample_data/ciliary_beat.csv", n_rods=20)
    print("| source | L | " + " | ".join(f"K_{i}" for i in RODS) + " | K_mean |")
    print("|---|---|" + "---|" * (len(RODS) + 1))
    for n_int in (50, 250):
        print(f"| paper (Paramecium) | {n_int} | " + " | ".join(f"{k:.2e}" for k in PAPER[n_int]) + " | |")
        for functional in ("weak", "strong"):
            r = fit(trace, n_intervals=n_int, functional=functional)
            ks = " | ".join(f"{r.K[i - 1]:.2e}" for i in RODS)
            print(f"| sample beat, {functional} | {n_int} | {ks} | {r.K_mean:.2e} |")
    print(f"\nperiod {r.period:.6f} s, {trace.n_frames} frames, damping 5000, C = inf (does not bind)")


if __name__ == "__main__":
    main()
