"""The stages of fit alone, swapped into fit, rebuilt by hand, and the refit cache."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest

from cilia_core import (
    CiliaInputError,
    ForwardVerifier,
    FreeLaw,
    Identification,
    InverseForces,
    SmoothBeat,
    SmoothControl,
    SmoothLaw,
    SplineSmoother,
    StageCache,
    StrongForm,
    WeakForm,
    beat_error,
    fit,
    forces_on_grid,
    identify_free,
    inverse_dynamics,
    make_trace,
    prepare_trace,
    smooth_periodic,
    to_relative,
)
from cilia_core.smoothing import fold_phase


def _json(res) -> dict:
    out = res.to_json()
    out.pop("timings_s")
    return out


@pytest.fixture(scope="module")
def trace(truth_beat):
    return truth_beat.trace


def test_smoother_alone_is_the_periodic_spline(trace):
    phase = fold_phase(trace.time, trace.period)
    for lam in (None, 1e-7):
        sb = SplineSmoother(lam=lam).smooth(phase, trace.phi)
        ref = smooth_periodic(phase, trace.phi, lam=lam)
        assert isinstance(sb, SmoothBeat) and sb.auto == (lam is None)
        np.testing.assert_array_equal(sb.coef, ref.coef)
    few = SplineSmoother(max_knots=12).smooth(phase, trace.phi)
    assert few.n_knots == 12


def test_forces_alone_are_the_inverse_dynamics(trace):
    sb = SplineSmoother().smooth(fold_phase(trace.time, trace.period), trace.phi)
    t = WeakForm().grid(10)
    f = forces_on_grid(sb, t)
    assert isinstance(f, InverseForces) and f.q_rel.shape == (t.size, trace.n_rods)
    q, q_rel = inverse_dynamics(sb(t, 0), sb(t, 1), sb(t, 2))
    np.testing.assert_array_equal(f.q, q)
    np.testing.assert_array_equal(f.q_rel, q_rel)
    np.testing.assert_array_equal(f.psi, to_relative(f.phi))
    np.testing.assert_array_equal(f.positional_target(5000.0), q_rel + 5000.0 * to_relative(sb(t, 1)))
    with pytest.raises(dataclasses.FrozenInstanceError):
        f.q = q  # type: ignore[misc]


def test_grids_of_the_functionals():
    assert WeakForm().grid(50).size == 50 * 16
    assert StrongForm().grid(50).size == 50 * 8
    assert WeakForm(samples_per_interval=20).grid(10).size == 10 * 40  # at least 400 samples


@pytest.fixture(scope="module")
def forces(trace):
    sb = SplineSmoother().smooth(fold_phase(trace.time, trace.period), trace.phi)
    return sb, forces_on_grid(sb, StrongForm().grid(10))


def test_free_law_alone_is_the_exact_identification(truth_beat, forces):
    _, f = forces
    ident = FreeLaw(n_intervals=10).identify(f, damping=5000.0, functional=StrongForm())
    ref = identify_free(f.psi, f.q_rel + 5000.0 * f.dpsi, 10)
    assert isinstance(ident, Identification) and ident.ok and ident.law == "free"
    np.testing.assert_array_equal(ident.c, ref.c)
    np.testing.assert_array_equal(ident.psi0, ref.psi0)
    assert ident.n_params == 2 * 10 * truth_beat.trace.n_rods
    m = f.t.size // 10
    model = -np.repeat(ref.c, m, 0) * (f.psi - np.repeat(ref.psi0, m, 0)) - 5000.0 * f.dpsi
    np.testing.assert_allclose(ident.q_model, model, rtol=0, atol=1e-9 * np.abs(model).max())
    with pytest.raises(CiliaInputError, match="n_intervals"):
        FreeLaw().identify(f, damping=5000.0)


def test_smooth_law_alone_has_status_and_control(forces):
    _, f = forces
    ident = SmoothLaw(n_intervals=10, n_harmonics=3).identify(f, damping=5000.0,
                                                             functional=StrongForm())
    assert ident.law == "smooth" and ident.ok and ident.message
    assert isinstance(ident.control, SmoothControl) and ident.control.n_harmonics == 3
    n = f.psi.shape[1]
    assert ident.n_params == n * (2 * 3 + 2)
    assert ident.cost.shape == (n,) and ident.total_cost == pytest.approx(float(ident.cost.sum()))
    assert ident.c.shape == (10, n) and ident.q_model.shape == f.q_rel.shape


def test_free_law_with_effects_alone_reports_the_coefficients(forces):
    _, f = forces
    ident = FreeLaw(n_intervals=10).identify(f, damping=5000.0, effects=("fluid_drag",),
                                             functional=StrongForm())
    assert set(ident.effects) == {"fluid_drag"} and ident.theta.size == len(ident.labels) > 0
    assert ident.coefficients() == ident.effects and len(ident.extras) == 1
    assert ident.n_params == 2 * 10 * f.psi.shape[1] + ident.theta.size


def test_verifier_alone_reproduces_the_true_beat(truth_beat, forces):
    sb, f = forces
    truth = Identification(c=truth_beat.control.c, psi0=truth_beat.control.psi0,
                           d=truth_beat.control.c * truth_beat.control.psi0,
                           reset_interval=truth_beat.reset_interval,
                           cost=np.zeros(truth_beat.trace.n_rods),
                           bound_active=np.zeros_like(truth_beat.control.c, dtype=bool))
    fw = ForwardVerifier().verify(truth, sb, f.t, damping=truth_beat.damping)
    assert fw.success
    k = beat_error(fw, f.phi)
    assert k.shape == (truth_beat.trace.n_rods,) and np.all(k < 1e-4)
    # a model that cannot be simulated is reported, not raised
    bad = dataclasses.replace(truth, c=np.full_like(truth.c, np.nan), control=None)
    fw_bad = ForwardVerifier().verify(bad, sb, f.t, damping=truth_beat.damping)
    assert not fw_bad.success and np.all(np.isinf(beat_error(fw_bad, f.phi)))
    assert np.all(np.isnan(beat_error(None, f.phi)))


@dataclass(frozen=True)
class CoarseSmoother:
    """A swapped differentiation stage: a spline on a fixed number of knots, counting calls."""

    n_knots: int = 16
    calls: list = dataclasses.field(default_factory=list, compare=False, hash=False)

    def smooth(self, phase: np.ndarray, phi: np.ndarray) -> SmoothBeat:
        self.calls.append(phase.size)
        return smooth_periodic(phase, phi, n_knots=self.n_knots)


def test_fit_uses_a_swapped_differentiation(trace):
    diff = CoarseSmoother()
    res = fit(trace, n_intervals=10, differentiation=diff, cache=None)
    assert diff.calls == [trace.n_frames]
    assert res.smooth.n_knots == 16 and res.stages.differentiation is diff
    default = fit(trace, n_intervals=10, cache=None)
    assert default.smooth.n_knots != 16 and not np.array_equal(res.c, default.c)


def test_fit_without_verifier_and_with_a_law_object(trace):
    res = fit(trace, verifier=None, law=SmoothLaw(n_intervals=10, n_harmonics=2))
    assert res.forward is None and not res.verified and np.all(np.isnan(res.K))
    assert "verification_not_run" in [p.kind for p in res.problems]
    assert res.params["control"] == "smooth" and res.n_intervals == 10
    by_keyword = fit(trace, n_intervals=10, control="smooth", verify=False)
    assert _json(res) == _json(by_keyword)
    strict = fit(trace, n_intervals=10, verifier=ForwardVerifier(rtol=1e-6, atol=1e-8))
    assert strict.solver_stats["rtol"] == 1e-6 and strict.verified


def test_fit_rebuilt_by_hand_from_the_public_stages(trace):
    res = fit(trace, n_intervals=10, damping=4000.0, cache=None)
    prep = prepare_trace(trace, trace.n_rods)
    sb = SplineSmoother().smooth(prep.phase, prep.phi_frames)
    f = forces_on_grid(sb, WeakForm().grid(10))
    ident = FreeLaw(n_intervals=10).identify(f, damping=4000.0, functional=WeakForm())
    fw = ForwardVerifier().verify(ident, sb, f.t, damping=4000.0)
    np.testing.assert_array_equal(ident.c, res.c)
    np.testing.assert_array_equal(ident.psi0, res.psi0)
    np.testing.assert_array_equal(beat_error(fw, f.phi), res.K)
    assert res.identification.status == ident.status and res.period == prep.period


def test_refit_reuses_smoothing_and_forces_and_matches_a_cold_fit(trace):
    cache = StageCache()
    first = fit(trace, n_intervals=10, cache=cache)
    assert cache.misses["smooth"] == 1 and cache.hits["smooth"] == 0
    for kw in (dict(damping=4000.0), dict(stiffness_max=3e4), dict(control="smooth"),
               dict(effects=("fluid_drag",))):
        warm = fit(trace, n_intervals=10, cache=cache, **kw)
        cold = fit(trace, n_intervals=10, cache=None, **kw)
        assert warm.smooth is first.smooth and warm.forces is first.forces
        assert cold.smooth is not first.smooth
        assert _json(warm) == _json(cold), kw
    assert cache.misses["smooth"] == 1 and cache.hits["smooth"] == 4
    assert cache.misses["forces"] == 1 and cache.hits["forces"] == 4
    # another L needs another grid, not another spline
    fit(trace, n_intervals=5, cache=cache)
    assert cache.misses["smooth"] == 1 and cache.misses["forces"] == 2
    # cached arrays cannot be changed behind the cache's back
    with pytest.raises(ValueError):
        first.phi_smooth[0, 0] = 1.0


def test_cache_is_invalidated_by_n_and_by_the_trace(trace):
    cache = StageCache()
    a = fit(trace, n_intervals=10, cache=cache)
    b = fit(trace, n_rods=4, n_intervals=10, cache=cache)
    assert cache.misses["smooth"] == 2 and b.smooth is not a.smooth and b.n_rods == 4
    # the same content in a new Trace object is a hit, changed angles are a miss
    same = make_trace(trace.time.copy(), trace.phi.copy(), period=trace.period)
    assert fit(same, n_intervals=10, cache=cache).smooth is a.smooth
    moved = make_trace(trace.time, trace.phi + 1e-3, period=trace.period)
    c = fit(moved, n_intervals=10, cache=cache)
    assert cache.misses["smooth"] == 3 and c.smooth is not a.smooth
    assert _json(c) == _json(fit(moved, n_intervals=10, cache=None))


def test_period_estimate_is_cached_once_per_trace(trace):
    cache = StageCache()
    free = make_trace(trace.time, trace.phi)  # no period: estimated
    fit(free, n_intervals=10, cache=cache)
    fit(free, n_rods=4, n_intervals=10, cache=cache)
    fit(free, cache=cache)  # default L reads the period too
    assert cache.misses["period"] == 1 and cache.hits["period"] >= 3


def test_cache_is_bounded():
    cache = StageCache(max_entries=2, max_bytes=10_000)
    for i in range(4):
        cache.get("x", i, lambda: np.zeros(100))  # 800 bytes each
    assert len(cache) == 2 and cache.nbytes == 1600
    big = cache.get("x", "big", lambda: np.zeros(10_000))  # larger than the bound: not kept
    assert big.flags.writeable and len(cache) == 2
    for i in range(3):
        cache.get("y", i, lambda: np.zeros(600))  # 4800 bytes each: three would exceed the bound
    assert cache.nbytes <= 10_000 and len(cache) == 2
    cache.clear()
    assert len(cache) == 0 and cache.nbytes == 0


def test_app_refit_reuses_the_core_cache(trace):
    """The app's fit service goes through fit's default cache: a new b reuses the spline."""
    from app.fitting import FitParams, FitService
    from cilia_core import DEFAULT_CACHE

    service = FitService(max_parallel=1)
    params = FitParams(n_rods=5, n_intervals=10)
    first = service.fit(trace, params)
    hits = DEFAULT_CACHE.hits["smooth"]
    again = service.fit(trace, dataclasses.replace(params, damping=4000.0))
    assert DEFAULT_CACHE.hits["smooth"] == hits + 1 and again.smooth is first.smooth
    assert again.params["damping"] == 4000.0


def test_a_smooth_law_solver_that_stops_short_is_flagged(trace, monkeypatch):
    """lsq_linear's status 0 (iteration limit) reaches the fit's problems as optimiser_failed.

    With an effect on, θ is fitted jointly, by lsq_linear's BVLS (without one, the smooth
    law is solved in closed form, one rod at a time, and has no iteration to stop short).
    """
    import scipy.optimize

    real = scipy.optimize.lsq_linear

    def stops_short(*args, **kwargs):
        sol = real(*args, **kwargs)
        sol.status, sol.message = 0, "The maximum number of iterations is exceeded."
        return sol

    # laws imports it where it is used (a cold fit never needs scipy.optimize), so from here
    monkeypatch.setattr(scipy.optimize, "lsq_linear", stops_short)
    opts = dict(control="smooth", n_intervals=10, verify=False, cache=None,
                effects=("quadratic_damping",))
    res = fit(trace, **opts)
    assert "optimiser_failed" in [p.kind for p in res.problems] and not res.ok
    monkeypatch.setattr(scipy.optimize, "lsq_linear", real)
    res = fit(trace, **opts)
    assert "optimiser_failed" not in [p.kind for p in res.problems]
