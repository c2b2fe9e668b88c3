"""Compiled kernels for the forward problem of the base model (numba, when importable).

The profile of a fit is dominated by the verification's integrator: a few thousand
steps, each a handful of 20×20 operations, where Python's per-call overhead is most of
the cost. ``bdf3_base`` (the default) is scipy's variable-order BDF capped at order 3,
the paper's method. ``forward.simulate`` falls back to scipy's Radau when numba is
missing or the model has effects the kernel does not carry.

For the chain's own lever matrix (m_ij depends on max(i, j) only) the inertia matrix A(φ)
is a rank-2 semiseparable matrix plus a diagonal, so the right-hand side
(``_rhs_chain_into``) and the Newton stage solve's products (``_stage_solve_chain_into``)
take O(N) instead of the dense O(N³) factor and O(N²) products: the same steps and the
same f to rounding, a third less time per warm refit (issue 15). Other m take the dense path.
"""

from __future__ import annotations

import numpy as np

from . import _pava
from ._numba import HAVE_NUMBA, njit


@njit(cache=True)
def _cholesky_into(a, lo):
    """Lower Cholesky factor of SPD ``a`` into ``lo`` (plain loops: quick to compile, no LAPACK glue)."""
    n = a.shape[0]
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= lo[j, k] * lo[j, k]
        lo[j, j] = np.sqrt(s)
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= lo[i, k] * lo[j, k]
            lo[i, j] = s / lo[j, j]


@njit(cache=True)
def _cholesky_solve_into(lo, b, x):
    """x with (lo loᵀ) x = b, by the two triangular solves (x may be b)."""
    n = lo.shape[0]
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= lo[i, k] * x[k]
        x[i] = s / lo[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= lo[k, i] * x[k]
        x[i] = s / lo[i, i]


@njit(cache=True)
def _chol_solve(a, rhs):
    """Solve A X = rhs for SPD A, column by column."""
    n = a.shape[0]
    lo = np.zeros((n, n))
    _cholesky_into(a, lo)
    x = rhs.copy()
    col = np.empty(n)
    for c in range(x.shape[1]):
        for i in range(n):
            col[i] = x[i, c]
        _cholesky_solve_into(lo, col, col)
        for i in range(n):
            x[i, c] = col[i]
    return x


@njit(cache=True)
def _ab(phi, m, adiag):
    n = phi.size
    cs = np.cos(phi)
    sn = np.sin(phi)
    a = np.empty((n, n))
    b = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            a[i, j] = m[i, j] * (cs[i] * cs[j] + sn[i] * sn[j])
            b[i, j] = m[i, j] * (sn[i] * cs[j] - cs[i] * sn[j])
        a[i, i] = adiag[i]
    return a, b


@njit(cache=True)
def _rhs(y, m, adiag, c, psi0, damping, ex):
    """f(y) of the base model (allocating; the integrators' loops use ``_rhs_into``)."""
    n = c.size
    out = np.empty(y.size)
    _rhs_into(y, m, adiag, c, psi0, damping, ex, out, np.empty((n, n)), np.empty((n, n)),
              np.zeros((n, n)), np.empty(n), np.empty(n), np.empty(n))
    return out


# Compiled extra effects: ex = [b2, k3, k_nb, xi_t, xi_n, xi_t_wall, xi_n_wall, radius,
# h_min, k_m, tau] (the effects of the same names in effects.py: quadratic damping, cubic
# stiffness, neighbour coupling, fluid drag, wall drag with its radius and height clamp,
# viscoelastic memory). Zeros leave the base model. The tests check each against the
# Python effect. Memory is the one effect with a state: its Maxwell variables z (one per
# hinge, Q^rel −= k_m z, ż = ψ̇ − z/τ) ride at y[2N:3N], and a state of 3N values (τ > 0)
# switches it on; with a 2N state ex[9:] is ignored.
N_EXTRA = 11
N_INSTANT = 9  # the slots of the effects without a state (what _extra_qrel_add reads)
MEM_KM, MEM_TAU = 9, 10
_G2_S = np.array([0.5 - 0.5 / np.sqrt(3.0), 0.5 + 0.5 / np.sqrt(3.0)])
_G2_W = np.array([0.5, 0.5])
_G4_X, _G4_W = np.polynomial.legendre.leggauss(4)
_G4_S = 0.5 * (_G4_X + 1.0)
_G4_W = 0.5 * _G4_W


@njit(cache=True)
def _rft_add(y, xt, xn, nodes, weights, wall, radius, h_min, q):
    """q += Q (absolute) of resistive-force drag, as effects._RFT (Gauss nodes per rod).

    ``wall``: the coefficients rise near the cell surface as log(2n/a)/log(2h/a) at height
    h (a = radius·n, h clamped at h_min·a), as effects.WallDrag.
    """
    n = q.size
    cs = np.cos(y[:n])
    sn = np.sin(y[:n])
    a = radius * n
    base_y = 0.0
    for k in range(n):
        for g in range(nodes.size):
            sg = nodes[g]
            ut = 0.0
            un = 0.0
            for j in range(k):
                ut += y[n + j] * (sn[k] * cs[j] - cs[k] * sn[j])  # n_j·e_k
                un += y[n + j] * (cs[j] * cs[k] + sn[j] * sn[k])  # n_j·n_k
            un += sg * y[n + k]
            wg = weights[g]
            if wall:
                h = max(base_y + sg * cs[k], h_min * a)
                wg *= np.log(2.0 * n / a) / np.log(2.0 * h / a)
            for i in range(k + 1):
                bi = 1.0 if i < k else sg
                pti = sn[k] * cs[i] - cs[k] * sn[i]
                pni = cs[i] * cs[k] + sn[i] * sn[k]
                q[i] -= wg * bi * (xt * pti * ut + xn * pni * un)
        base_y += cs[k]


@njit(cache=True)
def _extra_qrel_add(y, ex, qrel):
    """qrel += Q^rel of the compiled extra effects at state y = (φ, φ̇)."""
    n = qrel.size
    b2, k3, knb = ex[0], ex[1], ex[2]
    if b2 != 0.0 or k3 != 0.0 or knb != 0.0:
        for i in range(n):
            psi = y[i] - (y[i - 1] if i > 0 else 0.0)
            w = y[n + i] - (y[n + i - 1] if i > 0 else 0.0)
            qrel[i] -= b2 * abs(w) * w + k3 * psi * psi * psi
            if knb != 0.0:  # −k_nb (DᵀD ψ)_i, D the forward difference along the chain
                acc = 0.0
                if i > 0:
                    acc += psi - (y[i - 1] - (y[i - 2] if i > 1 else 0.0))
                if i < n - 1:
                    acc -= (y[i + 1] - y[i]) - psi
                qrel[i] -= knb * acc
    if ex[3] != 0.0 or ex[4] != 0.0 or ex[5] != 0.0 or ex[6] != 0.0:
        q = np.zeros(n)
        if ex[3] != 0.0 or ex[4] != 0.0:  # two nodes are exact for uniform ξ
            _rft_add(y, ex[3], ex[4], _G2_S, _G2_W, False, 1.0, 0.0, q)
        if ex[5] != 0.0 or ex[6] != 0.0:
            _rft_add(y, ex[5], ex[6], _G4_S, _G4_W, True, ex[7], ex[8], q)
        acc = 0.0
        for i in range(n - 1, -1, -1):
            acc += q[i]
            qrel[i] += acc


@njit(cache=True)
def _has_extra(ex):
    """Whether an instantaneous extra effect is on (memory is handled apart)."""
    for k in range(N_INSTANT):
        if ex[k] != 0.0:
            return True
    return False


@njit(cache=True)
def _set_psi0(harm, t, p0):
    """ψ⁰(t) of a smooth control from its harmonics (rows 1, cos 2πt, sin 2πt, …)."""
    kk = harm.shape[0]
    if kk == 0:
        return
    n = p0.size
    for i in range(n):
        p0[i] = harm[0, i]
    for mh in range(1, (kk - 1) // 2 + 1):
        cm = np.cos(2.0 * np.pi * mh * t)
        sm = np.sin(2.0 * np.pi * mh * t)
        for i in range(n):
            p0[i] += harm[2 * mh - 1, i] * cm + harm[2 * mh, i] * sm


#: a smooth law's stiffness floor, relative to max(largest c, 1): a rod at c = 0 still carries
#: its force d(t) as a tiny stiffness with a huge ψ⁰ (as ``laws.SmoothControl``'s)
C_FLOOR = 1e-9


@njit(cache=True)
def _set_control(harm, charm, t, c, p0):
    """A smooth control at t. Without ``charm`` rows, ψ⁰(t) from ``harm`` (c is constant);
    with them, c(t) from ``charm`` (rows as ``harm``'s, the mean first) and ψ⁰(t) =
    d(t)/c(t), ``harm`` then holding d = cψ⁰'s harmonics, c floored by :data:`C_FLOOR`."""
    _set_psi0(harm, t, p0)
    if charm.shape[0] == 0:
        return
    _set_psi0(charm, t, c)
    top = 1.0
    for i in range(c.size):
        top = max(top, charm[0, i])
    for i in range(c.size):
        c[i] = max(c[i], C_FLOOR * top)
        p0[i] /= c[i]


@njit(cache=True)
def _rhs_into(y, m, adiag, c, psi0, damping, ex, out, a, b, lo, v1, v2, v3):
    """``_rhs`` without allocations (same arithmetic): out = f(y); a, b, lo (N×N) and
    v1, v2, v3 (N) are work arrays. A state of 3N values carries the memory variables z."""
    n = c.size
    mem = y.size > 2 * n
    for i in range(n):
        v1[i] = np.cos(y[i])
        v2[i] = np.sin(y[i])
    for i in range(n):
        for j in range(n):
            a[i, j] = m[i, j] * (v1[i] * v1[j] + v2[i] * v2[j])
            b[i, j] = m[i, j] * (v2[i] * v1[j] - v1[i] * v2[j])
        a[i, i] = adiag[i]
    for i in range(n):
        psi = y[i] - (y[i - 1] if i > 0 else 0.0)
        dpsi = y[n + i] - (y[n + i - 1] if i > 0 else 0.0)
        v1[i] = -c[i] * (psi - psi0[i]) - damping * dpsi
    if _has_extra(ex):
        _extra_qrel_add(y, ex, v1)
    if mem:
        km = ex[MEM_KM]
        for i in range(n):
            v1[i] -= km * y[2 * n + i]
    for i in range(n):
        v2[i] = v1[i] - (v1[i + 1] if i < n - 1 else 0.0)
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += b[i, j] * y[n + j] * y[n + j]
        v2[i] -= acc
    _cholesky_into(a, lo)
    _cholesky_solve_into(lo, v2, v3)
    for i in range(n):
        out[i] = y[n + i]
        out[n + i] = v3[i]
    if mem:
        inv_tau = 1.0 / ex[MEM_TAU]
        for i in range(n):
            dpsi = y[n + i] - (y[n + i - 1] if i > 0 else 0.0)
            out[2 * n + i] = dpsi - inv_tau * y[2 * n + i]


@njit(cache=True)
def _lever_diagonal(m, g):
    """True (and g = diag(m)) when m_ij = m[max(i, j), max(i, j)]: the chain's lever matrix."""
    n = m.shape[0]
    for i in range(n):
        g[i] = m[i, i]
    for i in range(n):
        for j in range(n):
            k = max(i, j)
            if m[i, j] != m[k, k]:
                return False
    return True


@njit(cache=True)
def _rhs_chain_into(y, g, adiag, c, psi0, damping, ex, out, wk):
    """``_rhs_into`` in O(N) for the lever matrix m_ij = g[max(i, j)] (same model, same f).

    Below its diagonal A_ij = g_i (c_i c_j + s_i s_j) = u_i·v_j with u_i = g_i (c_i, s_i) and
    v_j = (c_j, s_j): a rank-2 semiseparable matrix plus a diagonal, whose Cholesky factor is
    L_ij = u_i·w_j (i > j) with 2-vectors w_j. So the factor and both solves take O(N), and so
    does Bφ̇² by prefix and suffix sums, where the dense path spent N³/6 on the factor alone
    (issue 15: the verification's forward run was most of a warm refit). The pivots are the
    dense Cholesky's, found by the same subtraction. ``wk`` (6, N) is work space.
    """
    n = c.size
    cs, sn, r, w0, w1, piv = wk[0], wk[1], wk[2], wk[3], wk[4], wk[5]
    for i in range(n):
        cs[i] = np.cos(y[i])
        sn[i] = np.sin(y[i])
    for i in range(n):
        psi = y[i] - (y[i - 1] if i > 0 else 0.0)
        dpsi = y[n + i] - (y[n + i - 1] if i > 0 else 0.0)
        r[i] = -c[i] * (psi - psi0[i]) - damping * dpsi
    if _has_extra(ex):
        _extra_qrel_add(y, ex, r)
    for i in range(n):  # Q = Pᵀ Q^rel, in place (r[i + 1] is read before it is overwritten)
        r[i] = r[i] - (r[i + 1] if i < n - 1 else 0.0)
    # (Bφ̇²)_i = s_i Σ_{j≠i} m_ij c_j w_j² − c_i Σ_{j≠i} m_ij s_j w_j², with m_ij = g_i for
    # j < i (prefix sums, kept in w0 and w1 for now) and m_ij = g_j for j > i (suffix sums)
    pc = 0.0
    ps = 0.0
    for i in range(n):
        w0[i] = pc
        w1[i] = ps
        v2 = y[n + i] * y[n + i]
        pc += cs[i] * v2
        ps += sn[i] * v2
    sc = 0.0
    ss = 0.0
    for i in range(n - 1, -1, -1):
        r[i] -= sn[i] * (g[i] * w0[i] + sc) - cs[i] * (g[i] * w1[i] + ss)
        v2 = y[n + i] * y[n + i]
        sc += g[i] * cs[i] * v2
        ss += g[i] * sn[i] * v2
    # A = L Lᵀ: l_j² = A_jj − u_jᵀ P u_j and w_j = (v_j − P u_j) / l_j with P = Σ_{k<j} w_k w_kᵀ;
    # the forward solve L z = r runs in the same sweep (zs = Σ_{k<j} w_k z_k), z into out[n:]
    p00 = 0.0
    p01 = 0.0
    p11 = 0.0
    zs0 = 0.0
    zs1 = 0.0
    for j in range(n):
        u0 = g[j] * cs[j]
        u1 = g[j] * sn[j]
        q0 = p00 * u0 + p01 * u1
        q1 = p01 * u0 + p11 * u1
        lj = np.sqrt(adiag[j] - (u0 * q0 + u1 * q1))
        a0 = (cs[j] - q0) / lj
        a1 = (sn[j] - q1) / lj
        p00 += a0 * a0
        p01 += a0 * a1
        p11 += a1 * a1
        zj = (r[j] - (u0 * zs0 + u1 * zs1)) / lj
        zs0 += a0 * zj
        zs1 += a1 * zj
        w0[j] = a0
        w1[j] = a1
        piv[j] = lj
        out[n + j] = zj
    # back substitution Lᵀ x = z: x_i = (z_i − w_i·Σ_{k>i} u_k x_k) / l_i
    t0 = 0.0
    t1 = 0.0
    for i in range(n - 1, -1, -1):
        x = (out[n + i] - (w0[i] * t0 + w1[i] * t1)) / piv[i]
        out[n + i] = x
        t0 += g[i] * cs[i] * x
        t1 += g[i] * sn[i] * x
    for i in range(n):
        out[i] = y[n + i]


@njit(cache=True)
def _f_into(chain, y, m, g, adiag, c, psi0, damping, ex, out, wa, wb, wl, v1, v2, v3, wk):
    """f(y) by the O(N) chain path when m is the lever matrix (``chain``), else densely."""
    if chain:
        _rhs_chain_into(y, g, adiag, c, psi0, damping, ex, out, wk)
    else:
        _rhs_into(y, m, adiag, c, psi0, damping, ex, out, wa, wb, wl, v1, v2, v3)


@njit(cache=True)
def _force_jac(y, acc, m, adiag, c, psi0, damping, ex):
    """A(φ) and D = [∂/∂φ, ∂/∂φ̇] of (Q − Bφ̇² − Aα) at fixed α = ``acc``: J = A⁻¹D.

    The memory force −k_m z does not depend on (φ, φ̇): its blocks are constant and enter
    the iteration matrix in ``_stage_matrix_into`` / ``_stage_solve_into``.
    """
    n = c.size
    phi = y[:n]
    w = y[n : 2 * n]
    a, b = _ab(phi, m, adiag)
    v = w * w
    c0 = a.copy()
    for i in range(n):
        c0[i, i] = 0.0
    c0v = np.zeros(n)
    balpha = np.zeros(n)
    for i in range(n):
        for j in range(n):
            c0v[i] += c0[i, j] * v[j]
            balpha[i] += b[i, j] * acc[j]
    rhs = np.zeros((n, 2 * n))
    # elastic part: -Pᵀ diag(c) P ; damping part: -b PᵀP
    for i in range(n):
        rhs[i, i] -= c[i]
        rhs[i, n + i] -= damping
        if i > 0:
            rhs[i, i - 1] += c[i]
            rhs[i, n + i - 1] += damping
        if i < n - 1:
            rhs[i, i] -= c[i + 1]
            rhs[i, i + 1] += c[i + 1]
            rhs[i, n + i] -= damping
            rhs[i, n + i + 1] += damping
    for i in range(n):
        rhs[i, i] += -c0v[i] + balpha[i]
        for j in range(n):
            rhs[i, j] += c0[i, j] * v[j] - b[i, j] * acc[j]
            rhs[i, n + j] -= 2.0 * b[i, j] * w[j]
    if _has_extra(ex):  # the extra effects' derivatives by forward differences
        e0 = np.zeros(n)
        _extra_qrel_add(y, ex, e0)
        yp = y.copy()
        e1 = np.empty(n)
        for col in range(2 * n):
            hh = 1e-7 * max(1.0, abs(y[col]))
            yp[col] = y[col] + hh
            e1[:] = 0.0
            _extra_qrel_add(yp, ex, e1)
            yp[col] = y[col]
            for i in range(n):
                d_i = (e1[i] - e0[i]) / hh
                d_n = (e1[i + 1] - e0[i + 1]) / hh if i < n - 1 else 0.0
                rhs[i, col] += d_i - d_n
    return a, rhs


@njit(cache=True)
def _jac(y, m, adiag, c, psi0, damping, ex):
    """The whole Jacobian ∂f/∂y (allocating; for the tests: the integrator uses its blocks)."""
    n = c.size
    size = y.size
    acc = _rhs(y, m, adiag, c, psi0, damping, ex)[n : 2 * n]
    a, d = _force_jac(y, acc, m, adiag, c, psi0, damping, ex)
    jac = np.zeros((size, size))
    for i in range(n):
        jac[i, n + i] = 1.0
    jac[n : 2 * n, : 2 * n] = _chol_solve(a, d)
    if size > 2 * n:  # memory: ∂α/∂z = A⁻¹Pᵀ(−k_m), ∂ż/∂φ̇ = P, ∂ż/∂z = −I/τ
        dz = np.zeros((n, n))
        for i in range(n):
            dz[i, i] = -ex[MEM_KM]
            if i < n - 1:
                dz[i, i + 1] = ex[MEM_KM]
        jac[n : 2 * n, 2 * n :] = _chol_solve(a, dz)
        for i in range(n):
            jac[2 * n + i, n + i] = 1.0
            if i > 0:
                jac[2 * n + i, n + i - 1] = -1.0
            jac[2 * n + i, 2 * n + i] = -1.0 / ex[MEM_TAU]
    return jac


# ---------------------------------------------------------------- BDF of order ≤ 3
# A port of scipy.integrate._ivp.bdf (Shampine & Reichelt's quasi-constant step NDF/BDF
# with the difference array D) capped at order 3, the paper's method. Every array a step
# touches is preallocated; the Jacobian is the force derivatives (A, D) of _force_jac and
# the iteration matrix (I − cJ) is factored as the N×N s²A − sD_φ̇ − D_φ with s = 1/c.
# Memory's z eliminates the same way. With K = (x, v, ζ), (sI − J)K = r reads
#   s x − v = r_φ;  A(s v) − D_φ x − D_φ̇ v + k_m Pᵀζ = A r_φ̇;  (s + 1/τ) ζ − P v = r_z,
# so ζ = μ(r_z + P v), μ = 1/(s + 1/τ): at a given s memory acts as an extra damping g·PᵀP,
# g = k_m μ, and the right-hand side gains g·Pᵀ(P r_φ − r_z). The N×N LU is all it needs.
BDF_MAX_ORDER = 3
BDF_NEWTON_MAXITER = 4
BDF_MIN_FACTOR = 0.2
BDF_MAX_FACTOR = 10.0
# Not in scipy: give up (flag −2) once 500 steps have covered so little of the interval
# that it would take more than 20 000 -- a lightly damped, very stiff oscillation (an
# identified stiffness of ~1e15, say), where BDF3, not A-stable, creeps at h ~ 1/ω while an
# L-stable method steps over it; forward.simulate then hands the interval to Radau.
BDF_BUDGET_MIN_STEPS = 500
BDF_BUDGET_STEPS = 20_000
# Also not in scipy: stop (flag −3) once a hinge has bent through more than two full turns,
# |ψ_i| > PSI_RUNAWAY. No cilium bends so; the motion has run away, as a softening cubic
# stiffness (k3 < 0) does once a hinge passes its barrier: ψ̈ ~ |k3|ψ³ blows up in finite
# time, so there is no solution to the end of the interval for Radau to find either (it
# spent its whole right-hand-side budget on it). forward.simulate fails the run at once.
PSI_RUNAWAY = 4.0 * np.pi
NDF_KAPPA = np.array([0.0, -0.1850, -1.0 / 9.0, -0.0823])  # scipy's NDF coefficients, orders 0..3
BDF_KAPPA = np.zeros(4)  # pure BDF


@njit(cache=True)
def _rms_scaled(x, scale, factor):
    """RMS of factor·x/scale."""
    s = 0.0
    for i in range(x.size):
        v = factor * x[i] / scale[i]
        s += v * v
    return np.sqrt(s / x.size)


@njit(cache=True)
def _lu_inplace(lu, piv):
    """LU with partial pivoting of ``lu`` in place; ``piv`` receives the order."""
    n = lu.shape[0]
    for i in range(n):
        piv[i] = i
    for k in range(n):
        p = k
        big = abs(lu[k, k])
        for i in range(k + 1, n):
            if abs(lu[i, k]) > big:
                big = abs(lu[i, k])
                p = i
        if p != k:
            for j in range(n):
                tmp = lu[k, j]
                lu[k, j] = lu[p, j]
                lu[p, j] = tmp
            tmp2 = piv[k]
            piv[k] = piv[p]
            piv[p] = tmp2
        for i in range(k + 1, n):
            lu[i, k] /= lu[k, k]
            f = lu[i, k]
            for j in range(k + 1, n):
                lu[i, j] -= f * lu[k, j]


@njit(cache=True)
def _lu_solve_into(lu, piv, b, out):
    """out[:n] = x with A x = b, from ``_lu_inplace``'s factors and order."""
    n = lu.shape[0]
    for i in range(n):
        out[i] = b[piv[i]]
    for i in range(n):
        v = out[i]
        for k in range(i):
            v -= lu[i, k] * out[k]
        out[i] = v
    for i in range(n - 1, -1, -1):
        v = out[i]
        for k in range(i + 1, n):
            v -= lu[i, k] * out[k]
        out[i] = v / lu[i, i]


@njit(cache=True)
def _stage_matrix_into(a, d, s, out, g=0.0):
    """s²A − sD_φ̇ − D_φ, plus s·g·PᵀP for memory at g = k_m/(s + 1/τ) (0 without)."""
    n = a.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = s * s * a[i, j] - s * d[i, n + j] - d[i, j]
    if g != 0.0:
        sg = s * g
        for i in range(n):
            out[i, i] += 2.0 * sg if i < n - 1 else sg
            if i < n - 1:
                out[i, i + 1] -= sg
                out[i + 1, i] -= sg


@njit(cache=True)
def _stage_solve_into(lu, piv, a, d, s, r, out, work, g=0.0, mu=0.0):
    """out = K with (sI − J)K = r, without allocations (the velocity half eliminated).

    With memory (r and out of 3N values) the z block is eliminated too: g = k_m μ and
    μ = 1/(s + 1/τ), as ``_stage_matrix_into`` was given.
    """
    n = a.shape[0]
    mem = r.size > 2 * n
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += a[i, j] * (r[n + j] + s * r[j]) - d[i, n + j] * r[j]
        work[i] = acc
    if mem and g != 0.0:  # + g Pᵀ(P r_φ − r_z)
        for i in range(n):
            ui = r[i] - (r[i - 1] if i > 0 else 0.0) - r[2 * n + i]
            work[i] += g * ui
            if i > 0:
                work[i - 1] -= g * ui
    _lu_solve_into(lu, piv, work, out)
    for i in range(n):
        out[n + i] = s * out[i] - r[i]
    if mem:  # ζ = μ (r_z + P v)
        for i in range(n):
            out[2 * n + i] = mu * (r[2 * n + i] + out[n + i] - (out[n + i - 1] if i > 0 else 0.0))


@njit(cache=True)
def _ran_away(y, n):
    """Whether a hinge angle ψ_i = φ_i − φ_{i−1} of state y is beyond ±PSI_RUNAWAY (or not finite)."""
    prev = 0.0
    for i in range(n):
        psi = y[i] - prev
        if not abs(psi) <= PSI_RUNAWAY:
            return True
        prev = y[i]
    return False


@njit(cache=True)
def _stage_solve_chain_into(lu, piv, adiag, g, jc, js, jw, damping, plain, d, s, r, out, work, x):
    """``_stage_solve_into`` with its products in O(N) for the lever matrix, at the Jacobian's
    state (cosines jc, sines js, rates jw of φ): A_ij = g[max(i, j)] (c_i c_j + s_i s_j) off
    the diagonal, so the sums over j < i and j > i are running sums. When ``plain`` (no extra
    effect), so is D_φ̇ r = −b PᵀP r − 2 B (φ̇ ∘ r), B_ij = g[max(i, j)] (s_i c_j − c_i s_j);
    otherwise that product is dense. ``x`` (N) is work space."""
    n = adiag.shape[0]
    for j in range(n):
        x[j] = r[n + j] + s * r[j]
    pc = 0.0
    ps = 0.0
    qc = 0.0
    qs = 0.0
    for i in range(n):
        acc = adiag[i] * x[i] + g[i] * (jc[i] * pc + js[i] * ps)
        if plain:  # + b (PᵀP r)_i + 2 (B u)_i, u = φ̇ ∘ r; here the j < i part of B u
            dr = r[i] - (r[i - 1] if i > 0 else 0.0)
            if i < n - 1:
                dr += r[i] - r[i + 1]
            acc += damping * dr + 2.0 * g[i] * (js[i] * qc - jc[i] * qs)
            u = jw[i] * r[i]
            qc += jc[i] * u
            qs += js[i] * u
        else:
            for j in range(n):
                acc -= d[i, n + j] * r[j]
        work[i] = acc
        pc += jc[i] * x[i]
        ps += js[i] * x[i]
    sc = 0.0
    ss = 0.0
    qc = 0.0
    qs = 0.0
    for i in range(n - 1, -1, -1):
        work[i] += jc[i] * sc + js[i] * ss
        sc += g[i] * jc[i] * x[i]
        ss += g[i] * js[i] * x[i]
        if plain:  # the j > i part of 2 (B u)_i
            work[i] += 2.0 * (js[i] * qc - jc[i] * qs)
            u = jw[i] * r[i]
            qc += g[i] * jc[i] * u
            qs += g[i] * js[i] * u
    _lu_solve_into(lu, piv, work, out)
    for i in range(n):
        out[n + i] = s * out[i] - r[i]


@njit(cache=True)
def _trig_into(y, jc, js, jw):
    """cos φ, sin φ and φ̇ of state y (the Jacobian's, for ``_stage_solve_chain_into``)."""
    n = jc.size
    for i in range(n):
        jc[i] = np.cos(y[i])
        js[i] = np.sin(y[i])
        jw[i] = y[n + i]


@njit(cache=True)
def _compute_r(order, factor, out):
    """scipy's compute_R into out[:order+1, :order+1]."""
    for j in range(order + 1):
        out[0, j] = 1.0
    for i in range(1, order + 1):
        out[i, 0] = 0.0
        for j in range(1, order + 1):
            out[i, j] = out[i - 1, j] * (i - 1 - factor * j) / i


@njit(cache=True)
def _change_d(dd, order, factor, rm, um, tmp):
    """scipy's change_D: D[:order+1] ← (R(factor) U)ᵀ D[:order+1], in place."""
    _compute_r(order, factor, rm)
    _compute_r(order, 1.0, um)
    size = dd.shape[1]
    for i in range(order + 1):
        for q in range(size):
            tmp[i, q] = 0.0
    for i in range(order + 1):
        for k in range(order + 1):
            ru = 0.0
            for j in range(order + 1):
                ru += rm[k, j] * um[j, i]
            if ru != 0.0:
                for q in range(size):
                    tmp[i, q] += ru * dd[k, q]
    for i in range(order + 1):
        for q in range(size):
            dd[i, q] = tmp[i, q]


@njit(cache=True)
def bdf3_base(y0, t0, t1, t_eval, rtol, atol, m, adiag, c, psi0, damping, kappa, ex, harm, charm):
    """Variable-order (≤ 3) BDF/NDF on one interval of constant control, as scipy's BDF.

    ``kappa`` (orders 0..3): zeros give the BDF, ``NDF_KAPPA`` scipy's NDF. Returns
    (y_end, values at the t_eval in (t0, t1], stats [nfev, njev, nsteps, nlu, flag]);
    flag −1 is a step-size underflow, −2 the step budget (``BDF_BUDGET_STEPS``), −3 a
    motion that ran away (a hinge past ``PSI_RUNAWAY``; y_end is that step's state). A
    Jacobian re-evaluated after a failed Newton iteration needs the acceleration there:
    that right-hand side is counted in njev, as scipy counts an analytic Jacobian that
    evaluates it internally. ``ex`` holds the compiled extra effects (``N_EXTRA``
    values, zeros for none); ``harm`` (K, N), if it has rows, makes ψ⁰ the smooth law's
    ψ⁰(t) (harmonics as in ``_set_psi0``), set at the time of every evaluation; ``charm``
    (K_c, N), if it has rows, makes c(t) vary too (``_set_control``). A state
    ``y0`` of 3N values carries viscoelastic memory's z (``ex[MEM_KM]``, ``ex[MEM_TAU]``),
    integrated and error-controlled with (φ, φ̇) as scipy's BDF does the whole state.
    ``atol`` has one absolute tolerance per state value (scipy's vector ``atol``).
    """
    n = c.size
    size = y0.size
    mem = size > 2 * n
    inv_tau = 1.0 / ex[MEM_TAU] if mem else 0.0
    g_lu, mu_lu = 0.0, 0.0  # memory's terms at the s the LU was made with
    span = t1 - t0
    max_order = BDF_MAX_ORDER
    newton_maxiter = BDF_NEWTON_MAXITER
    # method coefficients (orders 0..3)
    gamma = np.zeros(max_order + 1)
    for k in range(1, max_order + 1):
        gamma[k] = gamma[k - 1] + 1.0 / k
    alpha = np.empty(max_order + 1)
    error_const = np.empty(max_order + 1)
    for k in range(max_order + 1):
        alpha[k] = (1.0 - kappa[k]) * gamma[k]
        error_const[k] = kappa[k] * gamma[k] + 1.0 / (k + 1)
    newton_tol = max(10.0 * np.finfo(np.float64).eps / rtol, min(0.03, rtol**0.5))
    # work arrays
    dd = np.zeros((max_order + 3, size))
    rm = np.empty((max_order + 1, max_order + 1))
    um = np.empty((max_order + 1, max_order + 1))
    tmp = np.empty((max_order + 1, size))
    y = y0.copy()
    y_predict = np.empty(size)
    y_new = np.empty(size)
    psi = np.empty(size)
    dsum = np.empty(size)
    dy = np.empty(size)
    r = np.empty(size)
    scale = np.empty(size)
    work = np.empty(n)
    lu = np.empty((n, n))
    piv = np.empty(n, np.int64)
    out = np.empty((t_eval.size, size))
    pw = np.empty(max_order + 1)
    f = np.empty(size)
    fk = np.empty(size)
    wa = np.empty((n, n))
    wb = np.empty((n, n))
    wl = np.empty((n, n))
    v1 = np.empty(n)
    v2 = np.empty(n)
    v3 = np.empty(n)
    wk = np.empty((6, n))
    g = np.empty(n)
    # the chain's own lever matrix: f in O(N) (_rhs_chain_into); a memory state z takes the
    # dense path, which carries it
    chain = _lever_diagonal(m, g) and not mem
    plain = not _has_extra(ex)  # no extra effect: D_φ̇ has the chain's structure too
    jc = np.empty(n)
    js = np.empty(n)
    jw = np.empty(n)
    xw = np.empty(n)
    k_out = 0
    nfev, njev, nsteps, nlu = 0, 0, 0, 0
    psi0 = psi0.copy()  # ψ⁰(t) when harm has rows
    c = c.copy()  # c(t) when charm has rows
    _set_control(harm, charm, t0, c, psi0)

    _f_into(chain, y, m, g, adiag, c, psi0, damping, ex, f, wa, wb, wl, v1, v2, v3, wk)
    nfev += 1
    # select_initial_step (order 1)
    for i in range(size):
        scale[i] = atol[i] + abs(y[i]) * rtol
    d0 = _rms_scaled(y, scale, 1.0)
    d1 = _rms_scaled(f, scale, 1.0)
    if d0 < 1e-5 or d1 < 1e-5:
        h0 = 1e-6
    else:
        h0 = 0.01 * d0 / d1
    h0 = min(h0, span)
    for i in range(size):
        y_new[i] = y[i] + h0 * f[i]
    _set_control(harm, charm, t0 + h0, c, psi0)
    _f_into(chain, y_new, m, g, adiag, c, psi0, damping, ex, fk, wa, wb, wl, v1, v2, v3, wk)
    nfev += 1
    for i in range(size):
        dy[i] = fk[i] - f[i]
    d2 = _rms_scaled(dy, scale, 1.0) / h0
    if d1 <= 1e-15 and d2 <= 1e-15:
        h1 = max(1e-6, h0 * 1e-3)
    else:
        h1 = (0.01 / max(d1, d2)) ** 0.5
    h_abs = min(100.0 * h0, h1, span)

    am, dm = _force_jac(y, f[n : 2 * n], m, adiag, c, psi0, damping, ex)
    _trig_into(y, jc, js, jw)  # A's angles, for the O(N) products of the chain path
    njev += 1
    for i in range(size):
        dd[0, i] = y[i]
        dd[1, i] = f[i] * h_abs
    order = 1
    n_equal_steps = 0
    lu_valid = False
    lu_s = 0.0
    t = t0
    while t < t1:
        min_step = 10.0 * abs(np.nextafter(t, np.inf) - t)
        if h_abs < min_step:
            _change_d(dd, order, min_step / h_abs, rm, um, tmp)
            h_abs = min_step
            n_equal_steps = 0
        current_jac = False
        accepted = False
        n_iter = 0
        t_new = t
        while not accepted:
            if not h_abs >= min_step:  # (a NaN step too)
                return y, out[:k_out], np.array([nfev, njev, nsteps, nlu, -1])
            t_new = t + h_abs
            if t_new > t1:
                t_new = t1
                _change_d(dd, order, abs(t_new - t) / h_abs, rm, um, tmp)
                n_equal_steps = 0
                lu_valid = False
            h = t_new - t
            h_abs = abs(h)
            _set_control(harm, charm, t_new, c, psi0)
            for i in range(size):
                acc = 0.0
                for k in range(order + 1):
                    acc += dd[k, i]
                y_predict[i] = acc
                scale[i] = atol[i] + rtol * abs(acc)
                acc = 0.0
                for k in range(1, order + 1):
                    acc += dd[k, i] * gamma[k]
                psi[i] = acc / alpha[order]
            converged = False
            cc = h / alpha[order]
            s = 1.0 / cc
            while not converged:
                if not lu_valid:
                    if mem:
                        mu_lu = 1.0 / (s + inv_tau)
                        g_lu = ex[MEM_KM] * mu_lu
                    _stage_matrix_into(am, dm, s, lu, g_lu)
                    _lu_inplace(lu, piv)
                    nlu += 1
                    lu_valid = True
                    lu_s = s
                # solve_bdf_system: modified Newton on y = y_predict + d
                for i in range(size):
                    y_new[i] = y_predict[i]
                    dsum[i] = 0.0
                dy_norm_old = -1.0
                for k in range(newton_maxiter):
                    n_iter = k + 1
                    _f_into(chain, y_new, m, g, adiag, c, psi0, damping, ex, fk, wa, wb, wl, v1, v2, v3, wk)
                    nfev += 1
                    finite = True
                    for i in range(size):
                        if not np.isfinite(fk[i]):
                            finite = False
                            break
                    if not finite:
                        break
                    # (I − c'J) dy = c f − ψ − d  ⇔  (s'I − J) dy = s'(c f − ψ − d), where
                    # c' = 1/s' is the c the LU was made with (scipy keeps it after an
                    # error-test rejection, so c' ≠ c there)
                    for i in range(size):
                        r[i] = lu_s * (cc * fk[i] - psi[i] - dsum[i])
                    if chain:
                        _stage_solve_chain_into(lu, piv, adiag, g, jc, js, jw, damping, plain, dm, lu_s, r, dy,
                                                work, xw)
                    else:
                        _stage_solve_into(lu, piv, am, dm, lu_s, r, dy, work, g_lu, mu_lu)
                    dy_norm = _rms_scaled(dy, scale, 1.0)
                    if dy_norm_old >= 0.0:
                        rate = dy_norm / dy_norm_old
                        if rate >= 1.0 or (
                            rate ** (newton_maxiter - k) / (1.0 - rate) * dy_norm > newton_tol
                        ):
                            break
                    else:
                        rate = -1.0
                    for i in range(size):
                        y_new[i] += dy[i]
                        dsum[i] += dy[i]
                    if dy_norm == 0.0 or (rate >= 0.0 and rate / (1.0 - rate) * dy_norm < newton_tol):
                        converged = True
                        break
                    dy_norm_old = dy_norm
                if not converged:
                    if current_jac:
                        break
                    _f_into(chain, y_predict, m, g, adiag, c, psi0, damping, ex, fk, wa, wb, wl, v1, v2, v3, wk)
                    am, dm = _force_jac(y_predict, fk[n : 2 * n], m, adiag, c, psi0, damping, ex)
                    _trig_into(y_predict, jc, js, jw)
                    njev += 1
                    lu_valid = False
                    current_jac = True
            if not converged:
                h_abs *= 0.5
                _change_d(dd, order, 0.5, rm, um, tmp)
                n_equal_steps = 0
                lu_valid = False
                continue
            safety = 0.9 * (2 * newton_maxiter + 1) / (2 * newton_maxiter + n_iter)
            for i in range(size):
                scale[i] = atol[i] + rtol * abs(y_new[i])
            error_norm = _rms_scaled(dsum, scale, error_const[order])
            if error_norm > 1.0:
                factor = max(BDF_MIN_FACTOR, safety * error_norm ** (-1.0 / (order + 1)))
                h_abs *= factor
                _change_d(dd, order, factor, rm, um, tmp)
                n_equal_steps = 0
                # the Newton iteration converged: keep the LU (h changed, so it is stale)
            else:
                accepted = True
        n_equal_steps += 1
        nsteps += 1
        if _ran_away(y_new, n):
            return y_new, out[:k_out], np.array([nfev, njev, nsteps, nlu, -3])
        if nsteps >= BDF_BUDGET_MIN_STEPS and nsteps * span > BDF_BUDGET_STEPS * (t_new - t0):
            return y, out[:k_out], np.array([nfev, njev, nsteps, nlu, -2])
        t = t_new
        for i in range(size):
            y[i] = y_new[i]
        # differences: D[order+2] = d − D[order+1], D[order+1] = d, D[i] += D[i+1] downwards
        for i in range(size):
            dd[order + 2, i] = dsum[i] - dd[order + 1, i]
            dd[order + 1, i] = dsum[i]
        for k in range(order, -1, -1):
            for i in range(size):
                dd[k, i] += dd[k + 1, i]
        if n_equal_steps >= order + 1:
            if order > 1:
                error_m_norm = _rms_scaled(dd[order], scale, error_const[order - 1])
            else:
                error_m_norm = np.inf
            if order < max_order:
                error_p_norm = _rms_scaled(dd[order + 2], scale, error_const[order + 1])
            else:
                error_p_norm = np.inf
            best = -1.0
            delta_order = 0
            for j in range(3):
                en = error_m_norm if j == 0 else (error_norm if j == 1 else error_p_norm)
                fac = np.inf if en == 0.0 else en ** (-1.0 / (order + j))
                if fac > best:
                    best = fac
                    delta_order = j - 1
            order += delta_order
            factor = min(BDF_MAX_FACTOR, safety * best)
            h_abs *= factor
            _change_d(dd, order, factor, rm, um, tmp)
            n_equal_steps = 0
            lu_valid = False
        # dense output (BdfDenseOutput on (t_old, t] from the updated D, h and order)
        while k_out < t_eval.size and (t_eval[k_out] <= t or t >= t1):
            te = t_eval[k_out]
            p = 1.0
            for j in range(order):
                p *= (te - (t - h_abs * j)) / (h_abs * (1 + j))
                pw[j] = p
            for i in range(size):
                acc = dd[0, i]
                for j in range(order):
                    acc += dd[j + 1, i] * pw[j]
                out[k_out, i] = acc
            k_out += 1
    return y, out[:k_out], np.array([nfev, njev, nsteps, nlu, 0])


def warm_up() -> None:
    """Compile every kernel now (or load it from numba's on-disk cache): ~10-20 s cold."""
    if not HAVE_NUMBA:
        return
    n = 2
    m = np.array([[1.5, 0.5], [0.5, 0.5]])
    adiag = np.array([4.0 / 3.0, 1.0 / 3.0])
    y = np.zeros(2 * n)
    ex = np.zeros(N_EXTRA)
    tol = np.full(2 * n, 1e-6)
    bdf3_base(y, 0.0, 0.01, np.array([0.005]), 1e-4, tol, m, adiag, np.ones(n), np.zeros(n), 1.0,
              BDF_KAPPA, ex, np.zeros((0, n)), np.zeros((0, n)))
    bdf3_base(y, 0.0, 0.01, np.array([0.005]), 1e-4, tol, m, adiag, np.ones(n), np.zeros(n), 1.0,
              BDF_KAPPA, np.ones(N_EXTRA), np.zeros((3, n)), np.zeros((0, n)))
    bdf3_base(y, 0.0, 0.01, np.array([0.005]), 1e-4, tol, m, adiag, np.ones(n), np.zeros(n), 1.0,
              BDF_KAPPA, ex, np.zeros((3, n)), np.ones((3, n)))  # c(t) varying
    bdf3_base(np.zeros(3 * n), 0.0, 0.01, np.array([0.005]), 1e-4, np.full(3 * n, 1e-6), m, adiag,
              np.ones(n), np.zeros(n),
              1.0, BDF_KAPPA, np.ones(N_EXTRA), np.zeros((0, n)), np.zeros((0, n)))  # with memory's state
    _pava.warm_up()  # the identification's kernel, kept in its own module
