"""Forward problem: analytic Jacobian; BDF3 (the default) and scipy's paths against Radau references."""

from __future__ import annotations

import numpy as np
import pytest

from cilia_core.forward import ChainDynamics, Control, simulate
from cilia_core.synthetic import travelling_bend_control


def test_analytic_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    n = 6
    dyn = ChainDynamics(n, 5000.0)
    dyn.set_control(rng.uniform(1e3, 1e5, n), rng.normal(scale=0.3, size=n))
    y = rng.normal(scale=0.5, size=2 * n)
    jac = dyn.jac(0.0, y)
    eps = 1e-6
    fd = np.array([(dyn.rhs(0, y + eps * e) - dyn.rhs(0, y - eps * e)) / (2 * eps) for e in np.eye(2 * n)]).T
    assert np.abs(jac - fd).max() <= 1e-6 * np.abs(jac).max()


@pytest.mark.parametrize("method", ["BDF", "LSODA"])
def test_scipy_paths_with_the_analytic_jacobian_match_a_tight_reference(method):
    """Requirement: every integrator simulate offers is within 1e-5 rad of Radau at rtol 1e-11
    when run at rtol 1e-7 (the global error of a correct solver is a few times its tolerance)."""
    n, n_int = 8, 20
    ctl = travelling_bend_control(n, n_int, c_min=2e4)
    kw = dict(damping=5000.0, phi0=np.cumsum(ctl.psi0[0]), dphi0=np.zeros(n), t_eval=np.linspace(0, 1, 101))
    ref = simulate(ctl, method="Radau", rtol=1e-11, atol=1e-13, **kw)
    res = simulate(ctl, method=method, rtol=1e-7, atol=1e-9, **kw)
    assert ref.success and res.success
    assert (res.method, res.requested, res.fallback) == (method, method, "")
    assert ref.njev > 0 and res.njev > 0  # the analytic Jacobian was used
    assert np.abs(res.phi - ref.phi).max() < 1e-5


def test_bdf3_on_a_model_the_kernel_lacks_runs_radau_and_says_so():
    """No silent substitution: an effect the kernel does not carry (a subclass of a compiled
    one may change the force) makes BDF3 fall back to Radau, recorded in method, requested,
    fallback and message; fallback="none" refuses instead. (Memory's own case:
    tests/test_memory_kernel.py.)"""
    from cilia_core.effects import QuadraticDamping
    from cilia_core.errors import CiliaInputError

    class OwnDamping(QuadraticDamping):
        pass

    n = 4
    ctl = travelling_bend_control(n, 4, c_min=2e4)
    extras = [OwnDamping().bind({"b2": 100.0})]
    kw = dict(damping=5000.0, phi0=np.cumsum(ctl.psi0[0]), dphi0=np.zeros(n), t_eval=np.linspace(0, 1, 21),
              extras=extras)
    res = simulate(ctl, **kw)
    ref = simulate(ctl, method="Radau", **kw)
    assert res.success and (res.method, res.requested) == ("Radau", "BDF3")
    assert "not compiled" in res.fallback and res.message == res.fallback
    assert np.array_equal(res.phi, ref.phi)  # exactly the Radau run, nothing else
    with pytest.raises(CiliaInputError, match="BDF3 cannot run"):
        simulate(ctl, fallback="none", **kw)
    with pytest.raises(CiliaInputError, match="unknown method"):
        simulate(ctl, method="Rodas3", **kw)  # removed: it is refused, not replaced


def test_energy_balance_without_drive():
    """With c = 0 only damping acts: kinetic energy must fall."""
    from cilia_core.chain import kinetic_energy

    n = 4
    ctl = Control(c=np.zeros((1, n)), psi0=np.zeros((1, n)))
    res = simulate(ctl, damping=50.0, phi0=np.zeros(n), dphi0=np.full(n, 2.0), t_eval=np.linspace(0, 0.5, 50))
    e = kinetic_energy(res.phi, res.dphi)
    assert np.all(np.diff(e) < 1e-9)


def test_bad_initial_state():
    from cilia_core.errors import CiliaInputError

    ctl = Control(c=np.ones((2, 3)), psi0=np.zeros((2, 3)))
    with pytest.raises(CiliaInputError):
        simulate(ctl, damping=1.0, phi0=np.zeros(2), dphi0=np.zeros(3))


def test_rate_tolerance_is_checked_and_keeps_the_angles(bend_problem):
    """A looser tolerance on φ̇ alone (the diagnosis scores only φ) keeps φ near the tight
    reference, and a tolerance that is not > 0 is refused by name."""
    from cilia_core.errors import CiliaInputError

    ctl, kw, ref = bend_problem
    base = simulate(ctl, **{**kw, "rtol": 1e-4, "atol": 1e-6})
    loose = simulate(ctl, **{**kw, "rtol": 1e-4, "atol": 1e-6, "atol_rate": 1e-3})
    assert base.success and loose.success
    assert loose.n_steps < base.n_steps
    assert np.abs(loose.phi - ref.phi).max() < 5e-4
    with pytest.raises(CiliaInputError, match="atol_rate"):
        simulate(ctl, **{**kw, "atol_rate": 0.0})


def test_compiled_kernel_matches_python_path():
    """The compiled bdf3_base against the same driver in plain Python (its py_func)."""
    from cilia_core._kernels import HAVE_NUMBA

    if not HAVE_NUMBA:
        pytest.skip("numba not installed: only the Python path exists")
    n, n_int = 6, 8
    ctl = travelling_bend_control(n, n_int, c_min=3e4)
    t = np.linspace(0, 1, 57)
    kw = dict(damping=5000.0, phi0=np.cumsum(ctl.psi0[0]), dphi0=np.zeros(n), t_eval=t, rtol=1e-5, atol=1e-7,
              method="BDF3")
    a = simulate(ctl, **kw)
    b = simulate(ctl, use_kernel=False, **kw)
    assert a.method == b.method == "BDF3" and a.fallback == b.fallback == ""
    # the same driver, so every counter and the state agree to rounding
    assert a.success and b.success
    assert (a.n_steps, a.nfev, a.nlu, a.njev) == (b.n_steps, b.nfev, b.nlu, b.njev)
    assert np.abs(a.phi - b.phi).max() < 1e-12
    assert np.abs(a.final_state - b.final_state).max() < 1e-12


# ---------------------------------------------------------------- BDF3, the default verification


@pytest.fixture(scope="module")
def bend_problem():
    """An 8-rod, 20-interval travelling bend and its Radau reference at rtol 1e-10."""
    n, n_int = 8, 20
    ctl = travelling_bend_control(n, n_int, c_min=2e4)
    t = np.linspace(0, 1, 101)
    kw = dict(damping=5000.0, phi0=np.cumsum(ctl.psi0[0]), dphi0=np.zeros(n), t_eval=t)
    ref = simulate(ctl, method="Radau", rtol=1e-10, atol=1e-12, **kw)
    assert ref.success
    return ctl, kw, ref


@pytest.mark.parametrize("atol_rate", [1e-6, 1e-3])
def test_bdf3_kernel_matches_scipy_bdf_step_for_step(monkeypatch, atol_rate):
    """The kernel with scipy's NDF coefficients is scipy's BDF capped at order 3, with a
    separate absolute tolerance on the rates too (scipy's vector atol)."""
    from scipy.integrate import solve_ivp
    from scipy.integrate._ivp import bdf

    from cilia_core._kernels import N_EXTRA, NDF_KAPPA, bdf3_base

    monkeypatch.setattr(bdf, "MAX_ORDER", 3)

    class BDFOrder3(bdf.BDF):
        # scipy's __init__ sizes its coefficient arrays from MAX_ORDER against a fixed
        # 6-entry kappa, so it must see 5 there; the steps then read MAX_ORDER = 3
        def __init__(self, *args, **kwargs):
            bdf.MAX_ORDER = 5
            try:
                super().__init__(*args, **kwargs)
            finally:
                bdf.MAX_ORDER = 3

    n, n_int = 10, 10
    ctl = travelling_bend_control(n, n_int, c_min=2e4)
    dyn = ChainDynamics(n, 5000.0)
    y = np.concatenate([np.cumsum(ctl.psi0[0]), np.zeros(n)])
    total_steps = 0
    for k in range(4):
        dyn.set_control(ctl.c[k], ctl.psi0[k])
        a, b = k / n_int, (k + 1) / n_int
        te = np.linspace(a, b, 9)[1:]
        tol = np.r_[np.full(n, 1e-6), np.full(n, atol_rate)]
        sol = solve_ivp(dyn.rhs, (a, b), y, method=BDFOrder3, jac=dyn.jac, rtol=1e-4, atol=tol,
                        dense_output=True)
        y_end, vals, st = bdf3_base(y, a, b, te, 1e-4, tol, dyn.m, dyn._adiag, dyn.c, dyn.psi0, dyn.b,
                                    NDF_KAPPA, np.zeros(N_EXTRA), np.zeros((0, n)), np.zeros((0, n)))
        assert sol.success and st[4] == 0
        assert st[2] == sol.t.size - 1  # steps
        assert (st[0], st[1], st[3]) == (sol.nfev, sol.njev, sol.nlu)
        assert np.abs(y_end - sol.y[:, -1]).max() < 1e-10
        assert np.abs(vals - sol.sol(te).T).max() < 1e-10
        total_steps += st[2]
        y = y_end
    assert total_steps > 100  # the comparison covered real step-size and order changes


def test_bdf3_matches_tight_reference(bend_problem):
    """Pure BDF (the default) over a whole 20-interval control against Radau at rtol 1e-10."""
    ctl, kw, ref = bend_problem
    res = simulate(ctl, **kw)  # default method and tolerances (rtol 1e-5, atol 1e-7)
    assert res.success
    assert np.abs(res.phi - ref.phi).max() < 1e-4
    n = ref.phi.shape[1]
    assert np.abs(res.final_state[:n] - ref.final_state[:n]).max() < 1e-4  # angles at t = 1
    # modified Newton: about two right-hand sides per step and an LU every few steps
    assert res.nfev < 2.5 * res.n_steps
    assert res.nlu < 0.4 * res.n_steps
    assert res.njev < 0.05 * res.n_steps
    # the fit's tolerances (rtol 1e-4, atol 1e-6): the global error is 1.6e-4 rad here,
    # far below the fit's misfit (K ~ 2.5e-4 rad², ~0.016 rad)
    fit_tol = simulate(ctl, rtol=1e-4, atol=1e-6, **kw)
    assert np.abs(fit_tol.phi - ref.phi).max() < 3e-4


def test_bdf3_error_falls_as_a_third_order_method(bend_problem):
    ctl, kw, ref = bend_problem
    n = ref.phi.shape[1]
    errs, steps = [], []
    for tol in (1e-5, 1e-6, 1e-7, 1e-8):
        res = simulate(ctl, rtol=tol, atol=tol * 1e-2, **kw)
        errs.append(np.abs(res.phi - ref.phi).max())  # worst over the cycle
        steps.append(res.n_steps)
    assert all(np.diff(np.log(errs)) < 0)
    # global error against steps: ~ steps^-3 for order 3 (measured 3.0); order 2 gives ~2
    order = np.log(errs[0] / errs[-1]) / np.log(steps[-1] / steps[0])
    assert 2.5 < order < 3.8
    # NDF coefficients are also accepted, and take fewer steps at the same tolerance
    from cilia_core._kernels import NDF_KAPPA

    ndf = simulate(ctl, rtol=1e-6, atol=1e-8, kappa=NDF_KAPPA, **kw)
    bdf_ = simulate(ctl, rtol=1e-6, atol=1e-8, **kw)
    assert ndf.n_steps < bdf_.n_steps
    assert np.abs(ndf.final_state[:n] - ref.final_state[:n]).max() < 1e-5


def test_bdf3_rejects_bad_kappa():
    from cilia_core.errors import CiliaInputError

    ctl = Control(c=np.ones((2, 3)), psi0=np.zeros((2, 3)))
    with pytest.raises(CiliaInputError):
        simulate(ctl, damping=1.0, phi0=np.zeros(3), dphi0=np.zeros(3), kappa=np.zeros(6))


def test_bdf3_hands_a_stiff_oscillation_to_radau():
    """A nearly undamped 1e11 stiffness: BDF3 (not A-stable) would creep; Radau redoes it."""
    n = 3
    base = travelling_bend_control(n, 4, c_min=2e4)
    ctl = Control(c=np.full_like(base.c, 1e11), psi0=base.psi0)
    kw = dict(damping=5000.0, phi0=np.zeros(n), dphi0=np.zeros(n), t_span=(0.0, 0.002),
              t_eval=np.linspace(0.0, 0.002, 11), rtol=1e-4, atol=1e-6)
    bdf = simulate(ctl, **kw)
    radau = simulate(ctl, method="Radau", **kw)
    assert bdf.success and (bdf.method, bdf.requested) == ("BDF3+Radau", "BDF3")
    assert "handed 1 of 1 intervals to Radau" in bdf.message and bdf.message == bdf.fallback
    assert np.array_equal(bdf.phi, radau.phi)
    assert 0 < bdf.n_steps - radau.n_steps <= 1000  # what BDF3 spent before handing over
    strict = simulate(ctl, fallback="none", **kw)
    assert not strict.success and "step budget" in strict.message


@pytest.mark.parametrize("n", [2, 3, 20, 200])
@pytest.mark.parametrize("with_extras", [False, True])
def test_chain_path_matches_dense_kernels(n, with_extras):
    """The O(N) right-hand side and stage solve of the chain's lever matrix (issue 15) give the
    dense kernels' values to rounding, with and without compiled extra effects."""
    from cilia_core import _kernels as K

    dyn = ChainDynamics(n, 5000.0)
    g = np.empty(n)
    assert K._lever_diagonal(dyn.m, g)
    assert not K._lever_diagonal(dyn.m + np.eye(n) * 0.25, np.empty(n))  # another m: dense path
    rng = np.random.default_rng(n + 7 * with_extras)
    ex = np.array([1.0, 2.0, 3.0, 0.5, 1.0, 0.2, 0.4, 0.05, 1.5]) if with_extras else np.zeros(K.N_EXTRA)
    for _ in range(5):
        y = np.concatenate([np.cumsum(rng.uniform(-0.6, 0.6, n)) + rng.uniform(-3, 3),
                            rng.standard_normal(n) * 10 ** rng.uniform(-2, 2)])
        c, psi0 = rng.uniform(1.0, 1e7, n), rng.uniform(-0.5, 0.5, n)
        dense, chain = np.empty(2 * n), np.empty(2 * n)
        K._rhs_into(y, dyn.m, dyn._adiag, c, psi0, 5000.0, ex, dense, np.empty((n, n)), np.empty((n, n)),
                    np.zeros((n, n)), np.empty(n), np.empty(n), np.empty(n))
        K._rhs_chain_into(y, g, dyn._adiag, c, psi0, 5000.0, ex, chain, np.empty((6, n)))
        assert np.abs(chain - dense).max() <= 1e-11 * np.abs(dense).max()
        # the Newton stage solve at this state's Jacobian
        am, dm = K._force_jac(y, dense[n:], dyn.m, dyn._adiag, c, psi0, 5000.0, ex)
        jc, js, jw = np.empty(n), np.empty(n), np.empty(n)
        K._trig_into(y, jc, js, jw)
        lu, piv = np.empty((n, n)), np.empty(n, np.int64)
        K._stage_matrix_into(am, dm, 300.0, lu)
        K._lu_inplace(lu, piv)
        r = rng.standard_normal(2 * n)
        a, b = np.empty(2 * n), np.empty(2 * n)
        K._stage_solve_into(lu, piv, am, dm, 300.0, r, a, np.empty(n))
        K._stage_solve_chain_into(lu, piv, dyn._adiag, g, jc, js, jw, 5000.0, not with_extras, dm, 300.0, r,
                                  b, np.empty(n), np.empty(n))
        assert np.abs(b - a).max() <= 1e-11 * np.abs(a).max()


def test_shape_kept_control_beats_as_before_with_the_effect_acting():
    """bench_power's shape-kept truth: the same beat with drag, the motor paying for it."""
    from cilia_core.effects import make_effect
    from cilia_core.laws import travelling_wave_control
    from cilia_core.synthetic import generate_beat, shape_kept_control

    ctl = travelling_wave_control(3)
    drag = [make_effect("fluid_drag").bind({"xi_t": 50.0, "xi_n": 100.0}, n_rods=3)]
    before = generate_beat(ctl, frames_per_beat=20).phi_clean
    kept = generate_beat(shape_kept_control(ctl, drag, n_harmonics=24), extras=drag,
                         frames_per_beat=20).phi_clean
    near = generate_beat(shape_kept_control(ctl, drag), extras=drag, frames_per_beat=20).phi_clean
    changed = generate_beat(ctl, extras=drag, frames_per_beat=20).phi_clean
    assert np.max(np.abs(kept - before)) < 1e-4
    miss, moved = np.max(np.abs(near - before)), np.max(np.abs(changed - before))
    assert moved > 0.05  # the drag alone does change the beat
    assert 1e-4 < miss < 0.5 * moved  # within the class (M = 2): nearer, not the same


def test_bdf3_runs_a_smooth_law_with_varying_stiffness_as_a_tight_reference_does():
    """c_i(t) with harmonics of its own (the kernel sets c(t) and ψ⁰ = d/c at every
    evaluation) against SciPy's Radau at rtol 1e-10 through at(t): the same motion, and
    it differs from the same law with c held at its mean."""
    from cilia_core.laws import SmoothControl

    n = 6
    stiff = np.full(n, 2000.0)
    psi0 = np.zeros((5, n))
    psi0[0], psi0[1], psi0[2], psi0[3] = 0.1, 0.5, 0.3 * np.linspace(-1, 1, n), 0.1
    k = np.arange(n)
    ctl = SmoothControl.build(stiff, psi0 * stiff, c_coef=np.vstack([800 * np.cos(k), 800 * np.sin(k)]))
    assert ctl.c_harmonics == 1 and np.ptp(ctl.c[:, 0]) > 1000  # the samples vary too
    phi0 = np.cumsum(ctl.psi0_at(0.0)[0])
    te = np.linspace(0, 1, 41)
    kw = dict(damping=5000.0, phi0=phi0, dphi0=np.zeros(n), t_span=(0, 1), t_eval=te)
    fast = simulate(ctl, method="BDF3", rtol=1e-8, atol=1e-10, **kw)
    ref = simulate(ctl, method="Radau", rtol=1e-10, atol=1e-12, **kw)
    assert fast.method == "BDF3" and fast.success and ref.success
    assert np.abs(fast.phi - ref.phi).max() < 1e-6  # measured 1.4e-7, with 4.3 rad of motion
    mean_c = simulate(SmoothControl.build(stiff, psi0 * stiff), method="BDF3", rtol=1e-8,
                      atol=1e-10, **kw)
    assert np.abs(mean_c.phi - ref.phi).max() > 0.05
