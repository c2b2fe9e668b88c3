"""Identification of piecewise-constant stiffness c and equilibria ψ⁰ (paper eqs. 5–8).

For each rod i the force model is  Q^rel_i + bψ̇_i = −c_{i,l} ψ_i + d_{i,l}  on interval l,
with d = cψ⁰. The least-squares problem in (c, d) is convex. With d profiled out
interval by interval, what remains is a weighted isotonic regression of per-interval
slopes in the rod's own reset order (its chain starts at the interval holding the ψ_i
maximum and wraps round the cycle), clipped to [0, C]. That is exact. Where a ψ⁰ bound
(eq. 8) binds, the profiled cost of an interval becomes a convex piecewise quadratic in
c, and a generalised pool-adjacent-violators pass solves that exactly too.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.polynomial import legendre

from ._pava import HAVE_NUMBA, free_chains, pava_bounded
from .chain import forces_to_relative, inertia_products, to_relative
from .forward import Control

#: The control laws (paper's free law, and constant c with harmonic ψ⁰); defined once here.
ControlLaw = Literal["free", "smooth"]

_TINY = 1e-300


def psi0_bounds(n_rods: int) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 8: |ψ⁰_1| ≤ π/2 at the base, |ψ⁰_i| ≤ π elsewhere."""
    hi = np.full(n_rods, np.pi)
    hi[0] = np.pi / 2
    return -hi, hi


@dataclass(frozen=True)
class IntervalStats:
    """Sufficient statistics of each (interval, rod) least-squares problem, shape (L, N)."""

    n: np.ndarray  # quadrature weight of the interval
    mean_psi: np.ndarray
    mean_y: np.ndarray
    s_pp: np.ndarray  # Σ w ψ̃²  (centred)
    s_py: np.ndarray  # Σ w ψ̃ỹ
    s_yy: np.ndarray  # Σ w ỹ²


def interval_stats(psi: np.ndarray, y: np.ndarray, n_intervals: int, w: float) -> IntervalStats:
    """Stats from samples (L·m, N) laid out interval by interval, each sample of weight w."""
    g, n_rods = psi.shape
    m = g // n_intervals
    p = psi.reshape(n_intervals, m, n_rods)
    q = y.reshape(n_intervals, m, n_rods)
    mp, mq = p.mean(axis=1), q.mean(axis=1)
    pc, qc = p - mp[:, None], q - mq[:, None]
    return IntervalStats(
        n=np.full((n_intervals, n_rods), w * m),
        mean_psi=mp,
        mean_y=mq,
        s_pp=w * np.einsum("lmi,lmi->li", pc, pc),
        s_py=w * np.einsum("lmi,lmi->li", pc, qc),
        s_yy=w * np.einsum("lmi,lmi->li", qc, qc),
    )


def stats_from_quadratic(
    alpha: np.ndarray, beta: np.ndarray, gamma: np.ndarray, g1: np.ndarray, g2: np.ndarray,
    h: np.ndarray,
) -> IntervalStats:
    """Write α c² + 2β cd + γ d² − 2g₁c − 2g₂d + h in the profiled form of IntervalStats."""
    n = gamma
    mp = -beta / gamma
    my = g2 / gamma
    return IntervalStats(
        n=n, mean_psi=mp, mean_y=my, s_pp=alpha - n * mp**2, s_py=-g1 - n * my * mp,
        s_yy=h - n * my**2,
    )


def weak_parts(
    phi: np.ndarray,
    dphi: np.ndarray,
    n_intervals: int,
    damping: float,
    *,
    n_test: int = 6,
    power: int = 1,
    force: np.ndarray | None = None,
    base: tuple[np.ndarray, np.ndarray, np.ndarray, float] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Windows and the weak form's right-hand side, per (interval, window, rod).

    Returns ``w`` (K, m) (windows times the quadrature weight dt), ``psi_w`` (L, K, N) =
    ∫wψ, ``rhs`` (L, K, N) = ∫w(Q^rel + bψ̇ − force) integrated by parts, and the scale that
    keeps the cost near the strong form's units. ``force`` (L·m, N) is a known positional
    force (effects at fixed coefficients) moved to the right-hand side. ``base``, this
    function's own result without ``force`` for the same arguments, skips the inertia
    products: a search over θ changes only the force.
    """
    g, n_rods = phi.shape
    w, psi_w, rhs, scale = (_weak_base(phi, dphi, n_intervals, damping, n_test, power)
                            if base is None else base)
    if force is not None:  # − ∫w·force
        m = g // n_intervals
        rhs = rhs - np.einsum("km,lmi->lki", w, np.asarray(force).reshape(n_intervals, m, n_rods))
    return w, psi_w, rhs, scale


def _weak_base(phi, dphi, n_intervals, damping, n_test, power):
    """:func:`weak_parts` without a force: the windows and the inertia and damping terms."""
    g, n_rods = phi.shape
    m = g // n_intervals
    h = 1.0 / n_intervals
    s = (np.arange(m) + 0.5) / m
    x = 2 * s - 1
    bump = np.sin(np.pi * s) ** power
    dbump = power * np.sin(np.pi * s) ** (power - 1) * np.cos(np.pi * s) * np.pi
    eye = np.eye(n_test)
    pk = np.stack([legendre.legval(x, eye[k]) for k in range(n_test)])
    dpk = np.stack([2 * legendre.legval(x, legendre.legder(eye[k])) for k in range(n_test)])
    w = bump * pk * (h / m)  # test functions times the quadrature weight dt
    dw = (dbump * pk + bump * dpk) / h * (h / m)
    a_w, b_w = inertia_products(phi, dphi, dphi)
    momentum = forces_to_relative(a_w)
    extra = forces_to_relative(dphi * b_w)
    psi = to_relative(phi).reshape(n_intervals, m, n_rods)
    mom = momentum.reshape(n_intervals, m, n_rods)
    ext = extra.reshape(n_intervals, m, n_rods)
    # ∫w(−cψ + d) = −∫ẇ p^rel + ∫w (φ̇∘Bφ̇)^rel − b∫ẇψ − ∫w·force   (w = 0 at both ends)
    psi_w = np.einsum("km,lmi->lki", w, psi)
    rhs = (-np.einsum("km,lmi->lki", dw, mom) + np.einsum("km,lmi->lki", w, ext)
           - damping * np.einsum("km,lmi->lki", dw, psi))
    scale = 1.0 / (h * float(np.sum(w.sum(axis=1) ** 2)))
    return w, psi_w, rhs, scale


def weak_interval_stats(
    phi: np.ndarray,
    dphi: np.ndarray,
    n_intervals: int,
    damping: float,
    *,
    n_test: int = 6,
    power: int = 1,
    force: np.ndarray | None = None,
    base: tuple[np.ndarray, np.ndarray, np.ndarray, float] | None = None,
) -> IntervalStats:
    """Per-interval least squares of the equations of motion in weak form.

    Each interval's equations are tested against ``n_test`` windows w_k = sin^power(πs)·P_k
    (Legendre P_k, s the position in the interval) that vanish at its ends. Integrating by
    parts, Q = d(Aφ̇)/dt + φ̇∘(Bφ̇) and bψ̇ need only φ and φ̇, never φ̈, so the fit
    does not rest on the spline's second derivative. That derivative is what noise and
    the unresolved transients at control switches corrupt most.
    ``power`` = 1 keeps weight near the interval ends, where ψ moves fastest after a
    switch and so carries most of the information on c. On the noisy base-model truth
    (0.3°) power 1 with 6 windows halves the error of c against power 3 with 4 windows,
    and lowers K on the sample beat at L = 50.
    ``phi`` and ``dphi`` are (L·m, N) on a uniform midpoint grid, interval by interval;
    ``force`` (same shape) is a known positional force of effects at fixed coefficients;
    ``base`` as in :func:`weak_parts`.
    """
    w, psi_w, rhs, scale = weak_parts(phi, dphi, n_intervals, damping, n_test=n_test,
                                      power=power, force=force, base=base)
    coef_c = -psi_w
    coef_d = w.sum(axis=1)
    alpha = np.einsum("lki,lki->li", coef_c, coef_c) * scale
    beta = np.einsum("lki,k->li", coef_c, coef_d) * scale
    gamma = np.full_like(alpha, np.sum(coef_d**2) * scale)
    g1 = np.einsum("lki,lki->li", coef_c, rhs) * scale
    g2 = np.einsum("lki,k->li", rhs, coef_d) * scale
    hh = np.einsum("lki,lki->li", rhs, rhs) * scale
    return stats_from_quadratic(alpha, beta, gamma, g1, g2, hh)


@dataclass(frozen=True)
class Identification:
    """One identified control law, for every law and with or without effects.

    c and ψ⁰ (L, N) are samples at the L interval midpoints (the free law's values; the
    smooth law's display samples), ``control`` is what the forward simulation runs, and
    ``cost`` (N,) is Σ w·(model − target)² per rod. ``status`` > 0 means the solver
    converged (the exact free identification always does); ``message`` says how.
    ``model``/``residual`` are the positional force model and its misfit on the samples
    it was fitted to, ``q_model`` the model's Q^rel on the fit's grid (set by
    :func:`cilia_core.laws.identify_for_fit`), ``extras`` the bound effects for simulation.
    """

    c: np.ndarray
    psi0: np.ndarray
    d: np.ndarray  # c·ψ⁰
    reset_interval: np.ndarray  # (N,)
    cost: np.ndarray  # (N,) Σ ∫ (model − target)² per rod
    bound_active: np.ndarray  # (L, N) bool: a ψ⁰ bound binds
    law: ControlLaw = "free"
    status: int = 1
    message: str = "exact isotonic identification"
    n_params: int = 0  # 0: the free law's 2·L·N
    control: Control | None = None  # None: the piecewise Control(c, ψ⁰)
    theta: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (P,) effect coefficients
    labels: tuple[tuple[str, str], ...] = ()  # (effect, coefficient) per θ entry
    model: np.ndarray | None = None  # (G, N) positional model force −cψ + d + Fθ
    residual: np.ndarray | None = None  # (G, N) model − target
    q_model: np.ndarray | None = None  # (G, N) model Q^rel on the fit's grid
    extras: tuple = ()  # bound effects for the forward simulation
    effects: dict[str, dict[str, float]] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)  # solver details (nit, functional…)

    def __post_init__(self) -> None:
        if self.control is None:
            object.__setattr__(self, "control", Control(self.c, self.psi0))
        if not self.n_params:
            object.__setattr__(self, "n_params", int(2 * self.c.size))
        object.__setattr__(self, "labels", tuple(tuple(x) for x in self.labels))
        object.__setattr__(self, "extras", tuple(self.extras))

    @property
    def ok(self) -> bool:
        """The solver converged."""
        return self.status > 0

    @property
    def total_cost(self) -> float:
        return float(np.sum(self.cost))

    def coefficients(self) -> dict[str, dict[str, float]]:
        """θ by effect and coefficient name."""
        out: dict[str, dict[str, float]] = {}
        for (e, c), v in zip(self.labels, self.theta, strict=True):
            out.setdefault(e, {})[c] = float(v)
        return out


def _cost(st: IntervalStats, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    e = st.mean_y + c * st.mean_psi - d
    return (st.s_pp * c**2 + 2 * st.s_py * c + st.s_yy + st.n * e**2).sum(axis=0)


def _block_argmin(base2: float, base1: float, terms: np.ndarray, c_max: float) -> float:
    """argmin over [0, c_max] of base2·c² + 2·base1·c + Σ n·relu(s(a + b c))².

    ``terms`` rows are (n, s, a, b). The derivative is piecewise linear and non-decreasing,
    so its root is found exactly from its values at the kinks.
    """

    def deriv(c: np.ndarray) -> np.ndarray:
        c = np.atleast_1d(c)
        val = 2 * base2 * c + 2 * base1
        if terms.size:
            n, s, a, b = terms.T
            arg = s[None, :] * (a[None, :] + b[None, :] * c[:, None])
            val = val + (np.maximum(arg, 0.0) * (2 * n * s * b)[None, :]).sum(axis=1)
        return val

    if deriv(0.0)[0] >= 0:
        return 0.0
    top = c_max if np.isfinite(c_max) else np.inf
    if np.isfinite(top) and deriv(top)[0] <= 0:
        return float(top)
    kinks = np.array([], dtype=float)
    if terms.size:
        b = terms[:, 3]
        ok = np.abs(b) > 0
        kinks = -terms[ok, 2] / b[ok]
        kinks = np.sort(kinks[(kinks > 0) & (kinks < top)])
    pts = np.concatenate([[0.0], kinks])
    dv = deriv(pts)
    j = int(np.searchsorted(dv >= 0, True))  # first kink with derivative ≥ 0
    if j < len(pts):
        c0, c1, d0, d1 = pts[j - 1], pts[j], dv[j - 1], dv[j]
        return float(c0 - d0 * (c1 - c0) / (d1 - d0)) if d1 != d0 else float(c1)
    # root lies beyond the last kink, where the derivative is linear
    c0 = pts[-1]
    c1 = c0 + 1.0 + abs(c0)
    d0, d1 = deriv(np.array([c0, c1]))
    if d1 <= d0:
        return float(top if np.isfinite(top) else c0)
    root = c0 - d0 * (c1 - c0) / (d1 - d0)
    return float(min(root, top))


def _rod_bounded(
    st: IntervalStats, i: int, order: np.ndarray, lo: float, hi: float, c_max: float
) -> np.ndarray:
    """Exact c for one rod with ψ⁰ bounds, by generalised PAVA along ``order``."""
    if HAVE_NUMBA:
        c = np.empty(len(order))
        c[order] = pava_bounded(
            st.s_pp[order, i], st.s_py[order, i], st.n[order, i], st.mean_psi[order, i],
            st.mean_y[order, i], float(lo), float(hi), float(c_max),
        )
        return c
    return _rod_bounded_py(st, i, order, lo, hi, c_max)


def _rod_bounded_py(
    st: IntervalStats, i: int, order: np.ndarray, lo: float, hi: float, c_max: float
) -> np.ndarray:
    """The same PAVA in plain Python (the reference for the compiled one)."""
    # per interval: s_pp c² + 2 s_py c + n·relu(my + c(mp − hi))² + n·relu(−(my + c(mp − lo)))²
    terms_of = []
    for l in order:
        n, mp, my = st.n[l, i], st.mean_psi[l, i], st.mean_y[l, i]
        terms_of.append(np.array([[n, 1.0, my, mp - hi], [n, -1.0, my, mp - lo]]))
    blocks: list[tuple[float, float, np.ndarray, int, float]] = []  # (b2, b1, terms, count, value)
    for k, l in enumerate(order):
        b2, b1, tm, cnt = st.s_pp[l, i], st.s_py[l, i], terms_of[k], 1
        val = _block_argmin(b2, b1, tm, c_max)
        while blocks and blocks[-1][4] > val:
            pb2, pb1, ptm, pcnt, _ = blocks.pop()
            b2, b1, tm, cnt = b2 + pb2, b1 + pb1, np.vstack([ptm, tm]), cnt + pcnt
            val = _block_argmin(b2, b1, tm, c_max)
        blocks.append((b2, b1, tm, cnt, val))
    c_ord = np.concatenate([np.full(b[3], b[4]) for b in blocks])
    c = np.empty(len(order))
    c[order] = c_ord
    return c


def _rod_chain(
    st: IntervalStats, i: int, reset: int, slope: np.ndarray, wts: np.ndarray,
    lo: float, hi: float, c_max: float,
) -> np.ndarray:
    """Exact c for one rod whose monotone chain starts at interval ``reset``."""
    from scipy.optimize import isotonic_regression  # here: with numba a fit never calls it (issue 15)

    n_intervals = slope.shape[0]
    order = np.roll(np.arange(n_intervals), -reset)
    c = np.empty(n_intervals)
    c[order] = np.clip(isotonic_regression(slope[order], weights=wts[order]).x, 0.0, c_max)
    mean_psi, mean_y = st.mean_psi[:, i], st.mean_y[:, i]
    with np.errstate(divide="ignore", invalid="ignore"):
        psi0 = np.where(c > 0, (mean_y + c * mean_psi) / c, mean_psi)
    # at c = 0 the bounds force d = 0, so a zero stiffness also needs the exact pass
    if ((c <= 0) | (psi0 < lo) | (psi0 > hi)).any():
        c = _rod_bounded(st, i, order, lo, hi, c_max)
    return c


def _cost_rod(st: IntervalStats, i: int, c: np.ndarray, lo: float, hi: float) -> float:
    d = np.clip(st.mean_y[:, i] + c * st.mean_psi[:, i], c * lo, c * hi)
    e = st.mean_y[:, i] + c * st.mean_psi[:, i] - d
    return float(np.sum(st.s_pp[:, i] * c**2 + 2 * st.s_py[:, i] * c + st.s_yy[:, i]
                        + st.n[:, i] * e**2))


def _free_chains_py(slope, wts, n, mp, my, spp, spy, syy, cand, lo, hi, c_max):
    """``_pava.free_chains`` in plain Python, on scipy's isotonic regression (its reference)."""
    st = IntervalStats(n=n, mean_psi=mp, mean_y=my, s_pp=spp, s_py=spy, s_yy=syy)
    n_intervals, n_rods = slope.shape
    c = np.empty((n_intervals, n_rods))
    reset = np.empty(n_rods, dtype=int)
    for i in range(n_rods):
        best = None
        for r in cand[:, i]:
            ci = _rod_chain(st, i, int(r), slope[:, i], wts[:, i], lo[i], hi[i], c_max)
            cost_i = _cost_rod(st, i, ci, lo[i], hi[i])
            if best is None or cost_i < best[0] - 1e-12 * abs(best[0]):
                best = (cost_i, r, ci)
        c[:, i], reset[i] = best[2], best[1]
    return c, reset


def identify_free(
    psi: np.ndarray,
    target: np.ndarray,
    n_intervals: int,
    *,
    stiffness_max: float = np.inf,
    weight: float | None = None,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    stats: IntervalStats | None = None,
) -> Identification:
    """Exact constrained least squares for the paper's free equilibria (eqs. 5–8).

    ``psi`` and ``target`` are (L·m, N) samples on a uniform phase grid laid out interval
    by interval; ``target`` is the positional force Q^rel + bψ̇ from the inverse dynamics.
    ``stats`` replaces the pointwise least squares by another per-interval quadratic in
    (c, d), e.g. :func:`weak_interval_stats`; ``target`` is then unused.
    """
    g, n_rods = psi.shape
    if g % n_intervals:
        raise ValueError("the sample grid must hold the same number of samples in every interval")
    w = 1.0 / g if weight is None else weight
    st = interval_stats(psi, target, n_intervals, w) if stats is None else stats
    lo, hi = psi0_bounds(n_rods) if bounds is None else bounds
    m = g // n_intervals
    # c can only drop at an interval boundary: try the two boundaries around each ψ_i peak
    peak = np.argmax(psi, axis=0)
    cand = np.stack([peak // m, (peak // m + 1) % n_intervals])
    # an interval where ψ_i hardly moves says nothing about its c: near-zero weight, and a
    # neutral slope so that pooling, not a huge ratio of tiny numbers, decides its value
    flat = st.s_pp <= 1e-12 * (np.abs(st.s_pp).max(axis=0, keepdims=True) + _TINY)
    slope = np.where(flat, 0.0, -st.s_py / np.where(flat, 1.0, st.s_pp))
    wts = np.maximum(st.s_pp, 1e-15 * (st.s_pp.max() + _TINY))
    cand = cand if n_intervals > 1 else cand[:1]
    chains = free_chains if HAVE_NUMBA else _free_chains_py
    c, reset = chains(slope, wts, st.n, st.mean_psi, st.mean_y, st.s_pp, st.s_py, st.s_yy,
                      np.ascontiguousarray(cand, dtype=np.int64), np.asarray(lo, dtype=float),
                      np.asarray(hi, dtype=float), float(stiffness_max))
    d = np.clip(st.mean_y + c * st.mean_psi, c * lo[None, :], c * hi[None, :])
    with np.errstate(divide="ignore", invalid="ignore"):
        psi0 = np.where(c > 0, d / c, np.clip(st.mean_psi, lo[None, :], hi[None, :]))
    bound_active = (c > 0) & (
        np.isclose(psi0, lo[None, :], atol=1e-12) | np.isclose(psi0, hi[None, :], atol=1e-12)
    )
    return Identification(
        c=c,
        psi0=psi0,
        d=d,
        reset_interval=reset.astype(int),
        cost=_cost(st, c, d),
        bound_active=bound_active,
    )
