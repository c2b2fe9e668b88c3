"""Output-error refinement of the identified control (``trajectory.refine_control``).

Independent truths: the Jacobian by differences against forward differences of whole
runs (every segment simulated), and by sensitivities against tight central differences;
the refined control against SciPy's ``least_squares`` on the same training residual; a
hidden coefficient of a beat made by a different route (``generate_beat``), recovered by
the refined θ search; a paper-law beat with fluid drag, refined at its true θ, fitting
its training frames near the noise floor.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.optimize import least_squares

from cilia_core import trajectory
from cilia_core.diagnose import beat_index
from cilia_core.effects import make_effect
from cilia_core.errors import CiliaInputError
from cilia_core.laws import travelling_wave_control
from cilia_core.smoothing import fold_phase
from cilia_core.synthetic import generate_beat, paper_law_beat
from cilia_core.trajectory import (
    CHORD_DAMPING,
    CHORD_RUNS,
    REFINE_RUNS,
    LawSpec,
    fit_effect,
    heldout_residual,
    identify_control,
    law_control,
    law_vector,
    make_chord,
    make_folds,
    refine_control,
    run_control,
    sensitivity_jacobian,
)


def _folds(beat):
    tr = beat.trace
    phase = fold_phase(tr.time, tr.period)
    idx, complete = beat_index(tr.time, tr.period)
    return make_folds(phase, tr.phi, idx, complete, damping=beat.damping)[0]


@pytest.fixture(scope="module")
def damped_beat():
    """Smooth law, N = 5, hidden quadratic damping b2 = 2000, 0.1° noise."""
    extras = [make_effect("quadratic_damping").bind({"b2": 2000.0})]
    return generate_beat(travelling_wave_control(5), extras=extras, frames_per_beat=100,
                         n_beats=3, noise_deg=0.1, seed=2, phase_offset=0.21)


@pytest.fixture(scope="module")
def paper_beat():
    """Paper law, N = 5, L = 10, no effect, 0.05° noise, 2 beats of 60 frames."""
    return paper_law_beat(n_rods=5, n_intervals=10, n_beats=2, noise_deg=0.05, seed=3,
                          frames_per_beat=60)


def test_free_law_jacobian_equals_forward_differences_of_whole_runs(paper_beat):
    """Columns made by running only the segments a free-law parameter acts in are those of
    whole runs: the segments not run are exactly the unperturbed ones."""
    fold = _folds(paper_beat)[0]
    spec = LawSpec("free", 10, 1 / 3)  # a shifted grid: intervals straddle segment ends
    chord = make_chord(fold, spec, jacobian="differences", step=1e-4)
    ctl = identify_control(fold, spec)
    p0, unit, n_c = law_vector(ctl, spec)
    assert n_c == 50 and p0.size == 100 and chord.jac.shape == (fold.train_phi.size, 100)
    r0, ok = run_control(fold, spec, ctl, [], fold.train_phase, fold.train_phi)
    assert ok
    for j in (0, 7, 23, 49, 53, 77, 99):
        p = p0.copy()
        p[j] += 1e-4 * unit[j]
        r, ok = run_control(fold, spec, law_control(p, spec, 5), [], fold.train_phase,
                            fold.train_phi)
        assert ok
        whole = ((r - r0) / 1e-4).ravel()
        np.testing.assert_allclose(chord.jac[:, j] * chord.scale[j], whole, rtol=0,
                                   atol=1e-6 * np.abs(whole).max())  # float32 storage
        assert np.count_nonzero(whole) < whole.size  # it acts in some segments only


@pytest.mark.parametrize(("law", "effect", "theta"), [
    ("free", None, ()),  # a shifted grid: intervals straddle segment ends
    ("smooth", "fluid_drag", (30.0, 60.0)),
    ("free", "viscoelastic_memory", (500.0,)),  # a memory state z, with its own sensitivity
    ("smooth c(t)", None, ()),  # c(t) varying: its own harmonics' columns (the last 10)
])
def test_sensitivity_jacobian_matches_tight_central_differences(paper_beat, monkeypatch, law, effect,
                                                              theta):
    """The truth: central differences of runs at rtol 1e-8 (step 1e-5 of each parameter's
    unit), every segment run. The sensitivities must agree to 0.5% per column (measured:
    at most 1.2e-3; forward differences of the default runs, the Jacobian below 12 rods,
    were off by up to 85% on smooth-law columns), and their run must give run_control's
    residual."""
    fold = _folds(paper_beat)[0]
    spec = {"free": LawSpec("free", 10, 1 / 3), "smooth": LawSpec("smooth", 2),
            "smooth c(t)": LawSpec("smooth", 2, c_harmonics=1)}[law]
    extras = []
    if effect:
        e = make_effect(effect)
        extras = [e.bind(dict(zip(e.coefficients, theta, strict=True)), n_rods=5)]
    ctl = identify_control(fold, spec)
    p0, unit, _ = law_vector(ctl, spec)
    jac, r0 = sensitivity_jacobian(fold, spec, ctl, extras)
    r, ok = run_control(fold, spec, ctl, extras, fold.train_phase, fold.train_phi)
    assert ok and jac.shape == (fold.train_phi.size, p0.size)
    np.testing.assert_allclose(r0, r, rtol=0, atol=1e-12)
    monkeypatch.setattr(trajectory, "RTOL", 1e-8)
    monkeypatch.setattr(trajectory, "ATOL", 1e-10)
    monkeypatch.setattr(trajectory, "ATOL_RATE", 1e-10)
    for j in {"free": (0, 23, 53, 99), "smooth": (0, 7, 12, 29), "smooth c(t)": (0, 12, 31, 38)}[law]:
        rs = []
        for sign in (1.0, -1.0):
            p = p0.copy()
            p[j] += sign * 1e-5 * unit[j]
            rj, ok = run_control(fold, spec, law_control(p, spec, 5), extras, fold.train_phase,
                                 fold.train_phi)
            assert ok
            rs.append(rj.ravel())
        ref = (rs[0] - rs[1]) / 2e-5
        assert np.linalg.norm(jac[:, j] - ref) < 5e-3 * np.linalg.norm(ref), j


def test_auto_jacobian_takes_differences_below_12_rods_and_a_bad_name_is_refused(paper_beat):
    """Below 12 rods the compiled runs of the differences are the cheaper Jacobian; the
    sensitivities' own accuracy is tested above, and N = 20 diagnoses use them."""
    fold = _folds(paper_beat)[0]
    spec = LawSpec("free", 10, 1 / 3)
    auto = make_chord(fold, spec)
    np.testing.assert_array_equal(auto.jac, make_chord(fold, spec, jacobian="differences").jac)
    # either way the chord keeps its control's training residual: a refinement's start run
    r, ok = run_control(fold, spec, identify_control(fold, spec), [], fold.train_phase,
                        fold.train_phi)
    assert ok
    np.testing.assert_array_equal(auto.residual, r)
    sens = make_chord(fold, spec, jacobian="sensitivity")
    np.testing.assert_allclose(sens.residual, r, rtol=0, atol=1e-12)
    with pytest.raises(CiliaInputError, match="jacobian must be"):
        make_chord(fold, spec, jacobian="adjoint")  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def well_posed():
    """A fold of a beat of the fitted law itself (smooth M = 2, N = 5, 30 parameters, 0.1°
    noise), its law and the inverse method's control."""
    beat = generate_beat(travelling_wave_control(5), frames_per_beat=100, n_beats=3,
                         noise_deg=0.1, seed=2, phase_offset=0.21)
    fold = _folds(beat)[0]
    spec = LawSpec("smooth", 2)
    return fold, spec, identify_control(fold, spec)


def test_refinement_moves_towards_the_least_squares_optimum(well_posed):
    """Against SciPy's trust-region least squares (finite-difference Jacobians, converged)
    on the same training residual of a well-posed fold."""
    fold, spec, ctl = well_posed
    p0, unit, n_c = law_vector(ctl, spec)

    def residual(x: np.ndarray) -> np.ndarray:
        r, ok = run_control(fold, spec, law_control(x * unit, spec, 5), [], fold.train_phase,
                            fold.train_phi)
        assert ok
        return r.ravel()

    start = float(np.sum(residual(p0 / unit) ** 2))
    lower = np.full(p0.size, -np.inf)
    lower[:n_c] = 0.0
    ref = least_squares(residual, p0 / unit, method="trf", x_scale="jac", bounds=(lower, np.inf),
                        max_nfev=100, ftol=1e-12, xtol=1e-12, gtol=1e-12)
    best = 2 * ref.cost
    costs = []
    for runs in (5, 15, 200):
        refined, done = refine_control(fold, spec, ctl, [], runs=runs)
        cost = float(np.sum(residual(law_vector(refined, spec)[0] / unit) ** 2))
        assert cost == pytest.approx(done.cost, rel=1e-12) and done.runs <= runs
        costs.append(cost)
    assert costs[0] >= costs[1] >= costs[2] >= best * (1 - 1e-9)  # more runs never cost
    assert best < 0.9 * start  # there is something to gain (measured: start 3.49e-3)
    # measured: 3.12e-3 after 33 runs against SciPy's 3.00e-3, 75% of the way
    assert (start - costs[2]) > 0.6 * (start - best)
    assert done.runs < 200  # it stopped by its tolerance


def test_chord_refinement_takes_damped_gauss_newton_steps_and_never_raises_the_cost(
        well_posed, paper_beat, monkeypatch):
    """The chord form's first step against the damped Gauss–Newton step written out as an
    augmented least squares ([J; √μ I] x = [−r; 0], by NumPy's lstsq, the chord's columns
    scaled as it scales them), and its training cost, checked by a run of its own; more
    runs never cost more. With the damping made far too small a step overshoots (a free law
    of 100 parameters on 2 beats): the cost still never rises above the start's, where it
    ended is a step that lowered it, and it says how many runs it took."""
    fold, spec, ctl = well_posed
    p0, unit, n_c = law_vector(ctl, spec)

    def cost_of(p: np.ndarray) -> float:
        r, ok = run_control(fold, spec, law_control(p, spec, 5), [], fold.train_phase,
                            fold.train_phi)
        assert ok
        return float(np.sum(r**2))

    chord = trajectory.chord_for(fold, spec)
    jac = chord.jac.astype(float)
    r0, _ = run_control(fold, spec, ctl, [], fold.train_phase, fold.train_phi)
    mu = CHORD_DAMPING * float(np.max(np.sum(jac**2, axis=0)))
    aug = np.vstack([jac, np.sqrt(mu) * np.eye(p0.size)])
    x = np.linalg.lstsq(aug, np.concatenate([-r0.ravel(), np.zeros(p0.size)]), rcond=None)[0]
    expect = p0 + x / chord.scale * unit
    assert np.all(expect[:n_c] >= 0)  # no bound is met, so no clipping to mirror
    one, done1 = refine_control(fold, spec, ctl, [], runs=2, method="chord")
    np.testing.assert_allclose(law_vector(one, spec)[0], expect, rtol=1e-7, atol=1e-10)
    start = cost_of(p0)
    assert done1.runs == 2 and done1.cost == pytest.approx(cost_of(expect), rel=1e-9)
    assert done1.cost < start
    costs = []
    for runs in (2, CHORD_RUNS, 8):
        out, done = refine_control(fold, spec, ctl, [], runs=runs, method="chord")
        assert done.runs <= runs and done.cost == pytest.approx(cost_of(law_vector(out, spec)[0]),
                                                                rel=1e-9)
        costs.append(done.cost)
    assert costs[0] >= costs[1] >= costs[2]
    # measured: 3.49e-3 at the start, 3.21e-3 after the chord's four runs
    assert costs[1] < 0.95 * start

    fold = _folds(paper_beat)[0]
    spec = LawSpec("free", 10, 1 / 3)
    ctl = identify_control(fold, spec)
    r0, _ = run_control(fold, spec, ctl, [], fold.train_phase, fold.train_phi)
    start = float(np.sum(r0**2))
    monkeypatch.setattr(trajectory, "CHORD_DAMPING", 1e-14)
    out, done = refine_control(fold, spec, ctl, [], runs=CHORD_RUNS, method="chord")
    assert done.cost <= start and 1 <= done.runs <= CHORD_RUNS
    r, ok = run_control(fold, spec, out, [], fold.train_phase, fold.train_phi)
    assert ok and float(np.sum(r**2)) == pytest.approx(done.cost, rel=1e-9)


def test_a_chord_step_over_the_bdf3_step_budget_is_refused_without_a_radau_redo(
        well_posed, monkeypatch):
    """A chord step that stiffens the chain past the BDF3 kernel's step budget is refused,
    as one that raises the cost is, and is not redone by SciPy's Radau (which, on the null
    beats of a calibrated N = 20 drag diagnosis, only ever ran out of its own budget); the
    start run keeps the fallback. The stiff step: every stiffness at 10¹¹, as in
    test_forward's BDF3-to-Radau handover."""
    import scipy.integrate

    fold, spec, ctl = well_posed
    p0, unit, n_c = law_vector(ctl, spec)
    stiff = p0.copy()
    stiff[:n_c] = 1e11
    redos = []
    real_ivp = scipy.integrate.solve_ivp

    def counted(*args, **kwargs):
        redos.append(kwargs.get("method"))
        return real_ivp(*args, **kwargs)

    monkeypatch.setattr(scipy.integrate, "solve_ivp", counted)
    r, ok = run_control(fold, spec, law_control(stiff, spec, 5), [], fold.train_phase,
                        fold.train_phi, fallback="none")
    assert not ok and redos == []  # over the step budget: failed at once
    r0, ok0 = run_control(fold, spec, ctl, [], fold.train_phase, fold.train_phi)
    assert ok0 and redos == []  # the inverse method's control needs no redo either

    scale = trajectory.chord_for(fold, spec).scale
    monkeypatch.setattr(trajectory, "cho_solve", lambda factor, b: (stiff - p0) / unit * scale)
    fallbacks = []
    real_run = trajectory.run_control

    def spied(*args, **kwargs):
        fallbacks.append(kwargs.get("fallback", "Radau"))
        return real_run(*args, **kwargs)

    monkeypatch.setattr(trajectory, "run_control", spied)
    out, done = refine_control(fold, spec, ctl, [], runs=CHORD_RUNS, method="chord")
    assert redos == []  # the step's run was not redone by Radau
    assert fallbacks == ["Radau", "none"]  # the start run keeps the fallback; the step not
    assert done.runs == 2  # the start run and the refused step, which ended it
    np.testing.assert_array_equal(done.p, done.p_start)
    assert done.cost == pytest.approx(float(np.sum(r0**2)), rel=1e-12)
    np.testing.assert_allclose(law_vector(out, spec)[0], p0, rtol=1e-12)


def test_a_refinement_of_one_run_makes_no_jacobian(paper_beat, monkeypatch):
    """refine = 1 is the start run alone: no step can be taken, so no Jacobian is made (one
    would cost 100 runs at N = 20), and the control comes back as it went in."""
    fold = _folds(paper_beat)[0]
    spec = LawSpec("free", 10, 1 / 3)
    ctl = identify_control(fold, spec)

    def refused(*args, **kwargs):
        raise AssertionError("a Jacobian was made")

    monkeypatch.setattr(trajectory, "make_chord", refused)
    e = make_effect("fluid_drag")
    for extras in ([], [e.bind({"xi_t": 30.0, "xi_n": 60.0}, n_rods=5)]):
        out, done = refine_control(fold, spec, ctl, extras, runs=1)
        r, ok = run_control(fold, spec, ctl, extras, fold.train_phase, fold.train_phi)
        assert ok and done.runs == 1 and done.cost == pytest.approx(float(np.sum(r**2)), rel=1e-12)
        np.testing.assert_array_equal(done.p, done.p_start)
        np.testing.assert_allclose(law_vector(out, spec)[0], law_vector(ctl, spec)[0], rtol=1e-12)
    assert spec not in fold.chords


def test_refined_theta_search_recovers_a_hidden_coefficient(damped_beat):
    folds = _folds(damped_beat)
    spec = LawSpec("smooth", 2)
    e = make_effect("quadratic_damping")
    plain = fit_effect(folds, spec, e, start=np.array([500.0]))
    fit = fit_effect(folds, spec, e, start=np.array([500.0]), refine=60)
    # measured: 1975 (1.3% off), held-out 0.1066° against the unrefined 0.1083° (b2 2003)
    assert fit.theta[0] == pytest.approx(2000.0, rel=0.05)
    assert np.sum(fit.residual**2) < np.sum(plain.residual**2)
    base, failed = heldout_residual(folds, spec, refine=60)
    assert failed == 0 and np.sum(fit.residual**2) < 0.5 * np.sum(base**2)
    # the law's own refinement is made once per fold and kept: the same numbers again
    again, _ = heldout_residual(folds, spec, refine=60)
    np.testing.assert_array_equal(base, again)
    # the refined error is a function of θ alone: the same search gives the same θ
    fit2 = fit_effect(folds, spec, e, start=np.array([500.0]), refine=60)
    np.testing.assert_array_equal(fit.theta, fit2.theta)


def test_chord_refined_theta_search_recovers_a_hidden_coefficient(damped_beat):
    """The chord form in the θ search (fixed steps, so the held-out error is smooth in θ):
    the hidden b2 of a beat made by ``generate_beat`` again, and the same θ on a rerun."""
    folds = _folds(damped_beat)
    spec = LawSpec("smooth", 2)
    e = make_effect("quadratic_damping")
    fit = fit_effect(folds, spec, e, start=np.array([500.0]), refine=CHORD_RUNS,
                     refine_method="chord")
    assert fit.theta[0] == pytest.approx(2000.0, rel=0.05)
    base, failed = heldout_residual(folds, spec, refine=CHORD_RUNS, refine_method="chord")
    assert failed == 0 and np.sum(fit.residual**2) < 0.5 * np.sum(base**2)
    again = fit_effect(folds, spec, e, start=np.array([500.0]), refine=CHORD_RUNS,
                       refine_method="chord")
    np.testing.assert_array_equal(fit.theta, again.theta)


def test_diagnose_refuses_a_bad_refine():
    from cilia_core.diagnose import diagnose
    from cilia_core.trace import make_trace

    beat = generate_beat(travelling_wave_control(3), frames_per_beat=30, n_beats=2, noise_deg=0.0)
    tr = make_trace(beat.trace.time, beat.phi_clean, period=beat.trace.period)
    for bad in (-1, 2.5, 10_000):
        with pytest.raises(CiliaInputError, match="refine"):
            diagnose(tr, refine=bad)
    with pytest.raises(CiliaInputError, match="unknown refinement method 'newton'; choose 'lm' or 'chord'"):
        diagnose(tr, refine=4, refine_method="newton")
    for control in ("auto", "free"):  # the chord form is for the smooth ladder only
        with pytest.raises(CiliaInputError, match=f"smooth laws only, but the control ladder is '{control}'"):
            diagnose(tr, refine=4, refine_method="chord", control=control)


def test_cli_refine_is_recorded_in_the_json(tmp_path, capsys):
    from cilia_core.cli import main

    beat = generate_beat(travelling_wave_control(4), frames_per_beat=40, n_beats=2, noise_deg=0.1,
                         seed=1)
    path = tmp_path / "beat.csv"
    cols = ",".join(f"phi_{i + 1}" for i in range(4))
    rows = np.column_stack([beat.trace.time, beat.trace.phi])
    np.savetxt(path, rows, delimiter=",", header="time," + cols, comments="", fmt="%.8f")
    out = tmp_path / "d.json"
    rc = main(["diagnose", str(path), "--fast", "--control", "smooth", "--law-size", "2",
               "--refine", "--no-progress", "--json", str(out),
               "--period", str(beat.trace.period)])
    assert rc in (0, 1), capsys.readouterr()
    js = json.loads(out.read_text())
    assert js["params"]["refine"] == REFINE_RUNS  # a bare --refine
    assert js["params"]["refine_method"] == "lm"
    assert "refined by output error" in js["error_metric"]
    rc = main(["diagnose", str(path), "--fast", "--control", "smooth", "--law-size", "2",
               "--refine", "--refine-method", "chord", "--no-progress", "--json", str(out),
               "--period", str(beat.trace.period)])
    assert rc in (0, 1), capsys.readouterr()
    js = json.loads(out.read_text())
    assert js["params"]["refine"] == CHORD_RUNS and js["params"]["refine_method"] == "chord"
    assert f"chord steps at a fixed damping, at most {CHORD_RUNS} training runs" in js["error_metric"]
    with pytest.raises(SystemExit) as bad:  # argparse refuses a method that is not a choice
        main(["diagnose", str(path), "--fast", "--refine", "--refine-method", "newton"])
    assert bad.value.code == 2 and "invalid choice: 'newton'" in capsys.readouterr().err
    rc = main(["diagnose", str(path), "--fast", "--refine", "-3", "--no-progress"])
    assert rc == 2 and "refine" in capsys.readouterr().err


def test_calibrated_refined_diagnosis_refines_its_null_beats_too():
    """The null beats are scored by the same statistic: refined, with the trace's own
    Jacobians (carried to the replicates' folds)."""
    from cilia_core import calibrate
    from cilia_core.diagnose import diagnose
    from cilia_core.trace import make_trace

    extras = [make_effect("quadratic_damping").bind({"b2": 2000.0})]
    beat = generate_beat(travelling_wave_control(4), extras=extras, frames_per_beat=60, n_beats=2,
                         noise_deg=0.1, seed=4, phase_offset=0.21)
    tr = make_trace(beat.trace.time, beat.trace.phi, period=beat.trace.period)
    seen = []
    real = calibrate.replicate_folds

    def spy(*a, **kw):
        folds = real(*a, **kw)
        seen.append([len(f.chords) for f in folds])
        return folds

    calibrate.replicate_folds = spy
    try:
        d = diagnose(tr, n_jobs=1, control="smooth", law_size=2, candidates=("quadratic_damping",),
                     refine=20, calibrate=True, n_null=4, simulate_angles=False)
    finally:
        calibrate.replicate_folds = real
    qd = d.ranking[0]
    assert qd.effect == "quadratic_damping" and qd.screened, d.summary()
    assert d.calibration["calibrated"] and qd.p_value is not None
    assert len(seen) >= 4 and all(n >= 1 for counts in seen for n in counts)


def test_a_refinement_at_theta_uses_a_jacobian_made_at_that_theta():
    """Under the paper's law the chain's response to its control changes with the effect in
    it, so a Jacobian made at θ = 0 and reused at the true θ leaves the refinement far from
    the fit the truth allows: the true effect then seemed to explain less than its absence
    (N = 20 paper-law drag beat: held-out 0.187° at the truth against 0.167° at θ = 0). The
    truth: a paper-law beat with fluid drag, made by ``paper_law_beat``, refined on its own
    switch grid at the true θ, must fit its training frames near the noise floor and
    predict the held-out beat far better than θ = 0 does (one fold of two beats)."""
    e = make_effect("fluid_drag")
    theta = np.array([30.0, 60.0])
    extras = [e.bind(dict(zip(e.coefficients, theta, strict=True)), n_rods=5)]
    beat = paper_law_beat(n_rods=5, n_intervals=10, extras=extras, n_beats=2, noise_deg=0.1,
                          seed=4, frames_per_beat=60)
    fold = _folds(beat)[0]
    spec = LawSpec("free", 10, 0.3)  # the beat's own grid: it starts 0.37 into the cycle
    ctl0, done0 = refine_control(fold, spec, identify_control(fold, spec), [], runs=60)
    ctl, done = refine_control(fold, spec, identify_control(fold, spec, effects=[e], theta=theta),
                               extras, runs=60)
    floor = fold.train_phi.size * np.deg2rad(0.1) ** 2  # n σ²
    r0, ok0 = run_control(fold, spec, ctl0, [], fold.test_phase, fold.test_phi)
    r, ok = run_control(fold, spec, ctl, extras, fold.test_phase, fold.test_phi)
    assert ok0 and ok
    # measured: training cost 1.14 × n σ² at the truth (θ = 0: 4.67), held-out RMS 0.61 of
    # θ = 0's; with the θ = 0 Jacobian reused, 3.17 × n σ² and 0.87
    assert done.cost < 2.0 * floor < done0.cost
    assert np.sum(r**2) < 0.75**2 * np.sum(r0**2)
