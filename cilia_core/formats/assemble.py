"""Polylines → N-rod trace, and the checks and warnings every layout ends with."""

from __future__ import annotations

import warnings as _warnings

import numpy as np

from ..errors import CiliaInputError, CiliaWarning
from ..period import estimate_period
from ..polyline import (
    LENGTH_TOLERANCE,
    clean_polyline,
    estimate_wall_angle,
    polyline_length,
    polylines_to_rods,
    rotation_to_wall,
)
from ..trace import Trace, make_trace
from ._shared import MAX_RAISED_WARNINGS, Frames


def frames_to_trace(
    fr: Frames,
    *,
    source: str,
    n_rods: int,
    pixel_size: float | None,
    units: str,
    wall_angle: float | None,
    wall_source: str,
    length_policy: str,
    period: float | None,
    warn: list[str],
) -> Trace:
    raw = []
    for k, p in enumerate(fr.polylines):
        q = clean_polyline(p)
        if len(q) < 2 or polyline_length(q) <= 0:
            raise CiliaInputError(
                f"{source}, frame {k} ({fr.first_lines[k]}): all points coincide; "
                "the trace has no length"
            )
        raw.append(q)
    bases = np.array([p[0] for p in raw])
    lengths_file = np.array([polyline_length(p) for p in raw])
    spread = float(np.max(np.hypot(*(bases - np.median(bases, axis=0)).T)))
    if spread > 0.25 * np.median(lengths_file):
        warn.append(
            f"{source}: the base (first point) moves by up to {spread:.3g} across frames, "
            f"{100 * spread / np.median(lengths_file):.0f}% of the cilium length; check that "
            "every frame is traced from the base"
        )
    flip = np.array([1.0, -1.0]) if fr.y_down else np.array([1.0, 1.0])
    scale = pixel_size if pixel_size is not None else 1.0
    polys = [(p - p[0]) * flip * scale for p in raw]
    del raw  # one list of frames at a time: a 50,000-frame zip holds 50,000 small arrays per list
    if wall_angle is None:
        wall = estimate_wall_angle(polys)
        wall_source = "estimated"
    else:
        wall = float(wall_angle)
    rot = rotation_to_wall(wall)
    polys = [p @ rot.T for p in polys]
    heights = np.concatenate([p[1:, 1] for p in polys])
    if np.mean(heights) < 0:
        warn.append(
            f"{source}: wall_angle {wall:.3f} rad puts the cilium below the wall; using "
            f"{wall + np.pi:.3f} rad (the wall normal points to the cilium's side)"
        )
        wall += np.pi
        polys = [-p for p in polys]
    rods = polylines_to_rods(polys, n_rods, length_policy=length_policy)  # type: ignore[arg-type]
    segments = int(np.median([len(p) - 1 for p in polys]))
    if n_rods > segments:
        warn.append(
            f"{source}: N = {n_rods} rods is more than the {segments} traced segments per "
            "frame; hinges that fall inside a traced segment hardly bend, so their c and ψ⁰ "
            "are not determined by the data"
        )
    action = {
        "scale": "rescaled to the median length",
        "truncate": "cut at the tip or extended along its tip direction to the median length",
    }[length_policy]
    unit_label = {"um": "µm", "px": "px"}.get(units, units)
    for k in rods.off_frames:
        warn.append(
            f"{source}: frame {k} (t = {fr.time[k]:.6g} {fr.time_unit}, {fr.first_lines[k]}) "
            f"is traced {rods.ratio[k]:.2f}× the median length ({rods.lengths[k]:.4g} vs "
            f"{rods.length:.4g} {unit_label}, tolerance ±{LENGTH_TOLERANCE:.0%}); {action}"
        )
    length_um = rods.length if units == "um" else None
    fps_used = fr.fps if fr.fps is not None else float(1.0 / np.median(np.diff(fr.time)))
    meta = {
        "format": fr.fmt,
        "n_rods": n_rods,
        "units": units,
        "pixel_size_um": pixel_size,
        "fps": fps_used,
        "fps_source": fr.fps_source,
        "time_unit": fr.time_unit,
        "y_axis": "down (flipped to up)" if fr.y_down else "up",
        "wall_angle": float(np.angle(np.exp(1j * wall))),
        "wall_angle_source": wall_source,
        "length": rods.length,
        "length_um": length_um,
        "rod_length_um": None if length_um is None else length_um / n_rods,
        "length_policy": length_policy,
        "frame_length": rods.lengths.tolist(),
        "frame_length_ratio": rods.ratio.tolist(),
        "frame_points": [int(len(p)) for p in fr.polylines],
        "segments": segments,
        "off_length_frames": list(rods.off_frames),
        "base_spread": spread * scale,
    }
    if fr.files is not None:
        meta["files"] = fr.files
    return finish(fr.time, rods.phi, source=source, period=period, meta=meta, warn=warn)


#: A one-beat trace whose end is further than this fraction of its range of motion from
#: its start does not close: it is part of a beat, and its "period" would be its span.
OPEN_BEAT_GAP = 0.5


def flag_open_beat(trace: Trace, source: str, warn: list[str], meta: dict) -> None:
    """Warn when no repeat is found and the trace does not come back to its start.

    Without a repeat the period is taken as the span (one beat). That is right for a
    traced single beat, which ends where it started, but a truncated trace (18 frames
    of a 100-frame beat gave 7.2 ms for a 40 ms beat) would be folded as if it were a
    whole beat; ``meta["beat_closed"]`` records the verdict.
    """
    if trace.n_frames < 3:
        return
    # A few rods spread along the cilium are enough to find a repeat (and keep a table
    # of a thousand angle columns from costing minutes).
    cols = np.unique(np.linspace(0, trace.n_rods - 1, min(trace.n_rods, 12)).round().astype(int))
    try:
        est = estimate_period(trace.time, trace.phi[:, cols])
    except CiliaInputError:  # no beat at all: the fit says so, with the file's name
        return
    if est.method != "span":
        meta["beat_closed"] = True
        return
    phi = trace.phi
    motion = np.ptp(phi, axis=0)
    # The frame after the last, extrapolated, should land near the first.
    gap = np.abs(2 * phi[-1] - phi[-2] - phi[0])
    ratio = float(np.median(gap / np.maximum(motion, 1e-12)))
    closed = ratio <= OPEN_BEAT_GAP
    meta["beat_closed"] = closed
    if not closed:
        warn.append(
            f"{source}: no repeat found and the last frame is far from the first "
            f"({ratio:.0%} of the motion): this looks like part of a beat, so the period "
            f"({est.period:.3g} s, the trace's span) is unreliable; trace a whole beat or give the period"
        )


def finish(
    time: np.ndarray,
    phi: np.ndarray,
    *,
    source: str,
    period: float | None,
    meta: dict,
    warn: list[str],
) -> Trace:
    trace = make_trace(time, phi, period=period, source=source, meta=meta, warnings=tuple(warn))
    if period is not None:
        estimate_period(trace.time, trace.phi, period=period)  # ≥ 3 frames per beat
    else:
        flag_open_beat(trace, source, warn, meta)
        trace = make_trace(time, phi, period=period, source=source, meta=meta, warnings=tuple(warn))
    # Raise only once everything loaded: a failed load emits nothing half-done.
    for msg in warn[:MAX_RAISED_WARNINGS]:
        _warnings.warn(msg, CiliaWarning, stacklevel=3)
    if len(warn) > MAX_RAISED_WARNINGS:
        _warnings.warn(
            f"{source}: {len(warn) - MAX_RAISED_WARNINGS} more warnings (see trace.warnings)",
            CiliaWarning,
            stacklevel=3,
        )
    return trace
