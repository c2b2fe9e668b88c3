"""Detectability (issue 13): the 80%-power size of each effect, by simulation.

Truths: power curves written out by hand (for the crossing and the next sizes), the screen's
own rule applied by hand (for ``is_found``), a misfit that grows exactly as s² (for the first
guess), and a shipped beat whose hidden effect and noise are known (hidden_3: quadratic
damping b2 = 250 at 0.15°, found by the diagnosis) for the whole computation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cilia_core.calibrate import ReplicateScore
from cilia_core.detect import first_guess, is_found, next_scales, power_crossing
from cilia_core.null_test import STOP_MIN_REPLICATES

SAMPLES = Path(__file__).resolve().parent.parent / "sample_data"


def test_power_crossing_interpolates_the_80_percent_point_in_log_size():
    # 2/8 at s = 1, 8/8 at s = 4: 0.8 lies 0.55/0.75 of the way in log s
    s80, status = power_crossing([1.0, 4.0], [2, 8], 8)
    assert status == "estimated"
    assert s80 == pytest.approx(np.exp(np.log(4.0) * (0.8 - 0.25) / (1.0 - 0.25)))
    # a dip at a larger size is noise: power is made monotone (0.75, 0.625, 1 → 0.75, 0.75, 1)
    # before the crossing is read, so it lies 0.2 of the way from 2 to 4
    s_dip, status = power_crossing([1.0, 2.0, 4.0], [6, 5, 8], 8)
    assert status == "estimated" and s_dip == pytest.approx(2.0 * 2.0**0.2)
    assert power_crossing([1.0, 2.0], [8, 8], 8) == (1.0, "below_range")
    assert power_crossing([1.0, 2.0], [0, 6], 8) == (2.0, "above_range")


def test_next_sizes_extend_the_range_or_split_the_bracket():
    assert next_scales([1.0, 2.0], [8, 8], 8) == [0.25, 0.5]
    assert next_scales([1.0, 2.0], [0, 3], 8) == [4.0, 8.0]
    assert next_scales([1.0, 4.0], [0, 8], 8) == [pytest.approx(2.0)]
    assert next_scales([1.0, 1.2], [0, 8], 8) == [], "bracket within 1.35: resolved"


def _rep(lam, gain=0.5, folds=3, n_obs=1000):
    return ReplicateScore(lam=lam, gain=gain, folds_improved=folds, n_folds=3, n_obs=n_obs)


def test_a_draw_is_found_only_when_the_screen_and_the_corrected_test_both_pass():
    null = list(np.linspace(0.0, 40.0, 19))  # 19 null replicates, the largest Λ 40
    kw = dict(n_coef=1, min_gain=0.25, min_delta_ic=10.0, alpha=0.01, n_tests=6, inflation=1.0)
    assert is_found(_rep(500.0), null, **kw)
    assert not is_found(_rep(500.0, gain=0.2), null, **kw), "below the gain floor"
    assert not is_found(_rep(500.0, folds=2), null, **kw), "not in every fold"
    # ΔIC = −Λ + log n: Λ = 15 gives ΔIC ≈ −8.1, above −10
    assert not is_found(_rep(15.0), null, **kw)
    # inside the null replicates the empirical p is ≥ 1/20, times 6 tests: never below 0.01
    assert not is_found(_rep(39.0), null, **kw)
    assert not is_found(None, null, **kw) and not is_found(_rep(np.nan), null, **kw)


def test_first_guess_inverts_a_misfit_that_grows_as_s_squared():
    r0, n, g = 2.0, 1000, 0.25
    need = r0 * (1 / (1 - g) ** 2 - 1)
    m0, c = 0.3, 0.05  # misfit(s) = m0 + c s²
    misfits = {s: m0 + c * s**2 for s in (1.0, 8.0)}
    s = first_guess(m0, misfits, base_rss=r0, n_obs=n, n_coef=1, min_gain=g, min_delta_ic=10.0)
    assert s == pytest.approx(np.sqrt(need / c), rel=1e-9)
    assert first_guess(None, misfits, base_rss=r0, n_obs=n, n_coef=1, min_gain=g, min_delta_ic=10) is None
    assert first_guess(m0, {1.0: m0, 8.0: None}, base_rss=r0, n_obs=n, n_coef=1, min_gain=g,
                       min_delta_ic=10.0) is None, "no misfit above the null's: no guess"


@pytest.mark.slow
def test_without_the_early_stop_every_null_beat_asked_for_is_drawn():
    """hidden_3 again, with ``stop_early=False``: where the sequential rule stops at 50 (the
    test below), all 60 asked for are drawn, and the p and the verdict line say so. The first
    50 null beats have the same seeds in both runs, so the p from 60 can differ from the
    stopped run's only by what the last 10 add: the verdict stays significant."""
    from cilia_core.diagnose import diagnose
    from cilia_core.formats import load_trace

    tr = load_trace(SAMPLES / "hidden_3.csv")
    kw = dict(control="smooth", law_size=2, candidates=("quadratic_damping",),
              simulate_angles=False, calibrate=True, n_null=60, n_boot=0, n_jobs=2)
    d = diagnose(tr, stop_early=False, **kw)
    top, cal = d.ranking[0], d.calibration
    assert top.effect == "quadratic_damping" and top.significant, d.summary()
    assert cal["stop_early"] is False and cal["tests"]["quadratic_damping"]["replicates"] == 60
    assert cal["replicates_run"] == 60 and cal["incomplete"] == []
    assert "stopped after" not in top.p_method, top.p_method
    assert "calibrated, 60 null beats per screened effect (60 run)" in d.summary()
    assert d.to_json()["calibration"]["stop_early"] is False
    stopped = diagnose(tr, **kw)  # the default: the significant-side stop at 50
    assert stopped.calibration["tests"]["quadratic_damping"]["replicates"] == STOP_MIN_REPLICATES
    assert "up to 60 null beats per screened effect (50 run)" in stopped.summary()
    t_all, t_cut = cal["tests"]["quadratic_damping"], stopped.calibration["tests"]["quadratic_damping"]
    assert t_all["lambda"] == t_cut["lambda"]
    assert t_all["null_max"] >= t_cut["null_max"]  # the same first 50, and 10 more
    assert stopped.ranking[0].p_adjusted < 0.01 and top.p_adjusted < 0.01


@pytest.mark.slow
def test_p_value_and_detectability_on_a_beat_of_known_noise_and_effect():
    """hidden_3: quadratic damping b2 = 250 at 0.15° noise (smooth law, 100 frames/beat).

    The calibrated p-value must be below alpha. Its Λ lies so far beyond the null beats
    that the sequential rule stops at the first 50 of the 100 asked for (the rest could
    not change the verdict), and says so in ``p_method``. The 80%-power size
    must lie below the hidden 250 (the trace shows it) and be positive, and the draws are
    simulated at the trace's noise estimate, which must match the known 0.15°.
    """
    from cilia_core.diagnose import diagnose
    from cilia_core.formats import load_trace

    tr = load_trace(SAMPLES / "hidden_3.csv")
    d = diagnose(tr, control="smooth", law_size=2, candidates=("quadratic_damping",),
                 simulate_angles=False, calibrate=True, n_null=100, detect=True, detect_replicates=4)
    top = d.ranking[0]
    assert top.effect == "quadratic_damping" and top.significant, d.summary()
    assert top.p_value is not None and top.p_adjusted < 0.01
    assert d.calibration["tests"]["quadratic_damping"]["replicates"] == STOP_MIN_REPLICATES == 50
    assert "stopped after 50 of 100: the rest could not reach Λ" in top.p_method, top.p_method
    assert d.calibration["replicates_run"] == 50
    assert "calibrated" in d.calibration_text()
    det = d.calibration["detectability"]["quadratic_damping"]
    assert det["status"] == "estimated", det
    b2 = top.detectable_above["b2"]
    assert 0 < b2 < 250, det
    assert "quadratic damping below b2" in top.detectability and "not found by this diagnosis" in top.detectability
    assert 0.85 * 0.15 <= np.rad2deg(d.calibration["noise_rad"]) <= 1.2 * 0.15
    js = d.to_json()
    assert js["ranking"][0]["detectable_above"] == pytest.approx({"b2": b2})
    assert top.detectability in d.summary(), "the CLI's table says it in words"


def test_cli_asks_for_the_detectability_and_prints_it(diagnose_spy, capsys):
    """`cilia diagnose --detectability --detect-draws 6` reaches diagnose(detect=True, ...)."""
    import cilia_core.cli as cli

    seen = diagnose_spy
    rc = cli.main(["diagnose", str(SAMPLES / "hidden_2.csv"), "--detectability", "--detect-draws", "6",
                   "--no-progress"])
    assert rc in (0, 1)
    assert seen["detect"] is True and seen["detect_replicates"] == 6 and seen["calibrate"] is True
    seen.clear()
    cli.main(["diagnose", str(SAMPLES / "hidden_2.csv"), "--fast", "--no-progress"])
    assert seen["detect"] is False and seen["calibrate"] is False
    capsys.readouterr()


def test_the_limit_is_said_in_words_for_each_outcome():
    from cilia_core.detect import Detectability

    kw = dict(effect="fluid_drag", detectable_above={"xi_t": 3.0, "xi_n": 6.0},
              reference={"xi_t": 1.0, "xi_n": 2.0}, scales=(2.0, 4.0), found=(2, 8), replicates=8,
              null_replicates=19, law="smooth M=2", guess=3.0, alpha=0.01)
    est = Detectability(status="estimated", **kw)
    assert est.sentence() == ("fluid drag below xi_t ≈ 3, xi_n ≈ 6 is not found by this diagnosis in "
                              "this trace (80% power at alpha 0.01; the limit of its test, the data "
                              "may hold more)")
    assert est.to_json()["sentence"] == est.sentence()
    low = Detectability(status="below_range", **kw)
    assert low.sentence().startswith("fluid drag is found even at xi_t ≈ 3, xi_n ≈ 6")
    high = Detectability(status="above_range", **{**kw, "detectable_above": None})
    assert high.sentence() == ("fluid drag is not found by this diagnosis in this trace even at "
                               "xi_t ≈ 4, xi_n ≈ 8, the largest size simulated")
