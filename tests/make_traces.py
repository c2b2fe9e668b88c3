"""Small trace files shared by the app's unit and browser tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_frames(path: Path) -> Path:
    """A 6-point polyline traced in pixels, numbered by frame (no times): 3 beats of 12 frames.

    Its period depends on the frame rate the app is told, so it tests re-reading on an fps change.
    """
    lines = ["frame,point,x,y"]
    for f in range(36):
        a = 0.6 * np.sin(2 * np.pi * f / 12)
        for p in range(6):
            lines.append(f"{f},{p},{100 + 20 * p * np.sin(a):.4f},{300 - 20 * p * np.cos(a):.4f}")
    path.write_text("\n".join(lines) + "\n")
    return path
