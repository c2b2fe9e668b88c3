"""Beats that look like real hand traces: sparse frames, dense wobbly points, odd lengths.

Real traces (e.g. Poon et al. 2022's *Acropora* cilia) have about 13 frames per beat,
200–330 hand-clicked points per frame, 1–3° of error per segment, frames traced
0.6–1.35× the median length, and a headerless ``point, x, y, time`` layout with an
integer time column. Tests and ``scripts/make_hand_trace.py`` use this module to check
the loader and the fit at that quality, on a beat family that is *not* the base model.

The beat is given by its tangent angle φ(s, t) (from the wall normal, s ∈ [0, 1] the
arc-length fraction, t the phase in cycles): a base swing with a fast effective stroke
plus a bend that grows tipward as s². ``curl`` is the largest turn of the tip relative
to the base (rad); above π the tip curls past the base direction, into a hook.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HandTrace:
    """Rows of a Poon-layout trace and the truth they were drawn from."""

    rows: np.ndarray  # (n, 4): point, x, y, time (image pixels, y down; integer time)
    frame_phase: np.ndarray  # (frames,) phase of each frame in cycles
    length_factor: np.ndarray  # (frames,) traced length / true length
    frames_per_beat: float
    time_step: int
    curl: float

    def write(self, path) -> None:
        """Headerless CSV, as the authors' files are."""
        lines = [
            f"{int(p)},{x:.3f},{y:.3f},{int(t)}" for p, x, y, t in self.rows
        ]
        with open(path, "w", encoding="utf-8") as fh:
            fh.write("\n".join(lines) + "\n")


def tangent_angle(s: np.ndarray, phase: np.ndarray | float, *, curl: float = 1.5) -> np.ndarray:
    """φ(s, t): base swing 0.8 cos(2πτ) (τ skewed: effective stroke ~35% of the cycle)
    plus a tipward bend ``curl``·b(τ)·s², b in [0, 1], largest in the recovery stroke."""
    tau = np.asarray(phase, float) + 0.12 * np.sin(2 * np.pi * np.asarray(phase, float))
    base = 0.8 * np.cos(2 * np.pi * tau)
    bend = 0.5 * (1.0 - np.cos(2 * np.pi * (tau - 0.15)))
    return base[..., None] + curl * bend[..., None] * np.asarray(s)[None, :] ** 2


def shape(phase: float, *, curl: float = 1.5, n: int = 2001) -> np.ndarray:
    """Points (n, 2) of the true centreline at one phase, unit length, wall frame (y up)."""
    s = np.linspace(0.0, 1.0, n)
    phi = tangent_angle(s, np.array([phase]), curl=curl)[0]
    ds = np.diff(s)
    mid = 0.5 * (phi[1:] + phi[:-1])
    x = np.concatenate([[0.0], np.cumsum(np.sin(mid) * ds)])
    y = np.concatenate([[0.0], np.cumsum(np.cos(mid) * ds)])
    return np.column_stack([x, y])


def hand_trace(
    *,
    n_frames: int = 17,
    frames_per_beat: float = 13.0,
    curl: float = 1.5,
    noise_deg: float = 1.0,
    length_range: tuple[float, float] = (0.7, 1.3),
    points: tuple[int, int] = (200, 330),
    length_px: float = 120.0,
    wall_angle: float = 0.3,
    time_step: int = 4,
    seed: int = 0,
) -> HandTrace:
    """A hand-trace-like recording in the Poon layout (image pixels, y down).

    Each frame gets a random number of points in ``points``, placed at sorted random arc
    positions along the true shape scaled by a length factor drawn from ``length_range``
    (a tracer's zoom, foreshortening or a missed tip all change the traced length), plus
    Gaussian position noise that tilts a 1/20-length segment by ``noise_deg`` RMS. The
    wall lies at ``wall_angle`` (rad) in the image and the time column counts
    ``time_step`` per frame from 0.
    """
    rng = np.random.default_rng(seed)
    phases = np.arange(n_frames) / frames_per_beat
    factors = rng.uniform(*length_range, n_frames)
    sigma = (length_px / 20.0) * np.radians(noise_deg) / np.sqrt(2.0)
    c, s_ = np.cos(wall_angle), np.sin(wall_angle)
    rot = np.array([[c, -s_], [s_, c]])  # wall frame → image (y up), wall along +x rotated
    origin = np.array([400.0, 300.0])
    rows = []
    for k, ph in enumerate(phases):
        true = shape(float(ph % 1.0), curl=curl) * length_px * factors[k]
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(true, axis=0).T))])
        m = int(rng.integers(points[0], points[1] + 1))
        pos = np.sort(rng.uniform(0.0, arc[-1], m - 2))
        pos = np.concatenate([[0.0], pos, [arc[-1]]])
        pts = np.column_stack([np.interp(pos, arc, true[:, 0]), np.interp(pos, arc, true[:, 1])])
        pts[1:] += rng.normal(0.0, sigma, pts[1:].shape)
        img = pts @ rot.T
        img = origin + img * np.array([1.0, -1.0])  # image y points down
        for x, y in img:
            rows.append((len(rows) + 1, x, y, k * time_step))
    return HandTrace(
        rows=np.array(rows, float), frame_phase=phases, length_factor=factors,
        frames_per_beat=float(frames_per_beat), time_step=int(time_step), curl=float(curl),
    )
