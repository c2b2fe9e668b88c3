"""Missing physics, end to end: hidden effects are found, nothing is found where none is hidden.

Beats are generated fresh (N = 8, 3 beats of 100 frames, 0.15° noise) once per session;
the shipped ``sample_data/hidden_*`` beats are checked against their sidecar truth.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cilia_core.diagnose import (
    HIDDEN_EFFECTS,
    Diagnosis,
    ErrorHistory,
    diagnose,
    hidden_effect_beat,
)

SAMPLES = Path(__file__).resolve().parent.parent / "sample_data"
HIDDEN = tuple(HIDDEN_EFFECTS)  # fluid_drag, quadratic_damping, cubic_stiffness


@pytest.fixture(scope="session")
def beats():
    """Freshly generated beats, one per hidden effect plus one without (cached)."""
    return {name: hidden_effect_beat(name, seed=11) for name in (*HIDDEN, None)}


@pytest.fixture(scope="session")
def diagnoses(beats):
    return {name: diagnose(b.trace) for name, b in beats.items()}


def test_generator_beats_are_periodic(beats):
    for beat in beats.values():
        cycles = beat.phi_clean.reshape(3, 100, -1)
        assert np.max(np.abs(np.diff(cycles, axis=0))) < 1e-5
        assert beat.trace.n_frames == 300 and beat.trace.n_rods == 8


@pytest.mark.parametrize("name", HIDDEN)
def test_each_hidden_effect_is_found(diagnoses, name):
    d = diagnoses[name]
    top = d.ranking[0]
    assert top.effect == name and top.significant
    truth = HIDDEN_EFFECTS[name]
    for coef, value in truth.items():
        assert top.coefficients[coef] == pytest.approx(value, rel=0.25)
    assert top.gain >= 0.25
    assert all(top.gain > s.gain for s in d.ranking[1:])
    assert top.error_after < 0.75 * top.error_before


def test_no_false_discovery(diagnoses):
    d = diagnoses[None]
    assert not any(s.significant for s in d.ranking)
    assert d.best is None
    assert max(s.gain for s in d.ranking) < 0.05


def test_where_it_fails_maps_and_flags(diagnoses):
    d = diagnoses["fluid_drag"]
    assert d.force_residual.shape == (20, 8) and np.all(np.isfinite(d.force_residual))
    assert d.angle_error is not None and d.angle_error.shape == (20, 8)
    assert d.phase_bins[0] == 0 and d.phase_bins[-1] == 1
    kinds = {f.kind for f in d.flags}
    assert kinds <= {"c_at_zero", "c_at_max", "psi0_at_bound", "psi0_jump"}
    for f in d.flags:
        assert 1 <= f.rod <= 8 and (f.interval is None or 1 <= f.interval <= 50)


def test_json_has_the_contract_keys(diagnoses):
    js = json.loads(json.dumps(diagnoses["quadratic_damping"].to_json()))
    assert isinstance(js["error_metric"], str) and "held-out" in js["error_metric"]
    first = js["ranking"][0]
    for key in ("effect", "error_before", "error_after", "coefficients", "significant",
                "uncertainty"):
        assert key in first
    assert first["effect"] == "quadratic_damping" and first["significant"] is True
    assert js["history"][0]["n_params"] == 8 * 6


def test_adding_the_effect_refits_and_extends_the_history(beats, diagnoses):
    d0: Diagnosis = diagnoses["cubic_stiffness"]
    history = ErrorHistory()
    d0 = diagnose(beats["cubic_stiffness"].trace, history=history, simulate_angles=False)
    d1 = d0.add("cubic_stiffness")
    assert d1.effects == ("cubic_stiffness",) and len(history) == 2
    e0, e1 = history.entries
    assert e1.n_params == e0.n_params + 1 and e1.error < 0.75 * e0.error
    assert "cubic_stiffness" not in [s.effect for s in d1.ranking]
    assert d1.coefficients["cubic_stiffness"]["k3"] == pytest.approx(1.5e4, rel=0.25)
    assert not any(s.significant and s.gain > 0.25 for s in d1.ranking)


def test_shipped_hidden_beats_match_their_truth():
    from cilia_core.formats import load_trace

    files = sorted(SAMPLES.glob("hidden_*.csv"))
    assert len(files) >= 4
    for path in files:
        truth = json.loads(path.with_suffix(".json").read_text())
        d = diagnose(load_trace(path), simulate_angles=False)
        if truth["effect"] is None:
            assert d.best is None
        else:
            assert d.best is not None and d.best.effect == truth["effect"]
            for coef, value in truth["coefficients"].items():
                assert d.best.coefficients[coef] == pytest.approx(value, rel=0.25)


def test_free_law_and_bad_inputs(beats):
    from cilia_core.errors import CiliaInputError

    tr = beats[None].trace
    d = diagnose(tr, control="free", n_intervals=10, candidates=("quadratic_damping",),
                 simulate_angles=False)
    assert d.law == "free" and len(d.ranking) == 1
    with pytest.raises(CiliaInputError, match="control law"):
        diagnose(tr, control="wobbly")
    with pytest.raises(CiliaInputError, match="unknown effect"):
        diagnose(tr, effects=("nonsense",))
