"""The effect library: candidate physics missing from the paper's linear force law (docs/model.md §5).

Like a feature library in sparse identification, each effect turns a known motion into
*features*: its contribution to the relative forces Q^rel, linear in its coefficients θ,

    Q^rel_effect(t) = F(t) θ,    F of shape (G, N, n_coef), vectorised over time samples.

The identification (``laws.py``) then fits θ jointly with the control, and ``diagnose.py``
ranks effects by how much of the model's failure each explains. For forward simulation
an effect bound to coefficients (:meth:`Effect.bind`) is an ``ExtraForce`` with analytic
Jacobians; memory effects carry auxiliary states.

Adding your own effect takes a few lines: subclass :class:`Effect`, set ``name``,
``explanation``, ``coefficients`` and ``bounds``, write ``features``, and decorate the
class with :func:`register_effect`. Jacobians default to finite differences (slow but
correct); override ``jacobians`` for speed.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import ClassVar

import numpy as np

from .chain import forces_to_relative, relative_matrix, to_relative
from .errors import CiliaInputError

EFFECTS: dict[str, type[Effect]] = {}


def register_effect(cls: type[Effect]) -> type[Effect]:
    """Class decorator: add an effect to :data:`EFFECTS` under ``cls.name``."""
    if not isinstance(cls, type) or not issubclass(cls, Effect):
        raise TypeError("register_effect expects a subclass of Effect")
    if not cls.name or not cls.name.isidentifier():
        raise ValueError(f"effect name must be an identifier, got {cls.name!r}")
    if not cls.coefficients:
        raise ValueError(f"effect {cls.name!r} needs at least one coefficient")
    missing = [c for c in cls.coefficients if c not in cls.bounds]
    if missing:
        raise ValueError(f"effect {cls.name!r}: no bounds for {missing}")
    EFFECTS[cls.name] = cls
    return cls


def make_effect(spec: str | Effect) -> Effect:
    """An effect instance from a registered name (default parameters) or an instance."""
    if isinstance(spec, Effect):
        return spec
    if spec not in EFFECTS:
        raise CiliaInputError(
            f"unknown effect {spec!r}; choose from {', '.join(sorted(EFFECTS))}"
        )
    return EFFECTS[spec]()


def make_effects(specs: Iterable[str | Effect]) -> list[Effect]:
    """Instances for several specs; duplicates are an input error."""
    out = [make_effect(s) for s in specs]
    names = [e.name for e in out]
    if len(set(names)) != len(names):
        raise CiliaInputError(f"effect listed twice in {names}")
    return out


class Effect:
    """One candidate physical effect. Subclasses set the class attributes and ``features``."""

    name: ClassVar[str] = ""
    explanation: ClassVar[str] = ""  # plain-language markdown: what it is, why it matters
    coefficients: ClassVar[tuple[str, ...]] = ()
    bounds: ClassVar[dict[str, tuple[float, float]]] = {}
    n_aux: ClassVar[int] = 0  # auxiliary states per rod in forward simulation (memory)

    @property
    def n_coef(self) -> int:
        return len(self.coefficients)

    def coef_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.array([self.bounds[c][0] for c in self.coefficients], dtype=float)
        hi = np.array([self.bounds[c][1] for c in self.coefficients], dtype=float)
        return lo, hi

    def coef_vector(self, coef: Mapping[str, float] | Iterable[float]) -> np.ndarray:
        """Coefficients as an array in ``coefficients`` order (from a dict or a sequence)."""
        if isinstance(coef, Mapping):
            unknown = set(coef) - set(self.coefficients)
            if unknown:
                raise CiliaInputError(f"effect {self.name!r} has no coefficient {sorted(unknown)}")
            return np.array([float(coef.get(c, 0.0)) for c in self.coefficients])
        v = np.asarray(list(coef), dtype=float)
        if v.shape != (self.n_coef,):
            raise CiliaInputError(f"effect {self.name!r} takes {self.n_coef} coefficients")
        return v

    def features(self, t: np.ndarray | None, phi: np.ndarray, dphi: np.ndarray) -> np.ndarray:
        """Q^rel per unit coefficient, (G, N, n_coef), for absolute angles and rates (G, N).

        ``t`` is the phase of each sample (uniform over one cycle where an effect needs the
        history, as memory does); instantaneous effects ignore it.
        """
        raise NotImplementedError

    def q_rel(self, coef: np.ndarray, phi: np.ndarray, dphi: np.ndarray) -> np.ndarray:
        """Q^rel (N,) at one state (instantaneous effects)."""
        return self.features(None, phi[None], dphi[None])[0] @ coef

    def jacobians(
        self, coef: np.ndarray, phi: np.ndarray, dphi: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(∂Q^rel/∂φ, ∂Q^rel/∂φ̇) at one state; central differences unless overridden."""
        n = phi.size
        h = 1e-6
        jp, jw = np.empty((n, n)), np.empty((n, n))
        for j in range(n):
            e = np.zeros(n)
            e[j] = h
            jp[:, j] = (self.q_rel(coef, phi + e, dphi) - self.q_rel(coef, phi - e, dphi)) / (2 * h)
            jw[:, j] = (self.q_rel(coef, phi, dphi + e) - self.q_rel(coef, phi, dphi - e)) / (2 * h)
        return jp, jw

    def aux_initial(
        self, t: np.ndarray, phi: np.ndarray, dphi: np.ndarray, index: int = 0
    ) -> np.ndarray:
        """Auxiliary states at sample ``index`` of a periodic motion (zeros by default)."""
        return np.zeros(self.n_aux * phi.shape[1])

    def bind(
        self, coef: Mapping[str, float] | Iterable[float], *, n_rods: int | None = None
    ) -> BoundEffect:
        """This effect with fixed coefficients: an ``ExtraForce`` for forward simulation.

        Effects with auxiliary states need ``n_rods`` to size them.
        """
        if self.n_aux and n_rods is None:
            raise CiliaInputError(f"effect {self.name!r} has memory states: give n_rods")
        return BoundEffect(self, self.coef_vector(coef), self.n_aux * (n_rods or 0))

    def describe(self) -> dict:
        """Name, explanation and coefficient bounds, JSON-safe (for the app and the CLI)."""
        return {
            "name": self.name,
            "explanation": self.explanation,
            "coefficients": {c: [_json_num(lo), _json_num(hi)]
                             for c, (lo, hi) in self.bounds.items() if c in self.coefficients},
        }


def _json_num(x: float) -> float | str:
    return float(x) if np.isfinite(x) else ("inf" if x > 0 else "-inf")


class BoundEffect:
    """An effect with fixed coefficients, in the ``forward.ExtraForce`` protocol."""

    def __init__(self, effect: Effect, coef: np.ndarray, n_aux: int = 0):
        self.effect, self.coef = effect, np.asarray(coef, dtype=float)
        self.n_aux = int(n_aux)  # total auxiliary states (0: instantaneous)

    def q_rel(self, phi: np.ndarray, dphi: np.ndarray) -> np.ndarray:
        return self.effect.q_rel(self.coef, phi, dphi)

    def jacobians(self, phi: np.ndarray, dphi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.effect.jacobians(self.coef, phi, dphi)

    # memory effects (n_aux > 0): see forward.AuxExtraForce
    def q_rel_aux(self, phi, dphi, z):
        return self.effect.q_rel_aux(self.coef, phi, dphi, z)

    def aux_rhs(self, phi, dphi, z):
        return self.effect.aux_rhs(self.coef, phi, dphi, z)

    def aux_jacobians(self, phi, dphi, z):
        return self.effect.aux_jacobians(self.coef, phi, dphi, z)


def _upper_ones(n: int) -> np.ndarray:
    """S with Q^rel = S Q (S = P^{-T}): ones on and above the diagonal."""
    return np.triu(np.ones((n, n)))


# ---------------------------------------------------------------- resistive-force theory
def _gauss(nq: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(nq)
    return 0.5 * (x + 1.0), 0.5 * w


def _beta(n: int, nodes: np.ndarray) -> np.ndarray:
    """β[k, q, j] = ∂(point q of rod k)/∂φ_j along n_j: 1 inboard, σ_q on rod k, 0 outboard."""
    nq = nodes.size
    beta = np.zeros((n, nq, n))
    for k in range(n):
        beta[k, :, :k] = 1.0
        beta[k, :, k] = nodes
    return beta


class _RFT:
    """Resistive-force theory on the rods' absolute motion, with a height-dependent factor g.

    Point σ of rod k: r = Σ_{j<k} e_j + σ e_k, e = (sin φ, cos φ), n = (cos φ, −sin φ).
    Its velocity is u = Σ_j β_kj φ̇_j n_j, the force density f = −g(y)[ξ_t (u·e_k)e_k +
    ξ_n (u·n_k)n_k], and Q_i = Σ_k ∫ β_ki n_i·f dσ, by Gauss–Legendre quadrature (exact
    for g ≡ 1 with two nodes). This is Q = −G(φ)φ̇ of docs/model.md §5.
    """

    def __init__(self, n_nodes: int, g: Callable | None = None, dg: Callable | None = None):
        self.nodes, self.weights = _gauss(n_nodes)
        self.g, self.dg = g, dg

    def _beta(self, n: int) -> np.ndarray:
        if getattr(self, "_beta_n", None) != n:
            self._beta_cache, self._beta_n = _beta(n, self.nodes), n
        return self._beta_cache

    def parts(self, phi: np.ndarray, dphi: np.ndarray):
        n = phi.shape[-1]
        beta = self._beta(n)
        s, c = np.sin(phi), np.cos(phi)
        pt = s[..., None, :] * c[..., :, None] - c[..., None, :] * s[..., :, None]  # n_i·e_k
        pn = c[..., :, None] * c[..., None, :] + s[..., :, None] * s[..., None, :]  # n_i·n_k
        ut = np.einsum("kqj,...jk->...kq", beta, dphi[..., :, None] * pt)
        un = np.einsum("kqj,...jk->...kq", beta, dphi[..., :, None] * pn)
        if self.g is None:
            g = np.ones(ut.shape)
            dg = np.zeros(ut.shape)
        else:
            y = np.einsum("kqj,...j->...kq", beta, c)
            g, dg = self.g(y, n), self.dg(y, n)
        wg = self.weights * g
        return beta, s, pt, pn, ut, un, wg, dg

    def generalised(self, phi: np.ndarray, dphi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Q per unit ξ_t and per unit ξ_n, each (..., N)."""
        beta, _, pt, pn, ut, un, wg, _ = self.parts(phi, dphi)
        # Σ_q wg_kq β_kqi u_kq, then contracted with n_i·e_k (n_i·n_k) over k
        at = np.einsum("kqi,...kq->...ik", beta, wg * ut)
        an = np.einsum("kqi,...kq->...ik", beta, wg * un)
        return -np.sum(pt * at, axis=-1), -np.sum(pn * an, axis=-1)

    def features(self, phi: np.ndarray, dphi: np.ndarray) -> np.ndarray:
        qt, qn = self.generalised(phi, dphi)
        return forces_to_relative(np.stack([qt, qn], axis=-1).swapaxes(-1, -2)).swapaxes(-1, -2)

    def jacobians(self, xt: float, xn: float, phi: np.ndarray, dphi: np.ndarray):
        """Analytic (∂Q^rel/∂φ, ∂Q^rel/∂φ̇) at one state (derivation in the class docstring)."""
        n = phi.size
        beta, s, pt, pn, ut, un, wg, dg = self.parts(phi, dphi)
        w = self.weights
        # ∂Q/∂φ̇ = −G
        jw = -np.einsum("kq,kqi,kqj,ik,jk->ij", wg, beta, beta, xt * pt, pt, optimize=True)
        jw -= np.einsum("kq,kqi,kqj,ik,jk->ij", wg, beta, beta, xn * pn, pn, optimize=True)
        r = xt * pt[:, :, None] * ut[None] + xn * pn[:, :, None] * un[None]  # (i, k, q)
        # (a) height factor: ∂y_kq/∂φ_m = −β_kqm sin φ_m
        jp = np.einsum("kq,kqm,m,kqi,ikq->im", w * dg, beta, s, beta, r, optimize=True)
        # (b) n_i·e_k and (c) n_i·n_k
        bwt = np.einsum("mq,mqi,mq->im", wg, beta, ut)  # Σ_q wg_mq β_mqi ut_mq
        bwn = np.einsum("mq,mqi,mq->im", wg, beta, un)
        jp += -xt * bwt * pn + xn * bwn * pt
        jp[np.diag_indices(n)] += xt * np.sum(bwt * pn, axis=1) - xn * np.sum(bwn * pt, axis=1)
        # (d) velocities along e_k and n_k
        jp += -(xt * pt * bwn - xn * pn * bwt)
        bb = np.einsum("kq,kqi,kqm->ikm", wg, beta, beta)
        jp += dphi[None, :] * (
            np.einsum("ikm,ik,mk->im", bb, xt * pt, pn) - np.einsum("ikm,ik,mk->im", bb, xn * pn, pt)
        )
        up = _upper_ones(n)
        return up @ jp, up @ jw


class _DragEffect(Effect):
    """Resistive-force drag with coefficients (xi_t, xi_n); subclasses set ``self._rft``."""

    coefficients = ("xi_t", "xi_n")
    bounds = {"xi_t": (0.0, np.inf), "xi_n": (0.0, np.inf)}
    _rft: _RFT

    def features(self, t, phi, dphi):
        return self._rft.features(phi, dphi)

    def jacobians(self, coef, phi, dphi):
        return self._rft.jacobians(coef[0], coef[1], phi, dphi)


@register_effect
class FluidDrag(_DragEffect):
    name = "fluid_drag"
    explanation = (
        "**Fluid drag on the rods' absolute motion** (resistive-force theory, Gray & Hancock). "
        "Every piece of the cilium feels a drag against its own velocity through the water: "
        "`xi_t` per unit length for sliding along itself, `xi_n` (about twice as large) for "
        "moving sideways. The paper's damping `b` acts only on the *bending* rates, so a "
        "straight cilium swinging as a whole is damped only at its base; real water drags "
        "hardest on the fast-moving tip. Missing drag shows up as extra force on the outer "
        "rods during the fast effective stroke."
    )
    def __init__(self):
        self._rft = _RFT(2)


@register_effect
class WallDrag(_DragEffect):
    name = "wall_drag"
    explanation = (
        "**Drag that grows near the cell surface** (Katz, Blake & Paveri-Fontana 1975). "
        "Close to a wall the water cannot get out of the way, so resistance coefficients rise "
        "roughly as 1/ln(2h/a) at height h for a cilium of radius a. `xi_t` and `xi_n` are "
        "the coefficients at the height of the cilium's length; parts near the wall feel "
        "more. Missing wall drag shows up as extra force during the recovery stroke, when "
        "the cilium sweeps low over the surface."
    )
    def __init__(self, radius: float = 0.0125, h_min: float = 2.0):
        """``radius`` as a fraction of the cilium length; heights below h_min·a are clamped."""
        self.radius, self.h_min = float(radius), float(h_min)
        self._rft = _RFT(4, self._g, self._dg)

    def _g(self, y: np.ndarray, n: int) -> np.ndarray:
        a = self.radius * n
        h = np.maximum(y, self.h_min * a)
        return np.log(2.0 * n / a) / np.log(2.0 * h / a)

    def _dg(self, y: np.ndarray, n: int) -> np.ndarray:
        a = self.radius * n
        h = np.maximum(y, self.h_min * a)
        d = -np.log(2.0 * n / a) / (np.log(2.0 * h / a) ** 2 * h)
        return np.where(y > self.h_min * a, d, 0.0)


# ---------------------------------------------------------------- hinge-local effects
@register_effect
class QuadraticDamping(Effect):
    name = "quadratic_damping"
    explanation = (
        "**Damping that grows with the square of the bending rate**, Q^rel_i = −b2·|ψ̇_i|ψ̇_i. "
        "Fast bending meets more than proportional resistance, as in turbulent-like losses or "
        "rate-stiffening internal friction. Missing, it leaves force errors that peak where "
        "a hinge bends fastest and change sign with the bending direction."
    )
    coefficients = ("b2",)
    bounds = {"b2": (0.0, np.inf)}

    def features(self, t, phi, dphi):
        w = to_relative(dphi)
        return (-np.abs(w) * w)[..., None]

    def jacobians(self, coef, phi, dphi):
        n = phi.size
        w = to_relative(dphi)
        return np.zeros((n, n)), -2.0 * coef[0] * np.abs(w)[:, None] * relative_matrix(n)


@register_effect
class CubicStiffness(Effect):
    name = "cubic_stiffness"
    explanation = (
        "**Nonlinear elasticity of the hinges**, Q^rel_i = −k3·ψ_i³. With k3 > 0 a hinge "
        "stiffens as it bends further (as the axoneme's links straighten out); with k3 < 0 it "
        "softens. Missing, it leaves force errors at the extremes of each hinge's bend."
    )
    coefficients = ("k3",)
    bounds = {"k3": (-np.inf, np.inf)}

    def features(self, t, phi, dphi):
        return (-to_relative(phi) ** 3)[..., None]

    def jacobians(self, coef, phi, dphi):
        n = phi.size
        p = to_relative(phi)
        return -3.0 * coef[0] * (p**2)[:, None] * relative_matrix(n), np.zeros((n, n))


def _coupling_matrix(n: int) -> np.ndarray:
    """DᵀD for the energy ½ Σ_i (ψ_{i+1} − ψ_i)²."""
    d = np.eye(n, k=1)[: n - 1] - np.eye(n)[: n - 1]
    return d.T @ d


@register_effect
class NeighbourCoupling(Effect):
    name = "neighbour_coupling"
    explanation = (
        "**Elastic coupling between adjacent hinges**, as from the interdoublet (nexin) links "
        "that tie neighbouring stretches of the axoneme. The energy ½·k_nb·Σ(ψ_{i+1} − ψ_i)² "
        "resists *changes* of bending along the cilium, so it smooths the bend. Missing, it "
        "leaves errors where curvature changes sharply from one hinge to the next."
    )
    coefficients = ("k_nb",)
    bounds = {"k_nb": (0.0, np.inf)}

    def features(self, t, phi, dphi):
        n = phi.shape[-1]
        return (-(to_relative(phi) @ _coupling_matrix(n).T))[..., None]

    def jacobians(self, coef, phi, dphi):
        n = phi.size
        return -coef[0] * _coupling_matrix(n) @ relative_matrix(n), np.zeros((n, n))


@register_effect
class ViscoelasticMemory(Effect):
    name = "viscoelastic_memory"
    explanation = (
        "**Viscoelastic memory of the hinges** (a Maxwell element: a spring k_m in series with "
        "a dashpot). The hinge force relaxes exponentially with time constant `tau` (in beat "
        "cycles), Q^rel_i = −k_m·z_i with ż_i = ψ̇_i − z_i/τ, so the force depends on recent "
        "bending history, not only on the present state. Missing, it leaves errors that lag "
        "the bending by about τ."
    )
    coefficients = ("k_m",)
    bounds = {"k_m": (0.0, np.inf)}
    n_aux = 1

    def __init__(self, tau: float = 0.05):
        if not tau > 0:
            raise CiliaInputError(f"memory time constant tau must be > 0, got {tau}")
        self.tau = float(tau)

    def features(self, t, phi, dphi):
        """z from the periodic steady state: ẑ_k = iω_k ψ̂_k / (iω_k + 1/τ) on a uniform cycle."""
        if t is None:
            raise CiliaInputError("viscoelastic_memory needs the whole cycle (a phase grid)")
        t = np.asarray(t, dtype=float)
        g = t.size
        if g < 4 or not np.allclose(np.diff(t), 1.0 / g, rtol=1e-6, atol=1e-12):
            raise CiliaInputError("viscoelastic_memory needs a uniform phase grid over one cycle")
        psi = to_relative(phi)
        omega = 2j * np.pi * np.fft.rfftfreq(g, d=1.0 / g)
        z = np.fft.irfft(np.fft.rfft(psi, axis=0) * (omega / (omega + 1.0 / self.tau))[:, None],
                         n=g, axis=0)
        return (-z)[..., None]

    def aux_initial(self, t, phi, dphi, index=0):
        """z at grid sample ``index`` of the periodic steady state (see ``features``)."""
        return -self.features(t, phi, dphi)[index, :, 0]

    # forward simulation: z (N,) per rod
    def q_rel(self, coef, phi, dphi):
        raise CiliaInputError("viscoelastic_memory carries a state; use q_rel_aux")

    def q_rel_aux(self, coef, phi, dphi, z):
        return -coef[0] * z

    def aux_rhs(self, coef, phi, dphi, z):
        return to_relative(dphi) - z / self.tau

    def aux_jacobians(self, coef, phi, dphi, z):
        n = phi.size
        zero = np.zeros((n, n))
        return (zero, zero, -coef[0] * np.eye(n), zero, relative_matrix(n), -np.eye(n) / self.tau)


def extras_for(effects: Iterable[Effect], theta: Mapping[str, np.ndarray], n_rods: int) -> list:
    """Bound extra forces for forward simulation, with memory states sized to the chain."""
    return [e.bind(theta[e.name], n_rods=n_rods) for e in effects]


def feature_stack(
    effects: Iterable[Effect], t: np.ndarray | None, phi: np.ndarray, dphi: np.ndarray
) -> tuple[np.ndarray, list[tuple[str, str]]]:
    """All effects' features side by side, (G, N, Σ n_coef), with (effect, coefficient) labels."""
    blocks, labels = [], []
    for e in effects:
        f = np.asarray(e.features(t, phi, dphi), dtype=float)
        if f.shape != phi.shape + (e.n_coef,):
            raise ValueError(f"effect {e.name!r}: features have shape {f.shape}, "
                             f"expected {phi.shape + (e.n_coef,)}")
        blocks.append(f)
        labels += [(e.name, c) for c in e.coefficients]
    if not blocks:
        return np.zeros(phi.shape + (0,)), []
    return np.concatenate(blocks, axis=-1), labels
