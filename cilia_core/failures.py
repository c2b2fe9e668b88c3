"""Where the model fails: force residual and angle error by rod × phase, implausible parameters."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .chain import to_relative
from .forward import Control, simulate
from .identify import identify_free, psi0_bounds
from .laws import LawFit, identify_smooth
from .scores import ImplausibleFlag
from .smoothing import smooth_periodic
from .trajectory import Fold, LawSpec, bound_effects, effect_force


def where_it_fails(phase, phi_frames, spec: LawSpec, included, theta, *, damping,
                    stiffness_max, n_bins, simulate_angles, smoothing):
    """Force residual and forward angle error by rod × phase bin, and implausible parameters.

    Uses one smoothing of the whole recording under the chosen law.
    """
    sb = smooth_periodic(phase, phi_frames, lam=smoothing)
    fold = Fold(sb, phase, phi_frames, damping)
    g = spec.grid()
    s = fold.on_grid(g, spec.shift)
    force = effect_force(fold, g, included, theta if len(theta) else None, spec.shift)
    y = s["y"] if force is None else s["y"] - force
    if spec.law == "free":
        ident = identify_free(s["psi"], y, spec.size, stiffness_max=stiffness_max)
        m = g // spec.size
        model = -np.repeat(ident.c, m, 0) * s["psi"] + np.repeat(ident.d, m, 0)
        ctl = Control(ident.c, ident.psi0)
        lawfit = None
    else:
        lawfit = identify_smooth(s["t"], s["psi"], y, n_harmonics=spec.size, c_harmonics=spec.c_harmonics,
                                 stiffness_max=stiffness_max)
        model = lawfit.model
        ctl = lawfit.control
    resid = model - y
    scale = float(np.sqrt(np.mean(s["y"] ** 2))) or 1.0
    bins = np.minimum((np.mod(s["t"] + spec.shift, 1.0) * n_bins).astype(int), n_bins - 1)
    force_map = np.array([np.sqrt(np.mean(resid[bins == b] ** 2, axis=0))
                          for b in range(n_bins)]) / scale
    angle_map = None
    if simulate_angles:
        fw = simulate(ctl, damping=damping, phi0=s["phi"][0], dphi0=s["dphi"][0],
                      t_span=(float(s["t"][0]), float(s["t"][0]) + 1.0), t_eval=s["t"],
                      extras=bound_effects(fold, included, theta if len(theta) else None),
                      method="BDF3", rtol=1e-5, atol=1e-7)
        if fw.success:
            err = np.rad2deg(fw.phi - s["phi"])
            angle_map = np.array([np.sqrt(np.mean(err[bins == b] ** 2, axis=0))
                                  for b in range(n_bins)])
    samples = _Samples(t=s["t"], phi=s["phi"], dphi=s["dphi"], psi=to_relative(s["phi"]), y=y)
    flags = _flags(lawfit, samples, spec, stiffness_max)
    return force_map, angle_map, flags


@dataclass
class _Samples:
    t: np.ndarray
    phi: np.ndarray
    dphi: np.ndarray
    psi: np.ndarray
    y: np.ndarray  # positional target with the included effects' force removed


def _flags(fit: LawFit | None, s: _Samples, spec: LawSpec, c_max: float, *,
           jump_factor: float = 0.5) -> list[ImplausibleFlag]:
    """Implausible parameters of the free law (the chosen L, or 20) and of the smooth law used."""
    out: list[ImplausibleFlag] = []
    n = s.psi.shape[1]
    lo, hi = psi0_bounds(n)
    n_intervals = spec.size if spec.law == "free" else 20
    law = spec.law
    # the paper's free law, with the included effects' force already removed from s.y
    ident = identify_free(s.psi, s.y, n_intervals, stiffness_max=c_max)
    c, p0 = ident.c, ident.psi0
    top = float(np.max(c)) or 1.0
    amp = np.ptp(s.psi, axis=0)
    for i in range(n):
        for l_ in range(n_intervals):
            if c[l_, i] <= 1e-9 * top:
                out.append(ImplausibleFlag("c_at_zero", i + 1, l_ + 1, float(c[l_, i]), "free"))
            elif np.isfinite(c_max) and c[l_, i] >= c_max * (1 - 1e-9):
                out.append(ImplausibleFlag("c_at_max", i + 1, l_ + 1, float(c[l_, i]), "free"))
            if ident.bound_active[l_, i]:
                out.append(ImplausibleFlag("psi0_at_bound", i + 1, l_ + 1, float(p0[l_, i]),
                                           "free"))
            nxt = (l_ + 1) % n_intervals
            if (c[l_, i] > 1e-9 * top and c[nxt, i] > 1e-9 * top
                    and abs(p0[nxt, i] - p0[l_, i]) > jump_factor * amp[i]):
                out.append(ImplausibleFlag("psi0_jump", i + 1, l_ + 1,
                                           float(p0[nxt, i] - p0[l_, i]), "free"))
    if law == "smooth" and fit is not None:
        ctl = fit.control
        ct = ctl.stiffness_at(s.t, floor=False)  # c(t)'s extremes over the cycle, as fitted
        low, high = ct.min(axis=0), ct.max(axis=0)
        top = float(np.max(ctl.stiffness)) or 1.0
        for i in range(n):
            if low[i] <= 1e-9 * top:  # (a varying c_i: at zero somewhere in the cycle)
                out.append(ImplausibleFlag("c_at_zero", i + 1, None, float(low[i]), "smooth"))
            elif np.isfinite(c_max) and high[i] >= c_max * (1 - 1e-9):
                out.append(ImplausibleFlag("c_at_max", i + 1, None, float(high[i]), "smooth"))
        ps = fit.control.psi0
        for l_, i in zip(*np.nonzero((ps <= lo) | (ps >= hi)), strict=True):
            out.append(ImplausibleFlag("psi0_at_bound", int(i) + 1, int(l_) + 1,
                                       float(ps[l_, i]), "smooth"))
    return out
