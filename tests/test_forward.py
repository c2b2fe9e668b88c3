"""Forward problem: analytic Jacobian, Rodas3 against a tight-tolerance reference."""

from __future__ import annotations

import numpy as np
import pytest

from cilia_core.forward import ChainDynamics, Control, rodas3, simulate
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


def test_rodas3_is_third_order():
    def rhs(t, y):
        return np.array([-1000.0 * (y[0] - np.cos(y[1])), -y[1]])

    def jac(t, y):
        return np.array([[-1000.0, -1000.0 * np.sin(y[1])], [0.0, -1.0]])

    from scipy.integrate import solve_ivp

    ref = solve_ivp(rhs, (0, 1), [1.0, 1.0], method="Radau", rtol=1e-13, atol=1e-14, jac=jac).y[:, -1]
    steps, errs = [], []
    for tol in (1e-5, 1e-7):
        y, _, st = rodas3(rhs, jac, np.array([1.0, 1.0]), 0.0, 1.0, t_eval=np.array([]), rtol=tol, atol=tol)
        steps.append(st["n_steps"])
        errs.append(np.abs(y - ref).max())
    order = np.log(errs[0] / errs[1]) / np.log(steps[1] / steps[0])
    assert order > 2.3  # adaptive steps blur it; a 2nd-order method measures about 2


def test_simulate_matches_tight_reference():
    n, n_int = 8, 20
    ctl = travelling_bend_control(n, n_int, c_min=2e4)
    t = np.linspace(0, 1, 101)
    phi0 = np.cumsum(ctl.psi0[0])
    ref = simulate(ctl, damping=5000.0, phi0=phi0, dphi0=np.zeros(n), t_eval=t, method="Radau",
                   rtol=1e-11, atol=1e-13)
    fast = simulate(ctl, damping=5000.0, phi0=phi0, dphi0=np.zeros(n), t_eval=t, rtol=1e-4, atol=1e-6)
    assert fast.success and ref.success
    assert np.abs(fast.phi - ref.phi).max() < 1e-4
    tight = simulate(ctl, damping=5000.0, phi0=phi0, dphi0=np.zeros(n), t_eval=t, rtol=1e-7, atol=1e-9)
    assert np.abs(tight.phi - ref.phi).max() < 1e-6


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


def test_compiled_kernel_matches_python_path():
    from cilia_core._kernels import HAVE_NUMBA

    if not HAVE_NUMBA:
        pytest.skip("numba not installed: only the Python path exists")
    n, n_int = 6, 8
    ctl = travelling_bend_control(n, n_int, c_min=3e4)
    t = np.linspace(0, 1, 57)
    kw = dict(damping=5000.0, phi0=np.cumsum(ctl.psi0[0]), dphi0=np.zeros(n), t_eval=t, rtol=1e-5, atol=1e-7)
    a = simulate(ctl, **kw)
    b = simulate(ctl, use_kernel=False, **kw)
    assert a.n_steps == b.n_steps
    assert np.abs(a.phi - b.phi).max() < 1e-9
