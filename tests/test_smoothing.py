"""Periodic smoothing spline: basis, derivatives, GCV, periodicity."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import BSpline

from cilia_core.errors import CiliaInputError
from cilia_core.smoothing import fold_phase, periodic_design, smooth_periodic


def _f(t):
    return np.stack([np.sin(2 * np.pi * t) + 0.3 * np.cos(6 * np.pi * t), np.cos(4 * np.pi * t)], -1)


def _df(t):
    return np.stack([2 * np.pi * np.cos(2 * np.pi * t) - 1.8 * np.pi * np.sin(6 * np.pi * t),
                     -4 * np.pi * np.sin(4 * np.pi * t)], -1)


def _ddf(t):
    return np.stack([-(2 * np.pi) ** 2 * np.sin(2 * np.pi * t) - 0.3 * (6 * np.pi) ** 2 * np.cos(6 * np.pi * t),
                     -(4 * np.pi) ** 2 * np.cos(4 * np.pi * t)], -1)


@pytest.mark.parametrize("deriv", [0, 1, 2])
def test_basis_matches_scipy_periodic_bspline(deriv):
    k = 12
    s = np.linspace(0, 1, 57, endpoint=False)
    coef = np.random.default_rng(deriv).normal(size=k)
    spl = BSpline(np.arange(-3, k + 4) / k, np.concatenate([coef[-3:], coef]), 3, extrapolate="periodic")
    ref = spl.derivative(deriv)(s) if deriv else spl(s)
    assert np.allclose(periodic_design(s, k, deriv) @ coef, ref, atol=1e-10)


def test_noise_free_derivatives_are_accurate():
    t = np.sort(np.random.default_rng(0).uniform(0, 1, 300))
    sb = smooth_periodic(t, _f(t))
    g = np.linspace(0, 1, 500, endpoint=False)
    assert np.abs(sb(g) - _f(g)).max() < 1e-4
    assert np.abs(sb(g, 1) - _df(g)).max() / np.abs(_df(g)).max() < 2e-3
    assert np.abs(sb(g, 2) - _ddf(g)).max() / np.abs(_ddf(g)).max() < 2e-2


def test_noisy_derivatives_and_gcv():
    rng = np.random.default_rng(1)
    t = np.arange(300) / 100 % 1.0  # three beats folded onto one phase axis
    y = _f(t) + 0.005 * rng.normal(size=(300, 2))
    sb = smooth_periodic(t, y)
    assert sb.auto and np.all(sb.edf < 60)
    g = np.linspace(0, 1, 500, endpoint=False)
    assert np.sqrt(np.mean((sb(g) - _f(g)) ** 2)) < 0.004  # below the noise level
    assert np.sqrt(np.mean((sb(g, 1) - _df(g)) ** 2)) / np.sqrt(np.mean(_df(g) ** 2)) < 0.03
    assert np.sqrt(np.mean((sb(g, 2) - _ddf(g)) ** 2)) / np.sqrt(np.mean(_ddf(g) ** 2)) < 0.15
    # GCV beats both a much rougher and a much smoother fixed choice on held-out truth
    err = {}
    for lam in (None, sb.lam.mean() * 1e-3, sb.lam.mean() * 1e3):
        s2 = smooth_periodic(t, y, lam=lam)
        err[lam] = np.mean((s2(g, 1) - _df(g)) ** 2)
    assert err[None] < min(v for k, v in err.items() if k is not None)


def test_periodic_no_end_effects():
    t = np.arange(40) / 40
    sb = smooth_periodic(t, _f(t))
    for d in (0, 1, 2):
        assert np.allclose(sb(np.array([0.0]), d), sb(np.array([1.0 - 1e-12]), d), rtol=1e-6, atol=1e-6)


def test_fixed_strength_and_errors():
    t = np.arange(30) / 30
    sb = smooth_periodic(t, _f(t), lam=1e-6)
    assert not sb.auto and np.allclose(sb.lam, 1e-6)
    with pytest.raises(CiliaInputError, match="smoothing"):
        smooth_periodic(t, _f(t), lam=-1.0)
    with pytest.raises(CiliaInputError, match="distinct phase"):
        smooth_periodic(np.array([0.1, 0.1]), np.ones((2, 1)))
    assert np.allclose(fold_phase(np.array([1.0, 1.5, 2.0, 2.75]), 1.0), [0, 0.5, 0, 0.75])
