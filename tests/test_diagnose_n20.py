"""Issue 10 at N = 20: nothing significant on null beats of either control-law family.

The beats are the benchmark matrix's nulls (``benchmarks/bench_diagnose.py``): N = 20,
3 beats, made once without noise under the smooth law (M = 2, recorded from 0.21 of its
cycle) and under the paper's law (c and ψ⁰ piecewise constant on 10 intervals, each rod's
stiffness chain resetting at its own ψ maximum, recorded from 0.37 of its cycle, so its
switch grid is not the analysis grid; made here by ``synthetic.paper_law_beat``, within
1e-5 rad of the matrix's beat, the periodicity tolerance). Each draw adds fresh Gaussian angle noise, seeded
1000 + draw as in the matrix, and is diagnosed as ``cilia diagnose`` does by default
(the law chosen by the criterion, calibrated with 100 null beats per screened effect; the
screen alone, ``--fast``, passes drag on draw 3 of the smooth law). A miss costs nothing
here; any significant effect is a false discovery.
"""

from __future__ import annotations

import numpy as np
import pytest

from cilia_core.diagnose import diagnose
from cilia_core.effects import make_effect
from cilia_core.laws import travelling_wave_control
from cilia_core.synthetic import generate_beat, paper_law_beat
from cilia_core.trace import make_trace
from cilia_core.trajectory import REFINE_RUNS

N_RODS = 20
#: (frames per beat, noise in degrees, draws): the done-when quality, and hand-trace quality
QUALITIES = ((100, 0.1, range(5)), (13, 1.0, range(2)))


def null_beat(family: str, fpb: int):
    """The noise-free null beat of a family at ``fpb`` frames per beat (3 beats)."""
    if family == "smooth":
        return generate_beat(travelling_wave_control(N_RODS), frames_per_beat=fpb, n_beats=3,
                             noise_deg=0.0, phase_offset=0.21)
    return paper_law_beat(N_RODS, frames_per_beat=fpb, noise_deg=0.0)


@pytest.mark.parametrize("family", ["smooth", "paper"])
@pytest.mark.parametrize(("fpb", "noise_deg", "draws"), QUALITIES, ids=["100-frames", "13-frames"])
def test_no_false_discovery_on_n20_nulls(family, fpb, noise_deg, draws):
    beat = null_beat(family, fpb)
    assert beat.phi_clean.shape == (3 * fpb, N_RODS)
    for draw in draws:
        rng = np.random.default_rng(1000 + draw)
        phi = beat.phi_clean + np.deg2rad(noise_deg) * rng.standard_normal(beat.phi_clean.shape)
        d = diagnose(make_trace(beat.trace.time, phi, period=beat.trace.period), n_jobs=2,
                     calibrate=True, seed=draw)
        assert d.calibration["calibrated"]
        effects = [s for s in d.ranking if s.kind == "effect"]
        assert len(effects) == 6  # every effect of the library was tried
        assert not any(s.significant for s in effects), (family, fpb, draw, d.summary())
        assert d.best is None
        if fpb == 100:  # the law family is chosen from the data (at 13 frames the paper's
            # law is not resolved: the matrix's choice there is smooth M = 3)
            assert d.control["law"] == ("free" if family == "paper" else "smooth"), d.control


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


def test_refined_diagnosis_finds_the_damping_the_plain_one_misses(smooth_damped_beat):
    """Draw 3 of the matrix's smooth-law quadratic damping: the inverse method's control
    from the noisy training beats leaves an error as large as the effect, and fluid drag
    ranks above quadratic damping; refined by output error, the damping is first."""
    tr = _noisy(smooth_damped_beat, 3)
    plain = diagnose(tr, n_jobs=2, control="smooth")
    top = [s for s in plain.ranking if s.kind == "effect"][0]
    assert not (top.effect == "quadratic_damping" and top.significant
                and top.coefficients["b2"] == pytest.approx(250.0, rel=0.15)), plain.summary()
    d = diagnose(tr, n_jobs=2, control="smooth", refine=REFINE_RUNS)
    effects = [s for s in d.ranking if s.kind == "effect"]
    assert d.best is not None and d.best.effect == "quadratic_damping", d.summary()
    assert effects[0].significant and not effects[0].confounded_with, d.summary()
    assert effects[0].coefficients["b2"] == pytest.approx(250.0, rel=0.15)  # measured: 254.3
    # viscoelastic memory, another dissipation, passes this uncalibrated screen too (with
    # smooth M = 3, measured +24% over M = 4); it is told apart: a 10% higher error
    for s in effects[1:]:
        assert not s.significant or s.error_after > 1.1 * effects[0].error_after, d.summary()
    assert d.params["refine"] == REFINE_RUNS and "refined" in d.error_metric


def test_refined_diagnosis_of_a_null_finds_nothing():
    d = diagnose(_noisy(null_beat("smooth", 100), 0), n_jobs=2, control="smooth",
                 refine=REFINE_RUNS)
    effects = [s for s in d.ranking if s.kind == "effect"]
    assert len(effects) == 6 and not any(s.significant for s in effects), d.summary()
