"""Caps, message helpers and the frame container every layout reader shares."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from ..errors import CiliaInputError

#: Rods per frame when a polyline trace is loaded without ``n_rods``.
DEFAULT_N_RODS = 20
#: Coordinates beyond this are taken as a unit mistake (nm, or a corrupt file).
MAX_COORDINATE = 1e6
#: Fps assumed (with a warning) when frame numbers come without a frame rate.
DEFAULT_FPS = 1.0
#: Per-frame length warnings also sent through ``warnings.warn`` (the rest go to a summary).
MAX_RAISED_WARNINGS = 10
#: Caps checked before anything is allocated for them, so a hostile file costs at most
#: about 10x its size in memory and a few seconds (issue 12). Real traces are far below.
MAX_ROWS = 200_000
MAX_COLUMNS = 1_000
MAX_POINTS_PER_FRAME = 10_000
MAX_FRAMES = 50_000
#: ImageJ folders and zips hold one small file per frame, each parsed on its own (about
#: 1 ms): 5,000 frames load in about 4 s, 50,000 took 59 s. Hand tracing in ImageJ never
#: reaches this; longer recordings come as one table.
MAX_IMAGEJ_FRAMES = 5_000
#: Longest message a load error carries (the whole message, file name included).
MAX_MESSAGE = 300

DECIMAL_COMMA = re.compile(r"^[+-]?\d+,\d+(?:[eE][+-]?\d+)?$")


def natural_key(name: str) -> list:
    """Sort key putting ``f2`` before ``f10``."""
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", name)]


def shorten(text: str, limit: int = MAX_MESSAGE) -> str:
    """A message cut to ``limit`` characters (a hostile file must not make a huge one)."""
    return text if len(text) <= limit else text[: limit - 1] + "…"


def names(items: list[str], limit: int = 8) -> str:
    """The first few column names, for messages."""
    shown = ", ".join(shorten(str(c), 30) for c in items[:limit])
    return shown + (f", … ({len(items)} in all)" if len(items) > limit else "")


def is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def checked_number(name: str, value: object, *, positive: bool, origin: str = "") -> float:
    """``value`` as a finite float (and > 0 if ``positive``), or a message naming it.

    Options and the file's ``# fps:`` / ``# wall_angle:`` lines go through this same
    check, so a directive cannot smuggle in what the keyword would refuse.
    """
    what = "a positive number" if positive else "a finite number"
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        v = math.nan
    if not math.isfinite(v) or (positive and not v > 0):
        raise CiliaInputError(f"{origin}{name} must be {what}, got {shorten(repr(value), 40)}")
    return v


@dataclass
class Frames:
    """Frames of one trace as polylines (file units, file axes), base first."""

    time: np.ndarray
    polylines: list[np.ndarray]
    fmt: str
    y_down: bool
    time_unit: str
    fps: float | None
    fps_source: str
    first_lines: list[str]  # where each frame starts, for messages
    files: list[str] | None = None


def frame_time(
    frames: np.ndarray, fps: float | None, source: str, warn: list[str]
) -> tuple[np.ndarray, float, str, str]:
    """Times from frame numbers: divided by ``fps``, or in frames (with a warning) without it."""
    if fps is None:
        warn.append(
            f"{source}: frame numbers but no fps given; times and the period are in frames "
            "(pass fps=…, or time_unit='ms'/'s' if the time column is in real units)"
        )
        return frames / DEFAULT_FPS, DEFAULT_FPS, "frame", "default"
    t = frames / fps
    if not np.all(np.isfinite(t)):
        raise CiliaInputError(f"{source}: frame numbers divided by fps {fps:g} overflow; check the fps")
    return t, fps, "s", "given"


def timebase(
    raw: np.ndarray, *, time_unit: str | None, integer: bool, fps: float | None, source: str,
    warn: list[str],
) -> tuple[np.ndarray, float | None, str, str]:
    """Times in seconds (or frames) from a time column, as ``time_unit`` says it holds.

    Without ``time_unit``, whole numbers are frame numbers and anything else seconds.
    """
    if time_unit == "frames" or (time_unit is None and integer):
        return frame_time(raw, fps, source, warn)
    scale = 1e-3 if time_unit == "ms" else 1.0
    return raw * scale, fps, "s", "given" if fps else "from time"


def check_points(source: str, where: str, n: int) -> None:
    if n < 3:
        raise CiliaInputError(
            f"{source}, {where}: only {n} point(s); a frame needs at least 3 (base and two more)"
        )
    if n > MAX_POINTS_PER_FRAME:
        raise CiliaInputError(
            f"{source}, {where}: {n:,} points, over the limit of {MAX_POINTS_PER_FRAME:,} per frame"
        )


def check_frame_count(source: str, n: int, limit: int = MAX_FRAMES) -> None:
    if n > limit:
        extra = "" if limit == MAX_FRAMES else " one-file-per-frame files (save them as one CSV table)"
        raise CiliaInputError(f"{source}: {n:,} frames, over the limit of {limit:,}{extra}")
