"""Traced cilium polylines → absolute angles of an N-rod chain.

Every trace format that holds point coordinates (long CSV, Poon-style 4-column CSV,
ImageJ XY files) ends up here, so the geometry conventions live in one place:

- a polyline is an (n, 2) array of (x, y) points, **base first**;
- the *wall frame* has x along the wall and y along the wall normal (+y, away from
  the cell), and the rod angle is φ = atan2(dx, dy), so joint k sits at
  (Σ sin φ_j, Σ cos φ_j) for unit rods;
- each frame is resampled at equal arc length into N rods of equal length.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from .chain import joint_positions

LengthPolicy = Literal["scale", "truncate"]

#: Frames whose traced length differs from the median by more than this get a warning.
LENGTH_TOLERANCE = 0.10


chain_positions = joint_positions  # joint positions (..., N+1, 2) of unit rods; one convention


def clean_polyline(xy: np.ndarray) -> np.ndarray:
    """Drop repeated points (zero-length segments), which carry no direction."""
    xy = np.asarray(xy, dtype=float)
    if len(xy) < 2:
        return xy
    seg = np.hypot(*np.diff(xy, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-12 * max(1.0, float(np.abs(xy).max()))])
    return xy[keep]


def polyline_length(xy: np.ndarray) -> float:
    """Traced (arc) length of a polyline."""
    return float(np.hypot(*np.diff(np.asarray(xy, float), axis=0).T).sum())


def resample_polyline(
    xy: np.ndarray,
    n_rods: int,
    *,
    length: float | None = None,
    policy: LengthPolicy = "scale",
) -> np.ndarray:
    """Points at equal arc length, N+1 of them (base first), as rigid rods need.

    ``policy="scale"`` divides the frame's own traced length into N equal parts (the
    frame is, in effect, rescaled to ``length``); ``"truncate"`` uses rods of
    ``length / N``, cutting a long frame at the tip or extending a short one straight
    along its last segment. With ``length=None`` the frame's own length is used.
    """
    xy = clean_polyline(xy)
    if len(xy) < 2:
        raise ValueError("a polyline needs at least two distinct points")
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(s[-1])
    target = total if length is None else float(length)
    if policy == "scale":
        s_new = np.linspace(0.0, total, n_rods + 1)
    elif policy == "truncate":
        s_new = np.linspace(0.0, target, n_rods + 1)
    else:
        raise ValueError(f"unknown length policy {policy!r}")
    inside = s_new <= total
    out = np.empty((n_rods + 1, 2))
    out[inside, 0] = np.interp(s_new[inside], s, xy[:, 0])
    out[inside, 1] = np.interp(s_new[inside], s, xy[:, 1])
    if not inside.all():  # truncate policy, short frame: extend along the tip direction
        tip_dir = (xy[-1] - xy[-2]) / seg[-1]
        out[~inside] = xy[-1] + (s_new[~inside] - total)[:, None] * tip_dir
    if policy == "scale" and length is not None and total > 0:
        out *= target / total
    return out


def segment_angles(xy: np.ndarray) -> np.ndarray:
    """Absolute angles φ = atan2(dx, dy) of each segment, continuous along the cilium."""
    d = np.diff(np.asarray(xy, float), axis=-2)
    return np.unwrap(np.arctan2(d[..., 0], d[..., 1]), axis=-1)


#: Angles unwrapped at a time by :func:`unwrap_angles`.
UNWRAP_BLOCK = 65_536


def unwrap_angles(phi: np.ndarray) -> np.ndarray:
    """Make φ continuous along the cilium and, through the base rod, in time.

    Along the cilium each frame is unwrapped first; then the base angle is unwrapped
    in time and each frame is shifted by the same multiple of 2π as its base, so the
    two directions agree. Finally the whole trace is shifted so the mean base angle
    lies in (-π, π].
    """
    phi = np.asarray(phi, dtype=float)
    out = np.empty_like(phi)
    # Row blocks: each frame unwraps alone, and np.unwrap's temporaries stay small for a
    # table of a thousand rods (they were five copies of it).
    step = max(1, UNWRAP_BLOCK // max(1, phi.shape[1]))
    for i in range(0, phi.shape[0], step):
        out[i : i + step] = np.unwrap(phi[i : i + step], axis=1)
    base = out[:, 0].copy()
    out += (np.unwrap(base) - base)[:, None]
    out -= 2 * np.pi * np.round(np.mean(out[:, 0]) / (2 * np.pi))
    return out


def rotation_to_wall(wall_angle: float) -> np.ndarray:
    """Matrix taking y-up coordinates to the wall frame, for a wall at ``wall_angle``.

    ``wall_angle`` is the direction of the wall, counterclockwise from +x; the wall
    normal (new +y) is that direction turned a further 90° counterclockwise.
    """
    c, s = np.cos(wall_angle), np.sin(wall_angle)
    return np.array([[c, s], [-s, c]])


def estimate_wall_angle(polylines: list[np.ndarray], *, skip: float = 0.1) -> float:
    """Wall direction from the sector the cilium sweeps around its base.

    A cilium stays on one side of the cell surface, so the wall normal is taken as the
    bisector of the angular sector covered by all traced points (beyond ``skip`` of
    the frame's length from the base, over all frames), using the 2nd and 98th
    percentiles so one stray point does not tilt it. The mean base direction is a worse
    guess: a beat spends longer in recovery than in the effective stroke, which biased
    it by 16° on the Sleigh (1977) beat, against 3.5° for the bisector.
    Polylines must start at the base, which must be at the origin.
    """
    angles = []
    for xy in polylines:
        seg = np.hypot(*np.diff(xy, axis=0).T)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        far = xy[s > skip * s[-1]]
        if len(far) == 0:
            far = xy[-1:]
        angles.append(np.arctan2(far[:, 1], far[:, 0]))  # usual math angle of each point
    a = np.concatenate(angles)
    centre = np.arctan2(np.mean(np.sin(a)), np.mean(np.cos(a)))
    rel = np.angle(np.exp(1j * (a - centre)))
    lo, hi = np.percentile(rel, [2.0, 98.0])
    normal = centre + 0.5 * (lo + hi)
    return float(np.angle(np.exp(1j * (normal - np.pi / 2))))


@dataclass(frozen=True)
class RodsResult:
    """Angles of every frame as N rods, with the per-frame length bookkeeping."""

    phi: np.ndarray  # (frames, N), unwrapped
    lengths: np.ndarray  # traced length of each frame, input units
    length: float  # median traced length (the chain's physical length)
    ratio: np.ndarray  # lengths / length
    off_frames: tuple[int, ...] = ()  # frames outside the tolerance
    policy: str = "scale"


def polylines_to_rods(
    polylines: list[np.ndarray],
    n_rods: int,
    *,
    length_policy: LengthPolicy = "scale",
    tolerance: float = LENGTH_TOLERANCE,
) -> RodsResult:
    """Resample each frame (wall frame, base at origin) into ``n_rods`` equal rods.

    The chain's length is the median traced length over frames, which is robust to the
    occasional frame traced short or long; those frames are listed in ``off_frames``
    so the caller can warn about them.
    """
    lengths = np.array([polyline_length(p) for p in polylines])
    length = float(np.median(lengths))
    phi = np.empty((len(polylines), n_rods))
    for k, xy in enumerate(polylines):
        pts = resample_polyline(xy, n_rods, length=length, policy=length_policy)
        phi[k] = segment_angles(pts)
    ratio = lengths / length
    off = tuple(int(k) for k in np.flatnonzero(np.abs(ratio - 1.0) > tolerance))
    return RodsResult(
        phi=unwrap_angles(phi),
        lengths=lengths,
        length=length,
        ratio=ratio,
        off_frames=off,
        policy=length_policy,
    )
