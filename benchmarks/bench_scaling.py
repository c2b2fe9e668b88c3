"""Scaling of each stage of a fit with rods N, intervals L and frames; peak memory; RHS cost per step.

Run: .venv/bin/python benchmarks/bench_scaling.py [--repeat 3] [--quick]
(prints markdown tables, writes benchmarks/out/scaling.svg, scaling.png (matplotlib: the
``bench`` extra) and scaling.csv; nothing is asserted; one core, a few minutes)

Traces: the shipped sample beat's smooth fit, resampled to N rods and to F frames spread
over 3.1 beats (so phases do not repeat), with 0.5° noise; the period is given. Each
sweep holds the other two at N = 20, L = 50, F = 300. Times are the best of ``--repeat``
fits; peak memory is a separate run under tracemalloc (numpy's buffers are traced; the
compiled integrator's few (2N)² work arrays are not).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import csv  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import cilia_core.pipeline as _pipeline  # noqa: E402
from cilia_core import fit, load_trace, make_trace  # noqa: E402
from cilia_core.chain import resample_chain  # noqa: E402
from cilia_core.forward import ChainDynamics, Control, simulate  # noqa: E402
from cilia_core.pipeline import WEAK_SAMPLES_PER_INTERVAL  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "out"
STAGES = ("smoothing", "inverse_dynamics", "identification", "verification", "total")
BASE = {"N": 20, "L": 50, "F": 300}
SWEEPS = {"N": [5, 10, 20, 40, 80], "L": [5, 10, 25, 50, 100, 250, 500], "F": [50, 150, 500, 1500, 5000]}
QUICK = {"N": [5, 20, 80], "L": [5, 50, 500], "F": [50, 500, 5000]}
# Expected exponents from the algorithms, for the upper end of each sweep (see the notes printed below).
EXPECTED = {
    "N": {"smoothing": 1, "inverse_dynamics": 2, "identification": 2, "verification": 3, "total": 3},
    "L": {"smoothing": 1, "inverse_dynamics": 1, "identification": 1, "verification": 1, "total": 1},
    "F": {"smoothing": 1, "inverse_dynamics": 0, "identification": 0, "verification": 0, "total": 0},
}
LABEL = {"N": "rods N", "L": "intervals L", "F": "frames"}


class _CpuClock:
    """Stands in for ``time`` in the pipeline so its stage timers read this process's CPU time.

    The machine is shared; everything here runs on one thread, so CPU time is what a
    dedicated core would take, without the noise of the neighbours' load.
    """

    perf_counter = staticmethod(time.process_time)

    def __getattr__(self, name: str):
        return getattr(time, name)


def grid_size(n_intervals: int) -> int:
    return n_intervals * max(WEAK_SAMPLES_PER_INTERVAL, int(np.ceil(400 / n_intervals)))


class Source:
    """Smooth angles of the sample beat, to draw traces of any N and frame count from."""

    def __init__(self) -> None:
        src = load_trace(ROOT / "sample_data" / "ciliary_beat.csv", n_rods=20)
        self.warm = fit(src, n_intervals=50, verify=False)
        self.rng = np.random.default_rng(0)

    def trace(self, n_rods: int, frames: int, beats: float = 3.1):
        ph = np.arange(frames) * beats / frames
        phi = resample_chain(self.warm.smooth(ph % 1.0), n_rods)
        phi = phi + np.deg2rad(0.5) * self.rng.standard_normal(phi.shape)
        return make_trace(ph * self.warm.period, phi, period=self.warm.period, source=f"N{n_rods}_F{frames}")


def measure(tr, n_intervals: int, repeat: int) -> dict:
    best: dict[str, float] = {}
    res = None
    for k_rep in range(repeat):
        t0 = time.perf_counter()
        res = fit(tr, n_intervals=n_intervals)
        for k in STAGES:
            best[k] = min(best.get(k, np.inf), res.timings[k])
        best["wall"] = min(best.get("wall", np.inf), time.perf_counter() - t0)
        if k_rep == 0 and res.timings["total"] > 5.0:  # slow points: one timing is enough
            break
    tracemalloc.start()
    fit(tr, n_intervals=n_intervals)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {**best, "peak_mb": peak / 2**20, "steps": res.solver_stats["n_steps"], "nfev": res.solver_stats["nfev"],
            "K_mean": res.K_mean, "fit": res}


def slope(x, y) -> float:
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    return float(np.polyfit(lx, ly, 1)[0]) if len(lx) > 1 else float("nan")


def rhs_cost(n: int, res) -> tuple[float, float, float]:
    """Seconds per right-hand side at N rods: compiled (in a compiled loop) and numpy; and per Jacobian."""
    from numba import njit

    from cilia_core import _kernels

    rhs_into = _kernels._rhs_into
    if hasattr(_kernels, "_force_jac"):  # what a step evaluates: A and D = ∂(forces), no A⁻¹D
        force_jac = _kernels._force_jac

        @njit(cache=False)
        def jac_fn(y, m, adiag, c, psi0, b):
            return force_jac(y, y[y.size // 2:], m, adiag, c, psi0, b, np.zeros(_kernels.N_EXTRA))[1]
    else:
        jac_fn = _kernels._jac

    @njit(cache=False)
    def loop(k, y, m, adiag, c, psi0, b, jac):
        # the RHS as the integrators evaluate it: in place, into preallocated work arrays
        n = c.size
        out, v1, v2, v3 = np.empty(2 * n), np.empty(n), np.empty(n), np.empty(n)
        wa, wb, lo = np.empty((n, n)), np.empty((n, n)), np.zeros((n, n))
        ex = np.zeros(5)
        s = 0.0
        for _ in range(k):
            if jac:
                s += jac_fn(y, m, adiag, c, psi0, b)[0, 0]
            else:
                rhs_into(y, m, adiag, c, psi0, b, ex, out, wa, wb, lo, v1, v2, v3)
                s += out[n]
        return s

    dyn = ChainDynamics(n, 5000.0)
    dyn.set_control(res.c[0], res.psi0[0])
    y = np.concatenate([res.phi_smooth[0], res.dphi_smooth[0]])
    args = (y, dyn.m, dyn._adiag, dyn.c, dyn.psi0, dyn.b)
    loop(1, *args, False)
    loop(1, *args, True)
    reps = max(200, int(2e6 / n**3))
    out = []
    clock = time.process_time
    for jac in (False, True):
        t0 = clock()
        loop(reps, *args, jac)
        out.append((clock() - t0) / reps)
    t0 = clock()
    for _ in range(reps):
        dyn.rhs(0.0, y)
    t_np = (clock() - t0) / reps
    return out[0], t_np, out[1]


def verification_cost(res, method: str, repeat: int = 3) -> dict:
    """The fit's verification re-run alone with ``method``: best CPU seconds and solver counts."""
    st = res.solver_stats
    kw = dict(damping=5000.0, phi0=res.smooth(np.array([0.0]), 0)[0], dphi0=res.smooth(np.array([0.0]), 1)[0],
              t_eval=res.t, rtol=st["rtol"], atol=st["atol"], method=method)
    ctl = Control(res.c, res.psi0)
    fw = simulate(ctl, **kw)
    best = np.inf
    for _ in range(repeat):
        t0 = time.process_time()
        simulate(ctl, **kw)
        best = min(best, time.process_time() - t0)
    return {"s": best, "steps": fw.n_steps, "nfev": fw.nfev, "nlu": fw.nlu, "njev": fw.njev,
            "K": float(np.mean((fw.phi - res.phi_smooth) ** 2))}


# ---------------------------------------------------------------- the log-log plot (matplotlib)
COLORS = {"smoothing": "#1f77b4", "inverse_dynamics": "#ff7f0e", "identification": "#2ca02c",
          "verification": "#d62728", "total": "#444444"}


def plot_scaling(results: dict, stem: Path) -> list[Path]:
    """One log-log panel per sweep, a line per stage; writes ``stem``.svg and .png."""
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    panels = list(results)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), sharey=True,
                             constrained_layout=True)
    for ax, p in zip(np.atleast_1d(axes), panels, strict=True):
        xs = sorted(results[p])
        for k in STAGES:
            pts = [(x, results[p][x][k]) for x in xs if results[p][x][k] > 0]
            ax.loglog(*zip(*pts, strict=True), marker="o", ms=3.5, color=COLORS[k], label=k,
                      ls="--" if k == "total" else "-")
        ax.set_xticks(xs, [str(x) for x in xs], minor=False)
        ax.minorticks_off()
        ax.set_xlabel(f"{LABEL[p]} (others at N={BASE['N']}, L={BASE['L']}, F={BASE['F']})")
        ax.grid(True, which="major", color="#eee")
    np.atleast_1d(axes)[0].set_ylabel("CPU seconds")
    np.atleast_1d(axes)[0].legend(fontsize=8, loc="upper left")
    paths = [stem.with_suffix(".svg"), stem.with_suffix(".png")]
    for path in paths:
        fig.savefig(path, dpi=120)
    plt.close(fig)
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="three points per sweep")
    args = ap.parse_args()
    sweeps = QUICK if args.quick else SWEEPS
    OUT.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    load = os.getloadavg()[0]
    _pipeline.time = _CpuClock()  # type: ignore[assignment]
    source = Source()
    fit(source.trace(20, 300), n_intervals=50)  # compile / load the numba cache, not timed
    results: dict[str, dict[int, dict]] = {}
    for p, values in sweeps.items():
        results[p] = {}
        for v in values:
            cfg = {**BASE, p: v}
            tr = source.trace(cfg["N"], cfg["F"])
            r = measure(tr, cfg["L"], args.repeat)
            r.update(cfg)
            results[p][v] = r
            print(f"# {p}={v}: total {r['total']:.3f} s, peak {r['peak_mb']:.1f} MB, steps {r['steps']}", flush=True)

    rows = []
    print(f"\n## Cost of each stage (CPU seconds, best of {args.repeat}; one thread; load average at start "
          f"{load:.1f})\n")
    print("| sweep | N | L | F | grid G | smoothing | inverse dynamics | identification | verification "
          "| BDF3 steps | total | wall (best) | peak MB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for p, rs in results.items():
        for r in rs.values():
            print(f"| {p} | {r['N']} | {r['L']} | {r['F']} | {grid_size(r['L'])} | {r['smoothing']:.4f} "
                  f"| {r['inverse_dynamics']:.4f} | {r['identification']:.4f} | {r['verification']:.4f} "
                  f"| {r['steps']} | {r['total']:.4f} | {r['wall']:.4f} | {r['peak_mb']:.1f} |")
            rows.append({k: r[k] for k in ("N", "L", "F", *STAGES, "steps", "peak_mb", "K_mean")} | {"sweep": p})
    with (OUT / "scaling.csv").open("w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)

    print("\n## Fitted log-log exponent of each stage (whole sweep / upper half) against the expected one\n")
    print("| stage | " + " | ".join(f"{LABEL[p]}: fitted | expected" for p in results) + " |")
    print("|---|" + "---|---|" * len(results))
    for k in STAGES:
        cells = []
        for p, rs in results.items():
            xs = sorted(rs)
            up = xs[len(xs) // 2:]
            cells.append(f"{slope(xs, [rs[x][k] for x in xs]):.2f} / {slope(up, [rs[x][k] for x in up]):.2f}")
            cells.append(f"{EXPECTED[p][k]}")
        print(f"| {k} | " + " | ".join(cells) + " |")
    print("\nExpected (upper end of each sweep): smoothing is a dense B-spline design (F × K, K = min(distinct "
          "phases, 200) knots) plus one K×K eigenproblem, then an evaluation on the grid G ∝ L (G = L·max(16, "
          "⌈400/L⌉)); inverse dynamics and the weak-form statistics build the (G, N, N) inertia tensors; "
          "one BDF3 step is O(N³) (RHS and LU solves), and the integrator restarts at each of "
          "the L interval boundaries. Small sizes sit on fixed per-call overheads, so the whole-sweep "
          "exponents fall below the asymptotic ones. Smoothing's K×K eigenproblem (K ≤ 200) depends on "
          "neither N nor F and dominates it at these sizes, so its measured N and F exponents stay well "
          "below 1 (F·K² takes over only for F ≫ 10⁴); the total follows the verification, which does not "
          "depend on F.")

    print("\n## Peak memory (tracemalloc, one fit) against frames × N\n")
    print("| sweep | N | F | L | frames × N | G·N² | peak MB | bytes per frame·rod |")
    print("|---|---|---|---|---|---|---|---|")
    for p in ("F", "N"):
        for _v, r in results[p].items():
            fn = r["F"] * r["N"]
            print(f"| {p} | {r['N']} | {r['F']} | {r['L']} | {fn} | {grid_size(r['L']) * r['N'] ** 2} "
                  f"| {r['peak_mb']:.1f} | {r['peak_mb'] * 2**20 / fn:,.0f} |")
    for p in ("F", "N", "L"):
        xs = sorted(results[p])
        up = xs[len(xs) // 2:]
        print(f"\nmemory exponent in {LABEL[p]}: {slope(xs, [results[p][x]['peak_mb'] for x in xs]):.2f} whole sweep, "
              f"{slope(up, [results[p][x]['peak_mb'] for x in up]):.2f} upper half", end="")
    print()

    print("\n## Verification against the cost of its right-hand side (L = 50, F = 300)\n")
    print("The fit's verification re-run alone (best CPU seconds of 3) with the default BDF3 and, for "
          "comparison, scipy's Radau with the analytic Jacobian; the RHS is the compiled one, timed in a "
          "compiled loop.\n")
    print("| N | BDF3 steps | RHS evals | LUs | Jacobians | BDF3 s | s per step | compiled RHS s "
          "| step / RHS | RHS per step | rest / RHS | Radau steps | Radau s | Radau step / RHS "
          "| K BDF3 | K Radau |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n, r in results["N"].items():
        try:
            t_rhs, _, _ = rhs_cost(n, r["fit"])
        except Exception as exc:  # noqa: BLE001 -- the kernels' private helpers were renamed
            print(f"| {n} | compiled RHS not measurable: {exc} |")
            continue
        bd = verification_cost(r["fit"], "BDF3")
        ro = verification_cost(r["fit"], "Radau", repeat=1)  # Python, 10-20x slower: one timing
        per_step = bd["s"] / bd["steps"]
        rhs_per_step = bd["nfev"] / bd["steps"]
        print(f"| {n} | {bd['steps']} | {bd['nfev']} | {bd['nlu']} | {bd['njev']} | {bd['s']:.4f} "
              f"| {per_step:.2e} | {t_rhs:.2e} | {per_step / t_rhs:.1f} | {rhs_per_step:.2f} "
              f"| {per_step / t_rhs - rhs_per_step:.1f} | {ro['steps']} | {ro['s']:.4f} "
              f"| {ro['s'] / ro['steps'] / t_rhs:.1f} | {bd['K']:.4e} | {ro['K']:.4e} |")
    print("\nBDF3 (the default, the paper's method) is scipy's variable-order BDF capped at order 3, "
          "compiled: each step is a modified Newton iteration, about two right-hand sides and two "
          "N×N back-substitutions, with the LU of the iteration matrix reused until the step size or "
          "order changes (every few steps) and the Jacobian re-evaluated only when Newton fails with "
          "a stale one (a few times per interval; the integrator restarts at each of the L boundaries). "
          "With the velocity half eliminated, (I − cJ)dy = r is (s²A − sD_w − D_φ)dy_φ = s[A r_w + "
          "(sA − D_w) r_φ] with s = 1/c: one N×N LU. 'rest' is everything in a step that is not a right-hand side "
          "(LUs, solves, the error estimate and order selection, the difference-array updates, the "
          "dense output). scipy's Radau (order 5, a 3-stage implicit Runge-Kutta method, in Python) "
          "takes fewer, costlier steps. The reference RHS is the in-place _rhs_into "
          "with preallocated work arrays, exactly what BDF3's Newton loop calls. The target is "
          "≤ 5 RHS' worth per step. K is the mean squared angle misfit against the smooth fit "
          "on the grid (the fit's K_mean).")
    plots = plot_scaling({p: {v: {k: r[k] for k in STAGES} for v, r in rs.items()} for p, rs in results.items()},
                         OUT / "scaling")
    print(f"\nwrote {', '.join(str(x) for x in plots)} and {OUT / 'scaling.csv'} "
          f"({time.perf_counter() - t_all:.0f} s)")


if __name__ == "__main__":
    main()
