"""Issue 10 at N = 20, refined by output error (``diagnose(refine=...)``): the smooth-law
damping the plain diagnosis misses is found by the chord form, and a null stays empty
under either method.

The beats are the benchmark matrix's (``benchmarks/bench_diagnose.py``), as in
``test_diagnose_n20.py``; this file is kept apart from that one so that pytest-xdist's
one-file-per-worker split can run the two on different cores.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_diagnose_n20 import N_RODS, null_beat

from cilia_core.diagnose import diagnose
from cilia_core.effects import make_effect
from cilia_core.laws import travelling_wave_control
from cilia_core.synthetic import generate_beat
from cilia_core.trace import make_trace
from cilia_core.trajectory import CHORD_RUNS, REFINE_RUNS


@pytest.fixture(scope="module")
def smooth_damped_beat():
    """The matrix's smooth-law beat with quadratic damping b2 = 250 (noise-free)."""
    extras = [make_effect("quadratic_damping").bind({"b2": 250.0}, n_rods=N_RODS)]
    return generate_beat(travelling_wave_control(N_RODS), extras=extras, frames_per_beat=100,
                         n_beats=3, noise_deg=0.0, phase_offset=0.21)


def _noisy(beat, draw: int, noise_deg: float = 0.1):
    rng = np.random.default_rng(1000 + draw)
    phi = beat.phi_clean + np.deg2rad(noise_deg) * rng.standard_normal(beat.phi_clean.shape)
    return make_trace(beat.trace.time, phi, period=beat.trace.period)


@pytest.fixture(scope="module")
def draw3(smooth_damped_beat):
    return _noisy(smooth_damped_beat, 3)


def test_plain_diagnosis_misses_the_damping_of_draw_3(draw3):
    """Draw 3 of the matrix's smooth-law quadratic damping: the inverse method's control
    from the noisy training beats leaves an error as large as the effect, and the damping
    is not found with its b2."""
    plain = diagnose(draw3, n_jobs=2, control="smooth")
    top = [s for s in plain.ranking if s.kind == "effect"][0]
    assert not (top.effect == "quadratic_damping" and top.significant
                and top.coefficients["b2"] == pytest.approx(250.0, rel=0.15)), plain.summary()


# measured b2: 247.9 (chord, 4 runs, in bench_diagnose.py); the Levenberg-Marquardt form
# (60 runs) finds it too, b2 254.3, but took 216 s of CI here, so that case is left to the
# benchmark; its steps are tested on small chains in test_refine.py, and its null below
def test_refined_diagnosis_finds_the_damping_the_plain_one_misses(draw3):
    """Refined by output error with the chord form, the damping of draw 3 is first."""
    d = diagnose(draw3, n_jobs=2, control="smooth", refine=CHORD_RUNS, refine_method="chord")
    effects = [s for s in d.ranking if s.kind == "effect"]
    assert d.best is not None and d.best.effect == "quadratic_damping", d.summary()
    assert effects[0].significant and not effects[0].confounded_with, d.summary()
    assert effects[0].coefficients["b2"] == pytest.approx(250.0, rel=0.15)
    # viscoelastic memory, another dissipation, passes this uncalibrated screen too (lm:
    # with smooth M = 3, measured +24% over M = 4); it is told apart, by a 10% higher
    # error, or explained by the damping in the stepwise test
    for s in effects[1:]:
        assert not s.significant or s.error_after > 1.1 * effects[0].error_after, d.summary()
    assert d.params["refine"] == CHORD_RUNS and d.params["refine_method"] == "chord"
    assert "refined" in d.error_metric


@pytest.mark.parametrize(("method", "runs"), [("lm", REFINE_RUNS), ("chord", CHORD_RUNS)])
def test_refined_diagnosis_of_a_null_finds_nothing(method, runs):
    d = diagnose(_noisy(null_beat("smooth", 100), 0), n_jobs=2, control="smooth",
                 refine=runs, refine_method=method)
    effects = [s for s in d.ranking if s.kind == "effect"]
    assert len(effects) == 6 and not any(s.significant for s in effects), d.summary()
