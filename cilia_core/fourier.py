"""The fitted beat shape as a truncated Fourier series, in the layout of Poon et al. (2022).

Filament and swimmer codes take a beat as x(s, t), y(s, t) of the arc-length fraction
s ∈ [0, 1] (x along the cell surface, y along its normal, in units of the cilium's
length) and the phase θ = 2πt/T, written as (after Blake 1972):

    x(s, θ) = Σ_{m=0}^{M-1} [C^x_m(s) cos mθ + S^x_m(s) sin mθ],
    C^x_m(s) = Σ_{k=1}^{3} c^x_{m,k} s^k   (the same for S^x, and for y),

so the base stays at the origin. The coefficients are four tables of M rows (modes
m = 0 … M−1) and 3 columns (s, s², s³): ``x_cos``, ``x_sin``, ``y_cos``, ``y_sin``, written
as space-separated ``PREFIX_x_cos_coeffs.dat`` etc., the files the MATLAB script of Poon
et al. writes. Like theirs, the tables are scaled so the mean length over a beat is 1;
θ = 0 is the first frame.

Here the source is the *smoothed* beat of a fit (the periodic splines, as rigid rods),
so the series is of the shape the model was identified on.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .chain import joint_positions
from .errors import CiliaInputError

if TYPE_CHECKING:
    from .pipeline import FitResult

TABLES = ("x_cos", "x_sin", "y_cos", "y_sin")
#: Modes are added until the reconstruction's RMS joint error is below this (cilium lengths).
DEFAULT_TOLERANCE = 0.01
#: Phases sampled per beat for the time transform.
N_PHASES = 240


@dataclass(frozen=True)
class FourierBeat:
    """Coefficient tables (M, 3) for x and y, cos and sin; see the module docstring."""

    x_cos: np.ndarray
    x_sin: np.ndarray
    y_cos: np.ndarray
    y_sin: np.ndarray
    rms_error: float  # RMS joint distance, reconstruction vs smoothed beat (cilium lengths)
    mean_length: float  # mean length before the unit-length scaling

    @property
    def n_modes(self) -> int:
        return int(self.x_cos.shape[0])

    def positions(self, s: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Points (len(theta), len(s), 2) of the series at arc fractions ``s``, phases θ."""
        s = np.asarray(s, float)
        theta = np.atleast_1d(np.asarray(theta, float))
        powers = np.stack([s, s**2, s**3])  # (3, S)
        m = np.arange(self.n_modes)
        c, sn = np.cos(np.outer(theta, m)), np.sin(np.outer(theta, m))  # (T, M)
        x = c @ self.x_cos @ powers + sn @ self.x_sin @ powers
        y = c @ self.y_cos @ powers + sn @ self.y_sin @ powers
        return np.stack([x, y], axis=-1)

    def write(self, directory: str | Path, prefix: str = "beat") -> list[Path]:
        """Write the four ``PREFIX_{x,y}_{cos,sin}_coeffs.dat`` tables; returns their paths."""
        d = Path(directory)
        if d.exists() and not d.is_dir():
            raise CiliaInputError(f"{d}: the Fourier output must be a directory, and this is a file")
        d.mkdir(parents=True, exist_ok=True)
        paths = []
        for name in TABLES:
            p = d / f"{prefix}_{name}_coeffs.dat"
            np.savetxt(p, getattr(self, name), fmt="%.6e", delimiter=" ")
            paths.append(p)
        return paths

    @classmethod
    def read(cls, directory: str | Path, prefix: str = "beat") -> FourierBeat:
        """Read the four tables back (rms_error and mean_length are then unknown)."""
        d = Path(directory)
        tabs = {n: np.atleast_2d(np.loadtxt(d / f"{prefix}_{n}_coeffs.dat")) for n in TABLES}
        return cls(**tabs, rms_error=float("nan"), mean_length=float("nan"))


def smoothed_positions(result: FitResult, n_phases: int = N_PHASES) -> tuple[np.ndarray, np.ndarray]:
    """θ (n_phases,) and joint positions (n_phases, N+1, 2) of the smoothed beat, unit length."""
    phase = np.arange(n_phases) / n_phases
    phi = result.smooth(phase, 0)
    return 2 * np.pi * phase, joint_positions(phi) / phi.shape[1]


def fourier_beat(
    result: FitResult, *, n_modes: int | None = None, tolerance: float = DEFAULT_TOLERANCE,
    max_modes: int | None = None,
) -> FourierBeat:
    """Truncated Fourier series of a fit's smoothed beat (Poon et al. layout).

    ``n_modes=None`` takes the fewest modes (including m = 0) whose reconstruction is within
    ``tolerance`` cilium lengths RMS of the smoothed joints, up to ``max_modes`` (default:
    what the frames per beat resolve, at most 12). The cubic in s per mode is fitted by least
    squares at the N joints (no constant: the base is fixed).
    """
    theta, pos = smoothed_positions(result)
    n_ph, n_joints = pos.shape[0], pos.shape[1] - 1
    s = np.arange(1, n_joints + 1) / n_joints
    spec = np.fft.rfft(pos[:, 1:, :], axis=0) / n_ph  # (n_ph//2+1, N, 2)
    fpb = result.params.get("frames_per_beat") or n_ph
    limit = int(max(1, min(12, (int(fpb) + 1) // 2))) if max_modes is None else int(max_modes)
    if n_modes is not None:
        if not (isinstance(n_modes, int | np.integer) and 1 <= n_modes <= n_ph // 2):
            raise CiliaInputError(f"number of Fourier modes must be an integer in 1…{n_ph // 2}, got {n_modes}")
        candidates = [int(n_modes)]
    else:
        candidates = list(range(1, limit + 1))
    powers = np.stack([s, s**2, s**3], axis=1)  # (N, 3)
    best = None
    for m_count in candidates:
        cos = np.zeros((m_count, n_joints, 2))
        sin = np.zeros((m_count, n_joints, 2))
        cos[0] = spec[0].real
        cos[1:] = 2 * spec[1:m_count].real
        sin[1:] = -2 * spec[1:m_count].imag
        # cubic in s through the joints, per mode and coordinate
        fit = lambda a: np.linalg.lstsq(powers, a, rcond=None)[0].T  # noqa: E731  (M·2 cols)
        tab = {
            "x_cos": fit(cos[..., 0].T), "x_sin": fit(sin[..., 0].T),
            "y_cos": fit(cos[..., 1].T), "y_sin": fit(sin[..., 1].T),
        }
        raw = FourierBeat(**tab, rms_error=0.0, mean_length=1.0)
        err = float(np.sqrt(np.mean(np.sum((raw.positions(s, theta) - pos[:, 1:]) ** 2, axis=-1))))
        best = (raw, err)
        if err <= tolerance:
            break
    raw, err = best
    length = _mean_length(raw)
    tab = {n: getattr(raw, n) / length for n in TABLES}
    return FourierBeat(**tab, rms_error=err, mean_length=length)


def _mean_length(fb: FourierBeat, n_s: int = 200, n_theta: int = 300) -> float:
    """Mean arc length over a beat of the series (trapezium rule in s)."""
    s = np.linspace(0.0, 1.0, n_s)
    theta = np.arange(n_theta) * 2 * np.pi / n_theta
    dpow = np.stack([np.ones_like(s), 2 * s, 3 * s**2])
    m = np.arange(fb.n_modes)
    c, sn = np.cos(np.outer(theta, m)), np.sin(np.outer(theta, m))
    tx = c @ fb.x_cos @ dpow + sn @ fb.x_sin @ dpow
    ty = c @ fb.y_cos @ dpow + sn @ fb.y_sin @ dpow
    speed = np.hypot(tx, ty)
    return float(np.mean(np.trapezoid(speed, s, axis=1)))
