"""The smooth law with c(t) varying (docs/model.md §4): its place in the ladder, the JSON,
the CLI and the stepwise add, on beats whose stiffness truly varies."""

from __future__ import annotations

import importlib
import json

import numpy as np
import pytest

from cilia_core.errors import CiliaInputError
from cilia_core.laws import SmoothControl
from cilia_core.synthetic import generate_beat, travelling_wave_control, varying_stiffness_control
from cilia_core.trajectory import LawSpec, law_control, law_vector

dg = importlib.import_module("cilia_core.diagnose")  # the module (the package exports the function)


@pytest.fixture(scope="module")
def varying_beat():
    """N = 6, the stiffness wave of the benchmark's third family (±40%), 3 beats × 100
    frames, 0.1° noise."""
    return generate_beat(varying_stiffness_control(6), frames_per_beat=100, n_beats=3,
                         noise_deg=0.1, seed=11, phase_offset=0.29)


@pytest.fixture(scope="module")
def constant_beat():
    """The same size of beat under the smooth law (constant c), 0.1° noise."""
    return generate_beat(travelling_wave_control(6), frames_per_beat=100, n_beats=3,
                         noise_deg=0.1, seed=11, phase_offset=0.29)


def test_the_law_names_and_counts_its_own_harmonics():
    spec = LawSpec("smooth", 4, c_harmonics=1)
    assert spec.label == "smooth M=4 c(t) M=1" and LawSpec("smooth", 4).label == "smooth M=4"
    assert spec.n_params(20) == 20 * (2 * 4 + 2 + 2) == LawSpec("smooth", 4).n_params(20) + 40
    # off by default; law_c_harmonics adds it after the smooth laws (it is their richest)
    assert spec not in dg.DEFAULT_LADDER
    ladder = dg._ladder("auto", None, 1)
    assert ladder == [*dg.DEFAULT_LADDER[:4], spec, *dg.DEFAULT_LADDER[4:]]
    assert dg._ladder("smooth", None, 1)[-1] == spec and dg._ladder("smooth", 3, 1) == [
        LawSpec("smooth", 3, c_harmonics=1)]
    rng = np.random.default_rng(0)
    ctl = SmoothControl.build(rng.uniform(1, 2, 5) * 1e3, rng.normal(size=(9, 5)),
                              c_coef=rng.normal(size=(2, 5)) * 100)
    p, unit, n_c = law_vector(ctl, spec)
    assert p.size == spec.n_params(5) == unit.size and n_c == 5
    back = law_control(p, spec, 5)
    t = np.linspace(0, 1, 7)
    np.testing.assert_array_equal(back.stiffness_at(t), ctl.stiffness_at(t))
    np.testing.assert_array_equal(back.d_at(t), ctl.d_at(t))


def test_a_varying_stiffness_earns_its_place_only_where_the_stiffness_varies(varying_beat,
                                                                             constant_beat):
    """On the stiffness wave the c(t) law lowers the held-out error and the criterion takes
    it; on a constant-c beat of the same size it is not taken."""
    fits = {}
    for name, beat in (("varying", varying_beat), ("constant", constant_beat)):
        d = dg.diagnose(beat.trace, n_rods=6, calibrate=False, simulate_angles=False,
                        candidates=("quadratic_damping",), law_c_harmonics=1)
        assert len(d.laws) == len(dg.DEFAULT_LADDER) + 1
        laws = {s.label: s for s in d.laws}
        fits[name] = d, laws["smooth M=4 c(t) M=1"], laws["smooth M=4"]
    d, ct, const = fits["varying"]
    assert d.control["label"] == "smooth M=4 c(t) M=1" and d.control["c_harmonics"] == 1
    # at 0.1° the noise is most of the error: measured 0.00190 against 0.00198, ΔIC −56
    assert ct.error < const.error and ct.ic < const.ic - 10
    assert json.loads(json.dumps(d.to_json()))["control"]["c_harmonics"] == 1
    d, ct, const = fits["constant"]
    assert d.control["c_harmonics"] == 0 and ct.ic > const.ic


def test_fixing_the_law_with_c_harmonics_and_adding_an_effect_keeps_it(varying_beat):
    d = dg.diagnose(varying_beat.trace, n_rods=6, calibrate=False, simulate_angles=False,
                    control="smooth", law_size=3, law_c_harmonics=1,
                    candidates=("quadratic_damping", "fluid_drag"))
    assert [s.label for s in d.laws] == ["smooth M=3 c(t) M=1"]
    top = next(s for s in d.ranking if s.kind == "effect")
    d2 = d.add(top.effect)
    assert d2.control["label"] == "smooth M=3 c(t) M=1" and d2.effects == (top.effect,)


@pytest.mark.parametrize("kw", [dict(law_c_harmonics=1, control="free"),
                                dict(law_c_harmonics=1, control="free", law_size=10),
                                dict(law_c_harmonics=9, control="smooth", law_size=2),
                                dict(law_c_harmonics=-1), dict(law_c_harmonics=1.5)])
def test_a_bad_c_harmonics_is_refused_by_name(varying_beat, kw):
    with pytest.raises(CiliaInputError, match="c\\(t\\)'s harmonics"):
        dg.diagnose(varying_beat.trace, n_rods=6, calibrate=False, **kw)


def test_cli_c_harmonics_reaches_diagnose(diagnose_spy, capsys):
    from pathlib import Path

    import cilia_core.cli as cli

    sample = Path(__file__).resolve().parents[1] / "sample_data" / "hidden_2.csv"
    assert cli.main(["diagnose", str(sample), "--fast", "--no-progress", "--control", "smooth",
                     "--law-size", "2", "--c-harmonics", "1"]) in (0, 1)
    assert diagnose_spy["law_c_harmonics"] == 1
    assert "smooth M=2 c(t) M=1" in capsys.readouterr().out
