"""Shared fixtures: generated beats are expensive (periodic runs), so build them once."""

from __future__ import annotations

import pytest

from cilia_core.synthetic import base_model_beat, generate_beat


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernels():
    """Compile (or load from numba's cache) the kernels once, before any test or server.

    The first compile takes ~10-20 s; the browser tests' app subprocesses then load the
    cached machine code instead of compiling while a test waits for its first fit.
    """
    from cilia_core._kernels import warm_up

    warm_up()


@pytest.fixture
def diagnose_spy(monkeypatch):
    """What the CLI passes to ``diagnose``: the keywords of its last call, kept in the dict
    returned. The call itself runs cheaply and uncalibrated (one candidate, smooth M = 2)."""
    import importlib

    dg = importlib.import_module("cilia_core.diagnose")  # the module (the package exports the function)
    seen: dict = {}
    real = dg.diagnose

    def spy(trace, **kw):
        seen.update(kw)
        kw.update(candidates=("quadratic_damping",), control="smooth", law_size=2, calibrate=False)
        return real(trace, **kw)

    monkeypatch.setattr(dg, "diagnose", spy)
    return seen


@pytest.fixture(scope="session")
def truth_beat():
    """A periodic base-model beat (N = 5, L = 10, 100 frames per beat, no noise)."""
    return base_model_beat(5, 10)


@pytest.fixture(scope="session")
def noisy_truth_beat(truth_beat):
    """The same control with 0.3° angle noise, 10 beats (at 3 beats not every draw is within 15%)."""
    return generate_beat(
        truth_beat.control, frames_per_beat=100, n_beats=10, noise_deg=0.3, seed=3,
        phi_start=truth_beat.phi_clean[0],
    )
