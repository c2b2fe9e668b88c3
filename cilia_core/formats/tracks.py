"""Point tracks: the ``long-csv`` layout (time or frame, point, x, y) and ``poon-4col``."""

from __future__ import annotations

import numpy as np

from ..errors import CiliaInputError
from ._shared import Frames, check_frame_count, check_points, frame_time, timebase
from .table import Table, check_coordinates, integer_column, numeric


def long_frames(table: Table, fps: float | None, warn: list[str], time_unit: str | None = None) -> Frames:
    """Rows of (time or frame, point, x, y) in any order, grouped into frames by time."""
    cols = table.columns
    src = table.source
    x = numeric(table, "x")
    y = numeric(table, "y")
    check_coordinates(table, {"x": x, "y": y})
    point = integer_column(table, "point", "point")
    if "time" in cols:
        t, fps_used, time_unit, fps_source = timebase(
            numeric(table, "time"), time_unit=time_unit, integer=False, fps=fps, source=src,
            warn=warn)
    else:
        fr = integer_column(table, "frame", "frame").astype(float)
        t, fps_used, time_unit, fps_source = frame_time(fr, fps, src, warn)
    neg = point < 0
    if neg.any():
        i = int(np.argmax(neg))
        raise CiliaInputError(f"{src}, line {table.lines[i]}: point {point[i]} is negative")
    order = np.lexsort((point, t))
    times, starts = np.unique(t[order], return_index=True)
    check_frame_count(src, len(times))
    bounds = [*starts, len(order)]
    polylines, first_lines = [], []
    for f, ti in enumerate(times):
        idx = order[bounds[f] : bounds[f + 1]]
        pts = point[idx]
        first = int(table.lines[idx].min())
        dup = np.flatnonzero(np.diff(pts) == 0)
        if dup.size:
            a, b = sorted((int(table.lines[idx[dup[0]]]), int(table.lines[idx[dup[0] + 1]])))
            raise CiliaInputError(
                f"{src}, line {b}: time {ti:g} has point {pts[dup[0]]} twice (also line {a}); "
                "duplicate time or frame?"
            )
        if pts[0] != 0:
            raise CiliaInputError(
                f"{src}, line {first}: time {ti:g} has no point 0 (the base); "
                f"its points start at {pts[0]}"
            )
        check_points(src, f"time {ti:g} (line {first})", len(idx))
        polylines.append(np.column_stack([x[idx], y[idx]]))
        first_lines.append(f"line {first}")
    return Frames(times, polylines, "long-csv", False, time_unit, fps_used, fps_source, first_lines)


def poon_frames(table: Table, fps: float | None, warn: list[str], time_unit: str | None = None) -> Frames:
    """Headerless (point, x, y, time) rows; a frame is a block of equal time, base first."""
    src = table.source
    x = numeric(table, "1", "x (column 2)")
    y = numeric(table, "2", "y (column 3)")
    numeric(table, "0", "point (column 1)")
    t_raw = numeric(table, "3", "time (column 4)")
    check_coordinates(table, {"x": x, "y": y})
    # Frames are contiguous blocks of equal time, in file order.
    change = np.flatnonzero(np.diff(t_raw) != 0) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(t_raw)]])
    block_t = t_raw[starts]
    check_frame_count(src, len(block_t))
    seen: dict[float, int] = {}
    for s, tv in zip(starts, block_t, strict=True):
        if tv in seen:
            raise CiliaInputError(
                f"{src}, line {table.lines[s]}: time {tv:g} appears again (first at line "
                f"{table.lines[seen[tv]]}); duplicate frame?"
            )
        seen[tv] = int(s)
    integer = bool(np.all(np.abs(t_raw - np.round(t_raw)) < 1e-9))
    t, fps_used, time_unit, fps_source = timebase(
        block_t, time_unit=time_unit, integer=integer, fps=fps, source=src, warn=warn)
    order = np.argsort(t, kind="stable")
    polylines, first_lines = [], []
    for k in order:
        s, e = int(starts[k]), int(ends[k])
        check_points(src, f"time {block_t[k]:g} (line {table.lines[s]})", e - s)
        polylines.append(np.column_stack([x[s:e], y[s:e]]))
        first_lines.append(f"line {table.lines[s]}")
    return Frames(t[order], polylines, "poon-4col", True, time_unit, fps_used, fps_source, first_lines)
