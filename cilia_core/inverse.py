"""The inverse problem of dynamics (paper step 3): forces from a known motion."""

from __future__ import annotations

import numpy as np

from .chain import forces_to_relative, inertia_matrices


def inverse_dynamics(
    phi: np.ndarray, dphi: np.ndarray, ddphi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Q = A(φ)φ'' + B(φ)φ'² and Q^rel, for samples of shape (..., N); no loop over time."""
    a, b = inertia_matrices(phi)
    q = np.einsum("...ij,...j->...i", a, ddphi) + np.einsum("...ij,...j->...i", b, dphi**2)
    return q, forces_to_relative(q)
