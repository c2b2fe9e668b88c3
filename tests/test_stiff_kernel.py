"""Cubic stiffness in the compiled BDF3 kernel at large |k3|·ψ²: stiff motions it finishes, runaways it stops.

The θ search of ``cubic_stiffness`` tries coefficients whose force dwarfs the control's
(issue 10). Stiffening (k3 > 0) stays in BDF3 and is checked against scipy's Radau at
rtol 1e-10. Softening (k3 < 0) past the barrier ψ² = c/|k3| blows up in finite time: the
tight Radau reference itself bends a hinge through two full turns before the interval
ends, and BDF3 fails that run at once instead of handing it to Radau.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cilia_core import _kernels
from cilia_core.chain import to_relative
from cilia_core.effects import make_effect
from cilia_core.forward import ChainDynamics, Control, simulate

needs_numba = pytest.mark.skipif(not _kernels.HAVE_NUMBA, reason="numba not installed")

N, C, B = 3, 2e4, 5000.0
SPAN = (0.0, 0.25)  # a quarter cycle: one segment of trajectory.fold_residual
PHI0 = np.cumsum([0.6, 0.1, 0.1])  # hinge 1 beyond the barrier sqrt(c/|k3|) = 0.45 of k3 = −1e5


def _case(k3: float) -> tuple[Control, dict]:
    ctl = Control(c=np.full((1, N), C), psi0=np.zeros((1, N)))
    kw = dict(damping=B, phi0=PHI0, dphi0=np.zeros(N), t_span=SPAN, t_eval=np.linspace(*SPAN, 26),
              extras=[make_effect("cubic_stiffness").bind({"k3": k3})])
    return ctl, kw


def _radau_reference(ctl: Control, kw: dict):
    """Radau at rtol 1e-10 on the Python right-hand side, stopped where a hinge passes ±PSI_RUNAWAY."""
    dyn = ChainDynamics(N, B, kw["extras"])
    dyn.set_control(ctl.c[0], ctl.psi0[0])

    def runaway(t, y):
        return _kernels.PSI_RUNAWAY - np.abs(to_relative(y[:N])).max()

    runaway.terminal = True
    return solve_ivp(dyn.rhs, SPAN, np.concatenate([PHI0, np.zeros(N)]), method="Radau", jac=dyn.jac,
                     rtol=1e-10, atol=1e-12, events=runaway, dense_output=True)


@needs_numba
@pytest.mark.parametrize("k3", [3e6, 3e7])
def test_stiffening_cubic_stays_in_bdf3_and_matches_a_tight_radau_reference(k3):
    """k3·ψ² (hinge 1) 54 and 540 times c: a stiff, partly oscillatory chain BDF3 finishes itself,
    within 1e-4 rad of Radau at rtol 1e-10 (default tolerances; measured 0.9e-5 and 2.6e-5)."""
    ctl, kw = _case(k3)
    res = simulate(ctl, **kw)
    ref = _radau_reference(ctl, kw)
    assert ref.status == 0  # no runaway: the reference reaches the interval's end
    assert res.success and (res.method, res.fallback) == ("BDF3", "")
    assert np.abs(res.phi - ref.sol(kw["t_eval"]).T[:, :N]).max() < 1e-4


@needs_numba
def test_softening_cubic_past_its_barrier_fails_at_once_without_radau():
    ctl, kw = _case(-1e5)
    ref = _radau_reference(ctl, kw)
    # the tight reference runs away inside the interval: there is no motion to its end
    assert ref.status == 1 and SPAN[0] < ref.t_events[0][0] < SPAN[1]
    for fallback in ("Radau", "none"):
        res = simulate(ctl, fallback=fallback, **kw)
        assert not res.success and res.method == "BDF3" and res.fallback == ""
        assert "the motion ran away (hinge 1" in res.message
        assert res.n_steps < _kernels.BDF_BUDGET_MIN_STEPS  # stopped well before the step budget
    # the plain-Python driver stops at the same step
    py = simulate(ctl, use_kernel=False, **kw)
    assert not py.success and py.message == res.message and py.n_steps == res.n_steps
    # into the blow-up (hinge 1 at 2.8 rad) BDF3 at rtol 1e-7 follows the reference
    # (measured 4.6e-5 rad: the runaway amplifies every error; 1.6e-3 at rtol 1e-5)
    t_stop = 0.95 * ref.t_events[0][0]
    t = np.linspace(SPAN[0], t_stop, 9)
    early = simulate(ctl, **dict(kw, t_span=(SPAN[0], t_stop), t_eval=t, rtol=1e-7, atol=1e-9))
    assert early.success and early.method == "BDF3"
    assert np.abs(to_relative(early.phi[-1])).max() > 2.5
    assert np.abs(early.phi - ref.sol(t).T[:, :N]).max() < 1e-4


def test_ran_away_reads_hinge_angles_not_absolute_ones():
    """A curled chain whose tip angle φ_3 is past two turns, every hinge bent 5 rad: no runaway."""
    y = np.concatenate([np.cumsum([5.0, 5.0, 5.0]), np.zeros(N)])
    assert y[N - 1] > _kernels.PSI_RUNAWAY and not _kernels._ran_away(y, N)
    y[1] += 8.0  # hinge 2 bent 13 rad, past ±4π (hinge 3 now −3 rad)
    assert _kernels._ran_away(y, N)
    y[1] = np.nan
    assert _kernels._ran_away(y, N)
