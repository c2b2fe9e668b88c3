"""The effect library: features, analytic Jacobians, memory states, and the extension point."""

from __future__ import annotations

import numpy as np
import pytest

from cilia_core.chain import forces_to_relative, to_relative
from cilia_core.effects import (
    EFFECTS,
    Effect,
    feature_stack,
    make_effect,
    register_effect,
)
from cilia_core.errors import CiliaInputError
from cilia_core.forward import ChainDynamics, Control, simulate_periodic

INSTANT = [n for n in EFFECTS if not EFFECTS[n].n_aux]
BUILTIN = ("fluid_drag", "wall_drag", "quadratic_damping", "cubic_stiffness",
           "neighbour_coupling", "viscoelastic_memory")


def _state(n=5, seed=0):
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(0, 0.4, n)) + 0.3, rng.normal(0, 3, n)


def test_registry_has_the_library():
    for name in BUILTIN:
        e = make_effect(name)
        assert e.name == name and e.explanation and e.coefficients
        assert set(e.coefficients) <= set(e.bounds)
        assert e.describe()["name"] == name
    with pytest.raises(CiliaInputError, match="unknown effect"):
        make_effect("warp_drive")


@pytest.mark.parametrize("name", INSTANT)
def test_analytic_jacobians_match_finite_differences(name):
    e = make_effect(name)
    phi, dphi = _state()
    coef = np.linspace(0.7, 1.9, e.n_coef)
    jp, jw = e.jacobians(coef, phi, dphi)
    fp, fw = Effect.jacobians(e, coef, phi, dphi)  # central differences
    np.testing.assert_allclose(jp, fp, rtol=1e-6, atol=1e-7 * (np.abs(fp).max() + 1))
    np.testing.assert_allclose(jw, fw, rtol=1e-6, atol=1e-7 * (np.abs(fw).max() + 1))


@pytest.mark.parametrize("name", INSTANT)
def test_features_are_linear_and_vectorised(name):
    e = make_effect(name)
    rng = np.random.default_rng(3)
    phi = np.cumsum(rng.normal(0, 0.3, (7, 4)), axis=1)
    dphi = rng.normal(0, 2, (7, 4))
    f = e.features(None, phi, dphi)
    assert f.shape == (7, 4, e.n_coef)
    coef = np.arange(1, e.n_coef + 1, dtype=float)
    for g in range(7):
        np.testing.assert_allclose(e.bind(coef).q_rel(phi[g], dphi[g]), f[g] @ coef,
                                   rtol=1e-12, atol=1e-12)


def test_fluid_drag_is_rft_on_absolute_motion():
    """Q = −G(φ)φ̇ with weights 1, ½, ⅓ (docs/model.md §5), mapped by Q^rel_i = Σ_{j≥i} Q_j."""
    phi, dphi = _state(4, seed=5)
    n = phi.size
    g = np.zeros((n, n, 2))
    for i in range(n):
        for j in range(n):
            for k in range(max(i, j), n):
                w = 1.0 if (i < k and j < k) else (1 / 3 if i == j == k else 0.5)
                g[i, j, 0] += w * np.sin(phi[k] - phi[i]) * np.sin(phi[k] - phi[j])
                g[i, j, 1] += w * np.cos(phi[k] - phi[i]) * np.cos(phi[k] - phi[j])
    q = -np.einsum("ijc,j->ic", g, dphi)
    expect = forces_to_relative(q.T).T
    got = make_effect("fluid_drag").features(None, phi[None], dphi[None])[0]
    np.testing.assert_allclose(got, expect, atol=1e-12)
    # a straight cilium swinging rigidly is dragged (the base damping −bψ̇ sees only ψ̇_1)
    f = make_effect("fluid_drag").features(None, np.zeros((1, 3)), np.ones((1, 3)))[0]
    assert np.all(f[:, 1] < 0) and abs(f[0, 1]) > abs(f[2, 1])


def test_wall_drag_rises_near_the_wall():
    e = make_effect("wall_drag")
    n = 4
    dphi = np.zeros((1, n))
    dphi[0, -1] = 1.0  # only the tip rod turns
    upright = e.features(None, np.zeros((1, n)), dphi)[0, -1, 1]
    fluid = make_effect("fluid_drag").features(None, np.zeros((1, n)), dphi)[0, -1, 1]
    lying = e.features(None, np.full((1, n), 1.45), dphi)[0, -1, 1]  # near the surface
    assert abs(upright) > abs(fluid) * 0.99  # factor ≥ ~1 below the cilium's length
    assert abs(lying) > 1.5 * abs(upright)


def test_memory_features_match_the_forward_auxiliary_state():
    """z from the FFT of a periodic motion equals the simulated Maxwell state ż = ψ̇ − z/τ."""
    n, lsz = 3, 8
    s = (np.arange(lsz) + 0.5) / lsz
    psi0 = np.stack([0.5 * np.cos(2 * np.pi * s)] + [0.1 * np.sin(2 * np.pi * s)] * 2, 1)
    ctl = Control(c=np.full((lsz, n), 2e4), psi0=psi0)
    mem = make_effect("viscoelastic_memory")
    force = mem.bind({"k_m": 3e3}, n_rods=n)
    res, _ = simulate_periodic(ctl, damping=2000.0, phi0=np.cumsum(psi0[0]), extras=[force],
                               n_eval=256, tol=1e-8)
    z_fft = -mem.features(res.t, res.phi, res.dphi)[..., 0]
    np.testing.assert_allclose(z_fft, res.aux, atol=2e-3 * np.abs(res.aux).max())


def test_memory_jacobian_of_the_chain_matches_finite_differences():
    n = 3
    mem = make_effect("viscoelastic_memory").bind({"k_m": 500.0}, n_rods=n)
    drag = make_effect("fluid_drag").bind({"xi_t": 3.0, "xi_n": 6.0})
    dyn = ChainDynamics(n, 100.0, [mem, drag])
    dyn.set_control(np.full(n, 1e3), np.full(n, 0.1))
    rng = np.random.default_rng(1)
    y = rng.normal(0, 0.5, 3 * n)
    jac = dyn.jac(0.0, y)
    h = 1e-6
    fd = np.column_stack([(dyn.rhs(0.0, y + h * e) - dyn.rhs(0.0, y - h * e)) / (2 * h)
                          for e in np.eye(3 * n)])
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-5 * np.abs(fd).max())


def test_user_effect_in_a_few_lines():
    """The documented extension point: subclass, set four attributes, write features."""

    @register_effect
    class TipSpring(Effect):
        name = "tip_spring"
        explanation = "A spring pulling the tip rod back to vertical."
        coefficients = ("k_tip",)
        bounds = {"k_tip": (0.0, np.inf)}

        def features(self, t, phi, dphi):
            f = np.zeros(phi.shape + (1,))
            f[..., -1, 0] = -phi[..., -1]  # torque on the tip hinge only
            return f

    try:
        assert EFFECTS["tip_spring"] is TipSpring
        e = make_effect("tip_spring")
        phi, dphi = _state(4)
        feats, labels = feature_stack([e], None, phi[None], dphi[None])
        assert labels == [("tip_spring", "k_tip")] and feats.shape == (1, 4, 1)
        jp, jw = e.jacobians(np.array([2.0]), phi, dphi)  # finite-difference default
        assert jp[-1, -1] == pytest.approx(-2.0, rel=1e-6) and np.allclose(jw, 0)
    finally:
        EFFECTS.pop("tip_spring", None)


def test_register_rejects_incomplete_effects():
    class NoBounds(Effect):
        name = "no_bounds"
        coefficients = ("a",)

    with pytest.raises(ValueError, match="no bounds"):
        register_effect(NoBounds)
    assert "no_bounds" not in EFFECTS


def test_cubic_and_quadratic_are_hinge_local():
    phi, dphi = _state(4)
    np.testing.assert_allclose(
        make_effect("cubic_stiffness").features(None, phi[None], dphi[None])[0, :, 0],
        -to_relative(phi) ** 3)
    w = to_relative(dphi)
    np.testing.assert_allclose(
        make_effect("quadratic_damping").features(None, phi[None], dphi[None])[0, :, 0],
        -np.abs(w) * w)
