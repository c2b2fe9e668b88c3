"""The varying-stiffness generator: a control class outside both of the diagnosis's law
families (benchmarks/bench_diagnose.py's third family).

Truths: its formula written out by hand, and, with the stiffness swing and the third
harmonic off, the smooth law's own beat (travelling_wave_control), which the forward run
reaches by another path (the harmonic series of a SmoothControl).
"""

from __future__ import annotations

import numpy as np
import pytest

from cilia_core.errors import CiliaInputError
from cilia_core.laws import travelling_wave_control
from cilia_core.synthetic import generate_beat, varying_stiffness_control


def test_the_stiffness_wave_and_equilibria_are_the_formula():
    ctl = varying_stiffness_control(6, stiffness=4e4, swing=0.3, stiffness_lag=0.05)
    t = 0.37
    c, psi0 = ctl.at(t)
    tau = 0.15 + 0.05 * np.arange(6)
    assert c == pytest.approx(4e4 * (1 + 0.3 * np.sin(2 * np.pi * (t - tau))))
    smooth = travelling_wave_control(6)
    third = 0.15 * 0.3 * np.cos(3 * 2 * np.pi * (t - 0.04 * np.arange(6)))
    third[0] = 0.0  # the base hinge has no bend
    assert psi0 == pytest.approx(smooth.psi0_at(t)[0] + third, abs=1e-12)
    # the display samples are the same law at the interval midpoints, and c stays positive
    tm = (np.arange(ctl.n_intervals) + 0.5) / ctl.n_intervals
    assert ctl.c == pytest.approx(np.array([ctl.at(float(s))[0] for s in tm]))
    assert ctl.c.min() == pytest.approx(4e4 * 0.7, rel=1e-2) and ctl.c.max() <= 4e4 * 1.3
    with pytest.raises(CiliaInputError, match="swing"):
        varying_stiffness_control(6, swing=1.0)


def test_without_its_swing_and_third_harmonic_it_beats_as_the_smooth_law():
    """The forward run follows ``at(t)``: with both extras off, the beat is the smooth law's
    (3e-9 rad apart, measured); with the swing on, it is not (0.55 rad)."""
    plain = generate_beat(travelling_wave_control(6), frames_per_beat=40)
    same = generate_beat(varying_stiffness_control(6, swing=0.0, third_harmonic=0.0),
                         frames_per_beat=40)
    assert np.max(np.abs(same.phi_clean - plain.phi_clean)) < 1e-6
    swung = generate_beat(varying_stiffness_control(6, swing=0.4, third_harmonic=0.0),
                          frames_per_beat=40)
    assert np.max(np.abs(swung.phi_clean - plain.phi_clean)) > 0.1
