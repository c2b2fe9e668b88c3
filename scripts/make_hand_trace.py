"""Regenerate ``sample_data/hand_traced_hook.csv``: a beat traced the way real hand traces are.

The layout and quality follow the hand-traced *Acropora* cilia of Poon et al. (2022):
headerless ``point, x, y, time`` rows, image pixels (y down), 200–330 clicked points per
frame, about 1° of error per 1/20-length segment, frames traced 0.6–1.35× the median
length, 13 frames per beat and a time column in milliseconds stepping by 4 (so a 52 ms
beat). The shape is :mod:`cilia_core.handtrace`'s tangent-angle beat with ``curl`` 3.6 rad:
in the recovery stroke the tip curls past the base direction into a hook. 33 frames (2.5
beats), seed 3.

Run: ``python scripts/make_hand_trace.py [--out PATH]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from cilia_core.handtrace import hand_trace

OUT = Path(__file__).resolve().parent.parent / "sample_data" / "hand_traced_hook.csv"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    ht = hand_trace(n_frames=33, frames_per_beat=13, curl=3.6, noise_deg=1.0,
                    length_range=(0.6, 1.35), seed=3)
    ht.write(args.out)
    per_frame = np.unique(ht.rows[:, 3], return_counts=True)[1]
    f = ht.length_factor / np.median(ht.length_factor)
    print(f"{len(per_frame)} frames, {per_frame.min()}-{per_frame.max()} points per frame, "
          f"traced length {f.min():.2f}-{f.max():.2f}x the median; wrote {args.out}")


if __name__ == "__main__":
    main()
