"""Regenerate ``sample_data/ciliary_beat.csv``: a traced airway-type beat, 3 beats at 1000 fps.

The shape is Set 1 of the published Fourier-series beat shapes (form: Blake 1972;
Fulford & Blake 1986; coefficients labelled "Sleigh (1977)", tabulated below as
AX, BX, AZ, BZ), scaled to a *Paramecium*-sized cilium (10 µm,
period 40 ms). Each frame is resampled at equal arc length into 20 segments and
rescaled to constant length (the published shapes stretch by about ±7%), then the 20
traced points get seeded position noise equivalent to ~1° per segment, as hand tracing
adds. Output is the long CSV layout read by :func:`cilia_core.formats.load_trace`.

Run: ``python scripts/make_sample_beat.py [--check]`` (``--check`` only prints the checks).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent.parent / "sample_data" / "ciliary_beat.csv"
LENGTH_UM = 10.0
PERIOD_S = 0.040
FPS = 1000.0
N_BEATS = 3
N_SEGMENTS = 20
NOISE_DEG = 1.0
SEED = 1977

# Set 1, coefficients of s, s², s³ for harmonics 0..6 (a) and 1..6 (b).
AX = [
    [-0.654, 0.787, 0.202], [0.393, -1.516, 0.716], [-0.097, 0.032, -0.118],
    [0.079, -0.302, 0.142], [0.119, -0.252, 0.110], [0.119, -0.015, -0.013],
    [0.009, 0.035, -0.043],
]
BX = [
    [0.284, 1.045, -1.017], [0.006, 0.317, -0.276], [-0.059, 0.226, -0.196],
    [0.018, 0.004, -0.037], [0.053, -0.082, 0.025], [0.009, -0.040, -0.023],
]
AZ = [
    [1.895, -0.552, 0.096], [-0.018, -0.126, 0.263], [0.158, -0.341, 0.186],
    [0.010, 0.035, -0.067], [0.003, 0.006, -0.032], [0.013, -0.029, -0.002],
    [0.040, -0.068, 0.015],
]
BZ = [
    [0.192, -0.499, 0.339], [-0.050, 0.423, -0.327], [0.012, 0.138, -0.114],
    [-0.007, 0.125, -0.105], [-0.014, 0.075, -0.057], [-0.017, 0.067, -0.055],
]


def fourier_shape(s: np.ndarray, phase: float) -> tuple[np.ndarray, np.ndarray]:
    """x (along the surface) and z (normal) at arc parameters ``s``, phase in cycles."""
    powers = np.stack([s, s**2, s**3])
    n = np.arange(1, 7)[:, None]
    c, sn = np.cos(2 * np.pi * n * phase), np.sin(2 * np.pi * n * phase)
    out = []
    for a, b in ((AX, BX), (AZ, BZ)):
        an = np.asarray(a) @ powers
        bn = np.asarray(b) @ powers
        out.append(0.5 * an[0] + (an[1:] * c + bn * sn).sum(axis=0))
    return out[0], out[1]


def frame_points(phase: float, n_seg: int = N_SEGMENTS) -> np.ndarray:
    """Equal-arc-length points (n_seg+1, 2) of one frame, length 1, base first."""
    s = np.linspace(0.0, 1.0, 4001)
    x, z = fourier_shape(s, phase)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(z)))])
    target = np.linspace(0.0, arc[-1], n_seg + 1)
    pts = np.column_stack([np.interp(target, arc, x), np.interp(target, arc, z)])
    return pts / arc[-1]


def make_frames() -> tuple[np.ndarray, np.ndarray]:
    """Times (s) and noisy traced points (frames, N+1, 2) in µm."""
    rng = np.random.default_rng(SEED)
    n_frames = int(round(N_BEATS * PERIOD_S * FPS))
    time = np.arange(n_frames) / FPS
    pts = np.array([frame_points(t / PERIOD_S) for t in time]) * LENGTH_UM
    # Independent position errors σ on both ends of a segment of length ℓ tilt it by
    # about √2·σ/ℓ, so σ = ℓ·θ/√2 gives θ per segment. The base is fixed (the origin).
    sigma = (LENGTH_UM / N_SEGMENTS) * np.radians(NOISE_DEG) / np.sqrt(2.0)
    pts[:, 1:] += rng.normal(0.0, sigma, pts[:, 1:].shape)
    return time, pts


def checks(time: np.ndarray, pts: np.ndarray) -> dict[str, float]:
    """Numbers that show the beat is a plausible airway-type beat."""
    clean = np.array([frame_points(p) for p in np.linspace(0, 1, 400, endpoint=False)])
    d = np.diff(clean, axis=1)
    phi = np.unwrap(np.arctan2(d[..., 0], d[..., 1]), axis=0)
    # The effective stroke sweeps the cilium's mean angle from its most backward to its
    # most forward value (towards +x); the recovery brings it back.
    mean_angle = np.unwrap(phi.mean(axis=1))
    back, front = int(np.argmin(mean_angle)), int(np.argmax(mean_angle))
    effective = ((front - back) % 400) / 400
    sweep = float(np.ptp(mean_angle))
    raw_len = []
    s = np.linspace(0, 1, 4001)
    for p in np.linspace(0, 1, 200, endpoint=False):
        x, z = fourier_shape(s, p)
        raw_len.append(np.hypot(np.diff(x), np.diff(z)).sum())
    seg = np.hypot(*np.diff(pts, axis=1).transpose(2, 0, 1))
    d_noisy = np.diff(pts, axis=1)
    d_clean = np.diff(np.array([frame_points(t / PERIOD_S) for t in time]), axis=1)
    dphi = np.arctan2(d_noisy[..., 0], d_noisy[..., 1]) - np.arctan2(
        d_clean[..., 0], d_clean[..., 1]
    )
    return {
        "frames": float(len(time)),
        "frames_per_beat": PERIOD_S * FPS,
        "base_max_um": float(np.abs(pts[:, 0]).max()),
        "min_y_um": float(pts[..., 1].min()),
        "share_points_above_wall": float((pts[:, 1:, 1] > 0).mean()),
        "published_length_min": float(min(raw_len)),
        "published_length_max": float(max(raw_len)),
        "traced_length_um_min": float(seg.sum(axis=1).min()),
        "traced_length_um_max": float(seg.sum(axis=1).max()),
        "noise_deg_rms": float(np.degrees(np.sqrt(np.mean(np.angle(np.exp(1j * dphi)) ** 2)))),
        "effective_stroke_share_of_cycle": effective,
        "mean_angle_sweep_deg": float(np.degrees(sweep)),
        "effective_over_recovery_speed": (1.0 - effective) / effective,
    }


def write_csv(path: Path, time: np.ndarray, pts: np.ndarray) -> None:
    lines = [
        "# Cilia Beat Lab sample: airway-type ciliary beat, traced (synthetic).",
        "# Shape: Set 1 Fourier-series beat (form Blake 1972; Fulford & Blake 1986;",
        '#   coefficients labelled "Sleigh (1977)"), scaled to a 10 um cilium, 40 ms period.',
        f"# {N_BEATS} beats at {FPS:g} fps; {N_SEGMENTS} equal-arc segments per frame, "
        "rescaled to constant length;",
        f"#   ~{NOISE_DEG:g} deg/segment tracing noise (seed {SEED}). "
        "Regenerate: python scripts/make_sample_beat.py",
        "# x along the cell surface, y along its normal (wall frame), base at (0, 0).",
        "# units: um",
        "# wall_angle: 0",
        "time,frame,point,x,y",
    ]
    for k, t in enumerate(time):
        for j, (x, y) in enumerate(pts[k]):
            lines.append(f"{t:.6f},{k},{j},{x:.4f},{y:.4f}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="print the checks, write nothing")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    time, pts = make_frames()
    for key, value in checks(time, pts).items():
        print(f"{key:34s} {value:.4g}")
    if not args.check:
        write_csv(args.out, time, pts)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
