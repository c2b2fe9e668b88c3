"""Per-stage cost of one fit (N = 20, L = 50, 300 frames) on one core, against naive baselines.

Run: .venv/bin/python benchmarks/bench_fit.py   (prints a markdown table; nothing is asserted)
Baselines: SLSQP on the raw (c, d) variables of every rod; solve_ivp Radau with a
finite-difference Jacobian for the verification.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402
from scipy.optimize import minimize  # noqa: E402

from cilia_core import fit, load_trace, make_trace  # noqa: E402
from cilia_core.chain import resample_chain, to_relative  # noqa: E402
from cilia_core.forward import ChainDynamics, Control  # noqa: E402
from cilia_core.identify import identify_free, interval_stats, psi0_bounds  # noqa: E402


def _best(f, repeat: int = 5) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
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
    print("## fit, N = 20, L = 50, 300 frames, one core (best of 5)\n")
    print("| stage | seconds |\n|---|---|")
    for k, v in stages.items():
        print(f"| {k} | {min(v):.4f} |")
    print(f"\nK_mean = {res.K_mean:.3e}, {res.solver_stats['method']} steps = {res.solver_stats['n_steps']}")

    # identification alone, and the SLSQP baseline on the same problem
    y = res.q_rel + 5000.0 * to_relative(res.dphi_smooth)
    t_ident = _best(lambda: identify_free(res.psi_smooth, y, 50))
    ident = identify_free(res.psi_smooth, y, 50)
    st = interval_stats(res.psi_smooth, y, 50, 1.0 / res.t.size)
    lo, hi = psi0_bounds(20)
    t0 = time.perf_counter()
    slsqp_cost = np.empty(20)
    for i in range(20):
        order = np.roll(np.arange(50), -ident.reset_interval[i])
        n, mp, my = st.n[:, i], st.mean_psi[:, i], st.mean_y[:, i]
        spp, spy, syy = st.s_pp[:, i], st.s_py[:, i], st.s_yy[:, i]
        scale = max(ident.cost[i], 1.0)

        def f(x, n=n, mp=mp, my=my, spp=spp, spy=spy, syy=syy, scale=scale):
            c, d = x[:50] * 1e5, x[50:] * 1e5
            return np.sum(spp * c**2 + 2 * spy * c + syy + n * (my + c * mp - d) ** 2) / scale

        cons = [{"type": "ineq", "fun": lambda x, k=k, o=order: x[o[k + 1]] - x[o[k]]} for k in range(49)]
        cons += [{"type": "ineq", "fun": lambda x, l=l, lo=lo[i]: x[50 + l] - lo * x[l]} for l in range(50)]
        cons += [{"type": "ineq", "fun": lambda x, l=l, hi=hi[i]: hi * x[l] - x[50 + l]} for l in range(50)]
        x0 = np.concatenate([np.ones(50), np.zeros(50)])
        r = minimize(f, x0, method="SLSQP", bounds=[(0, None)] * 50 + [(None, None)] * 50,
                     constraints=cons, options={"maxiter": 500, "ftol": 1e-12})
        slsqp_cost[i] = r.fun * scale
    t_slsqp = time.perf_counter() - t0
    gap = np.max(slsqp_cost / ident.cost - 1)
    print("\n## identification (N = 20, L = 50)\n")
    print("| method | seconds | worst relative objective above the exact one |\n|---|---|---|")
    print(f"| exact isotonic + bounded PAVA | {t_ident:.5f} | 0 |")
    print(f"| SLSQP on 2NL variables | {t_slsqp:.2f} | {gap:.2e} |")
    print(f"\nspeed ratio: {t_slsqp / t_ident:.0f}x")

    # verification: BDF3 (the default) and Rodas3, analytic Jacobian, against Radau with a
    # finite-difference Jacobian
    ctl = Control(ident.c, ident.psi0)
    phi0, dphi0 = res.smooth(np.array([0.0]), 0)[0], res.smooth(np.array([0.0]), 1)[0]
    dyn = ChainDynamics(20, 5000.0)

    def radau_fd():
        y0 = np.concatenate([phi0, dphi0])
        for k in range(50):
            dyn.set_control(ctl.c[k], ctl.psi0[k])
            y0 = solve_ivp(dyn.rhs, (k / 50, (k + 1) / 50), y0, method="Radau", rtol=1e-4, atol=1e-6).y[:, -1]

    from cilia_core.forward import simulate

    def ours(method):
        return simulate(ctl, damping=5000.0, phi0=phi0, dphi0=dphi0, t_eval=res.t, rtol=1e-4, atol=1e-6,
                        method=method)

    t_ours = _best(lambda: ours("BDF3"), repeat=3)
    t_rodas = _best(lambda: ours("Rodas3"), repeat=3)
    fw_bdf, fw_rodas = ours("BDF3"), ours("Rodas3")
    t0 = time.perf_counter()
    radau_fd()
    t_fd = time.perf_counter() - t0
    y = np.concatenate([phi0, dphi0])
    t_rhs = _best(lambda: [dyn.rhs(0.0, y) for _ in range(1000)]) / 1000
    steps = fw_bdf.n_steps
    print("\n## verification (forward problem, one cycle)\n")
    print("| method | seconds | steps | RHS evals | K |\n|---|---|---|---|---|")
    for name, t_m, fw in (("BDF3 (default), analytic Jacobian", t_ours, fw_bdf),
                          ("Rodas3, analytic Jacobian", t_rodas, fw_rodas)):
        k_m = np.mean((fw.phi - res.phi_smooth) ** 2)
        print(f"| {name} | {t_m:.3f} | {fw.n_steps} | {fw.nfev} | {k_m:.4e} |")
    print(f"| solve_ivp Radau, finite-difference Jacobian | {t_fd:.3f} | | | |")
    print(f"\nspeed ratio: {t_fd / t_ours:.1f}x; one numpy right-hand side = {t_rhs * 1e6:.1f} µs; "
          f"{steps} BDF3 steps -> {t_ours / (steps * t_rhs):.2f} numpy right-hand sides' worth per step "
          "(benchmarks/bench_scaling.py compares with the compiled one)")


if __name__ == "__main__":
    main()
