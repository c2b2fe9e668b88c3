"""The coefficient ± of a found effect, against the spread of θ over independent noise draws.

The truth here is Monte Carlo: a smooth-law beat with hidden quadratic damping (N = 8,
b2 = 250, 3 beats × 100 frames) gets 12 independent draws of 0.1° noise, and θ is fitted
on each exactly as a diagnosis fits it. The standard deviation of those 12 estimates is
what a ± should say (measured 20.1). The parametric bootstrap of one draw
(:mod:`cilia_core.uncertainty`) must come near it; the θ search's Gauss–Newton ±
(measured 3.1) does not, which is why calibrated diagnoses bootstrap it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cilia_core.calibrate import estimate_noise
from cilia_core.diagnose import beat_index, diagnose
from cilia_core.effects import make_effect
from cilia_core.errors import CiliaInputError
from cilia_core.smoothing import fold_phase, smooth_periodic
from cilia_core.synthetic import hidden_effect_beat
from cilia_core.trace import make_trace
from cilia_core.trajectory import LawSpec
from cilia_core.uncertainty import bootstrap_coefficients

SAMPLES = Path(__file__).resolve().parent.parent / "sample_data"
EFFECT, TRUE_B2, NOISE_DEG, DRAWS = "quadratic_damping", 250.0, 0.1, 12
SPEC = LawSpec("smooth", 2)


@pytest.fixture(scope="module")
def beat():
    return hidden_effect_beat(EFFECT, {"b2": TRUE_B2}, n_rods=8, noise_deg=0.0)


def draw(beat, k: int):
    rng = np.random.default_rng(1000 + k)
    phi = beat.phi_clean + np.deg2rad(NOISE_DEG) * rng.standard_normal(beat.phi_clean.shape)
    return make_trace(beat.trace.time, phi, period=beat.trace.period)


def fast(tr):
    return diagnose(tr, control="smooth", law_size=2, candidates=[EFFECT], simulate_angles=False,
                    n_jobs=2).ranking[0]


@pytest.fixture(scope="module")
def spread(beat):
    """b2 fitted on 12 independent noise draws, and the Gauss–Newton ± of each."""
    fits = [fast(draw(beat, k)) for k in range(DRAWS)]
    assert all(f.effect == EFFECT and f.significant for f in fits)
    return (np.array([f.coefficients["b2"] for f in fits]),
            np.array([f.uncertainty["b2"] for f in fits]))


def boot(tr, theta, **kw):
    phase = fold_phase(tr.time, tr.period)
    bidx, complete = beat_index(tr.time, tr.period)
    whole = smooth_periodic(phase, tr.phi)
    sigma = estimate_noise(phase, tr.phi, smooth=whole).noise_rad
    return bootstrap_coefficients(phase, tr.phi, bidx, complete, SPEC, make_effect(EFFECT),
                                  np.asarray(theta, dtype=float), damping=5000.0, sigma=sigma,
                                  whole=whole, **kw)


def test_bootstrap_se_matches_the_spread_over_noise_draws(beat, spread):
    b2, gn = spread
    sd = float(np.std(b2, ddof=1))
    assert abs(np.mean(b2) - TRUE_B2) < 2 * sd  # the estimates scatter about the truth
    tr = draw(beat, 0)
    bt = boot(tr, [b2[0]], n_boot=20, jobs=2)
    assert bt.ok and bt.settled and bt.failed == 0 and len(bt.replicates) == 20, bt.message
    # 12 draws know their SD to about ±20%, 20 replicates theirs to about ±16%
    assert 0.6 < bt.se["b2"] / sd < 1.6, (bt.se, sd)
    assert np.median(gn) < sd / 3  # the Gauss–Newton ± understates it (measured 6.4×)
    assert bt.distance_rad < np.deg2rad(2 * NOISE_DEG)  # the fitted model's beat is the data's


def test_bootstrap_does_not_depend_on_the_workers_and_keeps_to_its_budget(beat):
    tr = draw(beat, 1)
    one, two = boot(tr, [250.0], n_boot=6, jobs=1), boot(tr, [250.0], n_boot=6, jobs=2)
    assert one.replicates == two.replicates and one.se == two.se
    none = boot(tr, [250.0], n_boot=6, budget=0.0)
    assert not none.ok and np.isnan(none.se["b2"]) and "budget" in none.message


def test_a_calibrated_diagnosis_reports_the_bootstrap_se(beat):
    tr = draw(beat, 0)
    d = diagnose(tr, control="smooth", law_size=2, candidates=[EFFECT], simulate_angles=False,
                 calibrate=True, n_null=30, alpha=0.05, n_jobs=2, n_boot=8)
    top = d.ranking[0]
    assert top.significant and top.uncertainty_method == "bootstrap", d.summary()
    rec = d.calibration["coefficients"][EFFECT]
    assert rec["ok"] and top.uncertainty["b2"] == pytest.approx(rec["se"]["b2"])
    assert len(rec["replicates"]) == 8
    js = d.to_json()
    assert js["ranking"][0]["uncertainty_method"] == "bootstrap"
    assert "parametric bootstrap" in d.summary()
    # without the bootstrap the ± is the search's own, and the result says which it is
    gn = diagnose(tr, control="smooth", law_size=2, candidates=[EFFECT], simulate_angles=False,
                  calibrate=True, n_null=30, alpha=0.05, n_jobs=2, n_boot=0)
    assert gn.ranking[0].uncertainty_method == "gauss-newton" and "coefficients" not in gn.calibration
    assert "Gauss–Newton" in gn.summary()
    with pytest.raises(CiliaInputError, match="n_boot"):
        diagnose(tr, calibrate=True, n_boot=3)


def test_cli_passes_the_coefficient_draws_and_refuses_a_bad_count(diagnose_spy, monkeypatch, capsys):

    import cilia_core.cli as cli

    seen = diagnose_spy
    sample = str(SAMPLES / "hidden_2.csv")
    assert cli.main(["diagnose", sample, "--coefficient-draws", "7", "--no-progress"]) in (0, 1)
    assert seen["n_boot"] == 7 and seen["calibrate"] is True
    out = capsys.readouterr().out
    assert "coefficient ±: the θ search's Gauss–Newton error" in out  # uncalibrated by the spy
    monkeypatch.undo()  # the real diagnose: its own check refuses the count
    assert cli.main(["diagnose", sample, "--coefficient-draws", "2", "--no-progress"]) == 2
    assert "n_boot" in capsys.readouterr().err
