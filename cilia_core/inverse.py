"""The inverse problem of dynamics (paper step 3): forces from a known motion."""

from __future__ import annotations

import numpy as np

from .chain import forces_to_relative, inertia_products


def inverse_dynamics(
    phi: np.ndarray, dphi: np.ndarray, ddphi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Q = A(φ)φ'' + B(φ)φ'² and Q^rel, for samples of shape (..., N); no loop over time."""
    a_dd, b_v = inertia_products(phi, ddphi, dphi**2)
    q = a_dd + b_v
    return q, forces_to_relative(q)
