"""Control laws identified jointly with effects: exactness, and the routes through fit()."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from cilia_core.chain import to_relative
from cilia_core.effects import feature_stack, make_effect
from cilia_core.forward import simulate, simulate_periodic
from cilia_core.identify import psi0_bounds
from cilia_core.laws import (
    SmoothControl,
    harmonic_basis,
    identify_free_effects,
    identify_smooth,
    travelling_wave_control,
)


def _motion(n=4, g=200, seed=0):
    rng = np.random.default_rng(seed)
    t = (np.arange(g) + 0.5) / g
    h = harmonic_basis(t, 3)
    phi = h @ rng.normal(0, 0.3, (7, n))
    dphi = (np.gradient(phi, t, axis=0))
    return t, phi, dphi


def test_smooth_law_recovers_exact_parameters_with_effects():
    t, phi, dphi = _motion()
    n = phi.shape[1]
    psi = to_relative(phi)
    effs = [make_effect("quadratic_damping"), make_effect("fluid_drag")]
    feats, labels = feature_stack(effs, t, phi, dphi)
    c = np.array([5e4, 3e4, 2e4, 1e4])
    d = np.random.default_rng(1).normal(0, 5e3, (5, n))
    theta = np.array([40.0, 3.0, 7.0])
    y = -c * psi + harmonic_basis(t, 2) @ d + feats @ theta
    lo = np.array([0.0, 0.0, 0.0])
    fit = identify_smooth(t, psi, y, n_harmonics=2, features=feats,
                          theta_bounds=(lo, np.full(3, np.inf)), labels=labels)
    np.testing.assert_allclose(fit.theta, theta, rtol=1e-6)
    np.testing.assert_allclose(fit.control.stiffness, c, rtol=1e-6)
    np.testing.assert_allclose(fit.control.d_coef, d, rtol=1e-6, atol=1e-3)
    co = fit.coefficients()
    assert co["quadratic_damping"]["b2"] == pytest.approx(40.0, rel=1e-6)
    assert co["fluid_drag"] == pytest.approx({"xi_t": 3.0, "xi_n": 7.0}, rel=1e-6)
    assert fit.n_params == n * 6 + 3


def test_smooth_law_respects_bounds():
    t, phi, dphi = _motion(seed=2)
    psi = to_relative(phi)
    feats, labels = feature_stack([make_effect("quadratic_damping")], t, phi, dphi)
    y = -2e4 * psi - 30.0 * feats[..., 0]  # a negative b2 would fit
    fit = identify_smooth(t, psi, y, n_harmonics=1, features=feats,
                          theta_bounds=(np.zeros(1), np.full(1, np.inf)), stiffness_max=1e4)
    assert fit.theta[0] == 0.0 and np.all(fit.control.stiffness <= 1e4 + 1e-6)


def test_free_law_with_effects_matches_a_general_solver():
    """Profiled L-BFGS-B over θ with the exact isotonic inner step = the joint optimum."""
    n, lsz, m = 2, 3, 6
    g = lsz * m
    t = (np.arange(g) + 0.5) / g
    rng = np.random.default_rng(4)
    phi = np.stack([0.6 * np.cos(2 * np.pi * t), 0.6 * np.cos(2 * np.pi * t)
                    + 0.3 * np.sin(2 * np.pi * t)], 1)
    dphi = np.gradient(phi, t, axis=0)
    psi = to_relative(phi)
    eff = make_effect("quadratic_damping")
    feats, _ = feature_stack([eff], t, phi, dphi)
    y = 800 * (-psi + 0.2) + 20.0 * feats[..., 0] + rng.normal(0, 30, psi.shape)
    fit = identify_free_effects(psi, y, lsz, features=feats,
                                theta_bounds=(np.zeros(1), np.full(1, np.inf)))
    reset = fit.reset_interval
    lo, hi = psi0_bounds(n)

    def cost(x):
        c, d, th = x[: n * lsz].reshape(lsz, n), x[n * lsz : 2 * n * lsz].reshape(lsz, n), x[-1]
        model = -np.repeat(c, m, 0) * psi + np.repeat(d, m, 0) + feats[..., 0] * th
        return float(np.sum((model - y) ** 2) / g)

    cons = []
    for i in range(n):
        order = np.roll(np.arange(lsz), -int(reset[i]))
        for a, b in zip(order[:-1], order[1:], strict=True):  # c non-decreasing along the chain
            cons.append({"type": "ineq", "fun": lambda x, a=a, b=b, i=i:
                         x[b * n + i] - x[a * n + i]})
        for l_ in range(lsz):  # c·lo ≤ d ≤ c·hi
            ci, di = l_ * n + i, n * lsz + l_ * n + i
            cons.append({"type": "ineq", "fun": lambda x, ci=ci, di=di, i=i:
                         x[di] - lo[i] * x[ci]})
            cons.append({"type": "ineq", "fun": lambda x, ci=ci, di=di, i=i:
                         hi[i] * x[ci] - x[di]})
    x0 = np.concatenate([np.full(n * lsz, 500.0), np.zeros(n * lsz), [0.0]])
    bnds = [(0, None)] * (n * lsz) + [(None, None)] * (n * lsz) + [(0, None)]
    ref = minimize(cost, x0, method="SLSQP", bounds=bnds, constraints=cons,
                   options={"ftol": 1e-14, "maxiter": 2000})
    assert ref.success
    assert fit.total_cost <= ref.fun * (1 + 1e-6) + 1e-9
    assert fit.theta[0] == pytest.approx(ref.x[-1], rel=1e-3, abs=1e-3)


def test_smooth_control_drives_the_forward_simulation():
    ctl = travelling_wave_control(4, bend_amplitude=0.2)
    assert isinstance(ctl, SmoothControl) and ctl.c.shape == (20, 4)
    c, p0 = ctl.at(0.3)
    np.testing.assert_allclose(p0, ctl.psi0_at(np.array([0.3]))[0])
    res, cycles = simulate_periodic(ctl, damping=5000.0, phi0=np.cumsum(ctl.psi0[0]),
                                    n_eval=100, rtol=1e-6, atol=1e-8)
    again = simulate(ctl, damping=5000.0, phi0=res.phi[0], dphi0=res.dphi[0],
                     t_eval=res.t, method="Radau", rtol=1e-6, atol=1e-8)
    assert cycles < 20
    assert np.max(np.abs(again.phi - res.phi)) < 1e-4


def test_fit_routes_the_smooth_law_and_effects():
    from cilia_core.diagnose import hidden_effect_beat
    from cilia_core.pipeline import fit

    beat = hidden_effect_beat("quadratic_damping", n_rods=4, frames_per_beat=60, n_beats=1,
                              noise_deg=0.0)
    base = fit(beat.trace, control="smooth", n_intervals=20)
    with_eff = fit(beat.trace, control="smooth", effects=("quadratic_damping",), n_intervals=20)
    # the smooth law's ψ⁰(t) and quadratic damping are compiled into the BDF3 kernel
    assert base.solver_stats["method"] == with_eff.solver_stats["method"] == "BDF3"
    assert set(with_eff.effects) == {"quadratic_damping"}
    assert with_eff.effects["quadratic_damping"]["b2"] == pytest.approx(250, rel=0.1)
    assert any("identif" in k for k in with_eff.timings)
    assert with_eff.params["n_params"] == base.params["n_params"] + 1
    assert with_eff.K_mean < 0.5 * base.K_mean
    assert with_eff.to_json()["effects"]["quadratic_damping"]["b2"] > 0


@pytest.mark.parametrize("weak", [None, 20])
def test_smooth_law_without_effects_matches_a_general_bounded_solver(weak):
    """Without θ the smooth law is solved one rod at a time (the trajectory search's inner
    solve); it must be the joint bounded least squares' minimiser, bounds active included."""
    from scipy.optimize import lsq_linear

    from cilia_core.identify import weak_parts

    t, phi, dphi = _motion(n=5, g=200, seed=4)
    n, g = 5, 200
    psi = to_relative(phi)
    rng = np.random.default_rng(5)
    y = 4e4 * rng.uniform(-1, 1, n) * psi + 2e3 * rng.standard_normal((g, n))  # some c < 0
    smax = 3e4 if weak is None else 2e3  # (the weak form's target comes from the motion)
    fit = identify_smooth(t, psi, y, n_harmonics=2, stiffness_max=smax, weak_intervals=weak,
                          phi=phi, dphi=dphi, damping=5000.0)
    h = harmonic_basis(t, 2)
    k = h.shape[1]
    a = np.zeros((g, n, n * (k + 1)))
    for i in range(n):
        a[:, i, i * (k + 1)] = -psi[:, i]
        a[:, i, i * (k + 1) + 1 : (i + 1) * (k + 1)] = h
    if weak is None:
        a_fit, y_fit = a.reshape(g * n, -1), y.reshape(-1)
    else:
        w, _, rhs, _ = weak_parts(phi, dphi, weak, 5000.0)
        a_fit = np.einsum("km,lmiv->lkiv", w, a.reshape(weak, g // weak, n, -1)).reshape(-1, a.shape[2])
        y_fit = rhs.reshape(-1)
    lo, hi = np.full(a.shape[2], -np.inf), np.full(a.shape[2], np.inf)
    lo[:: k + 1], hi[:: k + 1] = 0.0, smax
    sc = np.linalg.norm(a_fit, axis=0)
    ref = lsq_linear(a_fit / sc, y_fit, bounds=(lo * sc, hi * sc), method="bvls", tol=1e-14).x / sc
    ref = ref.reshape(n, k + 1)
    stiff = fit.control.stiffness
    assert np.any(stiff == 0.0) and np.any(stiff == smax), "both bounds are exercised"
    np.testing.assert_allclose(stiff, ref[:, 0], rtol=1e-8, atol=1e-6 * smax)
    np.testing.assert_allclose(fit.control.d_coef, ref[:, 1:].T, rtol=1e-7,
                               atol=1e-9 * np.abs(ref[:, 1:]).max())


# ------------------------------------------------------------------ c(t) varying
def _varying_case(swing, seed=4, g=400, n=3):
    """ψ with harmonics beyond d's (else c's mean hides in d), c_i(t) swinging by ``swing``."""
    rng = np.random.default_rng(seed)
    t = np.arange(g) / g
    psi = harmonic_basis(t, 7) @ rng.normal(0, 0.2, (15, n))
    c = 1e3 * (1 + np.asarray(swing)[None, :] * np.sin(2 * np.pi * (t[:, None] - rng.random(n))))
    y = -c * psi + harmonic_basis(t, 2) @ rng.normal(0, 300.0, (5, n))
    return t, psi, c, y


def test_smooth_law_with_varying_stiffness_recovers_an_exact_c_of_t():
    t, psi, c, y = _varying_case([0.4, 0.7, 0.2])
    fit = identify_smooth(t, psi, y, n_harmonics=2, c_harmonics=1)
    np.testing.assert_allclose(fit.control.stiffness_at(t), c, rtol=1e-8)
    np.testing.assert_allclose(fit.model, y, rtol=0, atol=1e-7 * np.abs(y).max())
    assert fit.n_params == 3 * (1 + 5 + 2) and fit.control.c_harmonics == 1
    # the control's samples and at(t) say the same c(t), ψ⁰(t) = d(t)/c(t)
    c_at, p_at = fit.control.at(0.3)
    np.testing.assert_allclose(c_at, fit.control.stiffness_at(0.3)[0])
    np.testing.assert_allclose(p_at * c_at, fit.control.d_at(0.3)[0])
    # a constant-c law cannot hold it
    const = identify_smooth(t, psi, y, n_harmonics=2)
    assert np.abs(const.residual).max() > 100 * np.abs(fit.residual).max()


def test_varying_stiffness_bounds_give_a_general_optimisers_minimum():
    """c(t) swinging through zero and past c_max: the bounded solve (least distance by NNLS)
    against SLSQP on each rod's own small problem, c(t) ∈ [0, c_max] at every grid time."""
    t, psi, c, y = _varying_case([1.6, 0.5, 2.5], seed=5, g=200)
    y = y + np.random.default_rng(6).normal(0, 20.0, y.shape)
    c_max = 2500.0
    fit = identify_smooth(t, psi, y, n_harmonics=2, c_harmonics=1, stiffness_max=c_max)
    ct = fit.control.stiffness_at(t)
    assert ct.min() >= 0.0 and ct.max() <= c_max * (1 + 1e-8)
    h = harmonic_basis(t, 2)
    for i in range(3):
        a = np.column_stack([-psi[:, i], h, -psi[:, i, None] * h[:, 1:3]])
        cm = np.column_stack([np.ones_like(t), np.zeros((t.size, 5)), h[:, 1:3]])
        scale = np.sqrt((a**2).sum(axis=0))
        a, cm = a / scale, cm / scale

        def cost(x, a=a, i=i):
            return 0.5 * np.sum((a @ x - y[:, i]) ** 2)

        ref = minimize(cost, np.linalg.lstsq(a, y[:, i], rcond=None)[0],
                       jac=lambda x, a=a, i=i: a.T @ (a @ x - y[:, i]), method="SLSQP",
                       constraints=[{"type": "ineq", "fun": lambda x, cm=cm: cm @ x, "jac": lambda x, cm=cm: cm},
                                    {"type": "ineq", "fun": lambda x, cm=cm: c_max - cm @ x,
                                     "jac": lambda x, cm=cm: -cm}],
                       options={"ftol": 1e-15, "maxiter": 2000})
        ours = 0.5 * np.sum(fit.residual[:, i] ** 2)
        assert ours <= ref.fun * (1 + 1e-7), i  # never worse than the general optimiser
        assert ours >= ref.fun * (1 - 1e-6), i  # and the same minimum
        unconstrained = 0.5 * np.sum((a @ np.linalg.lstsq(a, y[:, i], rcond=None)[0] - y[:, i]) ** 2)
        if i == 1:  # its swing (0.5) stays inside the bounds: the free minimum
            assert ours == pytest.approx(unconstrained, rel=1e-9)
        else:  # a bound is active
            assert ours > unconstrained * (1 + 1e-6), i


@pytest.mark.parametrize("size", [1e-6, 1e6, 1e9])
def test_varying_stiffness_bounds_hold_at_any_force_scale(size):
    """The bounded solve is homogeneous: forces (and C) scaled by ``size`` scale c(t) and
    d(t) by it. At 10⁶ (the shipped paper-law sample's forces) the least-distance test had
    called a feasible problem infeasible ("admit no solution")."""
    t, psi, c, y = _varying_case([1.6, 0.5, 2.5], seed=5, g=200)
    y = y + np.random.default_rng(6).normal(0, 20.0, y.shape)
    ref = identify_smooth(t, psi, y, n_harmonics=2, c_harmonics=1, stiffness_max=2500.0)
    big = identify_smooth(t, psi, size * y, n_harmonics=2, c_harmonics=1,
                          stiffness_max=size * 2500.0)
    np.testing.assert_allclose(big.control.stiffness_at(t, floor=False),
                               size * ref.control.stiffness_at(t, floor=False),
                               rtol=1e-7, atol=1e-9 * size * 2500.0)
    np.testing.assert_allclose(big.control.d_at(t), size * ref.control.d_at(t), rtol=1e-7,
                               atol=1e-9 * size * np.abs(y).max())
    ct = big.control.stiffness_at(t, floor=False)
    assert ct.min() >= -1e-9 * size * 2500.0 and ct.max() <= size * 2500.0 * (1 + 1e-8)


def test_varying_stiffness_with_effect_coefficients_is_refused():
    t, psi, c, y = _varying_case([0.4, 0.7, 0.2])
    from cilia_core.errors import CiliaInputError

    with pytest.raises(CiliaInputError, match="c\\(t\\) varying"):
        identify_smooth(t, psi, y, n_harmonics=2, c_harmonics=1, features=np.zeros((t.size, 3, 1)))
