"""Identification: exact against a general-purpose solver, and exact on known truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from cilia_core.chain import to_relative
from cilia_core.forward import ChainDynamics, simulate
from cilia_core.identify import identify_free, interval_stats, psi0_bounds
from cilia_core.inverse import inverse_dynamics
from cilia_core.pipeline import phase_grid


def _slsqp_cost(psi, y, n_int, reset, c_max, lo, hi, rng):
    """Best SLSQP optimum over random starts, on the raw (c, d) variables of one rod."""
    g = psi.size
    st = interval_stats(psi[:, None], y[:, None], n_int, 1.0 / g)
    n, mp, my = st.n[:, 0], st.mean_psi[:, 0], st.mean_y[:, 0]
    spp, spy, syy = st.s_pp[:, 0], st.s_py[:, 0], st.s_yy[:, 0]
    order = np.roll(np.arange(n_int), -reset)

    def f(x):
        c, d = x[:n_int], x[n_int:]
        return np.sum(spp * c**2 + 2 * spy * c + syy + n * (my + c * mp - d) ** 2)

    cons = [{"type": "ineq", "fun": lambda x, k=k: x[order[k + 1]] - x[order[k]]} for k in range(n_int - 1)]
    cons += [{"type": "ineq", "fun": lambda x, l=l: x[n_int + l] - lo * x[l]} for l in range(n_int)]
    cons += [{"type": "ineq", "fun": lambda x, l=l: hi * x[l] - x[n_int + l]} for l in range(n_int)]
    bounds = [(0, None if np.isinf(c_max) else c_max)] * n_int + [(None, None)] * n_int
    best = np.inf
    for _ in range(6):
        x0 = np.concatenate([rng.uniform(0, 5, n_int), rng.normal(size=n_int)])
        r = minimize(f, x0, method="SLSQP", bounds=bounds, constraints=cons,
                     options={"ftol": 1e-15, "maxiter": 2000})
        best = min(best, r.fun)
    return best


@pytest.mark.parametrize("case", range(8))
def test_exact_against_slsqp(case):
    """Random small problems that make c hit 0, hit C, and push ψ⁰ onto its bounds."""
    rng = np.random.default_rng(case)
    n_int, m, n_rods = 5, 6, 2
    g = n_int * m
    t = (np.arange(g) + 0.5) / g
    psi = np.stack([0.8 * np.sin(2 * np.pi * t + case), 2.0 * np.cos(2 * np.pi * t + 0.3 * case)], -1)
    true_c = rng.uniform(-2, 6, size=(g, n_rods))  # negative slopes force c = 0 somewhere
    y = -true_c * psi + rng.normal(scale=[3.0, 1.0], size=(g, n_rods)) + rng.normal(scale=4, size=n_rods)
    c_max = [np.inf, 3.0][case % 2]
    res = identify_free(psi, y, n_int, stiffness_max=c_max)
    lo, hi = psi0_bounds(n_rods)
    assert np.all(res.c >= 0) and np.all(res.c <= c_max)
    assert np.all(res.psi0 >= lo - 1e-12) and np.all(res.psi0 <= hi + 1e-12)
    for i in range(n_rods):
        order = np.roll(np.arange(n_int), -res.reset_interval[i])
        assert np.all(np.diff(res.c[order, i]) >= -1e-12)
        ref = _slsqp_cost(psi[:, i], y[:, i], n_int, res.reset_interval[i], c_max, lo[i], hi[i], rng)
        assert res.cost[i] <= ref * (1 + 1e-6) + 1e-12, (res.cost[i], ref)
        assert res.cost[i] >= ref * (1 - 1e-6) - 1e-9  # SLSQP reaches the same optimum


def test_reset_at_the_psi_maximum():
    n_int, m = 10, 8
    t = (np.arange(n_int * m) + 0.5) / (n_int * m)
    psi = np.cos(2 * np.pi * (t - 0.43))[:, None]  # peak at phase 0.43: interval 4
    y = -5.0 * psi + 1.0
    res = identify_free(psi, y, n_int)
    assert res.reset_interval[0] in (4, 5)
    assert np.allclose(res.c, 5.0) and np.allclose(res.psi0, 0.2)


def test_recovers_truth_from_exact_motion(truth_beat):
    """Synthetic truth: the base model's own motion and forces give back c and ψ⁰ exactly."""
    ctl = truth_beat.control
    n = ctl.c.shape[1]
    t = phase_grid(ctl.n_intervals)
    fw = simulate(ctl, damping=truth_beat.damping, phi0=truth_beat.phi_clean[0], dphi0=np.zeros(n),
                  t_span=(0.0, 3.0), t_eval=np.array([3.0]), method="Radau", rtol=1e-10, atol=1e-12)
    fw = simulate(ctl, damping=truth_beat.damping, phi0=fw.final_state[:n], dphi0=fw.final_state[n:],
                  t_eval=t, method="Radau", rtol=1e-10, atol=1e-12)
    dyn = ChainDynamics(n, truth_beat.damping)
    acc = np.empty_like(fw.phi)
    for k, tk in enumerate(t):
        idx = ctl.interval(tk)
        dyn.set_control(ctl.c[idx], ctl.psi0[idx])
        acc[k] = dyn.accel(fw.phi[k], fw.dphi[k])
    _, q_rel = inverse_dynamics(fw.phi, fw.dphi, acc)
    res = identify_free(to_relative(fw.phi), q_rel + truth_beat.damping * to_relative(fw.dphi), ctl.n_intervals)
    assert np.allclose(res.c, ctl.c, rtol=1e-8)
    assert np.allclose(res.psi0, ctl.psi0, atol=1e-8)


def test_compiled_pava_matches_python():
    from cilia_core._kernels import HAVE_NUMBA
    from cilia_core.identify import _rod_bounded, _rod_bounded_py

    if not HAVE_NUMBA:
        pytest.skip("numba not installed: only the Python path exists")
    rng = np.random.default_rng(7)
    # small chains, and long ones whose pools hold hundreds of bound terms (the compiled
    # block minimum sweeps the kinks; the Python one re-evaluates at each kink)
    for n_int, seeds in ((12, 1), (300, 3)):
        for _ in range(seeds):
            m = 5
            g = n_int * m
            psi = rng.normal(size=(g, 1)) * 0.5
            y = -rng.uniform(-3, 5, size=(g, 1)) * psi + rng.normal(size=(g, 1)) * 2 + 3
            st = interval_stats(psi, y, n_int, 1.0 / g)
            order = np.roll(np.arange(n_int), -4)
            for c_max in (np.inf, 2.0):
                a = _rod_bounded(st, 0, order, -0.5, 0.5, c_max)
                b = _rod_bounded_py(st, 0, order, -0.5, 0.5, c_max)
                assert np.allclose(a, b, rtol=1e-9, atol=1e-12)


def test_compiled_rod_chains_match_python():
    """``_pava.free_chains`` (every rod and reset candidate in one compiled loop) against the
    per-rod Python loop on scipy's isotonic regression, bounds and stiffness cap active."""
    from cilia_core._kernels import HAVE_NUMBA
    from cilia_core._pava import free_chains
    from cilia_core.identify import _free_chains_py

    if not HAVE_NUMBA:
        pytest.skip("numba not installed: only the Python path exists")
    rng = np.random.default_rng(11)
    hit_bound = False
    for n_int, n_rods in ((1, 3), (5, 4), (10, 6), (20, 5)):
        m = 8
        g = n_int * m
        psi = rng.normal(size=(g, n_rods)) * 0.6
        y = -rng.uniform(-2, 6, size=(g, n_rods)) * psi + rng.normal(size=(g, n_rods)) + 1.5
        st = interval_stats(psi, y, n_int, 1.0 / g)
        flat = st.s_pp <= 0
        slope = np.where(flat, 0.0, -st.s_py / np.where(flat, 1.0, st.s_pp))
        wts = np.maximum(st.s_pp, 1e-15)
        cand = rng.integers(0, n_int, size=(1 if n_int == 1 else 2, n_rods))
        lo, hi = psi0_bounds(n_rods)
        for c_max in (np.inf, 3.0):
            args = (slope, wts, st.n, st.mean_psi, st.mean_y, st.s_pp, st.s_py, st.s_yy, cand,
                    lo, hi, c_max)
            c1, r1 = free_chains(*args)
            c2, r2 = _free_chains_py(*args)
            assert np.array_equal(r1, r2)
            assert np.allclose(c1, c2, rtol=1e-12, atol=1e-14)
            hit_bound |= bool(np.any(c1 == 0) or np.any(c1 == c_max))
    assert hit_bound  # the bounded pass ran


def test_weak_parts_reuse_their_force_free_base():
    """A θ search passes ``base``: the same windows, and the force moved to the right-hand
    side exactly as when everything is computed afresh."""
    from cilia_core.identify import weak_interval_stats, weak_parts

    rng = np.random.default_rng(3)
    g, n, L = 160, 5, 10
    phi = np.cumsum(rng.normal(size=(g, n)) * 0.01, axis=0)
    dphi = rng.normal(size=(g, n))
    force = rng.normal(size=(g, n))
    base = weak_parts(phi, dphi, L, 5000.0)
    fresh = weak_parts(phi, dphi, L, 5000.0, force=force)
    reused = weak_parts(phi, dphi, L, 5000.0, force=force, base=base)
    for a, b in zip(fresh, reused, strict=True):
        assert np.array_equal(a, b)
    s1 = weak_interval_stats(phi, dphi, L, 5000.0, force=force)
    s2 = weak_interval_stats(phi, dphi, L, 5000.0, force=force, base=base)
    assert np.array_equal(s1.s_py, s2.s_py) and np.array_equal(s1.s_yy, s2.s_yy)
