"""Geometry of traced polylines: resampling, angles, wall frame, unwrapping."""

from __future__ import annotations

import numpy as np
import pytest

from cilia_core.polyline import (
    chain_positions,
    estimate_wall_angle,
    polyline_length,
    polylines_to_rods,
    resample_polyline,
    rotation_to_wall,
    segment_angles,
    unwrap_angles,
)


def beat_angles(n_frames: int = 40, n_rods: int = 20, period: float = 20.0) -> np.ndarray:
    """A symmetric travelling-bend beat, angles (frames, N) from the wall normal."""
    th = 2 * np.pi * np.arange(n_frames)[:, None] / period
    i = np.arange(n_rods)[None, :] / n_rods
    return 0.8 * np.sin(th - 2.0 * i) * (0.6 + i)


def test_chain_positions_convention():
    pos = chain_positions(np.array([0.0, np.pi / 2]))
    np.testing.assert_allclose(pos, [[0, 0], [0, 1], [1, 1]], atol=1e-15)


def test_resample_exact_chain_is_identity():
    phi = beat_angles()[5]
    pos = chain_positions(phi) * 0.37
    out = resample_polyline(pos, 20)
    np.testing.assert_allclose(out, pos, atol=1e-12)
    np.testing.assert_allclose(segment_angles(out), phi, atol=1e-12)


def test_resample_equal_arc_length_and_scale():
    xy = np.array([[0, 0], [0, 3.0], [4.0, 3.0]])  # length 7
    out = resample_polyline(xy, 7, length=14.0, policy="scale")
    seg = np.hypot(*np.diff(out, axis=0).T)
    np.testing.assert_allclose(seg[seg > 1.9], 2.0)  # straight pieces: rods of 14/7
    np.testing.assert_allclose(out[-1], [8.0, 6.0])  # tip, scaled ×2


def test_truncate_cuts_long_and_extends_short():
    xy = np.array([[0, 0], [0, 10.0]])
    cut = resample_polyline(xy, 5, length=5.0, policy="truncate")
    np.testing.assert_allclose(cut[-1], [0, 5.0])
    bent = np.array([[0, 0], [0, 2.0], [1.0, 2.0]])  # length 3, tip pointing +x
    ext = resample_polyline(bent, 6, length=6.0, policy="truncate")
    np.testing.assert_allclose(ext[-1], [4.0, 2.0])
    assert polyline_length(ext) == pytest.approx(6.0)


def test_duplicate_points_are_ignored():
    xy = np.array([[0, 0], [0, 0], [0, 1.0], [0, 1.0], [0, 2.0]])
    np.testing.assert_allclose(segment_angles(resample_polyline(xy, 4)), 0.0)


def test_rotation_to_wall():
    rot = rotation_to_wall(np.pi / 6)
    wall = np.array([np.cos(np.pi / 6), np.sin(np.pi / 6)])
    normal = np.array([-wall[1], wall[0]])
    np.testing.assert_allclose(rot @ wall, [1, 0], atol=1e-15)
    np.testing.assert_allclose(rot @ normal, [0, 1], atol=1e-15)


@pytest.mark.parametrize("wall", [0.0, 0.4, -1.1, 2.5])
def test_estimate_wall_angle_symmetric_beat(wall):
    phi = beat_angles()
    pos = chain_positions(phi)
    c, s = np.cos(wall), np.sin(wall)
    to_file = np.array([[c, -s], [s, c]])  # wall frame → file (inverse of rotation_to_wall)
    polys = [p @ to_file.T for p in pos]
    est = estimate_wall_angle(polys)
    assert abs(np.angle(np.exp(1j * (est - wall)))) < np.radians(3)


def test_unwrap_along_cilium_and_time():
    true = np.pi + 0.9 * np.sin(np.linspace(0, 4 * np.pi, 30))[:, None] + np.linspace(
        0, 1.5, 8
    )[None, :]
    wrapped = np.angle(np.exp(1j * true))
    out = unwrap_angles(wrapped)
    shift = out - true
    np.testing.assert_allclose(shift, shift[0, 0], atol=1e-12)
    assert abs(shift[0, 0] / (2 * np.pi) - round(shift[0, 0] / (2 * np.pi))) < 1e-12


def test_polylines_to_rods_flags_length_outliers():
    phi = beat_angles(10)
    pos = chain_positions(phi)
    scale = np.ones(10)
    scale[3], scale[7] = 2.0, 0.5
    res = polylines_to_rods([p * k for p, k in zip(pos, scale, strict=True)], 20)
    assert res.off_frames == (3, 7)
    np.testing.assert_allclose(res.phi, phi, atol=1e-9)
    assert res.length == pytest.approx(20.0)
