"""The bounded pool-adjacent-violators kernel of the identification (numba, when importable).

``identify.identify_free`` reduces the bounded fit of each rod to a weighted isotonic
regression whose blocks minimise a convex piecewise quadratic; this is its compiled
inner loop (``identify._rod_bounded_py`` is the pure-Python reference, used when numba is
missing). It lives apart from ``_kernels`` (the forward integrators): the two share
nothing but numba.
"""

from __future__ import annotations

import numpy as np

from ._numba import HAVE_NUMBA, njit

__all__ = ["HAVE_NUMBA", "free_chains", "pava_bounded", "warm_up"]


@njit(cache=True)
def _deriv(cval, s2, s1, tn, ts, ta, tb, k):
    d = 2.0 * s2 * cval + 2.0 * s1
    for j in range(k):
        arg = ts[j] * (ta[j] + tb[j] * cval)
        if arg > 0.0:
            d += 2.0 * tn[j] * ts[j] * tb[j] * arg
    return d


@njit(cache=True)
def _block_min(s2, s1, tn, ts, ta, tb, k, c_max):
    """argmin on [0, c_max] of s2 c² + 2 s1 c + Σ n·relu(s(a + b c))² (see identify).

    The derivative is α + βc between kinks, and each hinge term switches on or off at its
    kink, so one sweep over the sorted kinks finds the root in O(k log k) (the Python
    reference evaluates the derivative afresh at every kink, O(k²)).
    """
    if _deriv(0.0, s2, s1, tn, ts, ta, tb, k) >= 0.0:
        return 0.0
    finite = np.isfinite(c_max)
    if finite and _deriv(c_max, s2, s1, tn, ts, ta, tb, k) <= 0.0:
        return c_max
    alpha = 2.0 * s1
    beta = 2.0 * s2
    kinks = np.empty(k)
    idx = np.empty(k, np.int64)
    nk = 0
    for j in range(k):
        if tb[j] == 0.0:
            continue  # contributes nothing to the derivative
        on = ts[j] * ta[j] > 0.0 or (ta[j] == 0.0 and ts[j] * tb[j] > 0.0)  # just above 0
        if on:
            alpha += 2.0 * tn[j] * tb[j] * ta[j]
            beta += 2.0 * tn[j] * tb[j] * tb[j]
        x = -ta[j] / tb[j]
        if x > 0.0 and (not finite or x < c_max):
            kinks[nk] = x
            idx[nk] = j
            nk += 1
    order = np.argsort(kinks[:nk])
    c_prev = 0.0
    for q in range(nk):
        j = idx[order[q]]
        x = kinks[order[q]]
        if alpha + beta * x >= 0.0:
            return max(c_prev, -alpha / beta) if beta > 0.0 else x
        sign = 1.0 if ts[j] * tb[j] > 0.0 else -1.0  # switches on (+) or off (−) past x
        alpha += sign * 2.0 * tn[j] * tb[j] * ta[j]
        beta += sign * 2.0 * tn[j] * tb[j] * tb[j]
        c_prev = x
    if beta <= 0.0:
        return c_max if finite else c_prev
    return min(-alpha / beta, c_max)


@njit(cache=True)
def pava_bounded(spp, spy, n, mp, my, lo, hi, c_max):
    """Generalised pool-adjacent-violators for one rod, intervals already in chain order."""
    L = spp.size
    # two hinge terms per interval: ψ⁰ above hi, ψ⁰ below lo
    tn = np.empty(2 * L)
    ts = np.empty(2 * L)
    ta = np.empty(2 * L)
    tb = np.empty(2 * L)
    for l in range(L):
        tn[2 * l], ts[2 * l], ta[2 * l], tb[2 * l] = n[l], 1.0, my[l], mp[l] - hi
        tn[2 * l + 1], ts[2 * l + 1], ta[2 * l + 1], tb[2 * l + 1] = n[l], -1.0, my[l], mp[l] - lo
    start = np.empty(L, np.int64)
    val = np.empty(L)
    s2 = np.empty(L)
    s1 = np.empty(L)
    nb = 0
    for l in range(L):
        b_start, b2, b1 = l, spp[l], spy[l]
        v = _block_min(b2, b1, tn[2 * l:], ts[2 * l:], ta[2 * l:], tb[2 * l:], 2, c_max)
        while nb > 0 and val[nb - 1] > v:
            nb -= 1
            b_start = start[nb]
            b2 += s2[nb]
            b1 += s1[nb]
            k = 2 * (l + 1 - b_start)
            v = _block_min(b2, b1, tn[2 * b_start:], ts[2 * b_start:], ta[2 * b_start:],
                           tb[2 * b_start:], k, c_max)
        start[nb], val[nb], s2[nb], s1[nb] = b_start, v, b2, b1
        nb += 1
    out = np.empty(L)
    for j in range(nb):
        stop = start[j + 1] if j + 1 < nb else L
        for l in range(start[j], stop):
            out[l] = val[j]
    return out


@njit(cache=True)
def _pava_into(y, w, out):
    """Weighted isotonic (non-decreasing) regression of y, as scipy.optimize.isotonic_regression."""
    L = y.size
    val = np.empty(L)
    wt = np.empty(L)
    cnt = np.empty(L, np.int64)
    nb = 0
    for l in range(L):
        val[nb], wt[nb], cnt[nb] = y[l], w[l], 1
        while nb > 0 and val[nb - 1] > val[nb]:
            tot = wt[nb - 1] + wt[nb]
            val[nb - 1] = (wt[nb - 1] * val[nb - 1] + wt[nb] * val[nb]) / tot
            wt[nb - 1] = tot
            cnt[nb - 1] += cnt[nb]
            nb -= 1
        nb += 1
    k = 0
    for j in range(nb):
        for _ in range(cnt[j]):
            out[k] = val[j]
            k += 1


@njit(cache=True)
def free_chains(slope, wts, n, mp, my, spp, spy, syy, cand, lo, hi, c_max):
    """Every rod's exact stiffness chain (``identify.identify_free``'s loop over rods, compiled).

    Per rod and candidate reset interval: the isotonic regression of the slopes along the
    chain, clipped to [0, c_max]; where that leaves c = 0 or ψ⁰ outside its bounds, the
    bounded PAVA instead. The candidate with the lower cost wins (a tie: the first).
    Returns c (L, N) and the reset interval of each rod.
    """
    L, N = slope.shape
    c = np.empty((L, N))
    reset = np.empty(N, np.int64)
    order = np.empty(L, np.int64)
    ys = np.empty(L)
    ws = np.empty(L)
    c_ord = np.empty(L)
    ci = np.empty(L)
    sp = np.empty(L)  # one rod's stats in chain order, for the bounded pass
    sy = np.empty(L)
    nn = np.empty(L)
    mps = np.empty(L)
    mys = np.empty(L)
    for i in range(N):
        best = np.inf
        have = False
        for k in range(cand.shape[0]):
            r = cand[k, i]
            for j in range(L):
                order[j] = (r + j) % L
                ys[j] = slope[order[j], i]
                ws[j] = wts[order[j], i]
            _pava_into(ys, ws, c_ord)
            bounded = False
            for j in range(L):
                v = min(max(c_ord[j], 0.0), c_max)
                ci[order[j]] = v
                if v <= 0.0:
                    bounded = True
                else:
                    p0 = (my[order[j], i] + v * mp[order[j], i]) / v
                    if p0 < lo[i] or p0 > hi[i]:
                        bounded = True
            if bounded:
                for j in range(L):
                    o = order[j]
                    sp[j], sy[j], nn[j], mps[j], mys[j] = spp[o, i], spy[o, i], n[o, i], mp[o, i], my[o, i]
                cb = pava_bounded(sp, sy, nn, mps, mys, lo[i], hi[i], c_max)
                for j in range(L):
                    ci[order[j]] = cb[j]
            cost = 0.0
            for l in range(L):
                v = ci[l]
                u = my[l, i] + v * mp[l, i]
                d = min(max(u, v * lo[i]), v * hi[i])
                e = u - d
                cost += spp[l, i] * v * v + 2.0 * spy[l, i] * v + syy[l, i] + n[l, i] * e * e
            if not have or cost < best - 1e-12 * abs(best):
                best = cost
                have = True
                reset[i] = r
                for l in range(L):
                    c[l, i] = ci[l]
    return c, reset


def warm_up() -> None:
    """Compile the kernels now (or load them from numba's on-disk cache)."""
    if HAVE_NUMBA:
        pava_bounded(np.ones(3), np.ones(3), np.ones(3), np.zeros(3), np.ones(3), -1.0, 1.0, np.inf)
        a = np.ones((3, 2))
        free_chains(a, a, a, a, a, a, a, a, np.zeros((2, 2), np.int64), -np.ones(2), np.ones(2), np.inf)
