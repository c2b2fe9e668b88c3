"""The whole fit: recovery of a known truth, the sample beat, bad input, the CLI."""

from __future__ import annotations

import json
import re

import numpy as np
import pandas as pd
import pytest

from cilia_core import CiliaInputError, fit, load_trace, make_trace
from cilia_core.cli import main


def _away_from_switches(ctl) -> np.ndarray:
    """Intervals whose own control and both neighbours' controls are equal (no switch at either edge)."""
    same_prev = (ctl.c == np.roll(ctl.c, 1, 0)) & (ctl.psi0 == np.roll(ctl.psi0, 1, 0))
    same_next = np.roll(same_prev, -1, 0)
    return same_prev & same_next


def test_recovers_base_model_truth(truth_beat):
    """Issue 2: true c and ψ⁰ within 5% away from switches, K_mean ≤ 1e-4 (no noise)."""
    res = fit(truth_beat.trace, n_intervals=10)
    assert res.K_mean <= 1e-4
    ok = _away_from_switches(truth_beat.control)
    assert ok.sum() >= 10
    c_err = np.abs(res.c / truth_beat.control.c - 1)[ok]
    p_err = np.abs(res.psi0 - truth_beat.control.psi0)[ok] / np.abs(truth_beat.control.psi0)[ok]
    assert c_err.max() < 0.05 and p_err.max() < 0.05


def test_strong_form_is_worse_on_the_same_truth(truth_beat):
    """The pointwise functional needs φ̈, which the spline cannot give near the switches."""
    weak = fit(truth_beat.trace, n_intervals=10)
    strong = fit(truth_beat.trace, n_intervals=10, functional="strong")
    ok = _away_from_switches(truth_beat.control)
    err = [np.abs(r.c / truth_beat.control.c - 1)[ok].max() for r in (weak, strong)]
    assert err[0] < err[1]


def test_noisy_truth(noisy_truth_beat, truth_beat):
    """Issue 2: 0.3° noise: K_mean ≤ 1e-3, c and ψ⁰ within 15% in every interval away from switches."""
    res = fit(noisy_truth_beat.trace, n_intervals=10)
    assert res.K_mean <= 1e-3
    ok = _away_from_switches(truth_beat.control)
    c_err = np.abs(res.c / truth_beat.control.c - 1)[ok]
    p_err = np.abs(res.psi0 - truth_beat.control.psi0)[ok] / np.abs(truth_beat.control.psi0)[ok]
    assert c_err.max() < 0.15 and p_err.max() < 0.15


def test_sample_beat_fits_and_K_falls_with_L():
    tr = load_trace("sample_data/ciliary_beat.csv", n_rods=20)
    r50 = fit(tr, n_intervals=50)
    r250 = fit(tr, n_intervals=250)
    assert r50.verified and r50.solver_stats["success"]
    from cilia_core._kernels import HAVE_NUMBA

    assert r50.solver_stats["method"] == ("BDF3" if HAVE_NUMBA else "Radau")  # what really ran (documented fallback)
    assert r50.K_mean < 1e-3  # issue 2's requirement: K_mean ≤ 1e-3 rad² on a clean beat
    # the paper's claim: more intervals fit the motion and the force better
    assert r250.K_mean < r50.K_mean
    assert r250.residual_rms_rel < r50.residual_rms_rel
    # scripts/make_sample_beat.py made the beat with PERIOD_S = 0.040: the estimate within 2.5%
    assert 0.039 < r50.period < 0.041
    assert r50.residual_map().shape == (50, 20)
    js = r50.to_json()
    json.dumps(js)
    assert len(js["c"]) == 50 and len(js["c"][0]) == 20


def _trace():
    t = np.arange(30) / 30 * 0.04
    phi = np.stack([0.5 * np.sin(2 * np.pi * t / 0.04), 0.6 * np.sin(2 * np.pi * t / 0.04 - 0.3)], -1)
    return make_trace(t, phi, period=0.04)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"n_rods": 0}, "number of rods"),
        ({"n_rods": 500}, "number of rods"),
        ({"n_intervals": 0}, "number of intervals"),
        ({"n_intervals": 10**6}, "number of intervals"),
        ({"damping": 0.0}, "damping"),
        ({"damping": -3.0}, "damping"),
        ({"stiffness_max": 0.0}, "stiffness bound C"),
        ({"stiffness_max": -1.0}, "stiffness bound C"),
        ({"smoothing": -1.0}, "smoothing"),
        ({"period": -1.0}, "period"),
    ],
)
def test_bad_parameters(kw, match):
    with pytest.raises(CiliaInputError, match=match):
        fit(_trace(), **kw)


def _write(tmp_path, text, name="t.csv"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize(
    "text, match",
    [
        ("time,phi_1\n0,0.1\n", "1 frame|frame"),
        ("time,phi_2\n0,0.1\n1,0.2\n2,0.3\n", "phi_1"),
        ("t,phi_1\n0,0.1\n1,0.2\n2,0.3\n", "time"),
        ("time,phi_1\n0,0.1\n1,abc\n2,0.3\n", "not a number"),
        ("time,phi_1\n0,0.1\n1,nan\n2,0.3\n", "NaN|nan"),
        ("time,phi_1\n0,0.1\n2,0.2\n1,0.3\n", "time order|not increasing"),
    ],
)
def test_bad_angle_tables(tmp_path, text, match):
    with pytest.raises(CiliaInputError, match=match):
        load_trace(_write(tmp_path, text))


def test_too_few_frames_per_beat():
    t = np.array([0.0, 0.01, 0.02, 0.03, 0.04])
    tr = make_trace(t, np.c_[np.sin(t * 100), np.cos(t * 100)], period=0.02)
    with pytest.raises(CiliaInputError, match="frames per beat"):
        fit(tr, n_intervals=2)


def test_cli_fit_writes_json(tmp_path, capsys):
    tr = _trace()
    df = pd.DataFrame({"time": tr.time, "phi_1": tr.phi[:, 0], "phi_2": tr.phi[:, 1]})
    src = tmp_path / "a.csv"
    df.to_csv(src, index=False)
    out = tmp_path / "o.json"
    rc = main(["fit", str(src), "--intervals", "5", "--damping", "100", "--period", "0.04", "--json", str(out)])
    assert rc == 0
    js = json.loads(out.read_text())
    for key in ("K", "K_mean", "c", "psi0", "residual_rms_rel", "period_s", "params", "timings_s"):
        assert key in js
    assert any("identif" in k for k in js["timings_s"])
    assert len(js["c"]) == 5 and len(js["c"][0]) == 2 and js["period_s"] == pytest.approx(0.04)
    assert "K_mean" in capsys.readouterr().out


def test_cli_errors_have_no_traceback(tmp_path, capsys):
    rc = main(["fit", str(tmp_path / "missing.csv")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "missing.csv" in err and "Traceback" not in err
    src = _write(tmp_path, "time,phi_1\n0,0.1\n1,0.2\n2,0.3\n3,0.1\n")
    assert main(["fit", src, "--damping", "-1"]) == 2
    assert "damping" in capsys.readouterr().err


def test_cli_solver_failure_is_one_line_and_exit_1(tmp_path, capsys, monkeypatch):
    """A solve that fails (CiliaSolverError) is reported by name, status 1, no traceback."""
    import importlib

    from cilia_core import pipeline
    from cilia_core.errors import CiliaSolverError

    def failing(*args, **kwargs):
        raise CiliaSolverError("smooth law: bounded least squares failed: test")

    diagnose_module = importlib.import_module("cilia_core.diagnose")  # the name is the function
    src = _write(tmp_path, "time,phi_1\n0,0.1\n1,0.2\n2,0.3\n3,0.1\n")
    for command, module, name in (("fit", pipeline, "fit"), ("diagnose", diagnose_module, "diagnose")):
        monkeypatch.setattr(module, name, failing)
        assert main([command, src]) == 1, command
        err = capsys.readouterr().err
        assert "cilia: solver failed: smooth law: bounded least squares failed: test" in err
        assert "Traceback" not in err


def test_cli_help_prints_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["fit", "--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines at the terminal width
    # requirement (README, `cilia fit --help`): every option prints its default next to it
    # (N the trace's own, 20 for polylines; L = 50 capped at the frames per beat; b = 5000;
    # C = inf; λ by GCV); each default is read from its own option's help, not anywhere in the text
    expected = {"--rods": "the trace's own; 20 for", "--intervals": "50, capped at",
                "--damping": "5000)", "--stiffness-max": "inf", "--smoothing": "chosen by GCV"}
    for option, default in expected.items():
        start = text.index(f" {option} ", text.index("options:"))
        own = text[start + 1:].split(" --", 1)[0]  # up to the next option
        assert f"(default: {default}" in own, (option, own)


def test_rod_that_never_bends_does_not_break_the_fit():
    """ψ_2 ≡ 0: its stiffness is unidentifiable; the fit must still finish with finite numbers."""
    t = np.arange(60) / 60 * 0.04
    base = 0.6 * np.sin(2 * np.pi * t / 0.04)
    tr = make_trace(t, np.c_[base, base], period=0.04)
    res = fit(tr, n_intervals=6)
    assert np.all(np.isfinite(res.c)) and np.all(np.isfinite(res.psi0))
    assert res.solver_stats["success"] is False or np.all(np.isfinite(res.K))
    json.dumps(res.to_json())


def test_fit_honours_the_functional_with_effects_and_the_smooth_law():
    """Issue 10: the weak form is used (and recorded) for every law, effects included."""
    from pathlib import Path

    tr = load_trace(Path(__file__).resolve().parent.parent / "sample_data" / "hidden_1.csv")
    out = {}
    for functional in ("weak", "strong"):
        res = fit(tr, control="smooth", effects=("fluid_drag",), functional=functional,
                  verify=False)
        assert res.params["functional"] == functional
        out[functional] = res.effects["fluid_drag"]
    # both find the hidden drag (ξ_t 10, ξ_n 20), by different criteria
    assert out["weak"]["xi_n"] == pytest.approx(20.0, rel=0.15)
    assert out["strong"]["xi_n"] == pytest.approx(20.0, rel=0.15)
    assert out["weak"]["xi_n"] != out["strong"]["xi_n"]
    # the free law with an effect: the identified control follows the functional asked for
    free = {f: fit(tr, n_intervals=10, effects=("quadratic_damping",), functional=f,
                   verify=False) for f in ("weak", "strong")}
    assert {f: r.params["functional"] for f, r in free.items()} == {"weak": "weak",
                                                                   "strong": "strong"}
    plain = fit(tr, n_intervals=10, functional="weak", verify=False)
    assert np.allclose(free["weak"].c, plain.c)  # b2 = 0 here: exactly the weak base fit
    assert not np.allclose(free["weak"].c, free["strong"].c)


@pytest.fixture(scope="module")
def wave_beat():
    """N = 6 under the stiffness wave c_i(t) = c̄(1 + 0.4 sin 2π(t − φ_i)), 3 beats × 100
    frames, 0.02° noise, recorded from phase 0."""
    from cilia_core.synthetic import generate_beat, varying_stiffness_control

    return generate_beat(varying_stiffness_control(6), frames_per_beat=100, n_beats=3,
                         noise_deg=0.02, seed=3, phase_offset=0.0)


def test_fit_with_c_harmonics_lets_the_stiffness_vary(wave_beat, tmp_path):
    """``c_harmonics`` reaches the smooth law's identification and its forward run: the
    stiffness varies through the cycle, the model force is −c(t)ψ + d(t) − bψ̇ on the grid,
    and on this beat the pointwise fit's K falls (measured 8.8e-8 → 2.1e-8)."""
    from cilia_core.laws import harmonic_basis

    runs = {mc: fit(wave_beat.trace, n_rods=6, control="smooth", n_harmonics=4, c_harmonics=mc,
                    functional="strong") for mc in (0, 1)}
    ctl = runs[1].identification.control
    assert ctl.c_harmonics == 1 and runs[0].identification.control.c_harmonics == 0
    assert runs[1].params["c_harmonics"] == 1 and runs[0].params["c_harmonics"] == 0
    assert runs[1].params["n_params"] == runs[0].params["n_params"] + 2 * 6
    assert np.max(np.ptp(runs[1].c, axis=0)) > 0.1 * np.max(runs[1].c)  # c(t) varies
    assert np.ptp(runs[0].c, axis=0).max() == 0.0
    # the model force, rebuilt from the control alone
    f, b = runs[1].forces, runs[1].damping
    q = (-ctl.stiffness_at(f.t, floor=False) * f.psi + harmonic_basis(f.t, 4) @ ctl.d_coef
         - b * f.dpsi)
    np.testing.assert_allclose(runs[1].identification.q_model, q, rtol=1e-10,
                               atol=1e-10 * np.abs(q).max())
    assert np.mean(runs[1].K) < 0.5 * np.mean(runs[0].K)
    assert runs[1].residual_rms_control < runs[0].residual_rms_control
    out = json.loads(json.dumps(runs[1].to_json()))
    assert out["params"]["c_harmonics"] == 1
    path = tmp_path / "wave.csv"
    pd.DataFrame(np.c_[wave_beat.trace.time, wave_beat.trace.phi],
                 columns=["time"] + [f"phi_{i + 1}" for i in range(6)]).to_csv(path, index=False)
    assert main(["fit", str(path), "--control", "smooth", "--harmonics", "4", "--c-harmonics", "1",
                 "--functional", "strong", "--json", str(tmp_path / "f.json")]) in (0, 1)
    assert json.loads((tmp_path / "f.json").read_text())["params"]["c_harmonics"] == 1


@pytest.mark.parametrize("kw, words", [
    (dict(n_harmonics=-1), "harmonics M of the smooth law must be an integer in 1…50, got -1"),
    (dict(n_harmonics=51), "in 1…50, got 51"),
    (dict(n_harmonics=2.5), "got 2.5"),
    (dict(c_harmonics=9), "c(t)'s harmonics M_c must be an integer in 0…8, got 9"),
    (dict(c_harmonics=1, effects=("fluid_drag",)), "fitted without effects"),
    (dict(c_harmonics=1, control="free"), "belong to the smooth law"),
])
def test_bad_smooth_law_sizes_are_refused_by_name(kw, words):
    from pathlib import Path

    tr = load_trace(Path(__file__).resolve().parent.parent / "sample_data" / "hidden_2.csv")
    kw = {"control": "smooth", **kw}
    with pytest.raises(CiliaInputError, match=re.escape(words)):
        fit(tr, verify=False, **kw)


def test_cli_fit_refuses_a_negative_harmonic_count(capsys):
    """It was a ValueError traceback from a matrix product."""
    from pathlib import Path

    sample = Path(__file__).resolve().parent.parent / "sample_data" / "hidden_2.csv"
    assert main(["fit", str(sample), "--control", "smooth", "--harmonics", "-1", "--no-verify"]) == 2
    err = capsys.readouterr().err
    assert "harmonics M of the smooth law must be an integer in 1…50, got -1" in err
    assert "Traceback" not in err


def test_fit_with_c_harmonics_on_the_shipped_paper_law_sample():
    """On ``ciliary_beat.csv`` (N = 20, forces of 10⁶) the c(t) bounds' least-distance solve
    had called the problem infeasible. It fits now, c(t) ≥ 0 at every grid time, and its K
    is below the constant-c law's (measured 0.058 → 0.022 weak)."""
    from pathlib import Path

    tr = load_trace(Path(__file__).resolve().parent.parent / "sample_data" / "ciliary_beat.csv", n_rods=20)
    const, wave = (fit(tr, control="smooth", n_harmonics=4, n_intervals=50, c_harmonics=mc)
                   for mc in (0, 1))
    ct = wave.identification.control.stiffness_at(wave.forces.t, floor=False)
    assert ct.min() >= -1e-12 * ct.max()
    assert wave.K_mean < 0.6 * const.K_mean
