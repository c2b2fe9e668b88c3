"""Issue 10 at N = 20: nothing significant on null beats of any control-law family.

The beats are the benchmark matrix's nulls (``benchmarks/bench_diagnose.py``): N = 20,
3 beats, made once without noise
- under the smooth law (M = 2, recorded from 0.21 of its cycle);
- under a law that neither of the diagnosis's families holds
  (``synthetic.varying_stiffness_control``: c_i(t) swinging ±40% in a wave, ψ⁰_i(t) with
  3 harmonics, recorded from 0.29 of its cycle);
- under the paper's law (c and ψ⁰ piecewise constant on 10 intervals, each rod's stiffness
  chain resetting at its own ψ maximum, recorded from 0.37 of its cycle, so its switch grid
  is not the analysis grid; made here by ``synthetic.paper_law_beat``, within 1e-5 rad of
  the matrix's beat, the periodicity tolerance).

Each draw adds fresh Gaussian angle noise, seeded 1000 + draw as in the matrix, and is
diagnosed as ``cilia diagnose`` does by default (the law chosen by the criterion,
calibrated with up to 100 null beats per screened effect; the screen alone, ``--fast``,
passes drag on draw 3 of the smooth law and on draw 0 of the varying one at 13 frames). A
miss costs nothing here; any significant effect is a false discovery. The refined
diagnoses at N = 20 are in ``test_diagnose_n20_refined.py``, a file of their own so that
the two test workers share the load.
"""

from __future__ import annotations

import numpy as np
import pytest

from cilia_core.diagnose import diagnose
from cilia_core.laws import travelling_wave_control
from cilia_core.synthetic import generate_beat, paper_law_beat, varying_stiffness_control
from cilia_core.trace import make_trace

N_RODS = 20
#: (frames per beat, noise in degrees, draws): the done-when quality, and hand-trace quality
QUALITIES = ((100, 0.1, range(5)), (13, 1.0, range(2)))
#: the third family (not one the issue names) at 100 frames: 3 of the matrix's 5 draws, for
#: the CI budget (the other two took about 40 s; benchmarks/bench_diagnose.py runs all 5)
VARYING_DRAWS_100 = range(3)


def null_beat(family: str, fpb: int):
    """The noise-free null beat of a family at ``fpb`` frames per beat (3 beats)."""
    if family == "smooth":
        return generate_beat(travelling_wave_control(N_RODS), frames_per_beat=fpb, n_beats=3,
                             noise_deg=0.0, phase_offset=0.21)
    if family == "varying":
        return generate_beat(varying_stiffness_control(N_RODS), frames_per_beat=fpb, n_beats=3,
                             noise_deg=0.0, phase_offset=0.29)
    return paper_law_beat(N_RODS, frames_per_beat=fpb, noise_deg=0.0)


@pytest.mark.parametrize("family", ["smooth", "varying", "paper"])
@pytest.mark.parametrize(("fpb", "noise_deg", "draws"), QUALITIES, ids=["100-frames", "13-frames"])
def test_no_false_discovery_on_n20_nulls(family, fpb, noise_deg, draws):
    if family == "varying" and fpb == 100:
        draws = VARYING_DRAWS_100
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
        for s in effects:  # each says which test it failed; a screened one, its p
            assert s.verdict.startswith("not significant: "), s.verdict
            if s.screened:
                assert "Holm-adjusted p" in s.verdict or s.p_method in s.verdict, s.verdict
            assert f"  - {s.effect}: {s.verdict}" in d.summary()
        if fpb == 100:  # the law family is chosen from the data (at 13 frames the paper's
            # law is not resolved: the matrix's choice there is smooth M = 3); the varying
            # law's nearest family is the smooth one (M = 4 in the matrix)
            assert d.control["law"] == ("free" if family == "paper" else "smooth"), d.control
