"""The inverse problem of dynamics (paper step 3): forces from a known motion."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .chain import forces_to_relative, inertia_products, to_relative


@dataclass(frozen=True)
class InverseForces:
    """The motion on a phase grid and the forces it needs, arrays (G, N).

    ``q`` = A(φ)φ̈ + B(φ)φ̇², ``q_rel`` its relative (hinge) form; ``psi``/``dpsi`` are the
    relative angles and their rates, which every control law is fitted against.
    """

    t: np.ndarray  # (G,) phase grid
    phi: np.ndarray
    dphi: np.ndarray
    ddphi: np.ndarray
    psi: np.ndarray
    dpsi: np.ndarray
    q: np.ndarray
    q_rel: np.ndarray

    def positional_target(self, damping: float) -> np.ndarray:
        """y = Q^rel + bψ̇: the force the control (and the effects) must supply."""
        return self.q_rel + damping * self.dpsi

    @property
    def nbytes(self) -> int:
        return int(sum(getattr(self, k).nbytes for k in
                       ("t", "phi", "dphi", "ddphi", "psi", "dpsi", "q", "q_rel")))


def inverse_dynamics(
    phi: np.ndarray, dphi: np.ndarray, ddphi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Q = A(φ)φ'' + B(φ)φ'² and Q^rel, for samples of shape (..., N); no loop over time."""
    a_dd, b_v = inertia_products(phi, ddphi, dphi**2)
    q = a_dd + b_v
    return q, forces_to_relative(q)


def inverse_forces(
    t: np.ndarray, phi: np.ndarray, dphi: np.ndarray, ddphi: np.ndarray
) -> InverseForces:
    """:func:`inverse_dynamics` on a grid ``t``, with the relative angles, as one result."""
    q, q_rel = inverse_dynamics(phi, dphi, ddphi)
    return InverseForces(t=np.asarray(t, dtype=float), phi=phi, dphi=dphi, ddphi=ddphi,
                         psi=to_relative(phi), dpsi=to_relative(dphi), q=q, q_rel=q_rel)
