"""Read a digitised cilium trace in any supported layout and return N-rod angles.

:func:`load_trace` looks at the file's shape and header and picks one of:

``long-csv``
    Header with ``time`` (seconds) or ``frame`` (with ``fps``), ``point`` (0 = base),
    ``x``, ``y``; other columns are ignored. Coordinates are y-up (the wall frame if
    the file says ``# wall_angle: 0``, as the shipped sample does).
``poon-4col``
    No header, four columns: point index, x, y, time; the first point of each time
    is the base (the layout of Poon et al. 2022's hand-traced *Acropora* cilia). The
    time column holds frame numbers if all its values are integers (then ``fps``
    applies), otherwise seconds. Coordinates are image pixels, y down.
``angle-table``
    ``time, phi_1 … phi_N`` in radians (see :func:`cilia_core.trace.read_angle_table`).
    If ``n_rods`` differs from N the shape is rebuilt from the angles and resampled.
``imagej-xy``
    A folder or ``.zip`` of ImageJ/Fiji "XY coordinates" exports of a segmented-line
    ROI, one file per frame (columns ``X``, ``Y``, maybe a leading index column, tab or
    comma separated, or headerless x/y). Frames are in natural filename order
    (``f2`` before ``f10``) and time = frame index / ``fps``. Image y points down.

Image y axes point down, so those coordinates are flipped (y → −y) first: everything
after that, including ``wall_angle``, is in a y-up frame, i.e. angles are
counterclockwise **as seen on screen**, as ImageJ's angle tool reports them. The wall
normal is the wall direction turned 90° counterclockwise; a ``wall_angle`` that puts
the cilium below the wall is turned by π (with a warning). Without ``wall_angle`` it
is estimated by :func:`cilia_core.polyline.estimate_wall_angle` (bisector of the
sector the cilium sweeps).

Lines starting with ``#`` are comments. Comment lines ``# units: um``,
``# wall_angle: <rad>``, ``# y_axis: up|down`` and ``# fps: <Hz>`` set the matching
option when the keyword is not given.

``trace.meta`` records what the app shows: ``format``, ``units``, ``pixel_size_um``,
``fps``, ``time_unit``, ``y_axis``, ``wall_angle`` (+ ``wall_angle_source``),
``length`` (median traced length, in ``units``), ``length_um``, ``rod_length_um``,
``length_policy``, ``frame_length``, ``frame_length_ratio``, ``frame_points``,
``off_length_frames``, ``base_spread`` and, for ImageJ, ``files``.

The package is a sniffer (:mod:`.sniff`: bytes → text → rows, separator, header) that
parses the table once into float columns (:mod:`.table`), one reader per layout
(:mod:`.angles`, :mod:`.tracks`, :mod:`.imagej`) and the polyline → rods assembly
(:mod:`.assemble`).
"""

from __future__ import annotations

import math
import stat
import zipfile
from pathlib import Path
from typing import Literal

import numpy as np

from ..chain import MAX_RODS
from ..errors import CiliaInputError
from ..period import FoldReport, PeriodEstimate, estimate_period, fold_beats
from ..trace import Trace
from ._shared import (
    DEFAULT_FPS,
    DEFAULT_N_RODS,
    MAX_COLUMNS,
    MAX_COORDINATE,
    MAX_FRAMES,
    MAX_MESSAGE,
    MAX_POINTS_PER_FRAME,
    MAX_RAISED_WARNINGS,
    MAX_ROWS,
    checked_number,
    names,
    shorten,
)
from .angles import angle_trace
from .assemble import OPEN_BEAT_GAP, frames_to_trace
from .imagej import imagej_frames
from .sniff import decode, kind_of, read_bounded, sniff_table
from .tracks import long_frames, poon_frames

__all__ = [
    "DEFAULT_FPS",
    "DEFAULT_N_RODS",
    "FoldReport",
    "MAX_COLUMNS",
    "MAX_COORDINATE",
    "MAX_FRAMES",
    "MAX_MESSAGE",
    "MAX_POINTS_PER_FRAME",
    "MAX_RAISED_WARNINGS",
    "MAX_ROWS",
    "OPEN_BEAT_GAP",
    "PeriodEstimate",
    "check_load_options",
    "estimate_period",
    "fold_beats",
    "load_trace",
]


def _check_options(n_rods, fps, pixel_size, wall_angle, length_policy, period, max_bytes) -> None:
    if n_rods is not None:
        ok = not isinstance(n_rods, bool) and isinstance(n_rods, int | np.integer | float)
        if not (ok and math.isfinite(n_rods) and int(n_rods) == n_rods and n_rods >= 1):
            raise CiliaInputError(f"n_rods must be a whole number ≥ 1, got {shorten(repr(n_rods), 40)}")
        if n_rods > MAX_RODS:  # a million rods were still resampling after 120 s
            raise CiliaInputError(f"n_rods must be at most {MAX_RODS}, got {int(n_rods)}")
    for name, v in (("fps", fps), ("pixel_size", pixel_size), ("period", period)):
        if v is not None:
            checked_number(name, v, positive=True)
    if wall_angle is not None:
        checked_number("wall_angle (radians)", wall_angle, positive=False)
    if length_policy not in ("scale", "truncate"):
        raise CiliaInputError(
            f"length_policy must be 'scale' or 'truncate', got {shorten(repr(length_policy), 40)}"
        )
    if not (isinstance(max_bytes, int) and max_bytes > 0):
        raise CiliaInputError(f"max_bytes must be a positive whole number, got {max_bytes!r}")


def check_load_options(
    *, n_rods: int | None = None, fps: float | None = None, pixel_size: float | None = None,
    wall_angle: float | None = None, length_policy: str = "scale", period: float | None = None,
    time_unit: str | None = None,
) -> None:
    """:func:`load_trace`'s options checked without a file, so a batch refuses them up front."""
    _check_options(n_rods, fps, pixel_size, wall_angle, length_policy, period, 1)
    _check_time_unit(time_unit)


def _check_time_unit(time_unit: object) -> None:
    if time_unit not in (None, "s", "ms", "frames"):
        raise CiliaInputError(f"time_unit must be 's', 'ms' or 'frames', got {time_unit!r}")


def load_trace(
    path: str | Path,
    *,
    n_rods: int | None = None,
    fps: float | None = None,
    pixel_size: float | None = None,
    wall_angle: float | None = None,
    length_policy: Literal["scale", "truncate"] = "scale",
    period: float | None = None,
    max_bytes: int = 50_000_000,
    time_unit: Literal["s", "ms", "frames"] | None = None,
) -> Trace:
    """Load a trace in any supported layout (see the module docstring) as N rods.

    Polylines are resampled at equal arc length into ``n_rods`` rods (default
    :data:`DEFAULT_N_RODS`; an angle table keeps its own N). ``pixel_size`` is µm per
    pixel, ``fps`` frames per second, ``wall_angle`` the wall direction in radians;
    all three are recorded in ``trace.meta``. Frames traced more than 10% off the
    median length are warned about (``trace.warnings`` and :class:`CiliaWarning`) and
    handled by ``length_policy``. ``time_unit`` says what the time column holds ("s",
    "ms" or "frames", then divided by ``fps``); by default whole numbers are frame
    numbers and anything else seconds. Either a complete :class:`Trace` comes back or a
    :class:`CiliaInputError` naming the file, line and problem (at most
    :data:`MAX_MESSAGE` characters) is raised; nothing else escapes.
    """
    source = shorten(str(path), 120)
    try:
        return _load_trace(
            path, n_rods=n_rods, fps=fps, pixel_size=pixel_size, wall_angle=wall_angle,
            length_policy=length_policy, period=period, max_bytes=max_bytes, time_unit=time_unit,
        )
    except CiliaInputError as exc:
        raise CiliaInputError(shorten(str(exc))) from None
    except MemoryError:
        raise CiliaInputError(f"{source}: too large to read in the memory available") from None
    except RecursionError:
        raise CiliaInputError(f"{source}: too deeply nested to read") from None
    except Exception as exc:  # a case the checks above missed: still one clear error type
        raise CiliaInputError(
            shorten(f"{source}: cannot be read as a trace ({type(exc).__name__}: {exc})")
        ) from exc


def _load_trace(
    path: str | Path,
    *,
    n_rods: int | None,
    fps: float | None,
    pixel_size: float | None,
    wall_angle: float | None,
    length_policy: Literal["scale", "truncate"],
    period: float | None,
    max_bytes: int,
    time_unit: Literal["s", "ms", "frames"] | None,
) -> Trace:
    _check_options(n_rods, fps, pixel_size, wall_angle, length_policy, period, max_bytes)
    _check_time_unit(time_unit)
    n_rods = None if n_rods is None else int(n_rods)
    path = Path(path)
    source = str(path)
    warn: list[str] = []
    try:
        st = path.stat()  # follows symlinks: a link to /dev/zero is a device
    except FileNotFoundError:
        raise CiliaInputError(f"{source}: no such file or folder") from None
    except OSError as exc:
        raise CiliaInputError(f"{source}: cannot be opened ({exc.strerror})") from None
    if not (stat.S_ISDIR(st.st_mode) or stat.S_ISREG(st.st_mode)):
        raise CiliaInputError(
            f"{source}: {kind_of(st.st_mode)}, not a trace file; only regular files are read"
        )
    if stat.S_ISDIR(st.st_mode) or zipfile.is_zipfile(path):
        if not stat.S_ISDIR(st.st_mode) and st.st_size > max_bytes:
            raise CiliaInputError(
                f"{source}: {st.st_size / 1e6:.1f} MB, over the limit of "
                f"{max_bytes / 1e6:g} MB (max_bytes)"
            )
        fr = imagej_frames(path, fps, max_bytes, warn)
        units = "um" if pixel_size is not None else "px"
        return frames_to_trace(
            fr, source=source, n_rods=n_rods or DEFAULT_N_RODS, pixel_size=pixel_size,
            units=units, wall_angle=wall_angle, wall_source="given",
            length_policy=length_policy, period=period, warn=warn,
        )
    table = sniff_table(decode(read_bounded(path, max_bytes, source), source), source)
    cols = list(table.columns)
    d = table.directives
    if wall_angle is None and "wall_angle" in d:
        wall_angle = checked_number(
            "wall_angle", d["wall_angle"], positive=False, origin=f"{source}: the '# wall_angle:' line: "
        )
        wall_source = "file"
    else:
        wall_source = "given"
    if fps is None and "fps" in d:
        fps = checked_number("fps", d["fps"], positive=True, origin=f"{source}: the '# fps:' line: ")
    file_units = d.get("units", "").lower().replace("µ", "u")
    if file_units in ("um", "micron", "microns", "micrometre", "micrometer"):
        if pixel_size is not None:
            warn.append(f"{source}: the file states µm coordinates; pixel_size is ignored")
            pixel_size = None
        units = "um"
    elif pixel_size is not None:
        units = "um"
    elif file_units in ("px", "pixel", "pixels"):
        units = "px"
    else:
        units = file_units or None  # decided per layout below
    opts = dict(
        source=source, pixel_size=pixel_size, wall_angle=wall_angle,
        wall_source=wall_source, length_policy=length_policy, period=period, warn=warn,
    )

    if table.header:
        if "phi_1" in cols:
            ignored = [
                name for name, v in (("pixel_size", pixel_size), ("wall_angle", wall_angle))
                if v is not None
            ]
            return angle_trace(table, n_rods=n_rods, period=period, ignored=ignored, warn=warn,
                                time_unit=time_unit, fps=fps)
        if {"x", "y"} <= set(cols) and "point" in cols and ({"time", "frame"} & set(cols)):
            fr = long_frames(table, fps, warn, time_unit)
            table.release()
            if d.get("y_axis", "").lower() == "down":
                fr.y_down = True
            return frames_to_trace(
                fr, n_rods=n_rods or DEFAULT_N_RODS, units=units or "file units", **opts
            )
        if {"x", "y"} <= set(cols):
            missing = [c for c in ("point",) if c not in cols]
            if "time" not in cols and "frame" not in cols:
                raise CiliaInputError(
                    f"{source}: X/Y columns but no time, frame or point column: this looks "
                    "like one ImageJ XY-coordinates file (one frame); load the folder or "
                    ".zip holding one such file per frame"
                )
            raise CiliaInputError(f"{source}: missing column {missing[0]!r} (0 = base)")
        raise CiliaInputError(
            f"{source}: unknown columns ({names(cols)}); expected time (or frame), "
            "point, x, y — or time, phi_1 … phi_N"
        )
    width = table.width
    if width == 4:
        fr = poon_frames(table, fps, warn, time_unit)
        table.release()
        if d.get("y_axis", "").lower() == "up":
            fr.y_down = False
        return frames_to_trace(fr, n_rods=n_rods or DEFAULT_N_RODS, units=units or "px", **opts)
    if width in (2, 3):
        raise CiliaInputError(
            f"{source}: {width} unnamed columns: this looks like one ImageJ XY-coordinates "
            "file (one frame); load the folder or .zip holding one such file per frame"
        )
    raise CiliaInputError(
        f"{source}: {width} unnamed columns; a headerless trace has 4 (point, x, y, time). "
        "Decimal commas in a comma-separated file would double the column count"
    )
