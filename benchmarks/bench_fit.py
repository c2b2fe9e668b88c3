"""Per-stage cost of one fit (N = 20, L = 50, 300 frames) on one core, against the best baselines.

Run: .venv/bin/python benchmarks/bench_fit.py   (prints markdown tables; about 1-2 min)
Baselines, each what a user would really run on the same problem: for the identification,
scipy's trust-constr QP (exact gradient and Hessian, linear constraints) on each rod's
(c, d) problem, with both reset candidates; for the verification, solve_ivp's BDF and
Radau with the analytic Jacobian ``ChainDynamics.jac``, interval by interval.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import Bounds, LinearConstraint, minimize  # noqa: E402

import cilia_core.pipeline as _pipeline  # noqa: E402
from cilia_core import fit, load_trace, make_trace  # noqa: E402
from cilia_core.chain import resample_chain, to_relative  # noqa: E402
from cilia_core.forward import Control, simulate  # noqa: E402
from cilia_core.identify import identify_free, psi0_bounds, weak_interval_stats  # noqa: E402

clock = time.process_time  # CPU seconds of this one-threaded process: stable on a shared machine


class _CpuClock:
    """Stands in for ``time`` in the pipeline, so its stage timers read CPU time too."""

    perf_counter = staticmethod(clock)

    def __getattr__(self, name: str):
        return getattr(time, name)


_pipeline.time = _CpuClock()  # type: ignore[assignment]


def _best(f, repeat: int = 5) -> float:
    times = []
    for _ in range(repeat):
        t0 = clock()
        f()
        times.append(clock() - t0)
    return min(times)


def main() -> None:
    src = load_trace("sample_data/ciliary_beat.csv", n_rods=20)
    # 300 frames: the sample's 3 beats re-sampled at 100 frames per beat from its own smooth fit
    warm = fit(src, n_intervals=50)
    ph = np.arange(300) / 100.0
    phi = resample_chain(warm.smooth(ph % 1.0), 20)
    rng = np.random.default_rng(0)
    tr = make_trace(ph * warm.period, phi + np.deg2rad(0.5) * rng.standard_normal(phi.shape), period=warm.period)
    res = fit(tr, n_intervals=50)
    stages = {k: [] for k in res.timings}
    for _ in range(5):
        r = fit(tr, n_intervals=50)
        for k, v in r.timings.items():
            stages[k].append(v)
    print(f"## fit, N = 20, L = 50, 300 frames, CPU seconds of one thread (best of 5; load average "
          f"{os.getloadavg()[0]:.1f})\n")
    print("| stage | seconds |\n|---|---|")
    for k, v in stages.items():
        print(f"| {k} | {min(v):.4f} |")
    print(f"\nK_mean = {res.K_mean:.3e}, {res.solver_stats['method']} steps = {res.solver_stats['n_steps']}")

    # identification alone (the fit's weak-form statistics), and a QP solver on the same problem
    st = weak_interval_stats(res.phi_smooth, res.dphi_smooth, 50, 5000.0)
    y = res.q_rel + 5000.0 * to_relative(res.dphi_smooth)
    t_ident = _best(lambda: identify_free(res.psi_smooth, y, 50, stats=st))
    ident = identify_free(res.psi_smooth, y, 50, stats=st)
    assert np.allclose(ident.c, res.c, rtol=1e-9, atol=0.0), "not the fit's problem"
    t_qp, qp_cost, viol = qp_baseline(res.psi_smooth, st)
    gap = np.max((qp_cost - ident.cost) / ident.cost)
    print("\n## identification (N = 20, L = 50), the same per-rod QP\n")
    print("| method | seconds | worst relative objective above the exact one | worst constraint violation |")
    print("|---|---|---|---|")
    print(f"| exact isotonic + bounded PAVA | {t_ident:.5f} | 0 | 0 |")
    print(f"| trust-constr QP, exact gradient and Hessian, linear constraints | {t_qp:.2f} | {gap:.2e} "
          f"| {viol:.1e} |")
    print(f"\nspeed ratio: {t_qp / t_ident:.0f}x")

    # verification: the compiled BDF3 (the default) against scipy's BDF and Radau, each with
    # the analytic Jacobian (ChainDynamics.jac), at the fit's tolerances, interval by interval
    ctl = Control(ident.c, ident.psi0)
    phi0, dphi0 = res.smooth(np.array([0.0]), 0)[0], res.smooth(np.array([0.0]), 1)[0]

    def run(method):
        return simulate(ctl, damping=5000.0, phi0=phi0, dphi0=dphi0, t_eval=res.t, rtol=1e-4, atol=1e-6,
                        method=method)

    print("\n## verification (forward problem, one cycle, rtol 1e-4, atol 1e-6)\n")
    print("| method | CPU seconds (best of 3) | steps | RHS evals | Jacobians | LUs | K |")
    print("|---|---|---|---|---|---|---|")
    times = {}
    for name, method in (("BDF3 (default), compiled, analytic Jacobian", "BDF3"),
                         ("solve_ivp BDF, analytic Jacobian", "BDF"),
                         ("solve_ivp Radau, analytic Jacobian", "Radau")):
        times[method] = _best(lambda m=method: run(m), repeat=3)
        fw = run(method)
        assert fw.success and fw.method == method
        k_m = np.mean((fw.phi - res.phi_smooth) ** 2)
        print(f"| {name} | {times[method]:.3f} | {fw.n_steps} | {fw.nfev} | {fw.njev} | {fw.nlu} | {k_m:.4e} |")
    print(f"\nspeed ratio: {times['BDF'] / times['BDF3']:.1f}x against scipy BDF, "
          f"{times['Radau'] / times['BDF3']:.1f}x against scipy Radau")


def qp_baseline(psi: np.ndarray, st) -> tuple[float, np.ndarray, float]:
    """Each rod's (c, d) QP by trust-constr, for both reset candidates as identify_free tries.

    The objective is the exact quadratic Σ_l s_pp c² + 2 s_py c + s_yy + n (ȳ + c ψ̄ − d)²
    (scaled to 1 at c = d = 0), with its exact gradient and constant Hessian; the monotone
    chain from the reset, lo·c ≤ d ≤ hi·c (eq. 8) and c ≥ 0 are linear constraints.
    Returns (seconds, best cost per rod, worst constraint violation).
    """
    n_int, n_rods = st.n.shape
    lo, hi = psi0_bounds(n_rods)
    m = psi.shape[0] // n_int
    peak = np.argmax(psi, axis=0)
    cs = 10.0 * 5000.0  # c = cs·u, d = cs·v: a stiffness that relaxes in a tenth of a cycle
    eye = np.eye(n_int)
    best = np.full(n_rods, np.inf)
    viol = 0.0
    t0 = clock()
    for i in range(n_rods):
        n, mp, my = st.n[:, i], st.mean_psi[:, i], st.mean_y[:, i]
        spp, spy, syy = st.s_pp[:, i], st.s_py[:, i], st.s_yy[:, i]
        f0 = float(np.sum(syy + n * my**2))
        hess = np.block([[np.diag(2 * (spp + n * mp**2)), np.diag(-2 * n * mp)],
                         [np.diag(-2 * n * mp), np.diag(2 * n)]]) * cs**2 / f0
        grad0 = np.concatenate([2 * spy + 2 * n * my * mp, -2 * n * my]) * cs / f0
        for reset in (peak[i] // m, (peak[i] // m + 1) % n_int):
            order = np.roll(np.arange(n_int), -reset)
            chain = eye[order[1:]] - eye[order[:-1]]  # c[o(k+1)] − c[o(k)] ≥ 0
            a = np.vstack([np.hstack([chain, np.zeros_like(chain)]),
                           np.hstack([-lo[i] * eye, eye]), np.hstack([hi[i] * eye, -eye])])
            cons = LinearConstraint(a, 0.0, np.inf)
            x0 = np.concatenate([np.ones(n_int), np.clip(mp, lo[i], hi[i])])
            r = minimize(lambda x, h=hess, g=grad0: 0.5 * x @ h @ x + g @ x,
                         x0, jac=lambda x, h=hess, g=grad0: h @ x + g, hess=lambda x, h=hess: h,
                         method="trust-constr", constraints=[cons],
                         bounds=Bounds(np.r_[np.zeros(n_int), np.full(n_int, -np.inf)], np.inf),
                         options={"gtol": 1e-12, "xtol": 1e-14, "maxiter": 5000})
            c, d = r.x[:n_int] * cs, r.x[n_int:] * cs
            cost = float(np.sum(spp * c**2 + 2 * spy * c + syy + n * (my + c * mp - d) ** 2))
            v = float(max(0.0, -np.min(a @ r.x), -np.min(r.x[:n_int])))
            if cost < best[i]:
                best[i], viol = cost, max(viol, v)
    return clock() - t0, best, viol

if __name__ == "__main__":
    main()
