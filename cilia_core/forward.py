"""The forward (Cauchy) problem of eq. 2 under a piecewise-constant control (paper section 3).

The right-hand side jumps at interval boundaries, so the integration restarts at each
one. The system is stiff (b = 5000 against inertia of order N), so it uses an implicit
method with the analytic Jacobian below: by default "BDF3", the paper's variable-order
BDF of order ≤ 3 (a compiled port of scipy's BDF, ``_kernels.bdf3_base``, which also
carries viscoelastic memory's state); scipy's Radau
(the fallback where the kernel cannot run, and the tests' reference), BDF and LSODA, each
with that Jacobian, are the others.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from scipy.linalg.lapack import dposv

from ._kernels import BDF_KAPPA, HAVE_NUMBA, MEM_KM, MEM_TAU, N_EXTRA, PSI_RUNAWAY, bdf3_base
from .chain import forces_from_relative, inertia_matrices, lever, relative_matrix, to_relative
from .errors import CiliaInputError


class ExtraForce(Protocol):
    """An extra generalised relative force Q^rel(φ, φ̇) with its Jacobians (effects use this)."""

    def q_rel(self, phi: np.ndarray, dphi: np.ndarray) -> np.ndarray: ...

    def jacobians(self, phi: np.ndarray, dphi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(∂Q^rel/∂φ, ∂Q^rel/∂φ̇), each (N, N), at one state."""
        ...


class AuxExtraForce(Protocol):
    """An extra force with ``n_aux`` auxiliary states z (memory effects): Q^rel(φ, φ̇, z), ż.

    ``aux_jacobians`` returns (∂Q/∂φ, ∂Q/∂φ̇, ∂Q/∂z, ∂ż/∂φ, ∂ż/∂φ̇, ∂ż/∂z) at one state.
    """

    n_aux: int

    def q_rel_aux(self, phi: np.ndarray, dphi: np.ndarray, z: np.ndarray) -> np.ndarray: ...

    def aux_rhs(self, phi: np.ndarray, dphi: np.ndarray, z: np.ndarray) -> np.ndarray: ...

    def aux_jacobians(self, phi: np.ndarray, dphi: np.ndarray, z: np.ndarray) -> tuple: ...


@dataclass(frozen=True)
class Control:
    """Piecewise-constant stiffness and equilibria on L equal intervals of the cycle."""

    c: np.ndarray  # (L, N)
    psi0: np.ndarray  # (L, N)

    @property
    def n_intervals(self) -> int:
        return int(self.c.shape[0])

    def interval(self, t: np.ndarray) -> np.ndarray:
        """Index of the interval holding each phase t (periodic)."""
        s = np.mod(np.asarray(t, dtype=float), 1.0)
        return np.minimum((s * self.n_intervals).astype(int), self.n_intervals - 1)


@dataclass
class ForwardResult:
    """Motion φ(t), φ̇(t) at t_eval, plus solver statistics."""

    t: np.ndarray
    phi: np.ndarray  # (len(t), N)
    dphi: np.ndarray
    nfev: int
    njev: int
    nlu: int
    n_steps: int
    success: bool
    message: str = ""
    final_state: np.ndarray = field(default_factory=lambda: np.zeros(0))
    aux: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (len(t), n_aux)
    method: str = ""  # what ran: the method asked for, "Radau" (fallback) or "BDF3+Radau"
    requested: str = ""  # the method asked for
    fallback: str = ""  # why another method ran instead of (or besides) the one asked for; "" if none


class ChainDynamics:
    """Right-hand side and analytic Jacobian of eq. 2 for the base force model plus extras."""

    def _ab(self, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A and B at one state via cos(φi−φj) = cicj + sisj (no N×N trig calls)."""
        cs, sn = np.cos(phi), np.sin(phi)
        cc, ss = cs[:, None] * cs[None, :], sn[:, None] * sn[None, :]
        sc = sn[:, None] * cs[None, :]
        a = self.m * (cc + ss)
        a[self._diag] = self._adiag
        b = self.m * (sc - sc.T)
        return a, b

    @staticmethod
    def _solve_spd(a: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """A x = rhs for the SPD inertia matrix, by LAPACK's Cholesky (little call overhead)."""
        _, x, info = dposv(a, rhs)
        return x if info == 0 else np.linalg.solve(a, rhs)

    def __init__(self, n_rods: int, damping: float, extras: Sequence[ExtraForce] = ()):
        self.n = n_rods
        self.b = float(damping)
        self.p = relative_matrix(n_rods)
        self.ptp = self.p.T @ self.p
        self.m = lever(n_rods)
        self.extras = tuple(extras)
        self.c = np.zeros(n_rods)
        self.psi0 = np.zeros(n_rods)
        self._k_phi = np.zeros((n_rods, n_rods))
        self._diag = np.diag_indices(n_rods)
        self._adiag = inertia_matrices(np.zeros(n_rods))[0].diagonal().copy()
        # extras with auxiliary states (memory) and an optional time-dependent control
        self.aux_extras = tuple(e for e in self.extras if getattr(e, "n_aux", 0))
        self.extras = tuple(e for e in self.extras if not getattr(e, "n_aux", 0))
        self.n_aux = int(sum(e.n_aux for e in self.aux_extras))
        self.control_fn = None  # t ↦ (c, ψ⁰) for a smooth control law

    def set_control(self, c: np.ndarray, psi0: np.ndarray) -> None:
        self.c = np.asarray(c, dtype=float)
        self.psi0 = np.asarray(psi0, dtype=float)
        self._k_phi = -self.p.T @ (self.c[:, None] * self.p)  # ∂Q/∂φ of the elastic part

    def q_rel(self, phi: np.ndarray, dphi: np.ndarray) -> np.ndarray:
        q = -self.c * (to_relative(phi) - self.psi0) - self.b * to_relative(dphi)
        for e in self.extras:
            q = q + e.q_rel(phi, dphi)
        return q

    def accel(self, phi: np.ndarray, dphi: np.ndarray) -> np.ndarray:
        a, b = self._ab(phi)
        rhs = forces_from_relative(self.q_rel(phi, dphi)) - b @ dphi**2
        return self._solve_spd(a, rhs)

    def rhs(self, t: float, y: np.ndarray) -> np.ndarray:
        n = self.n
        if self.control_fn is not None:
            self.set_control(*self.control_fn(t))
        if self.n_aux:
            return self._rhs_aux(y)
        phi, w = y[:n], y[n:]
        return np.concatenate([w, self.accel(phi, w)])

    def _split_aux(self, y: np.ndarray):
        n, k = self.n, 2 * self.n
        zs = []
        for e in self.aux_extras:
            zs.append(y[k : k + e.n_aux])
            k += e.n_aux
        return y[:n], y[n : 2 * n], zs

    def _rhs_aux(self, y: np.ndarray) -> np.ndarray:
        phi, w, zs = self._split_aux(y)
        a, b = self._ab(phi)
        q = self.q_rel(phi, w)
        for e, z in zip(self.aux_extras, zs, strict=True):
            q = q + e.q_rel_aux(phi, w, z)
        acc = np.linalg.solve(a, forces_from_relative(q) - b @ w**2)
        dz = [e.aux_rhs(phi, w, z) for e, z in zip(self.aux_extras, zs, strict=True)]
        return np.concatenate([w, acc, *dz])

    def _jac_aux(self, t: float, y: np.ndarray) -> np.ndarray:
        """Jacobian with auxiliary states: the chain block plus the ż rows and Q(z) columns."""
        n, na = self.n, self.n_aux
        phi, w, zs = self._split_aux(y)
        saved = self.extras
        blocks = [e.aux_jacobians(phi, w, z) for e, z in zip(self.aux_extras, zs, strict=True)]
        # fold each aux force into the chain part as a frozen-z extra for the (φ, φ̇) block
        frozen = [_FrozenAux(e, z, jb) for e, z, jb in zip(self.aux_extras, zs, blocks,
                                                         strict=True)]
        self.extras = saved + tuple(frozen)
        try:
            jac_chain = self.jac(t, np.concatenate([phi, w]), _plain=True)
        finally:
            self.extras = saved
        a, _ = self._ab(phi)
        out = np.zeros((2 * n + na, 2 * n + na))
        out[: 2 * n, : 2 * n] = jac_chain
        k = 2 * n
        for e, jb in zip(self.aux_extras, blocks, strict=True):
            _, _, dq_dz, dz_dphi, dz_dw, dz_dz = jb
            out[n : 2 * n, k : k + e.n_aux] = np.linalg.solve(a, self.p.T @ dq_dz)
            out[k : k + e.n_aux, :n] = dz_dphi
            out[k : k + e.n_aux, n : 2 * n] = dz_dw
            out[k : k + e.n_aux, k : k + e.n_aux] = dz_dz
            k += e.n_aux
        return out

    def jac(self, t: float, y: np.ndarray, _plain: bool = False) -> np.ndarray:
        n = self.n
        if self.control_fn is not None and not _plain:
            self.set_control(*self.control_fn(t))
        if self.n_aux and not _plain:
            return self._jac_aux(t, y)
        phi, w = y[:n], y[n : 2 * n]
        a, b = self._ab(phi)
        rhs = forces_from_relative(self.q_rel(phi, w)) - b @ w**2
        alpha = self._solve_spd(a, rhs)
        c0 = a.copy()
        np.fill_diagonal(c0, 0.0)  # M∘cos(Δ) off the diagonal
        v = w**2
        dq_dphi = self._k_phi.copy()
        dq_dw = -self.b * self.ptp
        for e in self.extras:
            jp, jw = e.jacobians(phi, w)
            dq_dphi += self.p.T @ jp
            dq_dw += self.p.T @ jw
        # ∂/∂φ of (Q − Bφ̇² − Aα) at fixed α: see docs/model.md §1 and tests/test_forward.py
        d_phi = dq_dphi - (np.diag(c0 @ v) - c0 * v[None, :]) + (np.diag(b @ alpha) - b * alpha)
        d_w = dq_dw - 2.0 * b * w[None, :]
        jac = np.zeros((2 * n, 2 * n))
        jac[:n, n:] = np.eye(n)
        jac[n:, :] = self._solve_spd(a, np.hstack([d_phi, d_w]))
        return jac


class _FrozenAux:
    """An auxiliary-state force seen at fixed z, for the (φ, φ̇) block of the Jacobian."""

    def __init__(self, extra, z: np.ndarray, blocks: tuple):
        self.extra, self.z, self.blocks = extra, z, blocks

    def q_rel(self, phi: np.ndarray, dphi: np.ndarray) -> np.ndarray:
        return self.extra.q_rel_aux(phi, dphi, self.z)

    def jacobians(self, phi: np.ndarray, dphi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.blocks[0], self.blocks[1]


# effects the compiled kernels carry: name -> the ``_kernels`` ex slots of its coefficients
COMPILED_EFFECTS: dict[str, tuple[int, ...]] = {
    "quadratic_damping": (0,), "cubic_stiffness": (1,), "neighbour_coupling": (2,),
    "fluid_drag": (3, 4), "wall_drag": (5, 6), "viscoelastic_memory": (MEM_KM,),
}
COMPILED_MEMORY = "viscoelastic_memory"  # the one effect with a state the kernel carries


def compiled_extras(extras: Sequence[ExtraForce], *, n_rods: int | None = None) -> np.ndarray | None:
    """The kernels' ex vector for these extras, or None if one of them is not compiled.

    Memory is compiled when it is the library's ``viscoelastic_memory``, alone among the
    extras with a state and sized to the chain (``n_rods`` states; n_rods None: refused).
    """
    from .effects import EFFECTS

    ex = np.zeros(N_EXTRA)
    n_mem = 0
    for e in extras:
        eff = getattr(e, "effect", None)
        name = getattr(eff, "name", "")
        slots = COMPILED_EFFECTS.get(name)
        # only the library's own classes: a subclass may change the force
        if slots is None or type(eff) is not EFFECTS.get(name):
            return None
        n_aux = getattr(e, "n_aux", 0)
        if (name == COMPILED_MEMORY) != bool(n_aux):
            return None
        if n_aux:
            n_mem += 1
            if n_mem > 1 or n_rods is None or n_aux != n_rods or not eff.tau > 0:
                return None
            ex[MEM_TAU] = eff.tau
        for k, v in zip(slots, np.asarray(e.coef, dtype=float), strict=True):
            ex[k] += v
        if name == "wall_drag":
            ex[7], ex[8] = eff.radius, eff.h_min
    return ex


Method = Literal["BDF3", "Radau", "BDF", "LSODA"]
"""Integrators: the compiled BDF3 kernel, or scipy's solve_ivp with the analytic Jacobian."""

FALLBACK_METHOD = "Radau"
"""What runs where the BDF3 kernel cannot: scipy's Radau (L-stable, order 5) with ``jac``."""

Fallback = Literal["Radau", "none"]
"""Whether a BDF3 run may hand over to :data:`FALLBACK_METHOD` ("none": it fails instead)."""


def _kernel_gap(dyn: ChainDynamics, ex: np.ndarray | None, harm: np.ndarray, use_kernel: bool) -> str:
    """Why the BDF3 kernel cannot run this model ("" when it can)."""
    if ex is None and dyn.n_aux:
        return (f"an effect with auxiliary states (memory) other than one {COMPILED_MEMORY} sized to "
                "the chain is not compiled")
    if ex is None:
        return "an effect outside forward.COMPILED_EFFECTS is not compiled"
    if dyn.control_fn is not None and harm.shape[0] == 0:
        return "a time-dependent control without psi0 harmonics is not compiled"
    if use_kernel and not HAVE_NUMBA:
        return "numba is not installed (the kernel's loops in plain Python are slow)"
    return ""


def simulate(
    control: Control,
    *,
    damping: float,
    phi0: np.ndarray,
    dphi0: np.ndarray,
    t_span: tuple[float, float] = (0.0, 1.0),
    t_eval: np.ndarray | None = None,
    extras: Sequence[ExtraForce] = (),
    method: Method = "BDF3",
    fallback: Fallback = "Radau",
    rtol: float = 1e-5,
    atol: float = 1e-7,
    atol_rate: float | None = None,
    aux0: np.ndarray | None = None,
    use_kernel: bool = True,
    kappa: np.ndarray | None = None,
    max_rhs: int | None = None,
) -> ForwardResult:
    """Integrate eq. 2 from (φ0, φ̇0) over t_span (phases; periodic control), by interval.

    A control with a method ``at(t) -> (c, ψ⁰)`` (the smooth law) is time-dependent and
    has no jumps. Extras with auxiliary states start from ``aux0`` (zeros by default).

    "BDF3" (the default) is the compiled kernel ``_kernels.bdf3_base`` (the paper's BDF of
    order ≤ 3) for the base model, the smooth law's ψ⁰(t) and the extras of
    ``COMPILED_EFFECTS`` (viscoelastic memory with its state z: the kernel integrates
    (φ, φ̇, z) together); ``use_kernel=False`` runs the same driver as plain Python
    (numba's ``py_func``). "Radau", "BDF" and "LSODA" are scipy's ``solve_ivp`` with the
    analytic Jacobian ``ChainDynamics.jac``. The method that ran is the one asked for,
    except for one documented fallback, which ``fallback="none"`` refuses:

    * "BDF3" on a model the kernel does not carry (other effects, a memory effect other
      than the library's viscoelastic_memory, a control
      without ψ⁰ harmonics, or no numba) runs scipy's Radau: ``method`` is then "Radau"
      and ``fallback`` and ``message`` say why (with "none": CiliaInputError);
    * an interval where BDF3 would need more than ``_kernels.BDF_BUDGET_STEPS`` steps (a
      stiff, lightly damped oscillation, which BDF3, not A-stable, resolves at h ~ 1/ω)
      is redone by the L-stable Radau: ``method`` is then "BDF3+Radau" and ``message``
      says how many intervals (with "none": the run fails).

    A motion that runs away under BDF3 (a hinge bent beyond ``_kernels.PSI_RUNAWAY``, two
    full turns: a softening cubic stiffness past its barrier blows up in finite time) fails
    at once, with no Radau: there is no solution to the interval's end to hand over.

    ``kappa`` (4 values, orders 0..3) selects the kernel's formula: None or zeros give the
    pure BDF (the paper's), ``_kernels.NDF_KAPPA`` scipy's NDF. ``max_rhs`` caps the
    right-hand-side evaluations of the scipy paths (a run over it fails with a message):
    a search over coefficients may try some that make the chain extremely stiff.

    ``atol_rate`` (default ``atol``) is the absolute tolerance of the rates φ̇ alone. A
    stiff chain starts each interval with a thin layer where φ̇ relaxes to the slow motion;
    resolving φ̇ there to ``atol`` costs most of the steps and hardly moves φ.
    """
    n = control.c.shape[1]
    phi0 = np.asarray(phi0, dtype=float)
    dphi0 = np.asarray(dphi0, dtype=float)
    if phi0.shape != (n,) or dphi0.shape != (n,):
        raise CiliaInputError(f"initial state must have {n} angles and {n} rates")
    if damping <= 0:
        raise CiliaInputError(f"damping b must be > 0, got {damping}")
    if method not in ("BDF3", "Radau", "BDF", "LSODA"):
        raise CiliaInputError(f"unknown method {method!r}: BDF3, Radau, BDF or LSODA")
    if fallback not in ("Radau", "none"):
        raise CiliaInputError(f"fallback must be 'Radau' or 'none', got {fallback!r}")
    t0, t1 = map(float, t_span)
    if t_eval is None:
        t_eval = np.linspace(t0, t1, 201)
    t_eval = np.asarray(t_eval, dtype=float)
    dyn = ChainDynamics(n, damping, extras)
    if max_rhs is not None:
        dyn.rhs = _budgeted(dyn.rhs, int(max_rhs))
    dyn.control_fn = getattr(control, "at", None)
    ex = compiled_extras(tuple(dyn.extras) + tuple(dyn.aux_extras), n_rods=n)
    harm = charm = np.zeros((0, n))
    if dyn.control_fn is not None and hasattr(control, "d_coef"):
        if getattr(control, "c_harmonics", 0):  # c(t) varies: d's harmonics and c's own
            harm = np.ascontiguousarray(control.d_coef)
            charm = np.ascontiguousarray(np.vstack([control.stiffness, control.c_coef]))
        else:
            harm = np.ascontiguousarray(control.d_coef / control._c_eff()[None, :])  # ψ⁰(t)
    requested, why = method, ""
    bdf3 = None  # the BDF3 kernel to run
    if method == "BDF3":
        why = _kernel_gap(dyn, ex, harm, use_kernel)
        if why and fallback == "none":
            raise CiliaInputError(f"BDF3 cannot run here: {why}")
        if why:
            method = FALLBACK_METHOD
        else:
            bdf3 = bdf3_base.py_func if (HAVE_NUMBA and not use_kernel) else bdf3_base
    kappa = BDF_KAPPA if kappa is None else np.asarray(kappa, dtype=float)
    if kappa.shape != (4,):
        raise CiliaInputError(f"kappa must have 4 values (orders 0..3), got {kappa.shape}")
    lsteps = 1 if dyn.control_fn is not None else control.n_intervals
    # interval boundaries inside the span
    k0, k1 = int(np.floor(t0 * lsteps + 1e-12)), int(np.ceil(t1 * lsteps - 1e-12))
    edges = np.clip(np.arange(k0, k1 + 1) / lsteps, t0, t1)
    edges[0], edges[-1] = t0, t1
    aux0 = np.zeros(dyn.n_aux) if aux0 is None else np.asarray(aux0, dtype=float)
    if aux0.shape != (dyn.n_aux,):
        raise CiliaInputError(f"auxiliary initial state must have {dyn.n_aux} values")
    y = np.concatenate([phi0, dphi0, aux0])
    tol = np.full(y.size, float(atol))
    if atol_rate is not None:
        if not atol_rate > 0:
            raise CiliaInputError(f"atol_rate must be > 0, got {atol_rate}")
        tol[n : 2 * n] = float(atol_rate)
    out = np.full((t_eval.size, 2 * n + dyn.n_aux), np.nan)
    ex_k = np.zeros(N_EXTRA) if ex is None else ex
    nfev = njev = nlu = steps = handed_over = 0
    ok, msg = True, ""
    for k in range(len(edges) - 1):
        a, b = edges[k], edges[k + 1]
        if b <= a:
            continue
        idx = int(np.floor(0.5 * (a + b) * lsteps)) % lsteps
        if dyn.control_fn is None:
            dyn.set_control(control.c[idx], control.psi0[idx])
        elif bdf3 is not None:
            dyn.set_control(*dyn.control_fn(a))  # the kernel sets c(t), ψ⁰(t) from harm, charm
        last = k == len(edges) - 2
        sel = (t_eval >= a) & ((t_eval < b) if not last else (t_eval <= b))
        if bdf3 is not None:
            at_start = sel & (t_eval <= a)
            out[at_start] = y
            inner = sel & ~at_start
            y_end, vals, arr = bdf3(
                y, a, b, t_eval[inner], rtol, tol, dyn.m, dyn._adiag, dyn.c, dyn.psi0, dyn.b,
                kappa, ex_k, harm, charm,
            )
            nfev += int(arr[0])
            njev += int(arr[1])
            steps += int(arr[2])
            nlu += int(arr[3])
            if arr[4] == -1:
                ok, msg = False, f"interval {idx + 1}: step size underflow"
                break
            if arr[4] == -3:  # no solution to the interval's end: Radau would only spend its budget
                psi = to_relative(y_end[:n])
                i = int(np.argmax(np.where(np.isfinite(psi), np.abs(psi), np.inf)))
                ok, msg = False, (f"interval {idx + 1}: the motion ran away (hinge {i + 1} bent to {psi[i]:.3g} rad, "
                                  f"beyond ±{PSI_RUNAWAY / np.pi:.0f}π), no solution to hand to {FALLBACK_METHOD}")
                break
            if arr[4] == 0:
                out[inner] = vals
                y = y_end
                continue
            # -2: over the step budget (a stiff, lightly damped oscillation): Radau redoes it
            if fallback == "none":
                ok, msg = False, f"interval {idx + 1}: over the BDF3 step budget (fallback='none')"
                break
            handed_over += 1
        from scipy.integrate import solve_ivp  # here: scipy.integrate is not needed by BDF3 (issue 15)

        try:
            sol = solve_ivp(
                dyn.rhs, (a, b), y, method=FALLBACK_METHOD if method == "BDF3" else method,
                jac=dyn.jac, rtol=rtol, atol=tol, dense_output=bool(sel.any()),
            )
        except _OverBudget as exc:
            ok, msg = False, f"interval {idx + 1}: {exc}"
            break
        nfev += sol.nfev
        njev += sol.njev
        nlu += sol.nlu
        steps += sol.t.size - 1
        if not sol.success:
            ok, msg = False, f"interval {idx + 1}: {sol.message}"
            break
        if sel.any():
            out[sel] = sol.sol(t_eval[sel]).T
        y = sol.y[:, -1]
    if handed_over:
        method = f"BDF3+{FALLBACK_METHOD}"
        why = (f"BDF3 handed {handed_over} of {len(edges) - 1} intervals to {FALLBACK_METHOD} (over "
               "its step budget: a stiff, lightly damped oscillation)")
    elif why:
        why = f"BDF3 asked, {FALLBACK_METHOD} ran: {why}"
    if ok and why:
        msg = why
    return ForwardResult(
        t=t_eval,
        phi=out[:, :n],
        dphi=out[:, n : 2 * n],
        nfev=nfev,
        njev=njev,
        nlu=nlu,
        n_steps=steps,
        success=ok,
        message=msg,
        final_state=y,
        aux=out[:, 2 * n :],
        method=method,
        requested=requested,
        fallback=why,
    )


class _OverBudget(Exception):
    """The right-hand-side budget of one simulation is spent."""


def _budgeted(rhs, budget: int):
    count = [0]

    def wrapped(t, y):
        count[0] += 1
        if count[0] > budget:
            raise _OverBudget(f"over the budget of {budget} right-hand-side evaluations")
        return rhs(t, y)

    return wrapped


def simulate_periodic(
    control: Control,
    *,
    damping: float,
    phi0: np.ndarray,
    dphi0: np.ndarray | None = None,
    extras: Sequence[ExtraForce] = (),
    tol: float = 1e-5,
    max_cycles: int = 400,
    n_eval: int = 200,
    method: Method = "Radau",
    rtol: float = 1e-7,
    atol: float = 1e-9,
    accept_drift: float = 0.0,
) -> tuple[ForwardResult, int]:
    """Run whole cycles until two successive cycles differ by less than ``tol`` rad.

    Returns the last cycle (phases in [0, 1)) and the number of cycles run. The base
    model's whole-chain swing is lightly damped, so this can take tens of cycles. Some
    motions never settle but drift by a constant step per cycle (seen: 1.4e-4 rad with
    quadratic damping); with ``accept_drift`` > 0 such a motion is accepted once the
    difference has stopped shrinking (by less than 10% over 20 cycles) below that bound.
    """
    n = control.c.shape[1]
    dphi0 = np.zeros(n) if dphi0 is None else dphi0
    t_eval = np.arange(n_eval) / n_eval
    prev = None
    diffs: list[float] = []
    phi, dphi = np.asarray(phi0, float), np.asarray(dphi0, float)
    aux = None
    for cycle in range(1, max_cycles + 1):
        res = simulate(
            control, damping=damping, phi0=phi, dphi0=dphi, t_eval=t_eval, extras=extras,
            method=method, rtol=rtol, atol=atol, aux0=aux,
        )
        if not res.success:
            raise RuntimeError(f"forward simulation failed in cycle {cycle}: {res.message}")
        if prev is not None:
            diffs.append(float(np.max(np.abs(res.phi - prev))))
            if diffs[-1] < tol:
                return res, cycle
            if (accept_drift > 0 and len(diffs) > 20 and diffs[-1] < accept_drift
                    and diffs[-1] > 0.9 * diffs[-21]):
                return res, cycle
        prev = res.phi
        phi, dphi = res.final_state[:n], res.final_state[n : 2 * n]
        aux = res.final_state[2 * n :]
    raise RuntimeError(f"no periodic beat after {max_cycles} cycles (tolerance {tol} rad)")
