"""Viscoelastic memory in the compiled BDF3 kernel: the state (φ, φ̇, z) integrated together.

Independent truths: scipy's Radau at rtol 1e-10 on the Python right-hand side
(``ChainDynamics._rhs_aux``), the Python analytic Jacobian (itself checked against finite
differences in test_effects.py), and a dense solve of the BDF iteration matrix.
"""

from __future__ import annotations

import numpy as np
import pytest

from cilia_core import _kernels
from cilia_core.effects import ViscoelasticMemory, make_effect
from cilia_core.forward import ChainDynamics, compiled_extras, simulate, simulate_periodic
from cilia_core.synthetic import travelling_bend_control

needs_numba = pytest.mark.skipif(not _kernels.HAVE_NUMBA, reason="numba not installed")


def _memory(n: int, k_m: float, tau: float = 0.05):
    return ViscoelasticMemory(tau).bind({"k_m": k_m}, n_rods=n)


@pytest.mark.parametrize("n", [3, 20])
@pytest.mark.parametrize("k_m", [0.0, 3e3, 3e4])
def test_compiled_memory_matches_a_tight_radau_reference(n, k_m):
    """BDF3 at rtol 1e-6 within 2e-5 rad (and 2e-5 in z) of Radau at rtol 1e-10, over a
    stretch of a paper-law cycle with three control switches and a z far from rest."""
    ctl = travelling_bend_control(n, 10)
    span = (0.1, 0.35)
    kw = dict(damping=5000.0, phi0=np.cumsum(ctl.psi0[0]), dphi0=np.zeros(n), t_span=span,
              t_eval=np.linspace(*span, 26), aux0=np.linspace(-0.05, 0.05, n),
              extras=[_memory(n, k_m)])
    fast = simulate(ctl, method="BDF3", rtol=1e-6, atol=1e-8, **kw)
    ref = simulate(ctl, method="Radau", rtol=1e-10, atol=1e-12, **kw)
    assert fast.success and ref.success
    assert (fast.method, fast.requested, fast.fallback) == ("BDF3", "BDF3", "")
    assert fast.aux.shape == (26, n)
    assert np.abs(fast.phi - ref.phi).max() < 2e-5
    assert np.abs(fast.dphi - ref.dphi).max() < 2e-5 * max(1.0, np.abs(ref.dphi).max())
    assert np.abs(fast.aux - ref.aux).max() < 2e-5
    assert np.abs(fast.final_state - ref.final_state).max() < 2e-5 * max(1.0, np.abs(ref.final_state).max())
    if k_m:  # the memory force is really there: without it the motion differs by far more
        bare = simulate(ctl, method="BDF3", rtol=1e-6, atol=1e-8, **dict(kw, extras=[], aux0=None))
        assert np.abs(bare.phi - ref.phi).max() > 1e-3


@needs_numba
def test_compiled_jacobian_with_memory_matches_the_python_one():
    """_kernels._jac on (φ, φ̇, z), with memory beside compiled instantaneous effects,
    against ChainDynamics' analytic Jacobian of the same model."""
    n = 5
    rng = np.random.default_rng(3)
    extras = [_memory(n, 700.0, tau=0.08), make_effect("quadratic_damping").bind({"b2": 30.0}),
              make_effect("fluid_drag").bind({"xi_t": 3.0, "xi_n": 6.0})]
    dyn = ChainDynamics(n, 100.0, extras)
    c, psi0 = rng.uniform(1e3, 1e4, n), rng.normal(0, 0.2, n)
    dyn.set_control(c, psi0)
    y = rng.normal(0, 0.5, 3 * n)
    ex = compiled_extras(extras, n_rods=n)
    assert ex is not None and ex[_kernels.MEM_KM] == 700.0 and ex[_kernels.MEM_TAU] == 0.08
    f = _kernels._rhs(y, dyn.m, dyn._adiag, c, psi0, dyn.b, ex)
    np.testing.assert_allclose(f, dyn.rhs(0.0, y), rtol=1e-10, atol=1e-10 * np.abs(f).max())
    jac = _kernels._jac(y, dyn.m, dyn._adiag, c, psi0, dyn.b, ex)
    ref = dyn.jac(0.0, y)
    # the compiled extras' derivatives are forward differences: 1e-5 of the largest entry
    np.testing.assert_allclose(jac, ref, rtol=1e-4, atol=1e-5 * np.abs(ref).max())
    assert np.abs(jac[n : 2 * n, 2 * n :]).max() > 1.0  # the z columns are not empty


@needs_numba
@pytest.mark.parametrize("k_m", [0.0, 2e3])
def test_stage_solve_with_memory_is_the_dense_solve(k_m):
    """The BDF iteration (sI − J)K = r, solved by eliminating φ̇ and z down to N×N, equals
    numpy's solve of the whole 3N×3N system."""
    n, s, tau = 6, 350.0, 0.05
    rng = np.random.default_rng(7)
    dyn = ChainDynamics(n, 5000.0)
    c, psi0 = rng.uniform(1e3, 1e5, n), rng.normal(0, 0.2, n)
    ex = np.zeros(_kernels.N_EXTRA)
    ex[_kernels.MEM_KM], ex[_kernels.MEM_TAU] = k_m, tau
    y = rng.normal(0, 0.5, 3 * n)
    acc = _kernels._rhs(y, dyn.m, dyn._adiag, c, psi0, dyn.b, ex)[n : 2 * n]
    a, d = _kernels._force_jac(y, acc, dyn.m, dyn._adiag, c, psi0, dyn.b, ex)
    mu = 1.0 / (s + 1.0 / tau)
    lu, piv = np.empty((n, n)), np.empty(n, np.int64)
    _kernels._stage_matrix_into(a, d, s, lu, k_m * mu)
    _kernels._lu_inplace(lu, piv)
    r = rng.normal(size=3 * n)
    out, work = np.empty(3 * n), np.empty(n)
    _kernels._stage_solve_into(lu, piv, a, d, s, r, out, work, k_m * mu, mu)
    jac = _kernels._jac(y, dyn.m, dyn._adiag, c, psi0, dyn.b, ex)
    dense = np.linalg.solve(s * np.eye(3 * n) - jac, r)
    np.testing.assert_allclose(out, dense, rtol=1e-9, atol=1e-12 * np.abs(dense).max())


@needs_numba
def test_compiled_memory_matches_its_python_driver():
    """bdf3_base with memory against the same driver in plain Python (py_func): every
    counter and the state agree, so the compiled run is the algorithm written."""
    n = 6
    ctl = travelling_bend_control(n, 8, c_min=3e4)
    kw = dict(damping=5000.0, phi0=np.cumsum(ctl.psi0[0]), dphi0=np.zeros(n), t_eval=np.linspace(0, 1, 41),
              extras=[_memory(n, 5e3)], aux0=np.full(n, 0.02), method="BDF3")
    a = simulate(ctl, **kw)
    b = simulate(ctl, use_kernel=False, **kw)
    assert a.success and b.success and a.method == b.method == "BDF3"
    assert (a.n_steps, a.nfev, a.nlu, a.njev) == (b.n_steps, b.nfev, b.nlu, b.njev)
    assert np.abs(a.phi - b.phi).max() < 1e-12 and np.abs(a.aux - b.aux).max() < 1e-12


def test_periodic_motion_with_memory_under_bdf3_matches_radau():
    """simulate_periodic carries z from cycle to cycle (as calibrate's null motion does):
    the compiled periodic cycle and its z equal Radau's."""
    n = 4
    ctl = travelling_bend_control(n, 10, c_min=2e4)
    kw = dict(damping=5000.0, phi0=np.cumsum(ctl.psi0[0]), extras=[_memory(n, 1e4)], tol=1e-6,
              rtol=1e-7, atol=1e-9, n_eval=50)
    fast, cyc_fast = simulate_periodic(ctl, method="BDF3", **kw)
    ref, cyc_ref = simulate_periodic(ctl, method="Radau", **kw)
    assert fast.requested == "BDF3" and fast.method in ("BDF3", "BDF3+Radau")
    assert fast.aux.shape == (50, n) and np.abs(ref.aux).max() > 1e-2
    assert np.abs(fast.phi - ref.phi).max() < 2e-5
    assert np.abs(fast.aux - ref.aux).max() < 2e-5
    assert abs(cyc_fast - cyc_ref) <= 2


def test_memory_the_kernel_does_not_carry_runs_radau_and_says_so():
    """A subclass of the memory effect (it may change the force), or two memory effects, are
    not compiled: BDF3 falls back to Radau and records it; fallback="none" refuses."""
    from cilia_core.errors import CiliaInputError

    class SlowMemory(ViscoelasticMemory):
        pass

    n = 4
    ctl = travelling_bend_control(n, 4, c_min=2e4)
    kw = dict(damping=5000.0, phi0=np.cumsum(ctl.psi0[0]), dphi0=np.zeros(n), t_eval=np.linspace(0, 1, 21))
    for extras in ([SlowMemory().bind({"k_m": 1e4}, n_rods=n)], [_memory(n, 1e4), _memory(n, 2e3, tau=0.1)]):
        res = simulate(ctl, extras=extras, **kw)
        ref = simulate(ctl, extras=extras, method="Radau", **kw)
        assert res.success and (res.method, res.requested) == ("Radau", "BDF3")
        assert "memory" in res.fallback and res.message == res.fallback
        assert np.array_equal(res.phi, ref.phi)  # exactly the Radau run
        with pytest.raises(CiliaInputError, match="BDF3 cannot run"):
            simulate(ctl, extras=extras, fallback="none", **kw)
