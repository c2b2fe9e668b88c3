"""Kinematics and inertia of a planar chain of N equal rods (paper eq. 2), vectorised over time.

Every function takes angles with a trailing rod axis, ``(..., N)``, so a whole beat of
samples is handled in one call with no Python loop over time.
"""

from __future__ import annotations

import numpy as np

#: the most rods a chain may have: the loaders refuse more before resampling, and ``fit``
#: and ``diagnose`` before any work (the dense chain algebra is O(N³) per step)
MAX_RODS = 200


def lever(n_rods: int) -> np.ndarray:
    """m_ij = ½ + N − max(i, j) (1-based): mass beyond the outer hinge, plus half a rod."""
    k = np.arange(1, n_rods + 1)
    return 0.5 + n_rods - np.maximum.outer(k, k)


def diagonal_inertia(n_rods: int) -> np.ndarray:
    """A_ii = ⅓ + N − i: a rod's own moment about its hinge plus the mass beyond it."""
    return 1.0 / 3.0 + n_rods - np.arange(1, n_rods + 1)


def inertia_matrices(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A(φ) and B(φ) of eq. 2, shapes ``(..., N, N)``. A is symmetric, B antisymmetric."""
    phi = np.asarray(phi, dtype=float)
    n = phi.shape[-1]
    m = lever(n)
    d = phi[..., :, None] - phi[..., None, :]
    a = m * np.cos(d)
    idx = np.arange(n)
    a[..., idx, idx] = diagonal_inertia(n)
    b = m * np.sin(d)
    return a, b


def inertia_products(phi: np.ndarray, x: np.ndarray, v: np.ndarray | None = None):
    """A(φ)x and, if ``v`` is given, B(φ)v, for samples (..., N) without forming A or B.

    cos(φi−φj) = cicj + sisj turns each product into two (..., N)·(N, N) matrix products,
    so memory stays linear in samples × rods (the (..., N, N) tensors would be quadratic).
    """
    phi = np.asarray(phi, dtype=float)
    n = phi.shape[-1]
    m = lever(n)
    cs, sn = np.cos(phi), np.sin(phi)
    ax = cs * ((cs * x) @ m) + sn * ((sn * x) @ m)  # m is symmetric
    ax += (diagonal_inertia(n) - np.diag(m)) * x  # A_ii = ⅓ + N − i, not m_ii
    if v is None:
        return ax
    bv = sn * ((cs * v) @ m) - cs * ((sn * v) @ m)
    return ax, bv


def relative_matrix(n_rods: int) -> np.ndarray:
    """P with ψ = Pφ: 1 on the diagonal and −1 just below it."""
    return np.eye(n_rods) - np.eye(n_rods, k=-1)


def to_relative(phi: np.ndarray) -> np.ndarray:
    """ψ_1 = φ_1, ψ_i = φ_i − φ_{i−1}."""
    phi = np.asarray(phi, dtype=float)
    psi = phi.copy()
    psi[..., 1:] -= phi[..., :-1]
    return psi


def to_absolute(psi: np.ndarray) -> np.ndarray:
    """φ_i = Σ_{j≤i} ψ_j."""
    return np.cumsum(np.asarray(psi, dtype=float), axis=-1)


def forces_from_relative(q_rel: np.ndarray) -> np.ndarray:
    """Q = Pᵀ Q^rel: Q_i = Q^rel_i − Q^rel_{i+1}, Q_N = Q^rel_N (virtual work)."""
    q_rel = np.asarray(q_rel, dtype=float)
    q = q_rel.copy()
    q[..., :-1] -= q_rel[..., 1:]
    return q


def forces_to_relative(q: np.ndarray) -> np.ndarray:
    """Q^rel_i = Σ_{j≥i} Q_j."""
    q = np.asarray(q, dtype=float)
    return np.flip(np.cumsum(np.flip(q, axis=-1), axis=-1), axis=-1)


def joint_positions(phi: np.ndarray) -> np.ndarray:
    """Hinge and tip positions ``(..., N+1, 2)`` as (x, y), base at the origin, rods of length 1."""
    phi = np.asarray(phi, dtype=float)
    xy = np.stack([np.sin(phi), np.cos(phi)], axis=-1)
    out = np.zeros(phi.shape[:-1] + (phi.shape[-1] + 1, 2))
    out[..., 1:, :] = np.cumsum(xy, axis=-2)
    return out


def kinetic_energy(phi: np.ndarray, dphi: np.ndarray) -> np.ndarray:
    """T = ½ φ̇ᵀ A(φ) φ̇, for energy checks."""
    a, _ = inertia_matrices(phi)
    return 0.5 * np.einsum("...i,...ij,...j->...", dphi, a, dphi)


def resample_chain(phi: np.ndarray, n_rods: int) -> np.ndarray:
    """Re-discretise chains (..., N) into ``n_rods`` equal rods of the same total length.

    The shape is kept: joint positions are resampled at equal arc length and the new
    angles are those of the chords, then scaled back to unit rods (angles only).
    """
    phi = np.asarray(phi, dtype=float)
    n_old = phi.shape[-1]
    if n_old == n_rods:
        return phi.copy()
    flat = phi.reshape(-1, n_old)
    pts = joint_positions(flat)  # (F, n_old+1, 2), unit rods: arc length = index
    s_new = np.linspace(0.0, n_old, n_rods + 1)
    s_old = np.arange(n_old + 1, dtype=float)
    x = np.array([np.interp(s_new, s_old, p[:, 0]) for p in pts])
    y = np.array([np.interp(s_new, s_old, p[:, 1]) for p in pts])
    out = np.arctan2(np.diff(x, axis=1), np.diff(y, axis=1))
    out = np.unwrap(np.unwrap(out, axis=1), axis=0)
    return out.reshape(phi.shape[:-1] + (n_rods,))
