"""Control laws and their joint identification with effect coefficients θ.

Like an optimiser in sparse identification, this stage takes the features of the effect
library and finds the control and θ together. The force model is

    Q^rel_i = −c_i(t)(ψ_i − ψ⁰_i(t)) − bψ̇_i + Σ_p F_ip(t) θ_p,

with target y = Q^rel + bψ̇ from the inverse dynamics. Writing d = cψ⁰, it is linear in
(c, d, θ), so every law below is a convex problem solved exactly:

- ``free`` (the paper's eqs. 6–8): c, ψ⁰ piecewise constant on L intervals. For fixed θ the
  exact isotonic identification (``identify_free``) gives the optimum; the profiled cost
  J(θ) = min_{c,d} ‖·‖² is convex in θ with gradient −2Fᵀr (envelope theorem), so a bounded
  quasi-Newton search over the few θ reaches the joint optimum.
- ``smooth``: constant c_i and d_i(t) = c_iψ⁰_i(t) with M harmonics. Few parameters, so a
  missing effect cannot hide in the control (docs/model.md §4). Bounded linear least squares
  over (c_i ∈ [0, C], harmonic coefficients, θ within its bounds).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from ._kernels import C_FLOOR
from .chain import to_relative
from .effects import extras_for, feature_stack, make_effects
from .errors import CiliaInputError, CiliaSolverError
from .forward import Control
from .identify import (
    ControlLaw,
    Identification,
    identify_free,
    psi0_bounds,
    weak_interval_stats,
    weak_parts,
)

LAWS: tuple[ControlLaw, ...] = ("free", "smooth")
#: The former name of :class:`cilia_core.identify.Identification` (one type for every law).
LawFit = Identification


def band_limit(x: np.ndarray, k: int | None) -> np.ndarray:
    """Keep harmonics ≤ k along the first axis (a uniform grid over one cycle).

    The smooth law absorbs every effect's harmonics ≤ M; the evidence is in M+1…K, where
    the spline's derivative noise is still small, so fits compare forces in that band.
    """
    if k is None:
        return x
    spec = np.fft.rfft(x, axis=0)
    spec[k + 1 :] = 0.0
    return np.fft.irfft(spec, n=x.shape[0], axis=0)


def default_band(n_harmonics: int, n_samples: int) -> int:
    """K = 2M (at least M + 1), below the grid's Nyquist limit."""
    return min(max(2 * n_harmonics, n_harmonics + 1), n_samples // 2 - 1)


#: the most harmonics c(t) may have of its own, in ``fit`` and in the diagnosis's ladder
MAX_C_HARMONICS = 8


def check_c_harmonics_count(value, name: str) -> int:
    """M_c, c(t)'s own harmonics, as an int in 0…:data:`MAX_C_HARMONICS` (``name`` says which
    keyword it came from in the message)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 0 <= value <= MAX_C_HARMONICS:
        raise CiliaInputError(f"c(t)'s harmonics {name} must be an integer in 0…{MAX_C_HARMONICS}, "
                              f"got {value!r}")
    return int(value)


def harmonic_basis(t: np.ndarray, n_harmonics: int) -> np.ndarray:
    """[1, cos 2πt, sin 2πt, …, cos 2πMt, sin 2πMt], shape (G, 2M+1)."""
    t = np.asarray(t, dtype=float)
    cols = [np.ones_like(t)]
    for m in range(1, n_harmonics + 1):
        cols += [np.cos(2 * np.pi * m * t), np.sin(2 * np.pi * m * t)]
    return np.stack(cols, axis=-1)


@dataclass(frozen=True)
class SmoothControl(Control):
    """Stiffness c_i(t) and harmonic d_i(t) = c_iψ⁰_i(t); ``c``/``psi0`` hold samples.

    c_i is constant (its mean ``stiffness``) unless ``c_coef`` holds its own harmonics
    (cos 2πt, sin 2πt, … beyond the mean): the smooth law with c(t) varying
    (docs/model.md §4). ``at(t)`` makes :func:`forward.simulate` treat it as a smooth,
    time-dependent control.
    """

    stiffness: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,), c's mean
    d_coef: np.ndarray = field(default_factory=lambda: np.zeros((1, 0)))  # (2M+1, N)
    c_coef: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (2M_c, N) or empty

    @property
    def n_harmonics(self) -> int:
        return (self.d_coef.shape[0] - 1) // 2

    @property
    def c_harmonics(self) -> int:
        """M_c, the harmonics of c(t) (0: constant stiffness)."""
        return self.c_coef.shape[0] // 2

    def d_at(self, t: np.ndarray) -> np.ndarray:
        return harmonic_basis(np.atleast_1d(t), self.n_harmonics) @ self.d_coef

    def stiffness_at(self, t: np.ndarray, *, floor: bool = True) -> np.ndarray:
        """c(t), (G, N): floored as the forward runs use it, or (``floor=False``) as fitted."""
        t = np.atleast_1d(t)
        c = np.broadcast_to(self.stiffness, (t.size, self.stiffness.size))
        if self.c_harmonics:
            c = c + harmonic_basis(t, self.c_harmonics)[:, 1:] @ self.c_coef
        return np.maximum(c, self._c_floor()) if floor else c

    def psi0_at(self, t: np.ndarray) -> np.ndarray:
        return self.d_at(t) / self.stiffness_at(t)

    def _c_floor(self) -> float:
        # a rod with c = 0 still carries its force d(t): keep a tiny stiffness with a huge ψ⁰
        return C_FLOOR * max(float(np.max(self.stiffness, initial=0.0)), 1.0)

    def _c_eff(self) -> np.ndarray:
        return np.maximum(self.stiffness, self._c_floor())

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        m = 2 * np.pi * t * np.arange(1, max(self.n_harmonics, self.c_harmonics) + 1)
        basis = np.empty(2 * m.size + 1)
        basis[0], basis[1::2], basis[2::2] = 1.0, np.cos(m), np.sin(m)
        c = self.stiffness
        if self.c_harmonics:
            c = c + basis[1 : 2 * self.c_harmonics + 1] @ self.c_coef
        c = np.maximum(c, self._c_floor())
        return c, (basis[: 2 * self.n_harmonics + 1] @ self.d_coef) / c

    @classmethod
    def build(
        cls, stiffness: np.ndarray, d_coef: np.ndarray, *, n_intervals: int = 50,
        c_coef: np.ndarray | None = None,
    ) -> SmoothControl:
        """From c's mean (N,), d harmonics (2M+1, N) and c's own harmonics beyond the mean
        (2M_c, N; none: constant c); samples at L interval midpoints for display."""
        stiffness = np.asarray(stiffness, dtype=float)
        d_coef = np.asarray(d_coef, dtype=float)
        c_coef = (np.zeros((0, stiffness.size)) if c_coef is None
                  else np.asarray(c_coef, dtype=float).reshape(-1, stiffness.size))
        ctl = cls(c=np.zeros((0, stiffness.size)), psi0=np.zeros((0, stiffness.size)),
                  stiffness=stiffness, d_coef=d_coef, c_coef=c_coef)
        tm = (np.arange(n_intervals) + 0.5) / n_intervals
        c_eff = ctl.stiffness_at(tm)
        return replace(ctl, c=c_eff if ctl.c_harmonics else np.tile(stiffness, (n_intervals, 1)),
                       psi0=ctl.d_at(tm) / c_eff)

    @classmethod
    def from_psi0(
        cls, stiffness: np.ndarray, psi0_coef: np.ndarray, *, n_intervals: int = 50
    ) -> SmoothControl:
        """From c (N,) and ψ⁰ harmonics (2M+1, N) (for generating beats)."""
        stiffness = np.asarray(stiffness, dtype=float)
        return cls.build(stiffness, np.asarray(psi0_coef) * stiffness[None, :],
                         n_intervals=n_intervals)


def _theta_bounds(bounds, p: int) -> tuple[np.ndarray, np.ndarray]:
    if bounds is None:
        return np.full(p, -np.inf), np.full(p, np.inf)
    lo, hi = (np.asarray(b, dtype=float).reshape(p) for b in bounds)
    return lo, hi


def identify_smooth(
    t: np.ndarray,
    psi: np.ndarray,
    target: np.ndarray,
    *,
    n_harmonics: int = 2,
    c_harmonics: int = 0,
    features: np.ndarray | None = None,
    theta_bounds: tuple[np.ndarray, np.ndarray] | None = None,
    stiffness_max: float = np.inf,
    labels: list[tuple[str, str]] | None = None,
    n_intervals: int = 50,
    weak_intervals: int | None = None,
    phi: np.ndarray | None = None,
    dphi: np.ndarray | None = None,
    damping: float | None = None,
    force: np.ndarray | None = None,
    weak_base: tuple | None = None,
) -> Identification:
    """Exact bounded least squares for the smooth law, jointly with θ.

    ``t`` (G,), ``psi`` and ``target`` (G, N); ``features`` (G, N, P). All samples weigh the
    same (a uniform phase grid is a quadrature of ∫dt; stacked beats simply add up).
    ``weak_intervals`` = W fits the weak form instead (the windows of
    :func:`identify.weak_parts` on W equal intervals, one uniform cycle ``t``): it needs
    ``phi``, ``dphi`` and ``damping`` (the target then comes from them, minus ``force``);
    ``weak_base`` is :func:`identify.weak_parts`' result for them without ``force``.
    ``c_harmonics`` = M_c > 0 lets c_i(t) vary with M_c harmonics of its own, kept in
    [0, ``stiffness_max``] at every sample of ``t`` (without θ only: the diagnosis holds
    the effects' force fixed).
    """
    g, n = psi.shape
    feats = np.zeros((g, n, 0)) if features is None else np.asarray(features, dtype=float)
    p = feats.shape[2]
    h = harmonic_basis(t, max(n_harmonics, c_harmonics))  # (G, ·)
    k = 2 * n_harmonics + 1
    nv = n * (k + 1) + p
    if weak_intervals is not None and (phi is None or dphi is None or damping is None):
        raise ValueError("the weak smooth law needs phi, dphi and damping")
    if c_harmonics and p:
        raise CiliaInputError("the smooth law with c(t) varying is identified without effect "
                              "coefficients θ (the effects' force held fixed)")
    if p == 0:  # no θ: the rods' problems are independent (the trajectory search's inner solve)
        x, a3 = _smooth_by_rod(psi, target, h[:, :k], stiffness_max, weak_intervals, phi, dphi,
                               damping, force, weak_base, c_basis=h[:, : 2 * c_harmonics + 1])
        return _smooth_result(x, np.einsum("giv,iv->gi", a3, x), psi, target, n_harmonics,
                              n_intervals, weak_intervals, labels, 1,
                              _BY_ROD_VARYING if c_harmonics else _BY_ROD, np.zeros(0))
    h = h[:, :k]
    a = np.zeros((g, n, nv))
    for i in range(n):
        a[:, i, i * (k + 1)] = -psi[:, i]
        a[:, i, i * (k + 1) + 1 : (i + 1) * (k + 1)] = h
    a[:, :, n * (k + 1) :] = feats
    a_rows = a.reshape(g * n, nv)
    if weak_intervals is None:
        a_fit, y_fit = a_rows, np.asarray(target, dtype=float).reshape(g * n)
    else:
        w, _, rhs, wscale = weak_parts(phi, dphi, weak_intervals, damping, force=force, base=weak_base)
        mw = g // weak_intervals
        aw = np.einsum("km,lmiv->lkiv", w, a.reshape(weak_intervals, mw, n, nv))
        a_fit = aw.reshape(-1, nv) * np.sqrt(wscale)
        y_fit = rhs.reshape(-1) * np.sqrt(wscale)
    a = a_rows
    lo = np.full(nv, -np.inf)
    hi = np.full(nv, np.inf)
    lo[: n * (k + 1) : k + 1] = 0.0
    hi[: n * (k + 1) : k + 1] = stiffness_max
    tlo, thi = _theta_bounds(theta_bounds, p)
    lo[n * (k + 1) :], hi[n * (k + 1) :] = tlo, thi
    scale = np.sqrt(np.sum(a_fit**2, axis=0))
    scale = np.where(scale > 0, scale, 1.0)
    r, z = _normal_factor(a_fit / scale, y_fit)
    from scipy.optimize import lsq_linear  # here: the free law's fit never needs scipy.optimize (issue 15)

    sol = lsq_linear(r, z, bounds=(lo * scale, hi * scale), method="bvls")
    if sol.status < 0:
        raise CiliaSolverError(f"smooth law: bounded least squares failed: {sol.message}")
    x = sol.x / scale
    return _smooth_result(x[: n * (k + 1)].reshape(n, k + 1), (a @ x).reshape(g, n), psi, target,
                          n_harmonics, n_intervals, weak_intervals, labels, int(sol.status),
                          str(sol.message), x[n * (k + 1) :])


_BY_ROD = "exact: one rod at a time (no θ), the stiffness clipped to its bounds"
_BY_ROD_VARYING = ("exact: one rod at a time (no θ), c(t) kept in its bounds on the grid "
                   "(least distance by NNLS where a bound is active)")


def _smooth_result(blocks, model, psi, target, n_harmonics, n_intervals, weak_intervals, labels,
                   status, message, theta) -> Identification:
    g, n = psi.shape
    p = theta.size
    k = 2 * n_harmonics + 1
    stiff, d_coef, c_coef = blocks[:, 0], blocks[:, 1 : k + 1].T, blocks[:, k + 1 :].T
    resid = model - np.asarray(target, dtype=float)
    ctl = SmoothControl.build(stiff, d_coef, n_intervals=n_intervals, c_coef=c_coef)
    plo, phi_ = psi0_bounds(n)
    bound_active = (ctl.psi0 <= plo[None, :]) | (ctl.psi0 >= phi_[None, :])
    return Identification(
        c=ctl.c, psi0=ctl.psi0, d=ctl.c * ctl.psi0,
        reset_interval=np.argmax(psi, axis=0) * n_intervals // g,
        cost=np.sum(resid**2, axis=0) / g, bound_active=bound_active, law="smooth",
        status=status, message=message, n_params=int(blocks.size + p), control=ctl,
        theta=theta, labels=list(labels or [("", "")] * p)[:p], model=model, residual=resid,
        info={"status": status, "message": message, "n_harmonics": n_harmonics,
              "c_harmonics": ctl.c_harmonics, "functional": "strong" if weak_intervals is None else "weak"},
    )


def _smooth_by_rod(psi, target, h, stiffness_max, weak_intervals, phi, dphi, damping, force, weak_base=None,
                   c_basis=None):
    """The smooth law without θ: N independent problems of K + 1 unknowns (c_i, d_i harmonics).

    With ``c_basis`` (G, 2M_c + 1) of more than one column, c_i(t) varies: its 2M_c
    harmonics beyond the mean are unknowns too (after d_i's), and a rod whose c_i(t) leaves
    [0, c_max] on the grid is solved as least squares under those linear inequalities
    (:func:`_least_squares_above`).

    Each rod's columns meet only its own rows, so the joint problem is block diagonal; only
    c_i is bounded, and the partial minimum over d_i is a convex function of c_i, so the
    bounded minimiser is the free one with c_i clipped to [0, c_max] and d_i re-solved.
    The same scaled Gram matrix, floored by :func:`_floor_eigenvalues` as in
    :func:`_normal_factor`, is used, so the result is the joint bounded least squares' own
    (tests/test_laws.py checks it against BVLS).
    Returns x (N, K + 1) and the design (G, N, K + 1).
    """
    g, n = psi.shape
    k = h.shape[1]
    kc = 0 if c_basis is None else c_basis.shape[1] - 1
    a3 = np.empty((g, n, k + 1 + kc))
    a3[:, :, 0] = -psi
    a3[:, :, 1 : k + 1] = h[:, None, :]
    if kc:
        a3[:, :, k + 1 :] = -psi[:, :, None] * c_basis[:, None, 1:]
    if weak_intervals is None:
        a_fit, y_fit = a3, np.asarray(target, dtype=float)
    else:
        w, _, rhs, wscale = weak_parts(phi, dphi, weak_intervals, damping, force=force, base=weak_base)
        mw = g // weak_intervals
        aw = np.einsum("km,lmiv->lkiv", w, a3.reshape(weak_intervals, mw, n, a3.shape[2]))
        a_fit = aw.reshape(-1, n, a3.shape[2]) * np.sqrt(wscale)
        y_fit = rhs.reshape(-1, n) * np.sqrt(wscale)
    scale = np.sqrt(np.einsum("riv,riv->iv", a_fit, a_fit))  # (N, K + 1) column norms
    scale = np.where(scale > 0, scale, 1.0)
    gram = np.einsum("riv,riu->ivu", a_fit, a_fit) / (scale[:, :, None] * scale[:, None, :])
    b = np.einsum("riv,ri->iv", a_fit, y_fit) / scale
    ev, vec = np.linalg.eigh(gram)
    ev = _floor_eigenvalues(ev)  # over all rods: the joint Gram matrix's own spectrum
    gram = np.einsum("ivk,ik,iuk->ivu", vec, ev, vec)
    x = np.linalg.solve(gram, b[:, :, None])[:, :, 0]
    if kc:
        cols = np.r_[0, np.arange(k + 1, k + 1 + kc)]
        for i in range(n):
            cons = np.zeros((g, k + 1 + kc))  # c_i at every grid time, from the scaled unknowns
            cons[:, cols] = c_basis / scale[i, cols]
            c_t = cons @ x[i]
            if c_t.min() < 0.0 or c_t.max() > stiffness_max:
                low = np.zeros(g)
                if np.isfinite(stiffness_max):  # and −c_i(t) ≥ −c_max
                    cons, low = np.vstack([cons, -cons]), np.r_[low, np.full(g, -stiffness_max)]
                x[i] = _least_squares_above(ev[i], vec[i], b[i], cons, low)
    else:
        lo, hi = 0.0, stiffness_max * scale[:, 0]
        out = (x[:, 0] < lo) | (x[:, 0] > hi)
        for i in np.flatnonzero(out):  # c_i on its bound: re-solve d_i
            c = min(max(x[i, 0], lo), hi[i])
            x[i, 0] = c
            x[i, 1:] = np.linalg.solve(gram[i, 1:, 1:], b[i, 1:] - gram[i, 1:, 0] * c)
    if not np.all(np.isfinite(x)):
        raise CiliaSolverError("smooth law: the per-rod solve gave non-finite values")
    return x / scale, a3


def _least_squares_above(ev: np.ndarray, vec: np.ndarray, b: np.ndarray, cmat: np.ndarray,
                         low: np.ndarray) -> np.ndarray:
    """argmin ½xᵀGx − bᵀx subject to Cx ≥ low, exactly, with G = V diag(ev) Vᵀ.

    Lawson & Hanson's route (Solving Least Squares Problems, ch. 23): with R = diag(√ev)Vᵀ
    and z = Rx − R⁻ᵀb it is the least-distance problem min ‖z‖ subject to CR⁻¹z ≥ low −
    CR⁻¹R⁻ᵀb, whose solution comes from one non-negative least squares (SciPy's ``nnls``).
    """
    from scipy.optimize import nnls

    root = np.sqrt(ev)
    f = (vec.T @ b) / root  # R⁻ᵀb
    e = (cmat @ vec) / root[None, :]  # CR⁻¹
    # in units of the problem's own size: the test r[-1] < 0 below reads 1/(1 + ‖z‖²), which
    # for forces of 10⁶ (‖z‖ ~ 10⁷) fell under any absolute tolerance and called a feasible
    # problem infeasible; x scales with (b, low), so solve at unit size and scale back
    size = max(float(np.linalg.norm(f)), float(np.max(np.abs(low), initial=0.0)), 1e-300)
    f, low = f / size, low / size
    rhs = low - e @ f
    a = np.vstack([e.T, rhs[None, :]])
    target = np.zeros(a.shape[0])
    target[-1] = 1.0
    u, _ = nnls(a, target, maxiter=50 * a.shape[1])
    r = a @ u - target
    if not r[-1] < -1e-12:
        raise CiliaSolverError("smooth law: the stiffness bounds on c(t) admit no solution")
    z = -r[:-1] / r[-1]
    return size * (vec @ ((z + f) / root))


def _floor_eigenvalues(w: np.ndarray) -> np.ndarray:
    """A Gram matrix's eigenvalues raised to 1e-13 of the largest: rank deficiency stays solvable."""
    return np.maximum(w, 1e-13 * max(float(w.max(initial=0.0)), 1e-300))


def _normal_factor(a: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, z) with ‖Ax − y‖² = ‖Rx − z‖² + const, from the small Gram matrix.

    The bounded problem on the small square R has the same minimiser and is fast; the
    Gram route also avoids a tall multi-threaded QR, which is slow on a busy machine.
    """
    g = a.T @ a
    b = a.T @ y
    w, v = np.linalg.eigh(g)
    w = _floor_eigenvalues(w)
    r = (v * np.sqrt(w)).T  # RᵀR = G
    return r, (v.T @ b) / np.sqrt(w)


def _free_parts(psi, target, n_intervals, stiffness_max, bounds):
    def solve(theta, feats):
        y = target - feats @ theta
        ident = identify_free(psi, y, n_intervals, stiffness_max=stiffness_max, bounds=bounds)
        m = psi.shape[0] // n_intervals
        model_cd = -np.repeat(ident.c, m, axis=0) * psi + np.repeat(ident.d, m, axis=0)
        return ident, model_cd - y  # residual of the control part at this θ

    return solve


def identify_free_effects(
    psi: np.ndarray,
    target: np.ndarray,
    n_intervals: int,
    *,
    features: np.ndarray | None = None,
    theta_bounds: tuple[np.ndarray, np.ndarray] | None = None,
    stiffness_max: float = np.inf,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    labels: list[tuple[str, str]] | None = None,
    tol: float = 1e-12,
    weak: tuple[np.ndarray, np.ndarray, float] | None = None,
) -> Identification:
    """The paper's free law jointly with θ: exact inner identification, convex outer search.

    J(θ) = min over (c, d) obeying eqs. 7–8 is convex (partial minimum of a jointly convex
    quadratic over a convex set) and differentiable with ∇J = 2w Fᵀr, so L-BFGS-B within the
    θ bounds converges to the joint optimum. Each rod's reset interval is re-chosen at
    every θ, as ``identify_free`` does.
    ``weak`` = (φ, φ̇, b) fits the weak functional (``identify.weak_interval_stats``) with
    the effects' force moved to its right-hand side; its gradient is then taken by
    differences (θ has only a few entries).
    """
    from scipy.optimize import minimize  # here: a fit without effects never needs it (issue 15)

    g, n = psi.shape
    feats = np.zeros((g, n, 0)) if features is None else np.asarray(features, dtype=float)
    p = feats.shape[2]
    w = 1.0 / g
    solve = _free_parts(psi, target, n_intervals, stiffness_max, bounds)
    if p and weak is not None:
        phi_w, dphi_w, b_w = weak
        # u = θ·scale with u = 1 a force of 10% of the target's RMS: differences of the
        # profiled cost are then well above its rounding
        rms_f = np.sqrt(np.mean(feats**2, axis=(0, 1)))
        rms_y = float(np.sqrt(np.mean(target**2))) or 1.0
        scale = np.where(rms_f > 0, rms_f / (0.1 * rms_y), 1.0)
        tlo, thi = _theta_bounds(theta_bounds, p)

        def weak_cost(u):
            st = weak_interval_stats(phi_w, dphi_w, n_intervals, b_w, force=feats @ (u / scale))
            ident = identify_free(psi, target, n_intervals, stiffness_max=stiffness_max,
                                  bounds=bounds, stats=st)
            return float(np.sum(ident.cost))

        j0 = weak_cost(np.zeros(p)) or 1.0
        u0 = np.clip(np.zeros(p), tlo * scale, thi * scale)
        res = minimize(lambda u: weak_cost(u) / j0, u0, method="L-BFGS-B",
                       bounds=list(zip(tlo * scale, thi * scale, strict=True)),
                       options={"ftol": 1e-12, "gtol": 1e-9, "maxiter": 200, "eps": 1e-4})
        if not res.success and "ABNORMAL" not in str(res.message):
            raise CiliaSolverError(f"free law + effects (weak form): L-BFGS-B failed: {res.message}")
        theta = res.x / scale
        st = weak_interval_stats(phi_w, dphi_w, n_intervals, b_w, force=feats @ theta)
        ident = identify_free(psi, target, n_intervals, stiffness_max=stiffness_max,
                              bounds=bounds, stats=st)
        m = g // n_intervals
        model_cd = -np.repeat(ident.c, m, axis=0) * psi + np.repeat(ident.d, m, axis=0)
        r = model_cd + feats @ theta - target
        return Identification(
            c=ident.c, psi0=ident.psi0, d=ident.d, reset_interval=ident.reset_interval,
            cost=w * np.sum(r**2, axis=0), bound_active=ident.bound_active, law="free",
            status=int(bool(res.success)), message=str(res.message),
            n_params=int(2 * n * n_intervals + p), theta=theta,
            labels=list(labels or [("", "")] * p)[:p], model=target + r, residual=r,
            info={"nit": int(res.nit), "success": bool(res.success), "functional": "weak",
                  "message": str(res.message)},
        )
    if p:
        scale = np.sqrt(np.sum(feats**2, axis=(0, 1)))
        scale = np.where(scale > 0, scale, 1.0)
        fs = feats / scale
        tlo, thi = _theta_bounds(theta_bounds, p)
        j0 = w * float(np.sum(target**2)) or 1.0

        def fun(u):
            _, r = solve(u, fs)
            return w * float(np.sum(r**2)) / j0, 2 * w * np.einsum("gip,gi->p", fs, r) / j0

        u0 = np.clip(np.zeros(p), tlo * scale, thi * scale)
        res = minimize(fun, u0, jac=True, method="L-BFGS-B",
                       bounds=list(zip(tlo * scale, thi * scale, strict=True)),
                       options={"ftol": tol, "gtol": 1e-10, "maxiter": 500})
        if not res.success and "ABNORMAL" not in str(res.message):
            raise CiliaSolverError(f"free law + effects: L-BFGS-B failed: {res.message}")
        theta = res.x / scale
        info = {"nit": int(res.nit), "success": bool(res.success), "message": str(res.message)}
        status, message = int(bool(res.success)), str(res.message)
    else:
        theta = np.zeros(0)
        info = {}
        status, message = 1, "exact isotonic identification"
    ident, r = solve(theta, feats)
    model = target + r
    return Identification(
        c=ident.c, psi0=ident.psi0, d=ident.d, reset_interval=ident.reset_interval,
        cost=w * np.sum(r**2, axis=0), bound_active=ident.bound_active, law="free",
        status=status, message=message, n_params=int(2 * n * n_intervals + p), theta=theta,
        labels=list(labels or [("", "")] * p)[:p], model=model, residual=r, info=info,
    )


def identify_law(
    law: str,
    t: np.ndarray,
    psi: np.ndarray,
    target: np.ndarray,
    *,
    features: np.ndarray | None = None,
    theta_bounds: tuple[np.ndarray, np.ndarray] | None = None,
    labels: list[tuple[str, str]] | None = None,
    n_intervals: int = 50,
    n_harmonics: int = 2,
    c_harmonics: int = 0,
    stiffness_max: float = np.inf,
    weak: tuple[np.ndarray, np.ndarray, float] | None = None,
) -> Identification:
    """Dispatch on the control law (``"free"`` or ``"smooth"``).

    ``weak`` = (φ, φ̇, b) on the grid ``t`` (laid out in ``n_intervals`` equal intervals)
    selects the weak functional; None the pointwise (strong) one. ``c_harmonics`` > 0 (the
    smooth law only) lets each c_i(t) vary with that many harmonics of its own.
    """
    if c_harmonics and law != "smooth":
        raise CiliaInputError("c(t)'s harmonics belong to the smooth law, not the free one")
    if law == "smooth":
        wk = {} if weak is None else dict(weak_intervals=n_intervals, phi=weak[0],
                                          dphi=weak[1], damping=weak[2])
        return identify_smooth(t, psi, target, n_harmonics=n_harmonics, c_harmonics=c_harmonics,
                               features=features,
                               theta_bounds=theta_bounds, stiffness_max=stiffness_max,
                               labels=labels, n_intervals=n_intervals, **wk)
    if law == "free":
        return identify_free_effects(psi, target, n_intervals, features=features,
                                     theta_bounds=theta_bounds, stiffness_max=stiffness_max,
                                     labels=labels, weak=weak)
    raise ValueError(f"unknown control law {law!r}; choose from {LAWS}")


def positional_target(q_rel: np.ndarray, dphi: np.ndarray, damping: float) -> np.ndarray:
    """y = Q^rel + bψ̇: the force the control (and the effects) must supply."""
    return q_rel + damping * to_relative(dphi)


def travelling_wave_control(
    n_rods: int,
    *,
    n_harmonics: int = 2,
    stiffness: float = 5.0e4,
    base_amplitude: float = 0.9,
    bend_amplitude: float = 0.3,
    lag: float = 0.04,
    skew: float = 0.25,
    n_intervals: int = 20,
) -> SmoothControl:
    """A smooth-law control for synthetic beats: the base swings, a bend travels tipward.

    ψ⁰_1 = A(cos 2πt + ``skew``·sin 4πt) gives a fast effective and a slow recovery stroke;
    hinges i ≥ 2 carry a bend of amplitude B lagging by ``lag`` cycles per rod (with a
    second harmonic of 0.3·B), plus a small constant curvature.
    """
    coef = np.zeros((2 * n_harmonics + 1, n_rods))
    coef[1, 0] = base_amplitude
    if n_harmonics >= 2:
        coef[4, 0] = skew * base_amplitude
    for i in range(1, n_rods):
        ph = 2 * np.pi * lag * i
        coef[1, i], coef[2, i] = bend_amplitude * np.cos(ph), bend_amplitude * np.sin(ph)
        if n_harmonics >= 2:
            coef[3, i] = 0.3 * bend_amplitude * np.cos(2 * ph)
            coef[4, i] = 0.3 * bend_amplitude * np.sin(2 * ph)
    coef[0, 1:] = 0.05
    return SmoothControl.from_psi0(np.full(n_rods, stiffness), coef, n_intervals=n_intervals)


def identify_for_fit(
    law: str,
    t: np.ndarray,
    phi: np.ndarray,
    dphi: np.ndarray,
    q_rel: np.ndarray,
    *,
    damping: float,
    effects=(),
    n_intervals: int = 50,
    n_harmonics: int = 2,
    c_harmonics: int = 0,
    stiffness_max: float = np.inf,
    band: int | None | Literal["auto"] = "auto",
    functional: Literal["weak", "strong"] = "weak",
) -> Identification:
    """The identification stage of ``pipeline.fit`` for any law, jointly with effects.

    ``functional`` "weak" tests the equations against the windows of
    ``identify.weak_parts`` on the L intervals of the grid (for either law); "strong"
    matches forces pointwise, and fits the smooth law in harmonics ≤ K (``band``; "auto":
    K = 2M, or 2(M + M_c) with c(t) varying by ``c_harmonics`` = M_c). The model force is
    then evaluated on the full motion: the result's ``q_model`` is the model Q^rel on the
    grid ``t``.
    """
    effs = make_effects(effects)
    psi, dpsi = to_relative(phi), to_relative(dphi)
    feats, labels = feature_stack(effs, t, phi, dphi)
    lo = np.concatenate([e.coef_bounds()[0] for e in effs]) if effs else np.zeros(0)
    hi = np.concatenate([e.coef_bounds()[1] for e in effs]) if effs else np.zeros(0)
    k = None
    if law == "smooth" and functional == "strong":
        k = default_band(n_harmonics + c_harmonics, t.size) if band == "auto" else band
    y = q_rel + damping * dpsi
    fit = identify_law(law, t, band_limit(psi, k), band_limit(y, k),
                       features=band_limit(feats, k), theta_bounds=(lo, hi), labels=labels,
                       n_intervals=n_intervals, n_harmonics=n_harmonics,
                       c_harmonics=c_harmonics, stiffness_max=stiffness_max,
                       weak=(phi, dphi, damping) if functional == "weak" else None)
    coefs = fit.coefficients()
    ctl = fit.control
    model = fit.model
    if law == "smooth":
        model = (-ctl.stiffness_at(t, floor=False) * psi + harmonic_basis(t, n_harmonics) @ ctl.d_coef
                 + feats @ fit.theta)
    return replace(fit, q_model=model - damping * dpsi,
                   extras=tuple(extras_for(effs, coefs, phi.shape[1])), effects=coefs)
