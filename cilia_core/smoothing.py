"""Periodic cubic smoothing splines of φ_i over the beat phase (paper step 2).

A beat is periodic, so the spline is too: there are no end effects in φ' and φ'', which
the inverse dynamics needs. Several recorded beats are folded onto one phase axis.

The spline minimises, per rod,  (1/n) Σ_k (y_k − f(s_k))² + λ ∫₀¹ f''(s)² ds  over periodic
cubic splines on K uniform knots (K = number of distinct phases, at most ``max_knots``).
λ is chosen per rod by generalised cross-validation, or given. A Demmler–Reinsch
diagonalisation makes GCV over a grid of λ a closed-form sum, for all rods at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg

from .errors import CiliaInputError

_LAM_GRID = np.logspace(-14, 2, 161)


def _local_basis(u: np.ndarray, deriv: int) -> np.ndarray:
    """Uniform cubic B-spline pieces on [0, 1) in local coordinate u, shape (..., 4)."""
    if deriv == 0:
        return np.stack(
            [(1 - u) ** 3, 3 * u**3 - 6 * u**2 + 4, -3 * u**3 + 3 * u**2 + 3 * u + 1, u**3], -1
        ) / 6.0
    if deriv == 1:
        return np.stack(
            [-0.5 * (1 - u) ** 2, 1.5 * u**2 - 2 * u, -1.5 * u**2 + u + 0.5, 0.5 * u**2], -1
        )
    if deriv == 2:
        return np.stack([1 - u, 3 * u - 2, 1 - 3 * u, u], -1)
    if deriv == 3:
        one = np.ones_like(u)
        return np.stack([-one, 3 * one, -3 * one, one], -1)
    raise ValueError("deriv must be 0, 1, 2 or 3")


def periodic_design(s: np.ndarray, n_knots: int, deriv: int = 0) -> np.ndarray:
    """Dense design matrix (len(s), K) of the K periodic cubic B-splines on [0, 1)."""
    s = np.mod(np.asarray(s, dtype=float), 1.0)
    x = s * n_knots
    q = np.minimum(np.floor(x).astype(int), n_knots - 1)
    u = x - q
    vals = _local_basis(u, deriv) * float(n_knots) ** deriv
    cols = (q[:, None] + np.arange(-3, 1)[None, :]) % n_knots
    out = np.zeros((s.shape[0], n_knots))
    np.add.at(out, (np.repeat(np.arange(s.shape[0]), 4), cols.ravel()), vals.ravel())
    return out


def roughness_matrix(n_knots: int) -> np.ndarray:
    """Ω_jk = ∫₀¹ B_j'' B_k'' ds for the periodic basis (exact: B'' is piecewise linear)."""
    gx, gw = np.polynomial.legendre.leggauss(3)
    u = 0.5 * (gx + 1.0)
    v = _local_basis(u, 2)  # (3, 4)
    local = (v.T * (0.5 * gw)) @ v  # ∫₀¹ v vᵀ du
    omega = np.zeros((n_knots, n_knots))
    for a in range(4):
        for b in range(4):
            rows = (np.arange(n_knots) + a - 3) % n_knots
            cols = (np.arange(n_knots) + b - 3) % n_knots
            np.add.at(omega, (rows, cols), local[a, b])
    return omega * float(n_knots) ** 3


@dataclass(frozen=True)
class SmoothBeat:
    """A periodic spline per rod over phase s ∈ [0, 1). Call it to get φ̃, φ̃' or φ̃''."""

    coef: np.ndarray  # (K, N) B-spline coefficients
    lam: np.ndarray  # (N,) smoothing strength used
    edf: np.ndarray  # (N,) effective degrees of freedom (trace of the hat matrix)
    gcv: np.ndarray  # (N,) GCV score at lam
    residual_rms: np.ndarray  # (N,) RMS of data minus spline (rad)
    phase: np.ndarray  # (n,) phase of each data sample
    auto: bool  # λ chosen by GCV

    @property
    def n_knots(self) -> int:
        return int(self.coef.shape[0])

    def __call__(self, s: np.ndarray, deriv: int = 0) -> np.ndarray:
        """Values (len(s), N) of the deriv-th phase derivative."""
        return periodic_design(np.atleast_1d(s), self.n_knots, deriv) @ self.coef


def fold_phase(time: np.ndarray, period: float, *, t0: float | None = None) -> np.ndarray:
    """Phase s = ((t − t0) / T) mod 1 of every sample; t0 defaults to the first time."""
    time = np.asarray(time, dtype=float)
    t0 = time[0] if t0 is None else t0
    return np.mod((time - t0) / period, 1.0)


def phase_clusters(phase: np.ndarray, *, merge: float = 0.25) -> int:
    """Number of distinct phases, counting phases closer than ``merge``/n as one.

    Folding beats with a period that is not a whole number of frames puts frames of
    different beats a hair apart in phase (e.g. 33 frames at 12.996 frames per beat land
    in 13 tight clusters). One uniform knot per *raw* distinct phase then leaves knot
    intervals with no data, where the spline oscillates freely and φ'' (hence the inverse
    dynamics) is garbage: the fit of such a trace explained nothing (relative force
    residual 0.99 at every L). Clusters are what the data resolve.
    """
    s = np.sort(np.mod(np.asarray(phase, dtype=float), 1.0))
    n = s.size
    if n < 2:
        return n
    gaps = np.diff(np.concatenate([s, [s[0] + 1.0]]))
    return max(1, int(np.sum(gaps > merge / n)))


def smooth_periodic(
    phase: np.ndarray,
    y: np.ndarray,
    *,
    lam: float | None = None,
    max_knots: int = 200,
    n_knots: int | None = None,
) -> SmoothBeat:
    """Fit a periodic cubic smoothing spline to samples y (n, N) at phases in [0, 1).

    ``lam=None`` picks λ per rod by GCV; a number fixes it for every rod.
    """
    phase = np.mod(np.asarray(phase, dtype=float), 1.0)
    y = np.asarray(y, dtype=float)
    if y.ndim == 1:
        y = y[:, None]
    n = phase.shape[0]
    if y.shape[0] != n:
        raise CiliaInputError(f"{n} phases but {y.shape[0]} samples")
    if lam is not None and not (np.isfinite(lam) and lam >= 0):
        raise CiliaInputError(f"smoothing strength must be a number ≥ 0, got {lam}")
    distinct = phase_clusters(phase)
    if distinct < 3:
        raise CiliaInputError(
            f"only {distinct} distinct phase(s) in the beat; a periodic spline needs at least 3"
        )
    k = int(n_knots or min(distinct, max_knots))
    k = max(k, 4)
    x = periodic_design(phase, k)
    gram = x.T @ x / n
    omega = roughness_matrix(k)
    ridge = 1e-10 * np.trace(gram) / k
    evals, vecs = linalg.eigh(omega, gram + ridge * np.eye(k))
    evals = np.clip(evals, 0.0, None)
    z = vecs.T @ (x.T @ y) / n  # (K, N)
    yy = np.einsum("ij,ij->j", y, y) / n

    def scores(lams: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        shrink = 1.0 / (1.0 + lams[:, None] * evals[None, :])  # (G, K)
        tr = shrink.sum(axis=1)  # (G,)
        z2 = z**2
        rss = yy[None, :] - 2 * shrink @ z2 + (shrink**2) @ z2  # (G, N)
        rss = np.clip(rss, 0.0, None)
        denom = np.clip(1.0 - tr / n, 1e-12, None) ** 2
        return rss / denom[:, None], tr, rss

    if lam is None:
        g, tr, _ = scores(_LAM_GRID)
        best = np.argmin(g, axis=0)  # (N,)
        # parabolic refinement in log λ between grid neighbours
        logl = np.log(_LAM_GRID)
        lam_rod = np.empty(y.shape[1])
        for j, b in enumerate(best):
            if 0 < b < len(_LAM_GRID) - 1:
                y0, y1, y2 = g[b - 1, j], g[b, j], g[b + 1, j]
                den = y0 - 2 * y1 + y2
                off = 0.5 * (y0 - y2) / den if den > 0 else 0.0
                step = logl[1] - logl[0]
                lam_rod[j] = np.exp(logl[b] + np.clip(off, -1, 1) * step)
            else:
                lam_rod[j] = _LAM_GRID[b]
        auto = True
    else:
        lam_rod = np.full(y.shape[1], float(lam))
        auto = False
    shrink = 1.0 / (1.0 + lam_rod[None, :] * evals[:, None])  # (K, N)
    coef = vecs @ (z * shrink)
    fitted = x @ coef
    resid = y - fitted
    edf = shrink.sum(axis=0)
    rss = np.mean(resid**2, axis=0)
    gcv = rss / np.clip(1.0 - edf / n, 1e-12, None) ** 2
    return SmoothBeat(
        coef=coef,
        lam=lam_rod,
        edf=edf,
        gcv=gcv,
        residual_rms=np.sqrt(rss),
        phase=phase,
        auto=auto,
    )
