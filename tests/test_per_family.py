"""``functional="per-family"``: every smooth law identified pointwise, every free law weak
(docs/model.md §5, item 3), through the diagnosis, its JSON and the CLI."""

from __future__ import annotations

import importlib
import json

import numpy as np
import pytest

from cilia_core.errors import CiliaInputError
from cilia_core.smoothing import smooth_periodic
from cilia_core.synthetic import generate_beat, varying_stiffness_control
from cilia_core.trajectory import FUNCTIONALS, Fold, LawSpec, functional_for, identify_control

dg = importlib.import_module("cilia_core.diagnose")  # the module (the package exports the function)

FREE, SMOOTH, WAVE = LawSpec("free", 10), LawSpec("smooth", 3), LawSpec("smooth", 4, c_harmonics=1)


@pytest.fixture(scope="module")
def beat():
    """N = 6, the benchmark's stiffness-wave law, 3 beats × 100 frames, 0.1° noise."""
    return generate_beat(varying_stiffness_control(6), frames_per_beat=100, n_beats=3,
                         noise_deg=0.1, seed=5, phase_offset=0.29)


def _law(ctl, t: np.ndarray) -> np.ndarray:
    """(c, ψ⁰) of a control: a smooth law's on the phases ``t``, a free law's per interval."""
    if hasattr(ctl, "d_at"):
        return np.stack([ctl.stiffness_at(t), ctl.psi0_at(t)])
    return np.stack([ctl.c, ctl.psi0])


def test_each_family_gets_its_own_functional():
    assert FUNCTIONALS == ("weak", "strong", "per-family")
    assert [functional_for(s, "per-family") for s in (FREE, SMOOTH, WAVE)] == ["weak", "strong",
                                                                               "strong"]
    for f in ("weak", "strong"):
        assert {functional_for(s, f) for s in (FREE, SMOOTH, WAVE)} == {f}
    with pytest.raises(CiliaInputError, match="per-family"):
        functional_for(FREE, "pointwise")


def test_the_control_is_the_strong_one_for_smooth_laws_and_the_weak_one_for_free_laws(beat):
    tr = beat.trace
    phase = np.mod(tr.time / (100 * (tr.time[1] - tr.time[0])), 1.0)  # 100 frames a beat
    fold = Fold(smooth_periodic(phase, tr.phi), phase, tr.phi, 5000.0)
    t = np.linspace(0.0, 1.0, 41)
    for spec in (FREE, SMOOTH, WAVE):
        got = {f: identify_control(fold, spec, functional=f) for f in FUNCTIONALS}
        want = "weak" if spec.law == "free" else "strong"
        other = "weak" if want == "strong" else "strong"
        np.testing.assert_array_equal(_law(got["per-family"], t), _law(got[want], t))
        # the two functionals do differ, so the equality above says which one was used
        assert np.max(np.abs(_law(got[other], t)[1] - _law(got[want], t)[1])) > 1e-4


def test_the_diagnosis_scores_each_law_under_its_family_functional(beat):
    """Each rung's held-out error under "per-family" is the one "strong" gives it (smooth
    laws) or "weak" gives it (free laws), and the JSON says which was used."""
    kw = dict(n_rods=6, calibrate=False, simulate_angles=False, candidates=("quadratic_damping",),
              law_c_harmonics=1)
    runs = {f: dg.diagnose(beat.trace, functional=f, **kw) for f in FUNCTIONALS}
    errors = {f: {s.label: s.error for s in d.laws} for f, d in runs.items()}
    mixed = runs["per-family"]
    for s in mixed.laws:
        want = "strong" if s.law == "smooth" else "weak"
        assert s.functional == want
        assert s.error == pytest.approx(errors[want][s.label], rel=1e-9)
    # the smooth laws predict the held-out beat better pointwise (README: 1.35–2.1× on the
    # benchmark's varying-law beats)
    assert errors["strong"]["smooth M=4"] < errors["weak"]["smooth M=4"]
    out = json.loads(json.dumps(mixed.to_json()))
    assert out["params"]["functional"] == "per-family"
    assert out["control"]["functional"] == ("weak" if mixed.control["law"] == "free" else "strong")
    assert {(e["law"], e["functional"]) for e in out["laws"]} == {("free", "weak"),
                                                                  ("smooth", "strong")}
    assert {e["functional"] for e in runs["weak"].to_json()["laws"]} == {"weak"}


def test_an_unknown_functional_is_refused_by_name(beat):
    with pytest.raises(CiliaInputError, match="unknown functional 'pointwise'.*'per-family'"):
        dg.diagnose(beat.trace, n_rods=6, calibrate=False, functional="pointwise")


def test_cli_per_family_reaches_diagnose(diagnose_spy, tmp_path):
    from pathlib import Path

    import cilia_core.cli as cli

    sample = Path(__file__).resolve().parents[1] / "sample_data" / "hidden_2.csv"
    assert cli.main(["diagnose", str(sample), "--fast", "--no-progress", "--json",
                     str(tmp_path / "d.json"), "--functional", "per-family"]) in (0, 1)
    assert diagnose_spy["functional"] == "per-family"
    out = json.loads((tmp_path / "d.json").read_text())
    assert out["params"]["functional"] == "per-family" and out["control"]["functional"] == "strong"


def test_the_null_beats_follow_the_same_functional(beat):
    """The calibration's null model (its control identified on the whole recording) is the
    pointwise one for a smooth law under "per-family", the weak one for a free law."""
    from cilia_core.calibrate import null_motion

    tr = beat.trace
    cycles = tr.time / (100 * (tr.time[1] - tr.time[0]))
    for spec, want in ((SMOOTH, "strong"), (FREE, "weak")):
        got = {f: null_motion(np.mod(cycles, 1.0), tr.phi, spec, damping=5000.0, functional=f,
                              cycles=cycles, sigma=np.deg2rad(0.1))[0]
               for f in FUNCTIONALS}
        np.testing.assert_array_equal(got["per-family"], got[want])
        other = "weak" if want == "strong" else "strong"
        assert np.max(np.abs(got[other] - got[want])) > 1e-5
