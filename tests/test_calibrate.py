"""The calibrated test (issue 13): noise estimate, p-values, Holm, and the calibrated diagnosis.

Truths: shipped beats of known noise (sample_data/hidden_*.json), scipy's χ² distribution
for the tail approximation, Holm's definition written out by hand, and beats whose hidden
effect (or its absence) is known.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from cilia_core.calibrate import beyond_reach, bootstrap_p_value, estimate_noise, holm_adjust
from cilia_core.diagnose import RANKING_SHARE, diagnose
from cilia_core.formats import load_trace
from cilia_core.null_test import STOP_MIN_REPLICATES, stop_rule
from cilia_core.pipeline import resolve_period
from cilia_core.smoothing import fold_phase

SAMPLES = Path(__file__).resolve().parent.parent / "sample_data"


@pytest.mark.parametrize("name", ["hidden_3", "hidden_5", "hidden_8"])
def test_noise_estimate_on_beats_of_known_noise(name):
    truth = json.loads((SAMPLES / f"{name}.json").read_text())["noise_deg"]
    tr = load_trace(SAMPLES / f"{name}.csv")
    per, _ = resolve_period(tr, None)
    est = np.rad2deg(estimate_noise(fold_phase(tr.time, per), tr.phi).noise_rad)
    # requirement: the noise the p-values rest on is right within 20% (a cautious, high
    # estimate is allowed a little more room than a low one)
    assert 0.85 * truth <= est <= 1.2 * truth, (name, est, truth)


def test_empirical_p_value_inside_the_replicates():
    null = np.arange(1.0, 100.0)  # 99 replicates
    p, how = bootstrap_p_value(49.5, null)
    assert p == pytest.approx((1 + 50) / 100) and "empirical" in how
    assert bootstrap_p_value(0.0, null)[0] == 1.0


def test_tail_p_value_follows_a_scaled_chi2():
    rng = np.random.default_rng(3)
    a, nu = 3.0, 2.0
    null = a * rng.chisquare(nu, size=400)
    for q in (1e-4, 1e-6):
        x = a * stats.chi2.isf(q, nu)
        assert x > null.max()
        p, how = bootstrap_p_value(x, null)
        assert "scaled χ²" in how
        assert q / 3 < p < 3 * q, (q, p)


def test_no_spread_falls_back_to_the_likelihood_ratio_tail():
    p, how = bootstrap_p_value(30.0, np.zeros(50), df=1, inflation=2.0)
    assert "no spread" in how
    assert p == pytest.approx(stats.chi2.sf(15.0, 1))
    # a failed replicate (inf) counts as a null beat that did as well
    assert bootstrap_p_value(30.0, [np.inf, 0.0, 1.0])[0] == pytest.approx(2 / 4)


def test_holm_adjustment_by_its_definition():
    p = [0.01, 0.04, 0.03, None]
    # sorted raw: 0.01, 0.03, 0.04, 1 (untested) with m = 4: 0.04, 0.09, max(0.09, 0.08), 1
    adj = holm_adjust(p)
    assert adj[:3] == pytest.approx([0.04, 0.09, 0.09])
    assert adj[3] is None


def _sequential_verdict(obs, null, *, n_tests=6, alpha=0.01, df=2):
    """The calibration's verdict from the first k of ``null`` where its stop rule settles."""
    for k in range(1, null.size + 1):
        state = stop_rule(obs, list(null[:k]), n_null=null.size, alpha=alpha, n_tests=n_tests,
                          df=df, inflation=1.0)
        if state != "open":
            break
    p, _ = bootstrap_p_value(obs, null[:k], df=df)
    return p * n_tests < alpha, k, state


def test_the_significant_side_stop_gives_the_full_runs_verdict_on_scaled_chi2_nulls():
    """Stopping once Λ is far beyond the first null beats must not change the verdict.

    Null Λ drawn from a·χ²_ν (a skewed ν = 1, and ν = 10), 100 replicates per run, the
    observed Λ at a known true tail p. The full run's verdict (Holm over 6 at 0.01, all 100
    drawn) and the sequential one must agree on at least 97% of 120 runs per case, and the
    runs must really stop early (at STOP_MIN_REPLICATES in the median) where Λ is far out.
    """
    rng = np.random.default_rng(11)
    for a, nu in ((3.0, 1.0), (2.0, 10.0)):
        for q in (1e-3, 1e-4, 1e-10):
            obs = a * stats.chi2.isf(q, nu)
            agree, ks = 0, []
            for _ in range(120):
                null = a * rng.chisquare(nu, 100)
                full = bootstrap_p_value(obs, null, df=2)[0] * 6 < 0.01
                seq, k, _ = _sequential_verdict(obs, null)
                agree += seq == full
                ks.append(k)
            assert agree >= 0.97 * 120, (a, nu, q, agree)
            if q == 1e-10:
                assert np.median(ks) == STOP_MIN_REPLICATES, (a, nu, ks)


#: the null Λ of a chord-refined calibration (smooth-law damping, N = 20, draw 2 of the
#: matrix), in seed order, against its observed Λ: a heavy tail, four beats near 2200
#: among values mostly below 300, the first of them the 21st
HEAVY_NULL = [
    0.0, 164.7, 6.3, 3.8, 37.4, 3.8, 0.0, 8.2, 5.4, 0.0, 19.8, 0.0, 0.0, 0.0, 0.0, 0.0, 5.6, 0.0,
    70.1, 0.0, 2233.6, 291.1, 85.4, 84.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.4, 53.0, 0.0,
    20.2, 0.0, 119.8, 259.4, 23.3, 0.0, 0.0, 0.0, 0.0, 2246.6, 29.9, 33.8, 0.0, 0.0, 0.0, 0.0, 138.2,
    149.7, 59.2, 162.2, 0.0, 15.0, 183.6, 98.2, 6.0, 171.5, 445.5, 2155.6, 35.7, 0.0, 112.5, 53.7,
    0.0, 45.3, 0.0, 35.3, 10.2, 73.8, 0.0, 145.8, 4.3, 0.0, 22.2, 0.0, 80.1, 2023.4, 0.0, 179.5, 0.0,
    35.5, 0.0, 36.9, 13.6, 554.5, 95.0, 0.0, 0.0, 49.2, 12.1, 0.0, 34.9, 284.6, 0.0, 3.9, 0.0]
HEAVY_OBS = 6190.49


def test_a_heavy_tail_that_the_first_null_beats_hide_is_not_cut_short():
    """The measured chord-refined null above: its first 20 beats reach only 165, and a stop
    there (the rule's first minimum) put p at 8e-32 where all 100 give 2.4e-4. The rule
    must not stop before the outliers show, and must give the full run's p."""
    seq, k, state = _sequential_verdict(HEAVY_OBS, np.array(HEAVY_NULL), df=1)
    full, _ = bootstrap_p_value(HEAVY_OBS, HEAVY_NULL, df=1)
    assert k >= 90, (k, state)
    assert bootstrap_p_value(HEAVY_OBS, HEAVY_NULL[:k], df=1)[0] == pytest.approx(full, rel=0.05)
    assert seq and full * 6 < 0.01


def test_the_stop_rule_by_its_cases():
    k = STOP_MIN_REPLICATES
    null = list(np.linspace(0.0, 10.0, k))
    kw = dict(n_null=100, alpha=0.01, n_tests=6, df=1, inflation=1.0)
    assert stop_rule(1e4, null, **kw) == "beyond"
    assert stop_rule(1e4, null[:-1], **kw) == "open", "fewer than STOP_MIN_REPLICATES"
    assert stop_rule(5.0, null, **kw) == "reached"
    assert stop_rule(1e4, null + [np.nan], **kw) == "reached", "a failed beat counts as reaching"
    assert stop_rule(12.0, null, **kw) == "open", "beyond, but not by enough"
    assert stop_rule(1e4, null, **(kw | {"n_null": k})) == "done"
    p_c, risk = beyond_reach(25.0, null, n_total=100)
    assert p_c >= bootstrap_p_value(25.0, null)[0], "the conservative tail is no smaller"
    assert risk == pytest.approx(1 - (1 - p_c) ** (100 - k))


CHEAP = ("fluid_drag", "quadratic_damping", "cubic_stiffness")


@pytest.fixture(scope="module")
def hand_null_calibrated():
    """hidden_8 (the paper's law, no effect, 13 frames per beat and 1°), calibrated on 2 workers.

    The progress reports it made are kept on the result as ``reports``.
    """
    tr = load_trace(SAMPLES / "hidden_8.csv")
    reports: list[tuple[float, str]] = []
    d = diagnose(tr, candidates=CHEAP, simulate_angles=False, calibrate=True, n_null=100, n_jobs=2,
                 progress=lambda f, t: reports.append((f, t)))
    d.reports = reports
    return d


@pytest.mark.slow
def test_calibration_removes_the_false_discovery_on_a_hand_quality_paper_null(hand_null_calibrated):
    """hidden_8: the paper's law, no effect, 13 frames per beat and 1°.

    The uncalibrated screen calls an effect significant here; the calibrated test must not.
    """
    cal = hand_null_calibrated
    # `screened` is the uncalibrated verdict (what --fast says) of the same run
    assert any(s.screened for s in cal.ranking if s.kind == "effect"), cal.summary()
    assert cal.calibration["calibrated"]
    assert cal.calibration["incomplete"] == [], "settled by the null beats, not by the time budget"
    assert not any(s.significant for s in cal.ranking if s.kind == "effect"), cal.summary()
    screened = [s for s in cal.ranking if s.p_value is not None]
    assert screened and all(s.p_adjusted >= 0.01 for s in screened)
    js = cal.to_json()
    assert js["noise_rad"] == pytest.approx(cal.calibration["noise_rad"])
    assert all("p_value" in r for r in js["ranking"])


@pytest.mark.slow
def test_null_beats_do_not_depend_on_which_worker_finishes_first(hand_null_calibrated):
    """The null beats are drawn on one pool as workers free, and each effect is settled at a
    replicate count read in seed order: in one process, the same replicates, Λ's and p's."""
    two = hand_null_calibrated
    one = diagnose(load_trace(SAMPLES / "hidden_8.csv"), candidates=CHEAP, simulate_angles=False,
                   calibrate=True, n_null=100, n_jobs=1)
    assert one.calibration["replicates_run"] == two.calibration["replicates_run"] > 0
    assert one.calibration["tests"] == two.calibration["tests"]
    assert ([(s.effect, s.p_value, s.p_adjusted, s.p_method) for s in one.ranking]
            == [(s.effect, s.p_value, s.p_adjusted, s.p_method) for s in two.ranking])


@pytest.mark.slow
def test_the_progress_bar_gives_the_calibration_its_share(hand_null_calibrated):
    """The CLI's and the app's ETA come from the fraction reported: the ranking takes at most
    RANKING_SHARE of the bar, the null beats the rest up to 0.98 less the coefficient
    bootstrap's BOOT_SHARE, and it never goes back."""
    from cilia_core.diagnose import BOOT_SHARE

    rep = hand_null_calibrated.reports
    fr = [f for f, _ in rep]
    assert fr == sorted(fr) and fr[-1] == 1.0
    null = [f for f, t in rep if t.startswith("null beat")]
    assert null, "the screen passed an effect, so null beats were drawn"
    before = [f for f, t in rep[: next(i for i, (_, t) in enumerate(rep) if t.startswith("null beat"))]]
    assert max(before) <= RANKING_SHARE
    assert RANKING_SHARE < null[0] and null[-1] == pytest.approx(0.98 - BOOT_SHARE)


# the p-value on an effect beat (hidden_3, p < alpha) is tested with its detectability in
# tests/test_detect.py: one calibrated diagnosis serves both


def test_fast_diagnosis_says_it_is_uncalibrated():
    tr = load_trace(SAMPLES / "hidden_2.csv")
    d = diagnose(tr, control="smooth", law_size=2, candidates=("quadratic_damping",),
                 simulate_angles=False)
    assert not d.calibration["calibrated"]
    assert "UNCALIBRATED" in d.summary()
    assert all(s.p_value is None for s in d.ranking)


def test_bad_calibration_options_are_refused():
    from cilia_core.errors import CiliaInputError

    tr = load_trace(SAMPLES / "hidden_2.csv")
    with pytest.raises(CiliaInputError, match="alpha"):
        diagnose(tr, calibrate=True, alpha=1.5)
    with pytest.raises(CiliaInputError, match="n_null"):
        diagnose(tr, calibrate=True, n_null=1)


def test_cli_fast_says_uncalibrated_and_writes_p_values_as_null(tmp_path, capsys):
    from cilia_core.cli import main

    out = tmp_path / "d.json"
    rc = main(["diagnose", str(SAMPLES / "hidden_2.csv"), "--fast", "--control", "smooth",
               "--law-size", "2", "--no-progress", "--json", str(out)])
    text = capsys.readouterr().out
    assert rc in (0, 1) and "UNCALIBRATED" in text
    js = json.loads(out.read_text())
    assert js["calibration"]["calibrated"] is False and js["noise_rad"] is None
    assert all(r["p_value"] is None for r in js["ranking"])


def test_cli_refuses_a_bad_alpha(capsys):
    from cilia_core.cli import main

    rc = main(["diagnose", str(SAMPLES / "hidden_2.csv"), "--alpha", "2", "--no-progress"])
    assert rc == 2 and "alpha" in capsys.readouterr().err


def test_a_tail_beyond_double_precision_is_floored_not_zero():
    rng = np.random.default_rng(5)
    p, how = bootstrap_p_value(1e6, 2.0 * rng.chisquare(2.0, size=100))
    assert p > 0 and p == pytest.approx(1e-300) and "scaled χ²" in how
    assert bootstrap_p_value(1e6, np.zeros(20), df=1)[0] > 0


def test_null_beats_far_from_the_trace_are_a_problem(monkeypatch):
    """hidden_3 (quadratic damping passes the screen): its null model runs within a small
    share of the beat's motion, so no problem; the same run with the null model's distance
    made 10 rad is ``null_model_unlike_data``, naming the effect and the law, and not ok."""
    import cilia_core.null_test as nt

    tr = load_trace(SAMPLES / "hidden_3.csv")
    kw = dict(control="smooth", law_size=2, candidates=("quadratic_damping",),
              simulate_angles=False, calibrate=True, n_null=20, n_boot=0, n_jobs=2)
    near = diagnose(tr, **kw)
    dist = near.calibration["null_distance_rad"]["smooth M=2"]
    assert 0 < dist and "null_model_unlike_data" not in [p.kind for p in near.problems]
    real = nt.null_motion
    monkeypatch.setattr(nt, "null_motion", lambda *a, **k: (real(*a, **k)[0], 10.0))
    far = diagnose(tr, **kw)
    probs = [p for p in far.problems if p.kind == "null_model_unlike_data"]
    assert len(probs) == 1 and not far.ok, far.problems
    assert "quadratic_damping" in probs[0].message and "smooth M=2" in probs[0].message
    assert "10 rad RMS from the trace" in probs[0].message
    assert far.to_json()["problems"][-1]["kind"] == "null_model_unlike_data"


def test_detectability_beats_from_a_far_null_model_are_a_problem_too(monkeypatch):
    """Detectability simulates its beats from the pair laws' null motions, including laws
    the calibration did not need (neighbour coupling does not pass hidden_3's screen): with
    every null motion made 10 rad from the trace, the problem names both uses."""
    import importlib

    import cilia_core.null_test as nt

    dg = importlib.import_module("cilia_core.diagnose")  # the module (the package exports the function)
    real = nt.null_motion
    far = lambda *a, **k: (real(*a, **k)[0], 10.0)  # noqa: E731
    monkeypatch.setattr(nt, "null_motion", far)
    monkeypatch.setattr(dg, "null_motion", far)
    d = diagnose(load_trace(SAMPLES / "hidden_3.csv"), control="smooth", law_size=2,
                 candidates=("quadratic_damping", "neighbour_coupling"), simulate_angles=False,
                 calibrate=True, n_null=20, n_boot=0, detect=True, detect_replicates=4, n_jobs=2)
    assert d.calibration["null_law"] == {"quadratic_damping": "smooth M=2"}
    assert d.calibration["detectability_null_law"] == {"quadratic_damping": "smooth M=2",
                                                       "neighbour_coupling": "smooth M=2"}
    assert d.calibration["detectability_null_distance_rad"] == {"smooth M=2": 10.0}
    probs = [p.message for p in d.problems if p.kind == "null_model_unlike_data"]
    assert len(probs) == 1 and not d.ok, d.problems
    assert "the null beats of quadratic_damping" in probs[0], probs[0]
    assert ("the beats detectability simulated for neighbour_coupling, quadratic_damping"
            in probs[0]), probs[0]
