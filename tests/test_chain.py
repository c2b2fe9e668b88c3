"""Chain matrices against a symbolic derivation of Lagrange's equations."""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp

from cilia_core.chain import (
    forces_from_relative,
    forces_to_relative,
    inertia_matrices,
    joint_positions,
    relative_matrix,
    resample_chain,
    to_absolute,
    to_relative,
)


def _lagrange(n: int):
    """M(φ) and the velocity-squared terms from T of N uniform unit rods, by SymPy."""
    t = sp.symbols("t")
    phis = [sp.Function(f"p{i}")(t) for i in range(n)]
    s = sp.symbols("s")
    kin = 0
    for k in range(n):
        # point at fraction s along rod k
        x = sum(sp.sin(phis[j]) for j in range(k)) + s * sp.sin(phis[k])
        y = sum(sp.cos(phis[j]) for j in range(k)) + s * sp.cos(phis[k])
        v2 = sp.diff(x, t) ** 2 + sp.diff(y, t) ** 2
        kin += sp.integrate(sp.expand(v2), (s, 0, 1)) / 2
    eqs = [sp.diff(sp.diff(kin, sp.diff(p, t)), t) - sp.diff(kin, p) for p in phis]
    q = sp.symbols(f"q0:{n}")
    dq = sp.symbols(f"dq0:{n}")
    ddq = sp.symbols(f"ddq0:{n}")
    subs = {}
    for i, p in enumerate(phis):
        subs[sp.diff(p, t, 2)] = ddq[i]
        subs[sp.diff(p, t)] = dq[i]
    out = [sp.simplify(e.subs(subs).subs({p: q[i] for i, p in enumerate(phis)})) for e in eqs]
    return sp.lambdify((q, dq, ddq), out, "numpy")


@pytest.mark.parametrize("n", [2, 3])
def test_paper_matrices_match_lagrange(n):
    lhs = _lagrange(n)
    rng = np.random.default_rng(n)
    for _ in range(5):
        q, dq, ddq = rng.normal(size=(3, n))
        a, b = inertia_matrices(q)
        ours = a @ ddq + b @ dq**2
        assert np.allclose(ours, np.array(lhs(q, dq, ddq), dtype=float), atol=1e-12)
        assert np.allclose(a, a.T) and np.allclose(b, -b.T)


def test_relative_and_forces_are_consistent():
    rng = np.random.default_rng(0)
    phi = rng.normal(size=(7, 6))
    p = relative_matrix(6)
    assert np.allclose(to_relative(phi), phi @ p.T)
    assert np.allclose(to_absolute(to_relative(phi)), phi)
    q_rel = rng.normal(size=(7, 6))
    q = forces_from_relative(q_rel)
    assert np.allclose(q, q_rel @ p)  # Q = Pᵀ Q^rel
    assert np.allclose(forces_to_relative(q), q_rel)
    # virtual work: Q·δφ = Q^rel·δψ
    dphi = rng.normal(size=(7, 6))
    assert np.allclose(np.sum(q * dphi, 1), np.sum(q_rel * to_relative(dphi), 1))


def test_vectorised_over_time_matches_single_samples():
    rng = np.random.default_rng(1)
    phi = rng.normal(size=(4, 3, 5))
    a, b = inertia_matrices(phi)
    assert a.shape == (4, 3, 5, 5)
    a1, b1 = inertia_matrices(phi[2, 1])
    assert np.allclose(a[2, 1], a1) and np.allclose(b[2, 1], b1)


def test_joint_positions_and_resampling_keep_shape():
    phi = np.array([[0.0, 0.0, 0.0, 0.0]])
    assert np.allclose(joint_positions(phi)[0, :, 1], [0, 1, 2, 3, 4])
    rng = np.random.default_rng(2)
    phi = np.cumsum(0.05 * rng.normal(size=(3, 8)), axis=1)
    back = resample_chain(resample_chain(phi, 8), 8)
    assert np.allclose(back, phi)
    fine = resample_chain(phi, 16)
    tip = joint_positions(fine)[:, -1] * 0.5  # rods of length 1/2 of the original
    assert np.allclose(tip, joint_positions(phi)[:, -1], atol=0.05)


def test_inertia_products_match_the_matrices():
    from cilia_core.chain import inertia_products

    rng = np.random.default_rng(5)
    phi, x, v = rng.normal(size=(3, 7, 6))
    a, b = inertia_matrices(phi)
    ax, bv = inertia_products(phi, x, v)
    assert np.allclose(ax, np.einsum("gij,gj->gi", a, x), atol=1e-12)
    assert np.allclose(bv, np.einsum("gij,gj->gi", b, v), atol=1e-12)
